"""From an agent's raw metrics to the evidence a model reads: derived observations and demand.

Pure: plain dicts in, plain dicts out, one :class:`EvidenceDeriver` per
component (it keeps the short history a trend needs). The live diagnoser,
``qbfd replay`` and the evaluations all go through it, so a model sees the
same evidence wherever it runs.

Why this exists: from CPU, messages and console lines alone, a server
waiting for work and a server that cannot work look the same (no messages,
no CPU). What tells them apart is *demand*: work that arrives or waits
(messages on the component's inputs, bytes unread in its sockets,
connections not yet accepted, requests read and not answered). A component
is **demand-driven** when the agent measures a demand for it (``--input``
given, a listening socket, or connections it serves). For such a component:

- ``stall`` is derived: 1 when demand waits or arrives and the component
  shows no progress at all over the interval, 0 when demand is met with
  progress, absent without demand (an idle component is neither stalled
  nor not). Progress is what the component itself does: for one that
  publishes on zenoh (``msg_rate`` measured) its messages or console lines,
  since its session keeps switching and moving bytes whatever the
  component does; for a server, any voluntary context switch (a thread
  that waited for the next request, a disk read, a lock, and got it: a
  spinning or blocked server makes none, while it may still write error
  replies or its log may be another process's too), or writing a megabyte
  a second or more (a job that never blocks but delivers);
- while there is no demand, a reading at one of the model's *quiet* levels
  (``[demand.quiet]``: no messages, no console lines, few voluntary
  switches, little CPU) is left out of the evidence: silence without demand
  is no evidence of a failure. Readings at other levels still count:
  messages that flow say "working", a busy core says "spinning".

A component with no demand measured (a periodic producer: a driver, a timer)
is left as it is: its silence is evidence, as before.

Other derived observations: ``spin`` (1 when the process kept at least a
quarter of a core busy through the interval without a single voluntary
context switch and wrote less than a megabyte a second: it computed
without ever waiting for anything or delivering much, which a server
taking work never does for long, and an endless loop always does; absent
when either is not measured), ``blocked`` (share of threads that
wait on a lock, a timer or the disk, or are stopped: no thread free to
take work) and
``growth`` (the steepest steady growth of private memory (relative to the
whole resident set, and at least 4 MiB a minute), threads or descriptors
(at least one a minute), per minute, over the last 45 s: a leak).
"""

from __future__ import annotations

import math
from array import array
from bisect import bisect_left
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from qbfd.common.compiled import CompiledModel

__all__ = [
    "AGENT_METRICS",
    "DEMAND_METRICS",
    "DERIVED",
    "PROGRESS_METRICS",
    "EvidenceDeriver",
    "demand_driven",
    "demand_present",
    "known_observation",
]

#: Every metric the built-in agent can send (agent/README.md), and ``alive``.
AGENT_METRICS = frozenset(
    {
        "alive",
        "cpu",
        "memory",
        "memory_private",
        "threads",
        "fds",
        "page_fault_rate",
        "read_bytes_rate",
        "write_bytes_rate",
        "msg_rate",
        "console_rate",
        "ctx_voluntary_rate",
        "ctx_involuntary_rate",
        "threads_running",
        "threads_event_wait",
        "threads_lock_wait",
        "threads_timer_sleep",
        "threads_disk_wait",
        "threads_stopped",
        "threads_unclassified",
        "input_rate",
        "socket_pending_bytes",
        "socket_connections",
        "listen_backlog",
        "listen_sockets",
        "connections_served",
        "requests_unanswered",
    }
)

#: Work arriving or waiting.
DEMAND_METRICS = ("input_rate", "socket_pending_bytes", "listen_backlog", "requests_unanswered")
#: What counts as progress (:func:`_progress`): for a zenoh component the
#: outputs the user named (``--topic``, ``--log``, ``--exec`` pipes), never its
#: bytes read or written, since its session keeps reading and writing its
#: socket (keep-alives, the very inputs it no longer handles) while the
#: component itself is stuck; for a server its voluntary context switches;
#: else the outputs, or the bytes where none are named.
OUTPUT_METRICS = ("msg_rate", "console_rate")
IO_METRICS = ("write_bytes_rate", "read_bytes_rate")
PROGRESS_METRICS = OUTPUT_METRICS + IO_METRICS
#: Thread states in which no thread is free to take new work.
BLOCKED_STATES = ("threads_lock_wait", "threads_timer_sleep", "threads_disk_wait", "threads_stopped")
#: Levels whose growth is a leak, with the least growth per minute that
#: counts: private memory where the agent sends it (a database backend's RSS
#: grows for minutes as it touches shared buffers), relative to the whole
#: resident set; a thread or a descriptor more every minute.
GROWING_METRICS = {"memory_private": 4.0 * 2**20, "threads": 1.0, "fds": 1.0}

