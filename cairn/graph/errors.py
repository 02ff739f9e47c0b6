"""Domain errors of the estimation core."""
from cairn.frontends.errors import CairnError


class GraphError(CairnError):
    """The backend or the pipeline cannot do what was asked."""


class OutOfOrder(GraphError):
    """A measurement arrived older than one already consumed."""
