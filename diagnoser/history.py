"""The estimates published of one component, kept compactly for ``?history=N`` queries.

An encoded estimate is about 400 bytes as a bytes object, most of it field
names and the names of its states, the same in every one; kept as is, a
diagnoser's history would dominate its memory. Here each estimate is one
row of a numpy structured array (times, probabilities, flags, the index
of its diagnosis, its posterior in the order of the component's states: 50
to 90 bytes), plus the message string when it has one, and the bytes are
made again on a query. While a component warms up (its estimates have no
posterior yet) the array grows by doubling, so a component with a short
life costs little (a flood of invented names); once it is diagnosed it
takes its whole capacity at once, the memory it keeps from then on, rather
than over the minutes its history takes to fill: a diagnoser's memory is
then what it will stay. Rows are written in a ring.

Answers are byte for byte what was published: every field is kept exactly
(float64 stays float64), and ``encode`` of the rebuilt estimate is
deterministic.
"""

from __future__ import annotations

import functools
import math
import threading

import numpy as np

from qbfd.common.schema import Estimate, encode, estimate_of

_LEVELS = ("OK", "WARN", "ERROR", "STALE")
_NO_SEQ = np.uint64(2**64 - 1)
_START = 4  # rows allocated first


@functools.lru_cache(maxsize=None)  # one per number of states: every new component asks for it
def _dtype(states: int) -> np.dtype:
    return np.dtype([
        ("t", "f8"), ("p_failure", "f8"), ("evidence_t", "f8"), ("obs_seq", "u8"),
        ("flags", "u1"), ("level", "u1"), ("diagnosis", "u2"), ("posterior", "f8", (states,)),
    ])


# flags
_FAILURE, _STALE, _SEQ, _POSTERIOR, _MAX_SEQ = 1, 2, 4, 8, 16


class EstimateHistory:
    """The last ``capacity`` estimates of one (robot, component), appended on the event loop, read by queries.

    Queries run on zenoh's threads: a lock keeps a reader from seeing a row
    half written (appends are short; readers copy what they need under it).
    """

    __slots__ = ("capacity", "_rows", "_messages", "_names", "_states", "_plugin", "_robot", "_component",
                 "_next", "_count", "_lock")

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._rows: np.ndarray | None = None
        self._messages: list[str] = []
        self._names: list[str] = []  # diagnoses seen, by index
        self._states: tuple[str, ...] | None = None  # posterior keys, in order
        self._plugin = ""
        self._robot = ""
        self._component = ""
        self._next = 0  # ring position of the next row
        self._count = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self._count

    def append(self, est: Estimate) -> None:
        states = tuple(est.posterior)
        if self._rows is not None and (
            states and self._states is not None and states != self._states or est.plugin != self._plugin
        ):
            # another model or plug-in (rare: a configuration change); its rows cannot share the table
            self._clear()
        with self._lock:
            if self._rows is None:
                self._states = states or None
                self._plugin, self._robot, self._component = est.plugin, est.robot, est.component
                self._rows = np.zeros(min(_START, self.capacity), dtype=_dtype(len(states)))
                self._messages = [""] * len(self._rows)
            if self._states is None and states:
                self._states = states
                self._rows = np.zeros(len(self._rows), dtype=_dtype(len(states))) if self._count == 0 else self._widen(states)
            self._grow()
            i = self._next
            row = self._rows[i]
            row["t"] = est.t
            row["p_failure"] = est.p_failure
            row["evidence_t"] = math.nan if est.evidence_t is None else est.evidence_t
            flags = (_FAILURE if est.detection == "failure" else 0) | (_STALE if est.stale else 0)
            if est.obs_seq is not None:
                flags |= _SEQ
                if est.obs_seq == 2**64 - 1:
                    flags |= _MAX_SEQ
                else:
                    row["obs_seq"] = est.obs_seq
            if states:
                flags |= _POSTERIOR
                row["posterior"] = [est.posterior[s] for s in self._states]  # type: ignore[union-attr]
            row["flags"] = flags
            row["level"] = _LEVELS.index(est.level)
            try:
                row["diagnosis"] = self._names.index(est.diagnosis)
            except ValueError:
                self._names.append(est.diagnosis)
                row["diagnosis"] = len(self._names) - 1
            self._messages[i] = est.message
            self._next = (i + 1) % self.capacity
            self._count = min(self._count + 1, self.capacity)

    def last(self, n: int) -> list[bytes]:
        """The last ``n`` estimates, oldest first, encoded as they were published."""
        with self._lock:
            if self._rows is None or n <= 0:
                return []
            n = min(n, self._count)
            order = [(self._next - n + k) % self.capacity for k in range(n)]
            rows = self._rows[order].copy()
            messages = [self._messages[i] for i in order]
            names, states = list(self._names), self._states
        return [encode(self._rebuild(row, message, names, states)) for row, message in zip(rows, messages)]

    # ------------------------------------------------------------------
    def _rebuild(self, row: np.void, message: str, names: list[str], states: tuple[str, ...] | None) -> Estimate:
        flags = int(row["flags"])
        if flags & _SEQ:
            seq: int | None = 2**64 - 1 if flags & _MAX_SEQ else int(row["obs_seq"])
        else:
            seq = None
        posterior = dict(zip(states, (float(p) for p in row["posterior"]))) if flags & _POSTERIOR and states else {}
        evidence_t = float(row["evidence_t"])
        return estimate_of(
            robot=self._robot, component=self._component, t=float(row["t"]), plugin=self._plugin,
            posterior=posterior, p_failure=float(row["p_failure"]),
            detection="failure" if flags & _FAILURE else "ok", diagnosis=names[int(row["diagnosis"])],
            level=_LEVELS[int(row["level"])], stale=bool(flags & _STALE), obs_seq=seq, message=message,
            evidence_t=None if math.isnan(evidence_t) else evidence_t,
        )

    def _grow(self) -> None:
        """Before the ring wraps: the whole capacity once diagnosed, else double when a new row would not fit."""
        rows = self._rows
        assert rows is not None
        if len(rows) >= self.capacity or (self._count < len(rows) and self._states is None):
            return
        bigger = np.zeros(self.capacity if self._states is not None else min(self.capacity, 2 * len(rows)), dtype=rows.dtype)
        bigger[: len(rows)] = rows
        self._rows = bigger
        self._messages.extend([""] * (len(bigger) - len(rows)))
        self._next = self._count

    def _widen(self, states: tuple[str, ...]) -> np.ndarray:
        """Rows written without a posterior (warming up) moved into a table that has room for one."""
        old = self._rows
        assert old is not None
        new = np.zeros(len(old), dtype=_dtype(len(states)))
        for name in old.dtype.names:
            if name != "posterior":
                new[name] = old[name]
        return new

    def _clear(self) -> None:
        with self._lock:
            self._rows, self._messages, self._names, self._states = None, [], [], None
            self._next = self._count = 0
