"""One logging set-up for every ``qbfd`` command.

Every subcommand takes ``--log-level`` (DEBUG, INFO, WARNING, ERROR; default
INFO) and ``--log-format`` (``text`` or ``json``); :mod:`qbfd.cli` calls
:func:`configure` once, before the command runs. Records go to stderr, one
line each:

* ``text``: ``2026-12-15T07:57:58.123+00:00 INFO qbfd.diagnoser: message``.
  Under journald (stderr is the journal's stream: ``JOURNAL_STREAM`` names
  its device and inode) the time stamp is left out, since the journal stamps
  every entry itself, and the line starts with its syslog priority
  (``<4>WARNING qbfd.agent: ...``), which journald takes as the entry's
  priority (``journalctl -p warning``) and strips;
* ``json``: one object per line, ``{"time", "level", "logger", "message"}``,
  and ``"exception"`` with the traceback when there is one. The time is a
  field here, for whatever ships the lines on, so it stays under journald.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from datetime import datetime
from typing import IO, Any

__all__ = [
    "FORMATS",
    "LEVELS",
    "RateLimitedLog",
    "add_arguments",
    "configure",
    "set_stream",
    "under_journal",
    "worth_logging",
]

LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
FORMATS = ("text", "json")

#: syslog priorities (sd-daemon(3)) of the levels, for journald
_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


def _level(text: str) -> str:
    level = text.upper()
    if level not in LEVELS:
        raise argparse.ArgumentTypeError(f"invalid level {text!r}: choose from {', '.join(LEVELS)}")
    return level


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` and ``--log-format``, which every subcommand takes."""
    group = parser.add_argument_group("logging")
    group.add_argument(
        "--log-level", type=_level, default="INFO", metavar="LEVEL",
        help=f"least severe level logged: {', '.join(LEVELS)} (default INFO; any case)",
    )
    group.add_argument(
        "--log-format", choices=FORMATS, default="text",
        help="text: time stamp, level, logger, message (no time stamp under journald); "
        "json: one object per line (default text)",
    )


def _iso(created: float) -> str:
    return datetime.fromtimestamp(created).astimezone().isoformat(timespec="milliseconds")


class TextFormatter(logging.Formatter):
    """``TIME LEVEL LOGGER: MESSAGE``; under journald ``<PRIORITY>LEVEL LOGGER: MESSAGE``."""

    def __init__(self, journal: bool = False) -> None:
        stamp = "" if journal else "%(asctime)s "
        super().__init__(f"{stamp}%(levelname)s %(name)s: %(message)s")
        self.journal = journal

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:  # noqa: N802 (logging's name)
        return _iso(record.created)

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if self.journal:
            # each line is an entry of its own there (a traceback too): each gets the priority
            priority = f"<{_PRIORITY.get(record.levelno, 6)}>"
            return "\n".join(priority + line for line in text.split("\n"))
        return text


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time, level, logger, message (and exception)."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": _iso(record.created),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        elif record.exc_text:
            out["exception"] = record.exc_text
        return json.dumps(out, ensure_ascii=False)


def under_journal(stream: IO[Any]) -> bool:
    """Is ``stream`` connected to the journal? (``JOURNAL_STREAM`` is ``DEVICE:INODE`` of it.)

    The variable is inherited by every child, so it counts only when the
    stream really is that socket (systemd.exec(5), ``$JOURNAL_STREAM``).
    """
    value = os.environ.get("JOURNAL_STREAM", "")
    device, sep, inode = value.partition(":")
    if not sep:
        return False
    try:
        info = os.fstat(stream.fileno())
        return (info.st_dev, info.st_ino) == (int(device), int(inode))
    except (AttributeError, OSError, ValueError):
        return False


class _Handler(logging.StreamHandler):
    """The handler :func:`configure` installs (told apart from anyone else's)."""


def configure(level: str = "INFO", fmt: str = "text", stream: IO[Any] | None = None) -> logging.Handler:
    """Log records of ``level`` and above to ``stream`` (default stderr) in format ``fmt``.

    Replaces the handler an earlier call installed, so calling it again
    (tests, one process running several commands) does not double lines.
    """
    stream = sys.stderr if stream is None else stream
    handler = _Handler(stream)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter(journal=under_journal(stream)))
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _Handler)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(getattr(logging, _level(level)))
    return handler


def set_stream(stream: Any) -> None:
    """Write the configured records to ``stream`` from now on, in the same format.

    For a process whose stderr must never block it (the agent writes its log
    through the same never-blocking output as its children's stderr).
    """
    for handler in logging.getLogger().handlers:
        if isinstance(handler, _Handler):
            handler.setStream(stream)


def worth_logging(count: int, first: int = 3, every: int = 1000) -> bool:
    """Whether the ``count``-th occurrence of a per-message refusal is logged: the first few, then every so often."""
    return count <= first or count % every == 0


class RateLimitedLog:
    """Logs a recurring error the first ``first`` times, then at most once per ``period`` s.

    For the errors of periodic tasks and of every message: one fault that
    repeats each slice or each sample must not bury the log (nor cost more
    than the work). ``what`` names the kind of error (a fixed string, so the
    keys stay few); each line after the first ones says how many like it
    were left out since the last.
    """

    def __init__(
        self, logger: logging.Logger, period: float = 60.0, first: int = 3, clock: Any = time.monotonic
    ) -> None:
        self.logger = logger
        self.period = period
        self.first = first
        self.clock = clock
        self.counts: dict[str, int] = {}  # every occurrence, logged or not
        self._left_out: dict[str, int] = {}
        self._last: dict[str, float] = {}

    def __call__(self, what: str, message: str, *args: Any, level: int = logging.ERROR, exc_info: bool = True) -> bool:
        """Log ``message % args`` about ``what`` (with the traceback) unless too soon; True if logged."""
        count = self.counts[what] = self.counts.get(what, 0) + 1
        now = self.clock()
        if count > self.first and now - self._last.get(what, -float("inf")) < self.period:
            self._left_out[what] = self._left_out.get(what, 0) + 1
            return False
        left_out = self._left_out.pop(what, 0)
        if left_out:
            message = f"{message} ({left_out} more like it not logged in the last {self.period:g} s)"
        self._last[what] = now
        self.logger.log(level, message, *args, exc_info=exc_info)
        return True
