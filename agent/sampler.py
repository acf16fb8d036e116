"""Process evidence of one component: find its process, turn counters into rates.

A :class:`ProcessWatch` follows the process of one component across its
life: it resolves the selector while no process is watched (so a restarted
process, with a new pid, is found at the next sample), keeps the process's
``/proc`` files open while it lives, and reports per sample:

``cpu``              % of one core over the interval (all threads, user + system)
``memory``           resident set size, bytes
``memory_private``   its private part (anonymous pages: heap, stacks), bytes
``threads``          number of threads
``fds``              open file descriptors (same user only)
``page_fault_rate``  minor + major page faults per second
``read_bytes_rate``  bytes per second through read() and friends (same user only)
``write_bytes_rate`` bytes per second through write() and friends (same user only)
``ctx_voluntary_rate``, ``ctx_involuntary_rate``
                     context switches per second over all threads (:mod:`.threads`)
``threads_<category>`` fraction of the threads running, waiting for an event,
                     for a lock, for a timer, for the disk, or stopped
``socket_pending_bytes``, ``socket_connections``, ``listen_backlog``, ``listen_sockets``,
``connections_served``, ``requests_unanswered``
                     what waits for the process on its TCP sockets (:mod:`.sockets`)

A rate needs the counters at the start of the interval. When the process
was found during the interval, it started either during the interval (a
restart: its counters started at zero, so the rates are exact) or before (a
process the selector did not match before, e.g. the next-oldest of a pool):
then the rates are left out of this one sample rather than guessed.

``alive`` is false only when no process is the component. A process that
is there but cannot be read this time (EIO, or EACCES under a hardened
procfs) raises :class:`Unreadable`: that sample has no evidence at all,
and must not read as a crash of a process that is still running.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from qbfd.agent.fastcheck import QuickReading
from qbfd.agent.procfs import CLOCK_TICKS, PAGE_SIZE, ProcessFiles, ProcessGone, Procfs, ProcStat
from qbfd.agent.selector import Resolution
from qbfd.agent.sockets import SocketFiles, SocketTotals, TcpTables, socket_metrics
from qbfd.agent.threads import CATEGORIES, ThreadFiles, ThreadSample, switch_rates, thread_shares

__all__ = ["PROCESS_METRICS", "QUICK_MAX_THREADS", "ProcessWatch", "Reading", "Unreadable", "rates"]

log = logging.getLogger("qbfd.agent")

PROCESS_METRICS = (
    "cpu",
    "memory",
    "memory_private",
    "threads",
    "fds",
    "page_fault_rate",
    "read_bytes_rate",
    "write_bytes_rate",
    "ctx_voluntary_rate",
    "ctx_involuntary_rate",
    *(f"threads_{category}" for category in CATEGORIES),
    "threads_unclassified",
    "socket_pending_bytes",
    "socket_connections",
    "listen_backlog",
    "listen_sockets",
    "connections_served",
    "requests_unanswered",
)
#: A quick reading (the fast check's) reads the switch counts of at most this many
#: threads, the main thread and the oldest first: each costs a µs or two,
#: and a deadlock stops the switches of those too.
QUICK_MAX_THREADS = 32
# A process with no thread examined yet: every thread found later is new.
_NO_THREADS = ThreadSample(0, {}, 0, 0, {})


class Unreadable(Exception):
    """The component's process exists but could not be read: no sample now, alive or not is unknown."""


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
    #: what the threads were doing, None if not read or unreadable
    threads: ThreadSample | None = None
    #: the TCP sockets, None if not read or unreadable
    sockets: SocketTotals | None = None
    #: private resident pages (statm), None if not read
    private_pages: int | None = None


def rates(
    previous: Reading | None,
    current: Reading,
    clock_ticks: int = CLOCK_TICKS,
    interval_start_ticks: float | None = None,
) -> dict[str, float]:
    """The metrics of one interval, from the readings at its ends.

    Levels (memory, threads, fds, thread shares, sockets) need only
    ``current``; rates need ``previous``, of the same process, and are left
    out without it. ``interval_start_ticks`` (clock ticks after boot) tells
    which threads started during the interval (see :func:`switch_rates`).
    """
    stat = current.stat
    pages = stat.rss_pages if current.resident_pages is None else current.resident_pages
    metrics: dict[str, float] = {
        "memory": float(pages * PAGE_SIZE),
        "threads": float(stat.threads),
    }
    if current.private_pages is not None:
        metrics["memory_private"] = float(current.private_pages * PAGE_SIZE)
    if current.fds is not None:
        metrics["fds"] = float(current.fds)
    if current.threads is not None:
        metrics.update(thread_shares(current.threads))
    if current.sockets is not None:
        metrics.update(socket_metrics(current.sockets))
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
    if current.threads is not None and previous.threads is not None:
        metrics.update(switch_rates(previous.threads, current.threads, elapsed, interval_start_ticks))
    return metrics


