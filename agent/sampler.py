"""Process evidence of one component: find its process, turn counters into rates.

A :class:`ProcessWatch` follows the process of one component across its
life: it resolves the selector while no process is watched (so a restarted
process, with a new pid, is found at the next sample), keeps the process's
``/proc`` files open while it lives, and reports per sample:

``cpu``              % of one core over the interval (all threads, user + system)
``memory``           resident set size, bytes
``threads``          number of threads
``fds``              open file descriptors (same user only)
``page_fault_rate``  minor + major page faults per second
``read_bytes_rate``  bytes per second through read() and friends (same user only)
``write_bytes_rate`` bytes per second through write() and friends (same user only)

A rate needs the counters at the start of the interval. When the process
was found during the interval, it started either during the interval (a
restart: its counters started at zero, so the rates are exact) or before (a
process the selector did not match before, e.g. the next-oldest of a pool):
then the rates are left out of this one sample rather than guessed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from agent.procfs import CLOCK_TICKS, PAGE_SIZE, ProcessFiles, ProcessGone, Procfs, ProcStat
from agent.selector import Resolution

__all__ = ["PROCESS_METRICS", "ProcessWatch", "Reading", "rates"]

log = logging.getLogger("qbfd.agent")

PROCESS_METRICS = (
    "cpu",
    "memory",
    "threads",
    "fds",
    "page_fault_rate",
    "read_bytes_rate",
    "write_bytes_rate",
)


@dataclass(frozen=True, slots=True)
class Reading:
    """The raw counters of one process at one time (monotonic seconds)."""

    at: float
    stat: ProcStat
    #: exact resident pages (statm), or None to use the approximate ones of stat
    resident_pages: int | None
    fds: int | None
    read_chars: int | None
    write_chars: int | None


def rates(previous: Reading | None, current: Reading, clock_ticks: int = CLOCK_TICKS) -> dict[str, float]:
    """The metrics of one interval, from the readings at its ends.

    Levels (memory, threads, fds) need only ``current``; rates need
    ``previous``, of the same process, and are left out without it.
    """
    stat = current.stat
    pages = stat.rss_pages if current.resident_pages is None else current.resident_pages
    metrics: dict[str, float] = {
        "memory": float(pages * PAGE_SIZE),
        "threads": float(stat.threads),
    }
    if current.fds is not None:
        metrics["fds"] = float(current.fds)
    if previous is None:
        return metrics
    elapsed = current.at - previous.at
    if not elapsed > 0:
        return metrics
    before = previous.stat
    # counters never decrease for one process; max() guards the sum of the
    # threads' times, which drops when a thread exits between two reads
    metrics["cpu"] = max(0, stat.cpu_ticks - before.cpu_ticks) / clock_ticks / elapsed * 100.0
    faults = stat.minflt + stat.majflt - before.minflt - before.majflt
    metrics["page_fault_rate"] = max(0, faults) / elapsed
    if current.read_chars is not None and previous.read_chars is not None:
        metrics["read_bytes_rate"] = max(0, current.read_chars - previous.read_chars) / elapsed
    if current.write_chars is not None and previous.write_chars is not None:
        metrics["write_bytes_rate"] = max(0, current.write_chars - previous.write_chars) / elapsed
    return metrics


def _zero_reading(at: float, stat: ProcStat, fds: int | None, io_known: bool) -> Reading:
    """The counters of a process at its start: every cumulative counter is 0."""
    zero = stat.__class__(
        pid=stat.pid,
        comm=stat.comm,
        state=stat.state,
        ppid=stat.ppid,
        minflt=0,
        majflt=0,
        cpu_ticks=0,
        threads=0,
        start_ticks=stat.start_ticks,
        rss_pages=0,
    )
    return Reading(at, zero, 0, fds, 0 if io_known else None, 0 if io_known else None)


class ProcessWatch:
    """The process of one component, found by ``find`` and followed while it lives.

    Parameters
    ----------
    component:
        Name of the component, for the log.
    find:
        Returns the processes that are the component now, oldest first.
    procfs:
        Where to read ``/proc``.
    """

    def __init__(self, component: str, find: Callable[[], Resolution], procfs: Procfs) -> None:
        self.component = component
        self._find = find
        self._procfs = procfs
        self._files: ProcessFiles | None = None
        self._previous: Reading | None = None
        # the monotonic time of the previous sample, what "during the
        # interval" means for a newly found process
        self._last_sample: float | None = None
        self._said_several = False
        self._last_problem: str | None = None
        #: pid of the watched process, None while none is
        self.pid: int | None = None

    def _attach(self, now: float) -> bool:
        resolution = self._find()
        if resolution.problem != self._last_problem:
            if resolution.problem is not None:
                log.warning("component %s: %s", self.component, resolution.problem)
            self._last_problem = resolution.problem
        if not resolution.matches:
            return False
        oldest = resolution.matches[0]
        if len(resolution.matches) > 1 and not self._said_several:
            pids = ", ".join(str(s.pid) for s in resolution.matches[:10])
            log.warning(
                "component %s: %d processes match (%s); watching the oldest, pid %d",
                self.component, len(resolution.matches), pids, oldest.pid,
            )
            self._said_several = True
        try:
            self._files = self._procfs.open_process(oldest.pid)
        except ProcessGone:
            return False
        self.pid = oldest.pid
        log.info("component %s: watching pid %d (%s)", self.component, oldest.pid, oldest.comm)
        self._previous = None
        if self._last_sample is not None and self._started_since(oldest, now - self._last_sample):
            self._previous = _zero_reading(self._last_sample, oldest, None, True)
        return True

    def _started_since(self, stat: ProcStat, seconds_ago: float) -> bool:
        """Did the process start within the last ``seconds_ago`` seconds?"""
        try:
            uptime = self._procfs.uptime()
        except (OSError, ValueError, IndexError):
            return False
        # start times and /proc/uptime are both counted in 10 ms ticks, so a
        # process forked just after the previous sample may look up to two
        # ticks older; its counters then held at most that much activity
        slack = 2.0 / CLOCK_TICKS
        return stat.start_ticks / CLOCK_TICKS >= uptime - seconds_ago - slack

    def _detach(self, why: str, level: int = logging.INFO) -> None:
        if self._files is not None:
            self._files.close()
            log.log(level, "component %s: pid %s %s", self.component, self.pid, why)
        self._files = None
        self._previous = None
        self.pid = None

    def _read(self, now: float) -> Reading:
        assert self._files is not None
        stat = self._files.stat()
        pages = self._files.resident_pages()
        fds = self._files.fds()
        io = self._files.io()
        if io is None:
            return Reading(now, stat, pages, fds, None, None)
        return Reading(now, stat, pages, fds, io.read_chars, io.write_chars)

    def sample(self, now: float) -> tuple[bool, dict[str, float]]:
        """Whether the component's process is alive at ``now`` (monotonic s), and its metrics.

        A dead component has no metrics: missing evidence, not zero.
        """
        try:
            return self._sample(now)
        finally:
            self._last_sample = now

    def _sample(self, now: float) -> tuple[bool, dict[str, float]]:
        for attempt in range(2):
            if self._files is None and not self._attach(now):
                return False, {}
            try:
                reading = self._read(now)
            except ProcessGone:
                # exited since the last sample: look again at once, a
                # supervisor may already have restarted it
                self._detach("exited")
                continue
            except OSError as exc:
                self._detach(f"cannot be read ({exc.strerror or exc}); looking again", logging.WARNING)
                return False, {}
            metrics = rates(self._previous, reading)
            self._previous = reading
            return True, metrics
        return False, {}

    def close(self) -> None:
        self._detach("no longer watched", logging.DEBUG)
