"""Logging set-up: one JSON object per line on stdout, for journald and for machines.

structlog events and stdlib `logging` records (canopen and python-can log through the
latter) go through the same renderer and the same locked writer, so every line is one
complete JSON document. Under systemd (JOURNAL_STREAM set) each line starts with the
sd-daemon priority prefix "<N>", which journald turns into the record's priority.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from typing import Any, TextIO

import structlog
from structlog.typing import EventDict, Processor, WrappedLogger

_LEVELS: dict[str, int] = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}

# sd-daemon(3) priorities, keyed by the level names structlog.processors.add_log_level writes.
_PRIORITIES: dict[str, int] = {"debug": 7, "info": 6, "warning": 4, "error": 3, "critical": 2}


class _LineWriter:
    """Writes whole lines under one lock, shared by structlog and stdlib output."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self._lock = threading.Lock()

    def write_line(self, line: str) -> None:
        with self._lock:
            self._stream.write(line + "\n")
            self._stream.flush()


class _JsonLineLogger:
    """structlog's wrapped logger: writes the rendered line, whatever the level method."""

    def __init__(self, writer: _LineWriter, name: str) -> None:
        self.name = name  # read by structlog.stdlib.add_logger_name
        self._writer = writer

    def msg(self, message: str) -> None:
        self._writer.write_line(message)

    debug = info = warning = error = critical = msg


class _JsonLineLoggerFactory:
    """Called by structlog.get_logger(*args); the first argument names the logger."""

    def __init__(self, writer: _LineWriter) -> None:
        self._writer = writer

    def __call__(self, *args: Any) -> _JsonLineLogger:
        return _JsonLineLogger(self._writer, str(args[0]) if args else "root")


class _JsonLineRenderer:
    """JSON rendering, plus the journald priority prefix when logging to the journal."""

    def __init__(self, journal: bool) -> None:
        self._json = structlog.processors.JSONRenderer()
        self._journal = journal

    def __call__(self, logger: WrappedLogger, method_name: str, event_dict: EventDict) -> str:
        line = str(self._json(logger, method_name, event_dict))
        if self._journal:
            return f"<{_PRIORITIES.get(event_dict.get('level', ''), 6)}>{line}"
        return line


class _StdlibHandler(logging.Handler):
    """Hands stdlib records to the shared writer after structlog-style formatting."""

    def __init__(self, writer: _LineWriter, level: int) -> None:
        super().__init__(level)
        self._writer = writer

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._writer.write_line(self.format(record))
        except Exception:  # logging.Handler contract: report the failure, never raise
            self.handleError(record)


# python-can's socketcand client logs a normal split TCP read as a warning
# ("Got incomplete message"); only its errors are worth an operator's attention.
_QUIETED = {"can.interfaces.socketcand": logging.ERROR}


def quiet_library_loggers() -> None:
    """Silence library log lines that are not problems (also used by the tools)."""
    for name, lvl in _QUIETED.items():
        logging.getLogger(name).setLevel(lvl)


def configure_logging(level: str = "info", stream: TextIO = sys.stdout) -> None:
    """Set up structlog and stdlib logging; calling it again replaces the previous set-up.

    `level` filters structlog events. Stdlib records pass from WARNING up (or from `level`,
    if higher), so chatty libraries cannot flood the journal from inside the control loop.
    """
    quiet_library_loggers()
    try:
        levelno = _LEVELS[level.lower()]
    except KeyError:
        raise ValueError(
            f"unknown log level {level!r}, expected one of {sorted(_LEVELS)}"
        ) from None

    writer = _LineWriter(stream)
    renderer = _JsonLineRenderer(journal="JOURNAL_STREAM" in os.environ)
    shared: list[Processor] = [
        structlog.processors.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True, key="timestamp"),
    ]

    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            *shared,
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(levelno),
        logger_factory=_JsonLineLoggerFactory(writer),
        # No caching: loggers created before a re-configuration must follow it.
        cache_logger_on_first_use=False,
    )

    stdlib_level = max(levelno, logging.WARNING)
    handler = _StdlibHandler(writer, stdlib_level)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=shared,
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                structlog.processors.format_exc_info,
                renderer,
            ],
        )
    )
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _StdlibHandler)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(stdlib_level)