def _zero_reading(at: float, stat: ProcStat, fds: int | None, io_known: bool) -> Reading:
    """The counters of a process at its start: every cumulative counter is 0, no thread yet."""
    zero = dataclasses.replace(stat, minflt=0, majflt=0, cpu_ticks=0, threads=0, rss_pages=0)
    return Reading(at, zero, 0, fds, 0 if io_known else None, 0 if io_known else None, _NO_THREADS)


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
    wait_evidence:
        Whether to read the threads (context switches, what they wait for)
        and the TCP sockets too; off, a sample costs what it did without them.
    machine:
        The architecture whose system call numbers to use (``os.uname().machine``).
    tcp_tables:
        The TCP tables shared by the watches of one agent (one reading
        serves every process of a network namespace sampled together).
    selector:
        The selector ``find`` resolves, if the process is found by one:
        named in a warning, once each time, when nothing matches it (at the
        first sample, or after its process went).
    """

    def __init__(
        self,
        component: str,
        find: Callable[[], Resolution],
        procfs: Procfs,
        *,
        wait_evidence: bool = True,
        machine: str | None = None,
        tcp_tables: TcpTables | None = None,
        selector: str | None = None,
    ) -> None:
        self.component = component
        self.selector = selector
        self._find = find
        self._procfs = procfs
        self._wait_evidence = wait_evidence
        self._machine = machine
        self._tcp_tables = tcp_tables if tcp_tables is not None else TcpTables()
        self._files: ProcessFiles | None = None
        self._threads: ThreadFiles | None = None
        self._sockets: SocketFiles | None = None
        # start time of the watched process, to tell it from a successor under its pid
        self._start_ticks: int | None = None
        self._previous: Reading | None = None
        # the monotonic time of the previous sample, what "during the
        # interval" means for a newly found process
        self._last_sample: float | None = None
        self._said_several = False
        self._last_problem: str | None = None
        # whether "nothing matches" was said since the last match, and whether anything ever matched
        self._said_none = False
        self._matched = False
        # the quick readings' switch counts per thread, and their
        # cumulative increase since the process was found
        self._quick_switches: dict[int, int] = {}
        self._quick_switches_total = 0
        #: pid of the watched process, None while none is
        self.pid: int | None = None

    def _attach(self, now: float) -> bool:
        resolution = self._find()
        if resolution.problem != self._last_problem:
            if resolution.problem is not None:
                log.warning("component %s: %s", self.component, resolution.problem)
            self._last_problem = resolution.problem
        if not resolution.matches:
            if self.selector is not None and not self._said_none:
                self._said_none = True
                if resolution.problem is None:  # a problem (an unreadable pidfile) was said just above
                    log.warning(
                        "component %s: no process matches %s%s; it reads as not running until one does",
                        self.component, self.selector, " any more" if self._matched else "",
                    )
            return False
        self._said_none = False
        self._matched = True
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
        except OSError as exc:
            # it is there (it was just resolved), but its files cannot be opened
            raise Unreadable(f"pid {oldest.pid} cannot be read ({exc.strerror or exc})") from None
        if self._wait_evidence:
            self._threads = ThreadFiles(self._procfs.path(oldest.pid, "task"), self._machine)
            self._sockets = SocketFiles(f"{self._procfs.root}/{oldest.pid}", self._tcp_tables)
        self.pid = oldest.pid
        self._start_ticks = oldest.start_ticks
        self._quick_switches, self._quick_switches_total = {}, 0
        log.info("component %s: watching pid %d (%s)", self.component, oldest.pid, oldest.comm)
        self._previous = None
        if self._last_sample is not None and self._started_since(oldest, now - self._last_sample):
            self._previous = _zero_reading(self._last_sample, oldest, None, True)
        return True

    def _since_ticks(self, seconds_ago: float) -> float | None:
        """The time ``seconds_ago`` seconds back, in clock ticks after boot (None if unknown).

        Start times and /proc/uptime are both counted in 10 ms ticks, so a
        process or thread forked just after that time may look up to two
        ticks older; its counters then held at most that much activity.
        """
        try:
            uptime = self._procfs.uptime()
        except (OSError, ValueError, IndexError):
            return None
        return (uptime - seconds_ago) * CLOCK_TICKS - 2.0

    def _started_since(self, stat: ProcStat, seconds_ago: float) -> bool:
        """Did the process start within the last ``seconds_ago`` seconds?"""
        since = self._since_ticks(seconds_ago)
        return since is not None and stat.start_ticks >= since

    def _detach(self, why: str, level: int = logging.INFO) -> None:
        for files in (self._threads, self._sockets):
            if files is not None:
                files.close()
        self._threads = self._sockets = None
        if self._files is not None:
            self._files.close()
            log.log(level, "component %s: pid %s %s", self.component, self.pid, why)
        self._files = None
        self._previous = None
        self._start_ticks = None
        self.pid = None

    def _still_running(self) -> bool:
        """After an unexpected read error: is the watched process still the one under its pid?"""
        assert self.pid is not None
        try:
            stat = self._procfs.stat(self.pid)
        except ProcessGone:
            return False
        except (OSError, ValueError):
            return True  # the pid is there, unreadable too
        return not stat.dead and stat.start_ticks == self._start_ticks

    def _read(self, now: float) -> Reading:
        assert self._files is not None
        stat = self._files.stat()
        pages, private = self._files.memory_pages()
        fds = self._files.fds()
        io = self._files.io()
        threads = self._threads.sample(stat.threads) if self._threads is not None else None
        sockets = self._sockets.sample(fds, now) if self._sockets is not None else None
        if io is None:
            return Reading(now, stat, pages, fds, None, None, threads, sockets, private)
        return Reading(now, stat, pages, fds, io.read_chars, io.write_chars, threads, sockets, private)

    def _interval_start_ticks(self, previous: Reading | None, current: Reading) -> float | None:
        """The start of the interval in ticks after boot, read only if a thread is new (rarely)."""
        if previous is None or previous.threads is None or current.threads is None:
            return None
        if not current.threads.switches.keys() - previous.threads.switches.keys():
            return None
        return self._since_ticks(current.at - previous.at)

    def sample(self, now: float) -> tuple[bool, dict[str, float]]:
        """Whether the component's process is alive at ``now`` (monotonic s), and its metrics.

        A dead component has no metrics: missing evidence, not zero. Raises
        :class:`Unreadable` when the process is there but cannot be read:
        then no sample was taken, and the next one covers this interval too.
        """
        try:
            result = self._sample(now)
        except Unreadable:
            raise
        except BaseException:
            self._last_sample = now
            raise
        self._last_sample = now
        return result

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
                if not self._still_running():
                    self._detach("exited")
                    continue
                # kept open, with the previous reading: the next sample's
                # rates then span the skipped one too
                raise Unreadable(f"pid {self.pid} cannot be read ({exc.strerror or exc})") from None
            metrics = rates(self._previous, reading, interval_start_ticks=self._interval_start_ticks(self._previous, reading))
            self._previous = reading
            return True, metrics
        return False, {}

    def quick_reading(self, now: float, counts: Mapping[str, int] | None = None) -> QuickReading | None:
        """The cheap counters of the watched process at ``now``, for the fast check (:mod:`.fastcheck`).

        Reads ``stat`` and the switch counts of up to :data:`QUICK_MAX_THREADS`
        threads (:meth:`ThreadFiles.switch_counts`) through files kept open, nothing else; ``counts``
        (the message and console counts, the caller's) are added. None when no process is
        watched or it is gone (exited, a zombie): the next :meth:`sample`
        says which and finds its successor. Raises :class:`Unreadable` when
        it is there but cannot be read.
        """
        files = self._files
        if files is None or self.pid is None:
            return None
        try:
            stat = files.stat()
        except ProcessGone:
            return None
        except OSError as exc:
            raise Unreadable(f"pid {self.pid} cannot be read ({exc.strerror or exc})") from None
        counts = {**(counts or {}), "cpu": stat.cpu_ticks}
        if self._threads is not None:
            switches = self._threads.switch_counts(QUICK_MAX_THREADS)
            before = self._quick_switches
            # a thread seen at both ends adds its increase; one seen at one end only, nothing
            self._quick_switches_total += sum(
                max(0, count - before[tid]) for tid, count in switches.items() if tid in before
            )
            self._quick_switches = switches
            if switches:  # none readable (hidepid, not listed yet): unknown, not steady
                counts["switches"] = self._quick_switches_total
        return QuickReading(now, self.pid, stat.threads, counts)

    def close(self) -> None:
        self._detach("no longer watched", logging.DEBUG)
