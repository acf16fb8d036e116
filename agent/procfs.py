"""Cheap reads of Linux ``/proc``: what a process costs, without psutil.

psutil's ``oneshot`` costs ~180 µs per process and sample on this kind of
machine; ``os.pread`` of files kept open costs a tenth of that (the
project's measured figures). The agent samples a process from four reads:

``stat``   cpu ticks (utime + stime of every thread), threads, page
           faults, state and start time
``statm``  resident pages, exact: the rss in ``stat`` is the kernel's
           per-cpu approximation (Linux >= 6.2), off by up to 64 pages per
           cpu; ``statm`` sums it, as ``status`` and psutil do. Its shared
           pages (file-backed and shared memory) subtracted, the private
           ones (``RssAnon``): a leak grows these, while touching a shared
           cache (a database's buffers) grows the shared ones only
``io``     bytes through read()/write() of every thread (needs the same user)
``fd``     the number of open descriptors, as the ``st_size`` of the
           directory (Linux >= 6.2), else by listing it (needs the same user)

The root of procfs is a parameter, so that tests read recorded fixtures.
Parsing is pure and separate from reading.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = [
    "CLOCK_TICKS",
    "PAGE_SIZE",
    "IoCounters",
    "ProcStat",
    "ProcessFiles",
    "Procfs",
    "ProcessGone",
    "parse_io",
    "parse_stat",
    "parse_statm",
    "parse_statm_pages",
]

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")

# Process states that are no longer running code: zombie, dead.
_DEAD_STATES = frozenset("ZXx")
_READ_SIZE = 4096


class ProcessGone(Exception):
    """The process has exited (or its pid now names a zombie)."""


@dataclass(frozen=True, slots=True)
class ProcStat:
    """The fields of ``/proc/<pid>/stat`` the agent uses (see proc(5))."""

    pid: int
    comm: str
    state: str
    ppid: int
    #: process group id
    pgrp: int
    minflt: int
    majflt: int
    #: utime + stime of every thread, in clock ticks
    cpu_ticks: int
    threads: int
    #: start time after boot, in clock ticks
    start_ticks: int
    rss_pages: int

    @property
    def dead(self) -> bool:
        return self.state in _DEAD_STATES


@dataclass(frozen=True, slots=True)
class IoCounters:
    """Bytes through read()/write() and friends (``rchar``/``wchar``), of every thread."""

    read_chars: int
    write_chars: int


def parse_stat(data: bytes) -> ProcStat:
    """Parse the content of ``/proc/<pid>/stat``.

    The command name is in parentheses and may itself hold spaces and
    parentheses, so the fields are split after its *last* ``)``.
    """
    head, sep, tail = data.rpartition(b")")
    pid_text, open_paren, comm = head.partition(b" (")
    if not sep or not open_paren:
        raise ValueError(f"not a /proc/<pid>/stat line: {data[:80]!r}")
    fields = tail.split()
    # fields[0] is field 3 of proc(5) (state), so field n is fields[n - 3]
    if len(fields) < 22:
        raise ValueError(f"/proc/<pid>/stat has {len(fields) + 2} fields, expected >= 24")
    return ProcStat(
        pid=int(pid_text),
        comm=comm.decode("utf-8", "replace"),
        state=fields[0].decode("ascii", "replace"),
        ppid=int(fields[1]),
        pgrp=int(fields[2]),
        minflt=int(fields[7]),
        majflt=int(fields[9]),
        cpu_ticks=int(fields[11]) + int(fields[12]),
        threads=int(fields[17]),
        start_ticks=int(fields[19]),
        rss_pages=int(fields[21]),
    )


def parse_statm(data: bytes) -> int:
    """The resident pages in the content of ``/proc/<pid>/statm`` (its second field)."""
    return parse_statm_pages(data)[0]


def parse_statm_pages(data: bytes) -> tuple[int, int]:
    """The resident and the private resident pages (resident minus shared: fields 2 and 3) of a ``statm``."""
    fields = data.split()
    if len(fields) < 3:
        raise ValueError(f"not a /proc/<pid>/statm line: {data[:80]!r}")
    resident = int(fields[1])
    return resident, max(0, resident - int(fields[2]))


def parse_io(data: bytes) -> IoCounters:
    """Parse the content of ``/proc/<pid>/io``."""
    values: dict[bytes, int] = {}
    for line in data.splitlines():
        name, _, value = line.partition(b":")
        if value:
            values[name] = int(value)
    try:
        return IoCounters(read_chars=values[b"rchar"], write_chars=values[b"wchar"])
    except KeyError as exc:
        raise ValueError(f"/proc/<pid>/io has no {exc.args[0].decode()} line") from None


def _gone(exc: OSError) -> bool:
    # ESRCH: reading a kept-open file of a reaped process; ENOENT: opening it
    return exc.errno in (errno.ESRCH, errno.ENOENT)


class Procfs:
    """Read-only access to a procfs tree rooted at ``root`` (``/proc`` normally)."""

    def __init__(self, root: str = "/proc") -> None:
        self.root = root
        #: whether the ``st_size`` of a ``fd`` folder is its number of entries:
        #: true of procfs since Linux 6.2, never of a recorded fixture
        self.fd_count_in_size = self._fd_count_in_size()

    def _fd_count_in_size(self) -> bool:
        try:
            size = os.stat(f"{self.root}/self/fd").st_size
            # listing opens one more descriptor of its own while it lists
            listed = len(os.listdir(f"{self.root}/self/fd"))
        except OSError:
            return False
        return size > 0 and abs(listed - size) <= 1

    def path(self, pid: int, name: str) -> str:
        return f"{self.root}/{pid}/{name}"

    def pids(self) -> Iterator[int]:
        """Every pid, in no particular order."""
        with os.scandir(self.root) as entries:
            for entry in entries:
                if entry.name.isdigit():
                    yield int(entry.name)

    def _read(self, pid: int, name: str) -> bytes:
        try:
            fd = os.open(self.path(pid, name), os.O_RDONLY | os.O_CLOEXEC)
        except OSError as exc:
            if _gone(exc):
                raise ProcessGone(pid) from None
            raise
        try:
            chunks = []
            while chunk := os.read(fd, 65536):
                chunks.append(chunk)
            return b"".join(chunks)
        except OSError as exc:
            if _gone(exc):
                raise ProcessGone(pid) from None
            raise
        finally:
            os.close(fd)

    def stat(self, pid: int) -> ProcStat:
        """``/proc/<pid>/stat``, parsed; :class:`ProcessGone` if the pid does not exist."""
        data = self._read(pid, "stat")
        if not data:
            raise ProcessGone(pid)
        return parse_stat(data)

    def comm(self, pid: int) -> str:
        """The command name (at most 15 characters, as the kernel keeps it)."""
        return self._read(pid, "comm").rstrip(b"\n").decode("utf-8", "replace")

    def cmdline(self, pid: int) -> list[str]:
        """The arguments; empty for kernel threads and zombies."""
        data = self._read(pid, "cmdline")
        return [arg.decode("utf-8", "replace") for arg in data.rstrip(b"\0").split(b"\0")] if data else []

    def uptime(self) -> float:
        """Seconds since boot, on the clock that ``start_ticks`` counts on."""
        with open(f"{self.root}/uptime", "rb") as handle:
            return float(handle.read().split()[0])

    def open_process(self, pid: int) -> ProcessFiles:
        """Open the files of one process for repeated cheap reads."""
        return ProcessFiles(self, pid)


class ProcessFiles:
    """The ``/proc`` files of one process, kept open and re-read with ``pread``.

    A kept-open file belongs to the process it was opened for: once that
    process is reaped, reads fail with ESRCH even if its pid is reused, so a
    read never silently describes another process. :class:`ProcessGone` is
    raised then; the optional files (io, fd) raise ``PermissionError`` when
    the process belongs to another user, and the caller leaves them out.

    If the files cannot all be opened (the process exits between two opens,
    or a hardened procfs denies one), those already open are closed before
    the error is raised: a watch retries every sample, and must not leak a
    descriptor each time.
    """

    def __init__(self, procfs: Procfs, pid: int) -> None:
        self.pid = pid
        self._procfs = procfs
        self._stat_fd = self._open("stat")
        try:
            self._statm_fd = self._open("statm")
        except BaseException:
            os.close(self._stat_fd)
            self._stat_fd = -1
            raise
        self._io_fd: int | None = None
        self._io_denied = False
        self._fd_dir = procfs.path(pid, "fd")
        # a stat() of the folder is much cheaper than listing it
        self._fd_size_works = procfs.fd_count_in_size

    def _open(self, name: str) -> int:
        try:
            return os.open(self._procfs.path(self.pid, name), os.O_RDONLY | os.O_CLOEXEC)
        except OSError as exc:
            if _gone(exc):
                raise ProcessGone(self.pid) from None
            raise

    def _pread(self, fd: int) -> bytes:
        try:
            data = os.pread(fd, _READ_SIZE, 0)
        except OSError as exc:
            if _gone(exc):
                raise ProcessGone(self.pid) from None
            raise
        if not data:
            raise ProcessGone(self.pid)
        return data

    def stat(self) -> ProcStat:
        """The process's stat; :class:`ProcessGone` once it has exited or is a zombie."""
        stat = parse_stat(self._pread(self._stat_fd))
        if stat.dead:
            raise ProcessGone(self.pid)
        return stat

    def resident_pages(self) -> int:
        """The exact resident set size, in pages."""
        return parse_statm(self._pread(self._statm_fd))

    def memory_pages(self) -> tuple[int, int]:
        """The exact resident set size and its private part, in pages."""
        return parse_statm_pages(self._pread(self._statm_fd))

    def io(self) -> IoCounters | None:
        """The process's I/O counters, None if access is denied (another user)."""
        if self._io_denied:
            return None
        if self._io_fd is None:
            try:
                self._io_fd = self._open("io")
            except PermissionError:
                self._io_denied = True
                return None
        try:
            return parse_io(self._pread(self._io_fd))
        except PermissionError:
            self._io_denied = True
            return None

    def fds(self) -> int | None:
        """The number of open file descriptors, None if access is denied."""
        try:
            if self._fd_size_works:
                return os.stat(self._fd_dir).st_size
            return len(os.listdir(self._fd_dir))
        except PermissionError:
            return None
        except OSError as exc:
            if _gone(exc):
                raise ProcessGone(self.pid) from None
            raise

    def close(self) -> None:
        for fd in (self._stat_fd, self._statm_fd, self._io_fd):
            if fd is not None and fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._stat_fd = self._statm_fd = -1
        self._io_fd = None
