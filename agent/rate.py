"""Adaptive sampling rate of one component, after CARE's adaptive monitoring.

Evidence is worth most when something changes, so an agent samples a
component at its fastest (``min_interval``) right after a significant change
of any metric and backs off geometrically (``growth`` per steady sample) to
its slowest (``max_interval``) while all is steady. The diagnoser can ask
for faster sampling with a hint; a hint holds only until its deadline, so a
diagnoser that dies cannot pin an agent at its fastest rate.

The policy is pure: it is given metrics and times, never reads a clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["DEFAULT_FLOORS", "DEFAULT_FLOOR", "RatePolicy", "SamplingRate", "significant_change"]

#: Absolute change below which a metric is considered steady, whatever its
#: relative change: near zero every jitter is a large relative change.
DEFAULT_FLOORS: dict[str, float] = {
    # one 10 ms clock tick over a 1 s interval is 1 %, so a few % is noise
    "cpu": 5.0,
    "memory": 1024.0 * 1024.0,  # bytes: allocators grow in pages and arenas
    "memory_private": 1024.0 * 1024.0,
    "threads": 0.5,  # any change of the thread count is significant
    "fds": 0.5,  # idem for open file descriptors
    # rates are counted over the interval: +-1 event per second is quantisation
    "msg_rate": 1.0,
    "console_rate": 1.0,
    "page_fault_rate": 100.0,
    "read_bytes_rate": 64.0 * 1024.0,
    "write_bytes_rate": 64.0 * 1024.0,
    "input_rate": 1.0,
    # an idle event loop wakes ~10 times a second for its timers: a few
    # switches per second either way is its normal jitter
    "ctx_voluntary_rate": 5.0,
    "ctx_involuntary_rate": 5.0,
    # shares of the threads: one thread of ten changing what it waits for
    **dict.fromkeys(
        (
            "threads_running", "threads_event_wait", "threads_lock_wait", "threads_timer_sleep",
            "threads_disk_wait", "threads_stopped", "threads_unclassified",
        ),
        0.1,
    ),
    "socket_pending_bytes": 4096.0,  # one page of unread data comes and goes
    "socket_connections": 0.5,  # any change of the count is significant
    "listen_backlog": 0.5,
    "listen_sockets": 0.5,
    "connections_served": 0.5,
    "requests_unanswered": 0.5,  # a request waiting, or answered: at once
}
#: Floor of a metric not listed in the floors.
DEFAULT_FLOOR = 1.0


def significant_change(
    previous: Mapping[str, float],
    current: Mapping[str, float],
    threshold: float,
    floors: Mapping[str, float],
    default_floor: float = DEFAULT_FLOOR,
) -> str | None:
    """Name the first metric that changed significantly, or ``None`` if all are steady.

    A metric changed significantly when ``|current - previous|`` exceeds both
    ``threshold * |previous|`` and its absolute floor. A metric that appears
    or disappears (evidence gained or lost) is a significant change too.
    """
    for name, value in current.items():
        before = previous.get(name)
        if before is None:
            return name
        change = abs(value - before)
        if change > threshold * abs(before) and change > floors.get(name, default_floor):
            return name
    for name in previous:
        if name not in current:
            return name
    return None


@dataclass(frozen=True)
class RatePolicy:
    """Settings of the adaptive rate, checked at construction.

    Attributes
    ----------
    min_interval, max_interval:
        Bounds of the sampling interval, seconds; ``0 < min <= max``.
    threshold:
        Relative change (0.25 = 25 %) above which a metric changed.
    growth:
        Factor the interval grows by per steady sample, > 1.
    floors:
        Absolute change below which each metric is steady (its unit).
    default_floor:
        Floor of a metric missing from ``floors``.
    """

    min_interval: float = 1.0
    max_interval: float = 2.0
    threshold: float = 0.25
    growth: float = 1.5
    floors: Mapping[str, float] | None = None
    default_floor: float = DEFAULT_FLOOR

    def __post_init__(self) -> None:
        for name in ("min_interval", "max_interval", "threshold", "growth", "default_floor"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        if not 0 < self.min_interval <= self.max_interval:
            raise ValueError(
                f"need 0 < min_interval <= max_interval, got {self.min_interval} and {self.max_interval}"
            )
        if self.threshold < 0:
            raise ValueError(f"threshold must be >= 0, got {self.threshold}")
        if not self.growth > 1:
            raise ValueError(f"growth must be > 1, got {self.growth}")
        if self.default_floor < 0:
            raise ValueError(f"default_floor must be >= 0, got {self.default_floor}")
        for name, floor in (self.floors or {}).items():
            if not (math.isfinite(floor) and floor >= 0):
                raise ValueError(f"floor of {name!r} must be finite and >= 0, got {floor!r}")


class SamplingRate:
    """The sampling interval of one component: change-driven, hint-bounded.

    Call :meth:`update` with each sample; ask :meth:`next_interval` when to
    take the next one. Times are seconds on one monotonic clock.
    """

    def __init__(self, policy: RatePolicy | None = None) -> None:
        self.policy = policy or RatePolicy()
        self._floors = {**DEFAULT_FLOORS, **(self.policy.floors or {})}
        # interval chosen by the change policy alone; starts fast, since a
        # fresh agent knows nothing yet
        self.interval = self.policy.min_interval
        # the previous sample, what the next one is compared with
        self._previous: dict[str, float] | None = None
        self._previous_alive: bool | None = None
        # the diagnoser's request: (interval, deadline), or None
        self._request: tuple[float, float] | None = None
        #: the metric whose change made the last update significant ("alive"
        #: for a change of liveness), None when the last update was steady
        self.changed: str | None = None

    def update(self, metrics: Mapping[str, float], alive: bool) -> bool:
        """Take one sample into account; True if it changed significantly.

        A significant change resets the interval to ``min_interval``; a steady
        sample grows it by ``growth``, up to ``max_interval``. The first
        sample is compared with nothing and counts as a change.
        """
        policy = self.policy
        if self._previous is None or alive != self._previous_alive:
            changed: str | None = "alive"
        else:
            changed = significant_change(
                self._previous, metrics, policy.threshold, self._floors, policy.default_floor
            )
        self._previous = dict(metrics)
        self._previous_alive = alive
        self.changed = changed
        if changed is not None:
            self.interval = policy.min_interval
        else:
            self.interval = min(policy.max_interval, self.interval * policy.growth)
        return changed is not None

    def request(self, interval: float, until: float, now: float) -> None:
        """The diagnoser asks for samples at most ``interval`` s apart until ``until``.

        A new request replaces the previous one (a renewal may relax it). An
        interval below ``min_interval`` is raised to it: the minimum bounds
        the agent's cost, whoever asks. A request already expired is ignored.
        """
        if not (math.isfinite(interval) and interval > 0 and math.isfinite(until)):
            raise ValueError(f"invalid request: interval {interval!r}, until {until!r}")
        if until <= now:
            return
        self._request = (max(interval, self.policy.min_interval), until)

    def requested(self, now: float) -> float | None:
        """The interval the diagnoser requests at ``now``, None if no request holds.

        Only reads (an expired request stays until the next replaces it), so
        the metrics endpoint may ask from its own thread.
        """
        request = self._request
        if request is None or now >= request[1]:
            return None
        return request[0]

    def next_interval(self, now: float) -> float:
        """Seconds from the last sample to the next one, as of ``now``."""
        requested = self.requested(now)
        if requested is None:
            return self.interval
        return min(self.interval, requested)
