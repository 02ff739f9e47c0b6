"""Structured logs: one line per event, logfmt (``key=value``) or JSON, carrying request and session ids.

The ids travel in context variables: the request middleware sets ``request_id``
(and ``session_id`` once the route is known), each session worker sets
``session_id`` in its own thread, and :class:`ContextFilter` copies both onto every
record, so a handler's or the core's ``log.info(...)`` needs no extra arguments.
"""
from __future__ import annotations

import contextvars
import json
import logging
import time

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("cairn_request_id", default=None)
session_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("cairn_session_id", default=None)

# Record attributes that are logging's own, not fields a caller passed with ``extra=``
_STANDARD = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "request_id", "session_id", "color_message"}


class ContextFilter(logging.Filter):
    """Put the current request and session ids on the record (an explicit ``extra=`` wins)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "request_id", None) is None:
            record.request_id = request_id_var.get()
        if getattr(record, "session_id", None) is None:
            record.session_id = session_id_var.get()
        return True


def _fields(record: logging.LogRecord) -> dict:
    fields = {
        "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
        "level": record.levelname.lower(),
        "logger": record.name,
        "msg": record.getMessage(),
    }
    for key in ("request_id", "session_id"):
        if getattr(record, key, None) is not None:
            fields[key] = getattr(record, key)
    for key, value in vars(record).items():
        if key not in _STANDARD and not key.startswith("_"):
            fields[key] = value
    return fields


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        fields = _fields(record)
        if record.exc_info:
            fields["exc"] = self.formatException(record.exc_info)
        return json.dumps(fields, default=str)


class LogfmtFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        fields = _fields(record)
        if record.exc_info:
            fields["exc"] = self.formatException(record.exc_info)
        return " ".join(f"{k}={_logfmt_value(v)}" for k, v in fields.items())


def _logfmt_value(value) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)
    if text and not any(c in text for c in ' ="\\\n\t'):
        return text
    return json.dumps(text)


def configure_logging(level: str, fmt: str) -> None:
    """Root logger -> stderr in ``fmt`` ("logfmt" or "json"); uvicorn's loggers go through it too."""
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else LogfmtFormatter())
    handler.addFilter(ContextFilter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True