#: Derived observations: name -> what it means (for ``qbfd model check`` and docs).
DERIVED = {
    "stall": "1 when demand waits or arrives without any progress, 0 when it is met; absent without demand",
    "spin": "1 when a quarter of a core or more was busy without a single voluntary context switch or 1 MiB/s written, else 0",
    "blocked": "share of threads waiting on a lock, a timer or the disk, or stopped",
    "growth": "steepest steady relative growth of private memory (else RSS), threads or fds, per minute, over the trend window",
}

#: A trend window is cut into this many parts by time, each of which must
#: grow: more parts tell a leak from a one-off step as well (a step lifts
#: one part, or two), and let the growth end sooner after the leak does (the
#: last part must be flat, a quarter of the window)
TREND_PARTS = 4
#: cpu (% of one core) at or above which a process with no voluntary switch spins
SPIN_CPU = 25.0
#: bytes written per second at or above which a busy process is doing work, not
#: spinning: a database loading rows writes tens of MB/s without ever blocking,
#: a runaway script that answers "busy" to every client a few kB/s
WORK_WRITE_RATE = float(2**20)
# below this a rate is zero: one event in a 5 s interval is 0.2/s, so this is
# only rounding, never a real event
_ZERO = 1e-9


def known_observation(name: str) -> bool:
    """Is ``name`` something the built-in agent sends or the diagnoser derives?"""
    return name in AGENT_METRICS or name in DERIVED


def demand_driven(evidence: Mapping[str, float]) -> bool:
    """Does the agent measure a demand for this component?

    It does for a component given ``--input`` (``input_rate`` is sent only
    then), for a process with a listening TCP socket (a server) and for one
    serving connections another process accepted (a database backend); a
    component that only connects out (a zenoh client, a periodic producer)
    has no demand to measure.
    """
    return (
        "input_rate" in evidence
        or evidence.get("listen_sockets", 0.0) > 0
        or evidence.get("connections_served", 0.0) > 0
    )


def demand_present(evidence: Mapping[str, float]) -> bool:
    """Is work arriving or waiting in this interval?"""
    return any(evidence.get(name, 0.0) > _ZERO for name in DEMAND_METRICS)


