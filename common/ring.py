"""A bounded window of float values in one numpy array: what an adapting baseline keeps per observation.

A ``deque`` of Python floats costs 32 bytes a value (the float object and
its slot); a baseline that adapts keeps ``adapt_window`` values (1,800 by
default) of each observation its model learns from, for every component.
Here a value costs 4 bytes (float32: a baseline is a median and a
histogram over bins, for which seven significant digits are plenty), and
the array grows by doubling up to the bound, so a young window costs
little, or takes the whole bound at once (``full``) where the window is
sure to fill: memory taken when the window starts, not over the half hour
it takes to fill. It behaves like the ``deque(maxlen=...)`` it replaces where the
baseline uses one: ``append``, ``len``, iteration oldest first, ``maxlen``.
"""

from __future__ import annotations

from typing import Iterable, Iterator

import numpy as np

_START = 8


class FloatRing:
    __slots__ = ("maxlen", "_data", "_next", "_count")

    def __init__(self, values: Iterable[float] = (), maxlen: int = 1, full: bool = False):
        if maxlen < 1:
            raise ValueError(f"maxlen must be at least 1, not {maxlen}")
        self.maxlen = maxlen
        self._data = np.empty(maxlen if full else 0, dtype=np.float32)
        self._next = 0  # where the next value goes
        self._count = 0
        self.extend(values)

    def append(self, value: float) -> None:
        data = self._data
        if self._count == len(data) and len(data) < self.maxlen:  # not wrapped yet: grow
            bigger = np.empty(min(self.maxlen, max(_START, 2 * len(data))), dtype=np.float32)
            bigger[: len(data)] = data
            self._data = data = bigger
            self._next = self._count
        data[self._next] = value
        self._next = (self._next + 1) % len(data) if len(data) == self.maxlen else self._next + 1
        self._count = min(self._count + 1, self.maxlen)

    def extend(self, values: Iterable[float]) -> None:
        for v in values:
            self.append(v)

    def array(self) -> np.ndarray:
        """The values, oldest first (a copy)."""
        if self._count < len(self._data) or self._next == 0:
            return self._data[: self._count].copy()
        return np.concatenate((self._data[self._next:], self._data[: self._next]))

    def __len__(self) -> int:
        return self._count

    def __bool__(self) -> bool:
        return self._count > 0

    def __iter__(self) -> Iterator[float]:
        return iter(self.array().tolist())

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self.array()
        return out if dtype is None else out.astype(dtype)

    def __repr__(self) -> str:
        return f"FloatRing({self.array().tolist()!r}, maxlen={self.maxlen})"
