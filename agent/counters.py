"""Cumulative event counters read as rates over each sampling interval."""

from __future__ import annotations

import threading

__all__ = ["EventCounter", "RateReader"]


class EventCounter:
    """Counts events signalled from any thread (zenoh callbacks run on zenoh's).

    ``count += 1`` is several bytecodes, and zenoh may run the callbacks of
    one subscriber on several of its threads, so the increment holds a lock;
    uncontended, it costs a fraction of the ~2.7 µs a counting callback costs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._count = 0

    def add(self, n: int = 1) -> None:
        with self._lock:
            self._count += n

    def __call__(self, _sample: object) -> None:
        """Use the counter itself as a zenoh callback: count, never decode."""
        with self._lock:
            self._count += 1

    @property
    def count(self) -> int:
        return self._count


class RateReader:
    """Turns a cumulative count into events per second between two reads."""

    def __init__(self, initial: int = 0) -> None:
        self._last = initial

    def rate(self, total: int, elapsed: float) -> float:
        """Events per second since the previous call, given the new ``total``."""
        new = total - self._last
        self._last = total
        if not elapsed > 0:
            return 0.0
        return max(0, new) / elapsed