class _Trend:
    """Growth per minute of one level over a window, relative to its scale, if it grew steadily and enough.

    Steadily: at least 3/4 of the steps between samples did not go down (a
    leak only ever grows; a working set that breathes goes up and down), and
    the least-squares slopes of all :data:`TREND_PARTS` parts of the window
    (by time) are positive; the smallest counts. A one-off job that grew the
    level once lifts one part, or two: the others stay flat. Enough: that smallest
    slope is at least ``floor`` per minute in absolute terms (a cache filling
    up by a megabyte a minute is no leak worth an alarm, whatever its share).
    Needs two thirds of the window and two samples in every part.

    Every component adds a sample to three of these at every step, and
    recomputing the window each time was most of the diagnoser's work at
    1 Hz. So the window is kept as running sums: a part's slope is the
    difference of the sums at its ends, which bisection finds, in O(log n)
    a sample. Times and values are summed relative to the oldest point kept
    (``_t0``, ``_v0``), so that squares of epoch seconds or of bytes lose no
    precision; the arrays are cut down to the window once the points before
    it are half of them. Arrays of doubles: 8 bytes a number, not 32.
    """

    __slots__ = ("window", "floor", "_t", "_head", "_t0", "_v0", "_last", "_changed",
                 "_n_down", "_st", "_sv", "_stt", "_stv", "_ss")

    def __init__(self, window: float, floor: float = 0.0):
        self.window = window
        self.floor = floor
        self.clear()

    def clear(self) -> None:
        """Forget the history (a restarted process, or time that went back)."""
        self._t = array("d")  # the points' times as they came: parts are cut on these
        self._head = 0  # the first point in the window
        self._t0 = self._v0 = self._last = 0.0
        self._changed = 0  # the last point whose value differs from the one before it
        # running sums: element i sums points 0..i-1 (relative to _t0, _v0); element 0 is nothing
        self._n_down = array("q", (0,))  # steps that went down
        self._st = array("d", (0.0,))
        self._sv = array("d", (0.0,))
        self._stt = array("d", (0.0,))
        self._stv = array("d", (0.0,))
        self._ss = array("d", (0.0,))

    def __len__(self) -> int:
        """Points in the window."""
        return len(self._t) - self._head

    def _append(self, t: float, value: float, scale: float, down: int) -> None:
        dt, dv = t - self._t0, value - self._v0
        if self._t and value != self._last:
            self._changed = len(self._t)
        self._t.append(t)
        self._n_down.append(self._n_down[-1] + down)
        self._st.append(self._st[-1] + dt)
        self._sv.append(self._sv[-1] + dv)
        self._stt.append(self._stt[-1] + dt * dt)
        self._stv.append(self._stv[-1] + dt * dv)
        self._ss.append(self._ss[-1] + scale)
        self._last = value

    def _compact(self) -> None:
        """Drop the points before the window; sum the others again, relative to the oldest of them."""
        head, end, sv, ss, n_down = self._head, len(self._t), self._sv, self._ss, self._n_down
        kept = [
            (self._t[i], sv[i + 1] - sv[i] + self._v0, ss[i + 1] - ss[i], n_down[i + 1] - n_down[i])
            for i in range(head, end)
        ]
        last, changed = self._last, max(0, self._changed - head)
        self.clear()
        self._t0, self._v0 = kept[0][0], kept[0][1]
        for point in kept:
            self._append(*point)
        # exactly as they came, not as recovered from the sums
        self._last, self._changed = last, changed

    def add(self, t: float, value: float, scale: float | None = None) -> float | None:
        """The growth at ``t``; ``scale`` (default ``value``) is what the growth is relative to."""
        if self._t and t <= self._t[-1]:
            self.clear()  # time went back (a restarted trace): start again
        if not self._t:
            self._t0, self._v0 = t, value
        self._append(t, value, value if scale is None else scale, 1 if self._t and value < self._last else 0)
        times, head = self._t, self._head
        while t - times[head] > self.window:
            head += 1
        self._head = head
        if head > 32 and 2 * head > len(times):
            self._compact()
            times, head = self._t, 0
        end = len(times)
        n = end - head
        start = times[head]
        span = t - start
        if n < 6 or span < self.window * 2 / 3:
            return None
        # the steps between points in the window (not the one into its first point)
        down = self._n_down[end] - self._n_down[head + 1]
        if (n - 1) - down < 0.75 * (n - 1):
            return 0.0

        def part(when: float) -> int:
            return min(TREND_PARTS - 1, int(TREND_PARTS * (when - start) / span))

        cuts = [head]
        lo = head
        near = span * 1e-9  # far more than the rounding of part(), far less than any two samples apart
        for k in range(1, TREND_PARTS):
            # the first point of part k, found by its time; a point within rounding of the
            # boundary is settled by the formula itself, so that it falls where part() puts it
            boundary = start + k * span / TREND_PARTS
            i = bisect_left(times, boundary, lo, end)
            if (i > lo and boundary - times[i - 1] < near) or (i < end and times[i] - boundary < near):
                while i > lo and part(times[i - 1]) >= k:
                    i -= 1
                while i < end and part(times[i]) < k:
                    i += 1
            if i - lo < 2:
                return None
            cuts.append(i)
            lo = i
        if end - lo < 2:
            return None
        cuts.append(end)
        if self._changed <= head:
            return 0.0  # the same value all through the window (threads, descriptors mostly): no slope
        st, sv, stt, stv = self._st, self._sv, self._stt, self._stv
        slope = math.inf
        for k in range(TREND_PARTS):
            i, j = cuts[k], cuts[k + 1]
            # least squares from the sums: Σ(t - t̄)(v - v̄) / Σ(t - t̄)², per minute
            m = j - i
            sum_t = st[j] - st[i]
            var_t = (stt[j] - stt[i]) - sum_t * sum_t / m
            part_slope = ((stv[j] - stv[i]) - sum_t * (sv[j] - sv[i]) / m) / var_t * 60.0 if var_t > 0 else 0.0
            if part_slope < slope:
                slope = part_slope
        mean_scale = (self._ss[end] - self._ss[head]) / n
        if slope < self.floor or slope <= 0 or mean_scale <= 0:
            return 0.0
        return slope / mean_scale


