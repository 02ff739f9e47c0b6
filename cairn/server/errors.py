"""Domain errors of the HTTP service; ``cairn.server.problems`` maps each to a problem body."""
from __future__ import annotations

from dataclasses import dataclass

from cairn.frontends.errors import CairnError


@dataclass(frozen=True)
class FieldError:
    """One offending field: a human-readable path (``scans[3].ranges[17]``) and why."""

    field: str
    reason: str


class ServiceError(CairnError):
    """Base of the errors the service reports to a client. ``status`` is the HTTP status."""

    status: int = 400
    title: str = "Bad request"
    slug: str = "bad-request"

    def __init__(self, detail: str, errors: list[FieldError] | None = None, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.detail = detail
        self.errors = list(errors or [])
        self.headers = dict(headers or {})


class UnknownSession(ServiceError):
    status, title, slug = 404, "Unknown session", "unknown-session"

    def __init__(self, session_id: str):
        super().__init__(f"no session with id {session_id!r}")
        self.session_id = session_id


class UnknownMap(ServiceError):
    status, title, slug = 404, "Unknown map", "unknown-map"

    def __init__(self, map_id: str):
        super().__init__(f"no map with id {map_id!r}")
        self.map_id = map_id


class InvalidMap(ServiceError):
    """An uploaded map (PGM + YAML) cannot be read, or a map source cannot be used."""

    status, title, slug = 422, "Invalid map", "invalid-map"


class BatchConflict(ServiceError):
    """The batch_id was already accepted with different content."""

    status, title, slug = 409, "Batch id reused with different content", "batch-conflict"


class InvalidBatch(ServiceError):
    """The batch is well-formed JSON but breaks a rule (limits, ordering across batches)."""

    status, title, slug = 422, "Invalid batch", "invalid-batch"


class StaleStamp(InvalidBatch):
    """A stamp is not newer than the last one accepted for its stream in this session."""

    title, slug = "Stamp not newer than the session's last accepted stamp", "stale-stamp"


class OdometrySourceConflict(InvalidBatch):
    """Odometry poses in a session fed raw wheels/IMU, or the other way round: one source per session."""

    title, slug = "One odometry source per session", "odometry-source-conflict"


class SessionFailed(ServiceError):
    """The session's pipeline stopped on an error: it takes no more batches (its log is kept; delete it)."""

    status, title, slug = 409, "Session failed", "session-failed"


class LimitExceeded(ServiceError):
    """A request is over a documented size limit (see server.settings.Settings)."""

    status, title, slug = 413, "Request over a size limit", "limit-exceeded"


class FlushTimeout(ServiceError):
    status, title, slug = 504, "Flush timed out", "flush-timeout"


class Unauthorized(ServiceError):
    """No API key, or one the service does not know (RFC 6750 Bearer)."""

    status, title, slug = 401, "Unauthorized", "unauthorized"

    def __init__(self, detail: str, invalid_token: bool):
        challenge = 'Bearer realm="cairn"' + (', error="invalid_token"' if invalid_token else "")
        super().__init__(detail, headers={"WWW-Authenticate": challenge})


class SessionLimit(ServiceError):
    """The key already holds ``max_sessions_per_key`` live sessions; deleting one frees a place."""

    status, title, slug = 422, "Too many sessions for this key", "session-limit"


class SessionBacklogged(ServiceError):
    """The session's worker is ``max_pending_batches`` behind: retry after a while."""

    status, title, slug = 429, "Session backlogged", "session-backlogged"


class UnsupportedMediaType(ServiceError):
    """A request body that does not say it is JSON (Content-Type application/json)."""

    status, title, slug = 415, "Body must be JSON", "unsupported-media-type"


class BodyNotJson(ServiceError):
    """The body does not parse as JSON."""

    title, slug = "Body is not JSON", "body-not-json"


class BodyTooDeep(ServiceError):
    """The body is JSON nested deeper than the parser goes."""

    title, slug = "Body nested too deeply", "body-too-deep"


class StorageFull(ServiceError):
    """The store cannot grow: the disk is full, or the store is at CAIRN_MAX_STORE_BYTES."""

    status, title, slug = 507, "Storage full", "storage-full"


class StorageUnavailable(ServiceError):
    """The store failed to write (an I/O error): nothing was stored; retry later."""

    status, title, slug = 503, "Storage unavailable", "storage-unavailable"


class ServiceFull(ServiceError):
    """The service holds CAIRN_MAX_SESSIONS live sessions, every key together."""

    status, title, slug = 503, "Service full", "service-full"


class BadIdempotencyKey(ServiceError):
    """An Idempotency-Key header that is not 1-255 visible ASCII characters."""

    title, slug = "Bad Idempotency-Key", "bad-idempotency-key"


class IdempotencyKeyReused(ServiceError):
    """An Idempotency-Key already names a request with another body (draft-ietf-httpapi-idempotency-key-header)."""

    status, title, slug = 422, "Idempotency-Key reused with another request", "idempotency-key-reused"


class IdempotencyKeyInUse(ServiceError):
    """The session an Idempotency-Key created is being deleted: the key is free once it is gone."""

    status, title, slug = 409, "Idempotency-Key in use", "idempotency-key-in-use"


class LocalizeBusy(ServiceError):
    """CAIRN_GLOBAL_LOCALIZE_CONCURRENCY global localisations are running: retry after a while."""

    status, title, slug = 503, "Global localisation busy", "localize-busy"
