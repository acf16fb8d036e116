"""What the threads of a process are doing: context switches and what each one waits for.

A process that waits for work and a process that cannot work both use no
cpu; what tells them apart is where their threads sleep and whether they
still wake up. Per thread, from ``/proc/<pid>/task/<tid>/``:

``status``   the state letter and the voluntary / involuntary context
             switches of that thread (``/proc/<pid>/status`` has only the
             main thread's)
``wchan``    the kernel function the thread sleeps in (arch-independent);
             "0" while it runs, and also when the kernel hides it (no
             ptrace access, or symbol names restricted)
``syscall``  the number of the system call it is blocked in, or
             "running" (needs ptrace access: EACCES/EPERM otherwise)

A thread is put in one category: its state letter first where that
settles it (R running, D disk wait, T/t stopped), else by its wchan name,
else by its system call number (a table per architecture, chosen by
``os.uname().machine``), else it stays unclassified: nothing is guessed.

Parsing and classifying are pure; :class:`ThreadFiles` does the reading,
with the procfs root a parameter.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = [
    "CATEGORIES",
    "MAX_THREADS",
    "SYSCALL_TABLES",
    "ThreadFiles",
    "ThreadSample",
    "TaskStatus",
    "classify",
    "parse_syscall",
    "parse_task_status",
    "parse_wchan",
    "switch_rates",
    "syscall_categories",
    "thread_shares",
]

#: At most this many threads of one process are examined per sample (the
#: lowest thread ids: the main thread and the oldest). Beyond it, shares are
#: fractions of the examined threads and context switch rates leave the
#: others out; each examined thread costs a few µs and two descriptors.
MAX_THREADS = 256

RUNNING = "running"
EVENT_WAIT = "event_wait"
LOCK_WAIT = "lock_wait"
TIMER_SLEEP = "timer_sleep"
DISK_WAIT = "disk_wait"
STOPPED = "stopped"
#: every category, in the order of their metrics ``threads_<category>``
CATEGORIES = (RUNNING, EVENT_WAIT, LOCK_WAIT, TIMER_SLEEP, DISK_WAIT, STOPPED)
# the categories that only wchan or syscall can tell apart (state S)
_WAIT_CATEGORIES = (EVENT_WAIT, LOCK_WAIT, TIMER_SLEEP)

# State letters that settle the category without looking further.
_STATE_CATEGORIES = {"R": RUNNING, "D": DISK_WAIT, "T": STOPPED, "t": STOPPED}

# Kernel functions a thread sleeps in (wchan), after dropping compiler
# suffixes such as ".constprop.0". Exact names first, then name prefixes of
# families whose members differ between kernel versions.
_WCHAN_NAMES: dict[str, str] = {
    # waiting for I/O or an event on a socket, pipe, tty, child or signal
    **dict.fromkeys(
        (
            "do_epoll_wait", "ep_poll", "do_sys_poll", "do_select", "core_sys_select",
            "pipe_read", "pipe_wait", "pipe_wait_readable", "wait_for_partner",
            "sk_wait_data", "unix_stream_read_generic", "unix_dgram_recvmsg", "wait_woken",
            "inet_csk_accept", "inet_csk_wait_for_connect", "__skb_wait_for_more_packets",
            "__skb_recv_datagram", "n_tty_read", "tty_read", "io_cqring_wait", "read_events",
            "do_wait", "kernel_waitid", "do_sigtimedwait", "sigsuspend", "do_msgrcv",
            "eventfd_read", "signalfd_dequeue", "inotify_read",
        ),
        EVENT_WAIT,
    ),
    # waiting for a lock another thread or process holds
    **dict.fromkeys(
        ("futex_do_wait", "do_semtimedop", "locks_lock_inode_wait", "flock_lock_inode_wait"),
        LOCK_WAIT,
    ),
    # asleep until a time
    **dict.fromkeys(
        ("hrtimer_nanosleep", "do_nanosleep", "common_nsleep", "timerfd_read", "timerfd_read_iter"),
        TIMER_SLEEP,
    ),
}
# Not pipe_wait_writable: a writer blocked on a full pipe waits for its
# reader to catch up, which is not waiting for work.
_WCHAN_PREFIXES: tuple[tuple[str, str], ...] = (
    ("poll_schedule_timeout", EVENT_WAIT),
    ("futex_wait", LOCK_WAIT),  # futex_wait, futex_wait_queue, futex_wait_queue_me
    ("__futex_wait", LOCK_WAIT),
)
# pause(2) sleeps in its own system call body, named per architecture
# (__do_sys_pause, __x64_sys_pause, ...)
_WCHAN_SUFFIXES: tuple[tuple[str, str], ...] = (("sys_pause", TIMER_SLEEP),)

# System calls a sleeping thread may be blocked in, by category. read and
# friends on a regular file block in state D, not S, so in state S they
# wait on a socket, pipe or tty.
_SYSCALL_CATEGORIES: dict[str, str] = {
    **dict.fromkeys(
        (
            "read", "readv", "recvfrom", "recvmsg", "recvmmsg", "accept", "accept4",
            "poll", "ppoll", "select", "pselect6", "epoll_wait", "epoll_pwait", "epoll_pwait2",
            "io_getevents", "io_uring_enter", "wait4", "waitid", "rt_sigsuspend", "rt_sigtimedwait",
            "msgrcv", "mq_timedreceive",
        ),
        EVENT_WAIT,
    ),
    **dict.fromkeys(("futex", "futex_waitv", "semop", "semtimedop", "flock"), LOCK_WAIT),
    **dict.fromkeys(("nanosleep", "clock_nanosleep", "pause"), TIMER_SLEEP),
}

#: System call numbers by architecture (``os.uname().machine``), from the
#: kernel's uapi headers (asm/unistd_64.h; asm-generic/unistd.h for arm64).
SYSCALL_TABLES: dict[str, dict[str, int]] = {
    "x86_64": {
        "read": 0, "poll": 7, "readv": 19, "select": 23, "pause": 34, "nanosleep": 35,
        "accept": 43, "recvfrom": 45, "recvmsg": 47, "wait4": 61, "semop": 65, "msgrcv": 70,
        "flock": 73, "rt_sigtimedwait": 128, "rt_sigsuspend": 130, "futex": 202,
        "io_getevents": 208, "semtimedop": 220, "clock_nanosleep": 230, "epoll_wait": 232,
        "mq_timedreceive": 243, "waitid": 247, "pselect6": 270, "ppoll": 271, "epoll_pwait": 281,
        "accept4": 288, "recvmmsg": 299, "io_uring_enter": 426, "epoll_pwait2": 441,
        "futex_waitv": 449,
    },
    # arm64 has no poll, select, epoll_wait or pause: libc uses the p* forms
    "aarch64": {
        "io_getevents": 4, "epoll_pwait": 22, "flock": 32, "read": 63, "readv": 65,
        "pselect6": 72, "ppoll": 73, "waitid": 95, "futex": 98, "nanosleep": 101,
        "clock_nanosleep": 115, "rt_sigsuspend": 133, "rt_sigtimedwait": 137,
        "mq_timedreceive": 183, "msgrcv": 188, "semtimedop": 192, "semop": 193, "accept": 202,
        "recvfrom": 207, "recvmsg": 212, "accept4": 242, "recvmmsg": 243, "wait4": 260,
        "io_uring_enter": 426, "epoll_pwait2": 441, "futex_waitv": 449,
    },
}
SYSCALL_TABLES["arm64"] = SYSCALL_TABLES["aarch64"]  # what some systems call it


def syscall_categories(machine: str) -> dict[int, str]:
    """Category by system call number on ``machine``; empty for an architecture without a table."""
    numbers = SYSCALL_TABLES.get(machine, {})
    return {number: _SYSCALL_CATEGORIES[name] for name, number in numbers.items()}


@dataclass(frozen=True, slots=True)
class TaskStatus:
    """The fields of ``/proc/<pid>/task/<tid>/status`` used here."""

    state: str
    voluntary: int
    involuntary: int


def _field(data: bytes, name: bytes) -> bytes:
    start = data.find(name)
    if start < 0:
        raise ValueError(f"task status has no {name.strip().decode()} line")
    start += len(name)
    end = data.find(b"\n", start)
    return data[start:] if end < 0 else data[start:end]


def parse_task_status(data: bytes) -> TaskStatus:
    """Parse the content of ``/proc/<pid>/task/<tid>/status``."""
    # "\n" in front: "nonvoluntary_ctxt_switches:" contains the other name
    state = _field(data, b"\nState:").strip()[:1].decode("ascii", "replace")
    return TaskStatus(
        state=state,
        voluntary=int(_field(data, b"\nvoluntary_ctxt_switches:")),
        involuntary=int(_field(data, b"\nnonvoluntary_ctxt_switches:")),
    )


def parse_wchan(data: bytes) -> str | None:
    """The function name in a ``wchan`` file; None for "0" (running, or hidden by the kernel)."""
    name = data.strip().decode("ascii", "replace")
    return None if name in ("", "0") else name


def parse_syscall(data: bytes) -> int | str | None:
    """The first field of a ``syscall`` file: a number, ``"running"``, or None when not in a system call (-1)."""
    first = data.split(None, 1)[:1]
    if not first:
        raise ValueError("empty syscall file")
    if first[0] == b"running":
        return RUNNING
    number = int(first[0])
    return None if number < 0 else number


def wchan_category(name: str) -> str | None:
    """The category of a thread sleeping in kernel function ``name``, None if unknown."""
    base = name.split(".", 1)[0]  # do_select.constprop.0 -> do_select
    category = _WCHAN_NAMES.get(base)
    if category is not None:
        return category
    for prefix, category in _WCHAN_PREFIXES:
        if base.startswith(prefix):
            return category
    for suffix, category in _WCHAN_SUFFIXES:
        if base.endswith(suffix):
            return category
    return None


def classify(state: str, wchan: str | None, syscall: int | str | None, syscalls: Mapping[int, str]) -> str | None:
    """The category of one thread, None when what could be read does not tell.

    ``wchan`` and ``syscall`` are None where unreadable or uninformative.
    """
    category = _STATE_CATEGORIES.get(state)
    if category is not None:
        return category
    if wchan is not None:
        category = wchan_category(wchan)
        if category is not None:
            return category
    if syscall == RUNNING:
        return RUNNING  # woke up between reading its state and its syscall
    if isinstance(syscall, int):
        return syscalls.get(syscall)
    return None


@dataclass(frozen=True, slots=True)
class ThreadSample:
    """What the examined threads of one process were doing at one time."""

    #: threads examined (at most :data:`MAX_THREADS`)
    examined: int
    #: threads per category; the examined threads not counted are unclassified
    counts: Mapping[str, int]
    #: examined threads asleep in state S (or I): those that need wchan or syscall
    sleeping: int
    #: sleeping threads whose wchan or syscall could be read at all
    looked_into: int
    #: per thread id: (start time in clock ticks after boot, voluntary, involuntary switches)
    switches: Mapping[int, tuple[int, int, int]]


def thread_shares(sample: ThreadSample) -> dict[str, float]:
    """The metrics ``threads_<category>``: fractions (0..1) of the examined threads.

    The wait categories are left out when sleeping threads were there but
    none could be looked into (the kernel hid wchan and syscall): their
    zero would be invented. ``threads_unclassified`` is the rest.
    """
    if sample.examined <= 0:
        return {}
    total = float(sample.examined)
    hidden = sample.sleeping > 0 and sample.looked_into == 0
    metrics = {
        f"threads_{category}": sample.counts.get(category, 0) / total
        for category in CATEGORIES
        if not (hidden and category in _WAIT_CATEGORIES)
    }
    classified = sum(sample.counts.get(category, 0) for category in CATEGORIES)
    metrics["threads_unclassified"] = max(0, sample.examined - classified) / total
    return metrics


def switch_rates(
    previous: ThreadSample, current: ThreadSample, elapsed: float, interval_start_ticks: float | None
) -> dict[str, float]:
    """``ctx_voluntary_rate`` and ``ctx_involuntary_rate`` (1/s) over all threads, between two samples.

    A thread seen at both ends contributes its increase (never negative);
    one that exited during the interval takes its last switches with it
    (they are not counted, as with the cpu sum). A thread seen only at the
    end counts from zero if it started during the interval, i.e. at or
    after ``interval_start_ticks`` (ticks after boot); otherwise (it was
    there but not examined before) it is left out, and so it is when
    ``interval_start_ticks`` is None.
    """
    if not elapsed > 0 or not current.switches:
        return {}
    voluntary = involuntary = 0
    for tid, (start, now_voluntary, now_involuntary) in current.switches.items():
        before = previous.switches.get(tid)
        if before is not None and before[0] == start:
            voluntary += max(0, now_voluntary - before[1])
            involuntary += max(0, now_involuntary - before[2])
        elif interval_start_ticks is not None and start >= interval_start_ticks:
            voluntary += now_voluntary
            involuntary += now_involuntary
    return {"ctx_voluntary_rate": voluntary / elapsed, "ctx_involuntary_rate": involuntary / elapsed}


# ------------------------------------------------------------------ reading
# A read of a file of an exited thread: ESRCH from a kept-open file, ENOENT
# from opening one.
_GONE = (errno.ESRCH, errno.ENOENT)
# Where the kernel refuses: another user, ptrace restrictions, hidepid.
_DENIED = (errno.EACCES, errno.EPERM)
# Out of descriptors: read the file by opening it each time instead.
_NO_DESCRIPTORS = (errno.EMFILE, errno.ENFILE)
_READ_SIZE = 4096
# Re-list the threads this often even when their number has not changed: a
# thread may have exited and another started in between.
_RELIST_EVERY = 10


class _TaskFile:
    """One file of one thread, kept open where descriptors allow, read with ``pread``."""

    __slots__ = ("path", "fd", "denied")

    def __init__(self, path: str) -> None:
        self.path = path
        self.fd: int | None = None
        self.denied = False
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        except OSError as exc:
            if exc.errno in _DENIED:
                self.denied = True
            elif exc.errno not in _NO_DESCRIPTORS:
                raise

    def read(self) -> bytes | None:
        """The content; None if denied. Raises OSError (ESRCH/ENOENT) once the thread is gone."""
        if self.denied:
            return None
        try:
            if self.fd is not None:
                return os.pread(self.fd, _READ_SIZE, 0)
            fd = os.open(self.path, os.O_RDONLY | os.O_CLOEXEC)
            try:
                return os.read(fd, _READ_SIZE)
            finally:
                os.close(fd)
        except OSError as exc:
            if exc.errno in _DENIED:
                self.denied = True
                return None
            raise

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None


class _Thread:
    """The kept-open files of one thread and its start time."""

    __slots__ = ("tid", "start_ticks", "status", "wchan", "syscall", "schedstat", "_folder")

    def __init__(self, folder: str, tid: int, start_ticks: int) -> None:
        self.tid = tid
        self.start_ticks = start_ticks
        self._folder = folder
        self.status = _TaskFile(f"{folder}/status")
        try:
            self.wchan = _TaskFile(f"{folder}/wchan")
        except BaseException:
            self.status.close()
            raise
        # opened only when wchan does not tell (ptrace access is checked at open)
        self.syscall: _TaskFile | None = None
        # opened at the first quick reading: a component never checked fast does not pay its descriptor
        self.schedstat: _TaskFile | None = None

    def read_syscall(self) -> bytes | None:
        if self.syscall is None:
            self.syscall = _TaskFile(f"{self._folder}/syscall")
        return self.syscall.read()

    def read_schedstat(self) -> bytes | None:
        if self.schedstat is None:
            self.schedstat = _TaskFile(f"{self._folder}/schedstat")
        return self.schedstat.read()

    def close(self) -> None:
        for handle in (self.status, self.wchan, self.syscall, self.schedstat):
            if handle is not None:
                handle.close()


def _start_ticks(stat: bytes) -> int:
    # field 22 of proc(5), counted after the command name's last ")"
    return int(stat.rpartition(b")")[2].split()[19])


class ThreadFiles:
    """The per-thread files of one process, kept open and re-read with ``pread``.

    The thread list is taken again when the number of threads in the
    process's stat changes, after a thread is found gone, and every
    :data:`_RELIST_EVERY` samples. Only the :data:`MAX_THREADS` lowest thread ids are
    examined.
    """

    def __init__(self, task_folder: str, machine: str | None = None, max_threads: int = MAX_THREADS) -> None:
        self._folder = task_folder
        self._max_threads = max_threads
        self._syscalls = syscall_categories(machine or os.uname().machine)
        self._threads: dict[int, _Thread] = {}
        self._listed_count: int | None = None
        self._since_listing = 0
        #: whether the kernel keeps each thread's schedstat (None until a quick reading tried)
        self.schedstat: bool | None = None

    def _relist(self) -> None:
        try:
            tids = sorted(int(name) for name in os.listdir(self._folder) if name.isdigit())
        except OSError as exc:
            # denied (hidepid), or gone: then the process's stat says so
            if exc.errno in _DENIED + _GONE:
                tids = []
            else:
                raise
        self._listed_count = len(tids)
        self._since_listing = 0
        keep = set(tids[: self._max_threads])
        for tid in list(self._threads):
            if tid not in keep:
                self._threads.pop(tid).close()
        for tid in tids[: self._max_threads]:  # in order: the main thread and the oldest first
            if tid in self._threads:
                continue
            folder = f"{self._folder}/{tid}"
            try:
                with open(f"{folder}/stat", "rb", buffering=0) as handle:
                    start = _start_ticks(handle.read())
                self._threads[tid] = _Thread(folder, tid, start)
            except OSError as exc:
                if exc.errno not in _GONE + _DENIED:
                    raise
            except (ValueError, IndexError):
                continue  # a stat this code cannot read: the thread is not examined

    def sample(self, threads: int) -> ThreadSample | None:
        """What the threads do now, given the number of threads in the process's stat.

        None if no thread could be read at all (e.g. hidepid). Raises
        OSError for errors other than a thread gone or access denied.
        """
        self._since_listing += 1
        if threads != self._listed_count or self._since_listing >= _RELIST_EVERY:
            self._relist()
        counts = dict.fromkeys(CATEGORIES, 0)
        examined = sleeping = looked_into = 0
        switches: dict[int, tuple[int, int, int]] = {}
        gone: list[int] = []
        for tid, thread in self._threads.items():
            try:
                raw = thread.status.read()
                if raw is None:
                    continue
                if not raw:
                    gone.append(tid)
                    continue
                status = parse_task_status(raw)
                wchan = syscall = None
                seen = False
                if status.state not in _STATE_CATEGORIES:
                    sleeping += 1
                    raw_wchan = thread.wchan.read()
                    wchan = parse_wchan(raw_wchan) if raw_wchan is not None else None
                    category = wchan_category(wchan) if wchan is not None else None
                    seen = wchan is not None
                    if category is None:
                        raw_syscall = thread.read_syscall()
                        if raw_syscall:
                            syscall = parse_syscall(raw_syscall)
                            seen = True
            except OSError as exc:
                if exc.errno in _GONE:
                    gone.append(tid)
                    continue
                raise
            except ValueError:
                continue  # unparsable: this thread is not examined, nothing invented
            examined += 1
            looked_into += seen
            category = classify(status.state, wchan, syscall, self._syscalls)
            if category is not None:
                counts[category] += 1
            switches[tid] = (thread.start_ticks, status.voluntary, status.involuntary)
        for tid in gone:
            self._threads.pop(tid).close()
        if gone:
            self._listed_count = None  # a thread exited: list them again next time
        if examined == 0:
            return None
        return ThreadSample(examined, counts, sleeping, looked_into, switches)

    def switch_counts(self, limit: int) -> dict[int, int]:
        """How often each examined thread was switched to, for at most ``limit`` threads.

        The third field of ``/proc/<pid>/task/<tid>/schedstat`` (times the
        thread was run on a cpu: its voluntary and involuntary switches),
        a tenth of the cost of ``status``; where the kernel keeps no
        schedstat (``CONFIG_SCHED_INFO`` off: no file, or zeros), the
        voluntary switches of ``status``. Only the threads listed at the
        last :meth:`sample` are read (the fast check's reading: no listing,
        no ``wchan``); one gone or unreadable is left out, never raised.
        """
        switches: dict[int, int] = {}
        for tid, thread in self._threads.items():
            if len(switches) >= limit:
                break
            handle = thread.schedstat
            if self.schedstat and handle is not None and handle.fd is not None:
                # the usual case, kept short: it runs for every thread at every check
                try:
                    switches[tid] = int(os.pread(handle.fd, _READ_SIZE, 0).split()[2])
                except (OSError, ValueError, IndexError):
                    pass  # gone (ESRCH), or unparsable: the next full sample says which
                continue
            try:
                if self.schedstat is not False:
                    count = self._times_run(thread)
                    if count is not None:
                        switches[tid] = count
                        continue
                    if self.schedstat is not False:
                        continue  # this thread only: gone, or denied
                raw = thread.status.read()
                if raw:
                    switches[tid] = int(_field(raw, b"\nvoluntary_ctxt_switches:"))
            except (OSError, ValueError, IndexError):
                continue  # gone, or unparsable: the next full sample says which
        return switches

    def _times_run(self, thread: _Thread) -> int | None:
        """schedstat's count of one thread; None if unknown (and ``schedstat`` False if the kernel has none)."""
        try:
            raw = thread.read_schedstat()
        except FileNotFoundError:
            # the thread is gone, or the kernel has no such file: its status tells which
            if thread.status.read():
                self.schedstat = False
            return None
        if not raw:
            return None
        count = int(raw.split()[2])
        if count == 0:  # every thread has run once at least: schedstat is kept as zeros
            self.schedstat = False
            return None
        self.schedstat = True
        return count

    def close(self) -> None:
        for thread in self._threads.values():
            thread.close()
        self._threads.clear()
        self._listed_count = None