def _progress(evidence: Mapping[str, float]) -> list[float]:
    """The measured rates any of which above zero is progress (see the module docstring)."""
    if "msg_rate" in evidence:
        return [evidence[m] for m in OUTPUT_METRICS if m in evidence]
    if "ctx_voluntary_rate" in evidence:
        # a job that never blocks but writes its results is working too
        written = evidence.get("write_bytes_rate", 0.0)
        return [evidence["ctx_voluntary_rate"], written if written >= WORK_WRITE_RATE else 0.0]
    measured = [evidence[m] for m in OUTPUT_METRICS if m in evidence]
    return measured or [evidence[m] for m in IO_METRICS if m in evidence]


class EvidenceDeriver:
    """The evidence of one component, sample after sample.

    Parameters
    ----------
    wanted:
        Observation names the component's model reads; only the derived ones
        among them are computed.
    quiet:
        name -> the bins (indices) of its quiet levels, left out without demand.
    bins:
        name -> function giving the bin of a value, for ``quiet``.
    trend_window:
        Seconds of history of the growth trend.
    """

    def __init__(
        self,
        wanted: Iterable[str],
        quiet: Mapping[str, frozenset[int]] | None = None,
        bins: Mapping[str, object] | None = None,
        trend_window: float = 45.0,
    ):
        wanted = set(wanted)
        self.derive_stall = "stall" in wanted
        self.derive_blocked = "blocked" in wanted
        self.derive_spin = "spin" in wanted
        self.trends = (
            {m: _Trend(trend_window, floor) for m, floor in GROWING_METRICS.items()} if "growth" in wanted else {}
        )
        self.quiet = dict(quiet or {})
        self.bins = dict(bins or {})

    def use_model(self, model: "CompiledModel") -> None:
        """Take the quiet levels ``model`` declares (its ``demand_quiet``), binned by its edges."""
        self.quiet = {name: frozenset(bins) for name, bins in model.demand_quiet.items()}
        self.bins = {name: model.observation(name).bin for name in model.demand_quiet}

    def derive(self, t: float, evidence: Mapping[str, float]) -> dict[str, float]:
        """``evidence`` with the derived observations added (what warm-up learns from)."""
        out = dict(evidence)
        if evidence.get("alive", 1.0) == 0.0:
            for trend in self.trends.values():
                trend.clear()  # a restarted process starts a new history
            return out
        if self.derive_stall and demand_driven(evidence) and demand_present(evidence):
            measured = _progress(evidence)
            if measured:
                out["stall"] = 0.0 if any(v > _ZERO for v in measured) else 1.0
        if self.derive_spin and "cpu" in evidence and "ctx_voluntary_rate" in evidence:
            spinning = (
                evidence["cpu"] >= SPIN_CPU
                and evidence["ctx_voluntary_rate"] <= _ZERO
                and evidence.get("write_bytes_rate", 0.0) < WORK_WRITE_RATE
            )
            out["spin"] = 1.0 if spinning else 0.0
        if self.derive_blocked and "threads_lock_wait" in evidence:
            out["blocked"] = min(1.0, sum(evidence.get(m, 0.0) for m in BLOCKED_STATES))
        if self.trends:
            growth = None
            for name, trend in self.trends.items():
                value = evidence.get(name)
                scale = None
                if name == "memory_private":
                    # relative to the whole resident set: a small private part
                    # would make the jitter of a cache filling up look steep
                    scale = evidence.get("memory")
                    if value is None:
                        value = scale  # an agent that does not send it
                if value is not None and math.isfinite(value) and (scale is None or math.isfinite(scale)):
                    g = trend.add(t, value, scale)
                    if g is not None:
                        growth = g if growth is None else max(growth, g)
            if growth is not None:
                out["growth"] = growth
        return out

    def gate(self, evidence: Mapping[str, float]) -> dict[str, float]:
        """Leave out the quiet readings of a demand-driven component that has no demand."""
        if not self.quiet or not demand_driven(evidence) or demand_present(evidence):
            return dict(evidence)
        quiet, bins = self.quiet, self.bins
        return {
            name: value
            for name, value in evidence.items()
            if name not in quiet or bins[name](value) not in quiet[name]  # type: ignore[operator]
        }
