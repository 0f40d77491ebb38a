"""Log setup for the ``rndf-server`` entry point: plain text or one JSON object per line.

Only entry points call ``setup_logging``; modules just use ``logging.getLogger(__name__)``.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Hashable

__all__ = ["JsonFormatter", "log_every", "setup_logging"]

_TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
# LogRecord attributes that are not user extras
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """{"ts": ISO-8601 UTC, "level", "logger", "message", "thread", extras..., "exc"?}."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": dt.datetime.fromtimestamp(record.created, dt.timezone.utc).isoformat(
                timespec="milliseconds"
            ),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "thread": record.threadName,
        }
        entry.update({k: v for k, v in vars(record).items() if k not in _STANDARD})
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


class _ServerHandler(logging.StreamHandler):
    """Marks the handler setup_logging installed, so a second call replaces it."""


def setup_logging(log_format: str = "text", level: str = "INFO") -> Callable[[], None]:
    """Send the root logger's records at ``level`` and above to stderr as ``log_format``.

    Returns a function that undoes it (for callers of ``main`` in a longer-lived process).
    """
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _ServerHandler)]:
        root.removeHandler(old)
    handler = _ServerHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if log_format == "json" else logging.Formatter(_TEXT_FORMAT))
    previous_level = root.level
    root.addHandler(handler)
    root.setLevel(level.upper())

    def undo() -> None:
        root.removeHandler(handler)
        root.setLevel(previous_level)

    return undo


_LOG_INTERVAL_S = 10.0
_last_logged: dict[Hashable, tuple[float, int]] = {}  # key -> (time logged, times suppressed since)
_last_logged_lock = threading.Lock()


def log_every(
    logger: logging.Logger, key: Hashable, level: int, message: str, *args: object,
    interval_s: float = _LOG_INTERVAL_S,
) -> None:
    """Log ``message % args`` as one line, at most once per ``interval_s`` per ``key`` (a
    cause: e.g. the error kind and the method), saying how many were left out meanwhile,
    so that a flood of bad requests cannot flood the log."""
    now = time.monotonic()
    with _last_logged_lock:
        last, suppressed = _last_logged.get(key, (-float("inf"), 0))
        if now - last < interval_s:
            _last_logged[key] = (last, suppressed + 1)
            return
        _last_logged[key] = (now, 0)
    if suppressed:
        message += " (%d more like it in the last %.0f s not logged)"
        args = (*args, suppressed, now - last)
    logger.log(level, message, *args)
