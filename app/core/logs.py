"""One logging configuration for the service's processes (``liftmon serve``, ``worker``, the API
under uvicorn): text lines, or one JSON object per line with ``LIFTMON_LOG_FORMAT=json`` (for a log
collector). uvicorn gets the same configuration (:func:`log_config` is what ``uvicorn.run`` is given),
so its access and error logs come out in the same format as ours."""

from __future__ import annotations

import datetime as dt
import json
import logging
import logging.config
from typing import Any

TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time (UTC, ISO 8601), level, logger, message, exception."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": dt.datetime.fromtimestamp(record.created, dt.timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname, "logger": record.name, "message": record.getMessage(),
            "process": record.process,
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def log_config(level: str = "info", fmt: str = "text") -> dict[str, Any]:
    """A :func:`logging.config.dictConfig` dictionary: one stderr handler on the root logger, in
    ``fmt`` (``text`` or ``json``); uvicorn's and huey's loggers pass their records to it."""
    if fmt not in ("text", "json"):
        raise ValueError(f"log format must be text or json, got {fmt!r}")
    level = level.upper()
    passthrough = {"level": level, "handlers": [], "propagate": True}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"text": {"format": TEXT_FORMAT}, "json": {"()": "app.core.logs.JsonFormatter"}},
        "handlers": {"stderr": {"class": "logging.StreamHandler", "formatter": fmt, "stream": "ext://sys.stderr"}},
        "root": {"level": level, "handlers": ["stderr"]},
        "loggers": {**{name: dict(passthrough) for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "huey")},
                    # a line per request of the upload client and per alembic plugin is noise at info
                    **{name: {"level": "WARNING"} for name in ("httpx", "httpcore", "alembic.runtime.plugins")}},
    }


def configure(level: str = "info", fmt: str = "text") -> dict[str, Any]:
    """Configure this process's logging; returns the configuration (to hand to uvicorn)."""
    config = log_config(level, fmt)
    logging.config.dictConfig(config)
    return config
