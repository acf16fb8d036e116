"""Fast checks between samples: a change is published at once, not at the next sample.

The adaptive rate (:mod:`.rate`) samples a steady component only every
``max_interval`` seconds, so a failure that starts just after a sample
would wait that long to be seen. Between samples, every ``period``
seconds, the agent takes a :class:`QuickReading` of each component: only
the cheap counters (``stat``: cpu ticks, state, threads; each thread's
``schedstat``: how often it was switched to; the message and console
counts it keeps anyway). :class:`FastCheck` decides from those readings whether
the component changed significantly since its last *published*
observation; if so the agent takes and publishes a full sample at once.
While all is steady it decides nothing, and the traffic is what the
adaptive rate makes it.

A significant change is one of:

``gone``      the process exited or is a zombie: at the first reading
``stopped``   a count (context switches, messages, console lines) that
              the last observation showed moving has not moved
              for ``confirm`` periods, for ``quiet_factor`` times the
              longest pause it made in the recent ``history``, and for long
              enough that the published rate expects ``stop_events`` events
``jumped``    in each of the last ``confirm`` windows a rate (cpu,
              switches, messages, lines) is above the
              published one by more than ``relative`` of it and more than
              its absolute margin, and above every window of the history
``threads``   in each of the last ``confirm`` readings the thread count
              differs from the published one and lies outside the range of
              the history

Why margins *and* history: a window of 0.25 s is short. One 10 ms clock
tick in it is 4 % of a core, and a healthy component works in bursts at
every time scale: a periodic job of 0.2 s every 2 s reads as 80 % of a
core in one window and 0 % in the next nine, while its published average
over the interval is 8 %. Margins against the published value alone would
fire on every burst; the history says what this component's windows look
like when nothing is wrong, and only what lies outside it, for two windows
in a row, is a change. A cpu that wanders from 10 % to 14 % is inside both.

Two further bounds keep the traffic where it is. A rule other than
``gone`` waits until ``learn`` seconds of readings make a history; and
changes are budgeted (``burst`` of them, one more every ``refill``
seconds): a component noisy beyond every margin gets at most one sample at
once per ``refill`` (with the agent's follow-ups, see
:mod:`qbfd.agent.service`). ``gone`` is never held back.

The policy is pure: given readings and times, it never reads a clock or ``/proc``.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from qbfd.agent.procfs import CLOCK_TICKS

__all__ = ["DEFAULT_MARGINS", "PUBLISHED", "STOPPING", "FastCheck", "FastPolicy", "QuickReading", "SlidingExtreme"]

#: Absolute margin of the ``jumped`` rule, in each metric's unit; a rate
#: has jumped only if it rose by more than this and ``relative`` of its value.
DEFAULT_MARGINS: dict[str, float] = {
    # six clock ticks in a 0.25 s window, a quarter of a core: what the
    # generic model's spin evidence needs too
    "cpu": 25.0,
    # five switches more per 0.25 s window: an idle event loop's timers
    # jitter by a few per second
    "switches": 20.0,
    # two more messages or lines per window than the published rate: a
    # 10 Hz publisher shows 2 or 3 in each
    "msg_rate": 8.0,
    "console_rate": 8.0,
}
#: The counts a reading may hold, and the published metrics whose sum is
#: their rate: a thread is switched to after each of its switches, voluntary
#: or not (where the kernel has no schedstat the count is the voluntary
#: switches alone, and the sum expects somewhat more of them than come).
PUBLISHED: dict[str, tuple[str, ...]] = {
    "cpu": ("cpu",),
    "switches": ("ctx_voluntary_rate", "ctx_involuntary_rate"),
    "msg_rate": ("msg_rate",),
    "console_rate": ("console_rate",),
}
#: The counts whose stop is a change. Not the cpu ticks: a tick is 10 ms
#: charged to whichever thread the timer finds running, so a healthy
#: component at 10 % of a core goes without one for windows on end; a
#: process whose threads stop running stops being switched to as well,
#: which the switch count tells without that noise.
STOPPING = frozenset(("switches", "msg_rate", "console_rate"))


@dataclass(frozen=True, slots=True)
class QuickReading:
    """The cheap counters of one component at one time.

    Attributes
    ----------
    at:
        Monotonic seconds.
    pid:
        The process read; a new pid starts the history over.
    threads:
        Its thread count (``stat``).
    counts:
        Cumulative counts (see :data:`PUBLISHED`): ``cpu`` (clock ticks,
        utime + stime), ``switches`` (times the threads read were switched
        to), ``msg_rate`` (messages), ``console_rate`` (lines). A count
        that is absent is unknown now (the agent has no router, no log
        file): its history starts over when it is back.
    """

    at: float
    pid: int
    threads: int
    counts: Mapping[str, int]


@dataclass(frozen=True)
class FastPolicy:
    """Settings of the fast check, checked at construction (see the module docstring)."""

    #: seconds between two quick readings of a component
    period: float = 0.25
    #: seconds of readings the history covers
    history: float = 30.0
    #: seconds of readings needed before a rule other than ``gone`` applies
    learn: float = 5.0
    #: relative margin of ``jumped``: above ``(1 + relative)`` times the published rate
    relative: float = 0.5
    #: absolute margins of ``jumped``; a count without one never jumps
    margins: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_MARGINS))
    #: windows (readings) in a row a change must hold for
    confirm: int = 2
    #: ``stopped`` needs a pause this many times the longest of the history
    quiet_factor: float = 2.0
    #: ... and this many events expected at the published rate
    stop_events: float = 5.0
    #: early publications allowed at once, and seconds to earn one more
    burst: int = 3
    refill: float = 10.0

    def __post_init__(self) -> None:
        for name in ("period", "history", "learn", "relative", "quiet_factor", "stop_events", "refill"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not self.period > 0:
            raise ValueError(f"period must be > 0, got {self.period!r}")
        if self.confirm < 1 or self.burst < 1:
            raise ValueError(f"confirm and burst must be >= 1, got {self.confirm} and {self.burst}")
        for name, margin in self.margins.items():
            if not (math.isfinite(margin) and margin >= 0):
                raise ValueError(f"margin of {name!r} must be finite and >= 0, got {margin!r}")


class SlidingExtreme:
    """The largest (or smallest) value pushed within the last ``span`` seconds.

    A deque of candidates in monotonic order: each push and each query
    costs O(1) amortised, whatever the number of values in the span.
    """

    __slots__ = ("_span", "_sign", "_items")

    def __init__(self, span: float, largest: bool = True) -> None:
        self._span = span
        self._sign = 1.0 if largest else -1.0
        self._items: collections.deque[tuple[float, float]] = collections.deque()

    def push(self, at: float, value: float) -> None:
        key = self._sign * value
        items = self._items
        while items and items[-1][1] <= key:
            items.pop()  # never the extreme again: an as large value came later
        items.append((at, key))
        if items[0][0] <= at - self._span:
            items.popleft()  # expired: one per push keeps the deque bounded without a query

    def value(self, now: float) -> float | None:
        """The extreme of the values pushed in ``(now - span, now]``; None if there is none."""
        items = self._items
        while items and items[0][0] <= now - self._span:
            items.popleft()
        return self._sign * items[0][1] if items else None


class _Track:
    """What one count did over the history: its pauses and its windows' rates."""

    __slots__ = ("last_increase", "pauses", "windows", "recent")

    def __init__(self, at: float, history: float, confirm: int) -> None:
        #: end of the last window in which the count moved (or of its first reading)
        self.last_increase = at
        #: pauses (s without a move) that ended with a move
        self.pauses = SlidingExtreme(history)
        #: rates of the windows before the recent ones
        self.windows = SlidingExtreme(history)
        #: (end, rate) of the last ``confirm`` windows
        self.recent: collections.deque[tuple[float, float]] = collections.deque(maxlen=confirm)


