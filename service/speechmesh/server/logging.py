"""Structured logs: one JSON object per line (``log_format=json``), or plain text for development.

Every record carries the request id of the request it was logged in (a context variable the middleware sets),
so a line from deep in a handler can be matched with the access line of its request. Logs never hold request
bodies, transcripts or API keys: the access line names the route template and the status only, and a filter
masks anything that looks like a bearer token in case a message quotes a header.
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import re
import sys
from typing import Any

REQUEST_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("speechmesh_request_id", default=None)
ACCESS = logging.getLogger("speechmesh.access")

# Fields a record may carry (``log.info(..., extra={...})``) that the JSON line names as they are.
FIELDS = ("request_id", "route", "method", "status", "duration_ms", "client", "kind")
_BEARER = re.compile(r"(?i)(bearer\s+)[^\s,;\"']+")


class RequestIdFilter(logging.Filter):
    """Adds the current request's id to every record logged while it is handled; masks bearer tokens."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "request_id", None) is None:
            record.request_id = REQUEST_ID.get()
        if isinstance(record.msg, str) and "earer" in record.msg:
            record.msg = _BEARER.sub(r"\1[redacted]", record.msg)
        return True


class JsonFormatter(logging.Formatter):
    """``{"time", "level", "logger", "message", "request_id", "route", "status", "duration_ms", ...}`` per line."""

    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        doc: dict[str, Any] = {
            "time": dt.datetime.fromtimestamp(record.created, dt.timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": _BEARER.sub(r"\1[redacted]", message) if "earer" in message else message,
        }
        for name in FIELDS:
            value = getattr(record, name, None)
            if value is not None:
                doc[name] = value
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, ensure_ascii=False, default=str)


TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"


def configure_logging(log_format: str = "text", level: str | int = "INFO", stream=None) -> logging.Handler:
    """Route every logger (uvicorn's too) through one handler on the root logger, in ``log_format``.

    Replaces the root logger's handlers, so calling it twice does not double lines. Returns the handler.
    """
    if log_format not in ("text", "json"):
        raise ValueError(f"log_format must be 'text' or 'json', not {log_format!r}")
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter() if log_format == "json" else logging.Formatter(TEXT_FORMAT))
    handler.addFilter(RequestIdFilter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level if isinstance(level, int) else level.upper())
    # uvicorn's loggers propagate to the root (uvicorn.run(log_config=None) leaves them unconfigured); its access
    # log is off, because the middleware's access line says the same with the request id and without the query.
    for name in ("uvicorn", "uvicorn.error"):
        logging.getLogger(name).handlers.clear()
        logging.getLogger(name).propagate = True
    logging.getLogger("uvicorn.access").disabled = True
    return handler


def log_access(route: str, method: str, status: int, seconds: float, request_id: str) -> None:
    """The one access line per request: route template (never the query or body), status and duration."""
    ACCESS.info("%s %s %d", method, route, status,
                extra={"request_id": request_id, "route": route, "method": method, "status": status,
                       "duration_ms": round(seconds * 1e3, 2)})  # fmt: skip
