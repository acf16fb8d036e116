"""Which process is a component: selectors and their resolution over procfs.

A selector is written ``KIND:VALUE``:

``pid:N``          that pid
``name:PROCNAME``  processes whose name is PROCNAME (the kernel's ``comm``,
                   or the basename of argv[0] when the name is longer than
                   the 15 characters ``comm`` keeps, as ``ps`` and psutil do)
``cmd:REGEX``      processes whose arguments, joined by spaces, match REGEX
                   (``re.search``)
``pidfile:PATH``   the pid written in PATH, read again at every resolution

Resolution lists every live (non-zombie) match, oldest first, so that the
agent can pick one deterministically: the oldest is the one that was there
first, e.g. the parent of a pool of workers.
"""

from __future__ import annotations

import os
import re
from collections.abc import Collection
from dataclasses import dataclass, field
from stat import S_ISREG

from qbfd.agent.procfs import ProcessGone, Procfs, ProcStat

__all__ = ["SELECTOR_KINDS", "Resolution", "Selector", "own_lineage", "resolve"]

SELECTOR_KINDS = ("pid", "name", "cmd", "pidfile")
_COMM_LENGTH = 15  # TASK_COMM_LEN - 1


@dataclass(frozen=True)
class Selector:
    """A parsed ``KIND:VALUE`` selector (build it with :meth:`parse`)."""

    kind: str
    value: str
    pattern: re.Pattern[str] | None = field(default=None, compare=False, repr=False)

    @classmethod
    def parse(cls, text: str) -> Selector:
        """Parse and check a selector; ValueError says what is wrong with ``text``."""
        kind, sep, value = text.partition(":")
        if not sep or kind not in SELECTOR_KINDS:
            raise ValueError(
                f"invalid selector {text!r}: expected pid:N, name:PROCNAME, cmd:REGEX or pidfile:PATH"
            )
        if not value:
            raise ValueError(f"invalid selector {text!r}: nothing after {kind}:")
        if kind == "pid":
            if not value.isdigit() or int(value) <= 0:
                raise ValueError(f"invalid selector {text!r}: pid must be a positive integer")
            return cls(kind, str(int(value)))
        if kind == "pidfile" and "\0" in value:
            raise ValueError(f"invalid selector {text!r}: the pidfile path contains a NUL byte")
        if kind == "cmd":
            try:
                pattern = re.compile(value)
            except re.error as exc:
                raise ValueError(f"invalid selector {text!r}: bad regular expression: {exc}") from None
            return cls(kind, value, pattern)
        return cls(kind, value)

    def __str__(self) -> str:
        return f"{self.kind}:{self.value}"


@dataclass(frozen=True)
class Resolution:
    """The processes a selector matches, oldest first, and why none if so."""

    matches: tuple[ProcStat, ...]
    #: why nothing could match (e.g. an unreadable pidfile), for the log
    problem: str | None = None


def own_lineage(procfs: Procfs, pid: int | None = None) -> frozenset[int]:
    """``pid`` (default: this process) and its ancestors.

    They are never a component: the agent's own command line holds every
    ``cmd:`` pattern it was given, and so may the shell that started it.
    """
    pid = os.getpid() if pid is None else pid
    lineage = set()
    while pid > 0 and pid not in lineage:
        lineage.add(pid)
        try:
            pid = procfs.stat(pid).ppid
        except (ProcessGone, OSError, ValueError):
            break
    return frozenset(lineage)


def _name_matches(procfs: Procfs, pid: int, name: str) -> bool:
    comm = procfs.comm(pid)
    if comm == name:
        return True
    if len(comm) == _COMM_LENGTH and name.startswith(comm):
        args = procfs.cmdline(pid)
        return bool(args) and os.path.basename(args[0]) == name
    return False


def _read_pidfile(path: str) -> tuple[int | None, str | None]:
    """The pid in the file at ``path``, or why there is none.

    Opened without blocking and read only if it is a regular file: a FIFO
    at the path would otherwise hold the agent's loop until a writer came.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        return None, f"pidfile {path} does not exist"
    except OSError as exc:
        return None, f"pidfile {path} cannot be read: {exc.strerror or exc}"
    except ValueError as exc:  # a NUL byte in the path
        return None, f"pidfile {path!r} cannot be read: {exc}"
    try:
        if not S_ISREG(os.fstat(fd).st_mode):
            return None, f"pidfile {path} is not a regular file"
        text = os.read(fd, 64).strip()
    except OSError as exc:
        return None, f"pidfile {path} cannot be read: {exc.strerror or exc}"
    finally:
        os.close(fd)
    if not text.isdigit() or int(text) <= 0:
        return None, f"pidfile {path} holds {text[:20]!r}, not a pid"
    return int(text), None


def resolve(selector: Selector, procfs: Procfs, exclude: Collection[int] = ()) -> Resolution:
    """Every live process ``selector`` matches, oldest first.

    ``name:`` and ``cmd:`` never match the pids in ``exclude`` (the agent's
    :func:`own_lineage`); ``pid:`` and ``pidfile:`` name their process
    explicitly and are taken as meant.

    A process that exits during the scan is skipped, and so is one whose
    files cannot be read (another user's ``cmdline`` is readable, but a
    hardened procfs may hide it): resolution never raises for a process.
    """
    if selector.kind in ("pid", "pidfile"):
        if selector.kind == "pid":
            candidates, problem = [int(selector.value)], None
        else:
            pid, problem = _read_pidfile(selector.value)
            candidates = [] if pid is None else [pid]
    else:
        candidates, problem = procfs.pids(), None
    matches = []
    scanning = selector.kind in ("name", "cmd")
    for pid in candidates:
        # only a scan can stumble on the agent itself; an explicit pid is taken as meant
        if scanning and pid in exclude:
            continue
        try:
            if selector.kind == "name" and not _name_matches(procfs, pid, selector.value):
                continue
            if selector.kind == "cmd":
                assert selector.pattern is not None
                args = procfs.cmdline(pid)
                if not args or selector.pattern.search(" ".join(args)) is None:
                    continue
            stat = procfs.stat(pid)
        except (ProcessGone, OSError, ValueError):
            continue
        if not stat.dead:
            matches.append(stat)
    matches.sort(key=lambda s: (s.start_ticks, s.pid))
    return Resolution(tuple(matches), problem)