class FastCheck:
    """Decides, one quick reading after another, whether a component changed since its last observation.

    Call :meth:`published` with every observation published, and
    :meth:`check` with every quick reading (None when the process is gone);
    :meth:`check` names the change, or returns None while all is steady.
    """

    def __init__(self, policy: FastPolicy | None = None, clock_ticks: int = CLOCK_TICKS) -> None:
        self.policy = policy or FastPolicy()
        # from a count per second to the metric's unit
        self._scale = {"cpu": 100.0 / clock_ticks}
        # the last observation published: whether alive, and the rates of the counts
        self._alive = False
        self._metrics: dict[str, float] = {}
        self._threads_published: float | None = None
        self._previous: QuickReading | None = None
        self._since = 0.0  # when the history of this process began
        self._tracks: dict[str, _Track] = {}
        self._thread_counts: collections.deque[int] = collections.deque(maxlen=self.policy.confirm)
        self._threads_low = SlidingExtreme(self.policy.history, largest=False)
        self._threads_high = SlidingExtreme(self.policy.history)
        self._tokens = float(self.policy.burst)
        self._tokens_at: float | None = None
        #: changes found but not published: the budget was spent
        self.held_back = 0

    def published(self, alive: bool, metrics: Mapping[str, float]) -> None:
        """The observation just published: what the next readings are compared with."""
        self._alive = alive
        self._metrics = {}
        for count, names in PUBLISHED.items():
            values = [metrics[name] for name in names if name in metrics]
            if values:
                self._metrics[count] = sum(values)
        self._threads_published = metrics.get("threads")
        if not alive:
            self._previous = None  # a process found again starts a new history

    @property
    def watching(self) -> bool:
        """Whether quick readings are worth taking: the last observation saw the process."""
        return self._alive

    def check(self, reading: QuickReading | None) -> str | None:
        """The change ``reading`` shows against the last observation, or None.

        ``reading`` None means that the process is gone (exited, a zombie).
        A change other than ``gone`` is returned only while the budget of
        early publications allows, and spends from it.
        """
        if not self._alive:
            return None
        if reading is None:
            return "gone"
        previous, self._previous = self._previous, reading
        if previous is None or previous.pid != reading.pid:
            self._start(reading)
            return None
        window = reading.at - previous.at
        if not window > 0:
            return None
        change = self._counts(previous, reading, window)
        threads = self._threads(reading)
        change = change or threads
        if change is None or not reading.at - self._since >= self.policy.learn:
            return None
        if not self._spend(reading.at):
            self.held_back += 1
            return None
        return change

    # ------------------------------------------------------------ rules
    def _start(self, reading: QuickReading) -> None:
        policy = self.policy
        self._since = reading.at
        self._tracks = {name: _Track(reading.at, policy.history, policy.confirm) for name in reading.counts}
        self._thread_counts.clear()
        self._threads_low = SlidingExtreme(policy.history, largest=False)
        self._threads_high = SlidingExtreme(policy.history)
        self._thread_counts.append(reading.threads)

    def _counts(self, previous: QuickReading, reading: QuickReading, window: float) -> str | None:
        policy = self.policy
        now = reading.at
        change = None
        for name, count in reading.counts.items():
            before = previous.counts.get(name)
            track = self._tracks.get(name)
            if before is None or track is None:
                # unknown until now (no router, no log file): its history starts here
                self._tracks[name] = _Track(now, policy.history, policy.confirm)
                continue
            increase = max(0, count - before)
            scale = self._scale.get(name, 1.0)
            rate = increase * scale / window
            if len(track.recent) == track.recent.maxlen:
                track.windows.push(*track.recent[0])  # leaves the recent ones: part of the history now
            track.recent.append((now, rate))
            if increase > 0:
                track.pauses.push(now, previous.at - track.last_increase)
                track.last_increase = now
            published = self._metrics.get(name)
            if change is not None or published is None:
                continue
            # the cheap conditions first: they fail at nearly every reading
            if increase == 0 and published > 0 and name in STOPPING:
                quiet = now - track.last_increase
                if (
                    quiet >= policy.confirm * policy.period
                    and published / scale * quiet >= policy.stop_events
                    and quiet >= policy.quiet_factor * (track.pauses.value(now) or 0.0)
                ):
                    change = f"{name} stopped"
                    continue
            margin = policy.margins.get(name)
            if margin is None or rate <= max(published * (1.0 + policy.relative), published + margin):
                continue
            envelope = track.windows.value(now)
            if envelope is None or len(track.recent) < policy.confirm:
                continue  # no history yet: nothing says what this component's windows look like
            above = max(published * (1.0 + policy.relative), published + margin, envelope)
            if all(recent > above for _at, recent in track.recent):
                change = f"{name} jumped"
        if len(self._tracks) != len(reading.counts):
            for name in [name for name in self._tracks if name not in reading.counts]:
                del self._tracks[name]  # unknown now: its history is no longer continuous
        return change

    def _threads(self, reading: QuickReading) -> str | None:
        counts = self._thread_counts
        if len(counts) == counts.maxlen:
            self._threads_low.push(reading.at, counts[0])
            self._threads_high.push(reading.at, counts[0])
        counts.append(reading.threads)
        published = self._threads_published
        low, high = self._threads_low.value(reading.at), self._threads_high.value(reading.at)
        if published is None or low is None or high is None or len(counts) < self.policy.confirm:
            return None
        if all(count != published and not low <= count <= high for count in counts):
            return "threads changed"
        return None

    def _spend(self, now: float) -> bool:
        policy = self.policy
        if self._tokens_at is not None and policy.refill > 0:
            self._tokens = min(float(policy.burst), self._tokens + (now - self._tokens_at) / policy.refill)
        elif policy.refill == 0:
            self._tokens = float(policy.burst)
        self._tokens_at = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True
