"""structlog for the daemon: JSON lines off a terminal (journald), console format on one.

Only the asyncio thread logs. The control thread bumps counters and posts to the bounded
EventQueue; the asyncio side turns those events into log lines (see scarabd.event_log).
"""
from __future__ import annotations

import logging
import sys

import structlog

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def configure_logging(level: str = "info", fmt: str = "auto", stream=None) -> None:
    stream = stream or sys.stderr
    tty = stream.isatty() if fmt == "auto" else fmt == "console"
    processors = [
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=not tty),
    ]
    if tty:
        processors.append(structlog.dev.ConsoleRenderer(colors=stream.isatty()))
    else:
        processors += [structlog.processors.format_exc_info, structlog.processors.JSONRenderer()]
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(stream),
        cache_logger_on_first_use=True,
    )


def get_logger(name: str = "scarabd"):
    return structlog.get_logger(name).bind(logger=name)
