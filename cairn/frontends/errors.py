"""The root of Cairn's exceptions; every package subclasses it."""


class CairnError(Exception):
    """Base class of every error Cairn raises on purpose."""


class FrontendError(CairnError):
    """A frontend was given input it cannot work with."""


class DegenerateMatch(FrontendError):
    """Scan matching had too few correspondences to constrain a pose."""
