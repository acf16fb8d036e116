"""Synthetic per-component observation traces with ground truth (paper, section IV-B).

A run alternates operation and failure states until every failure type has
occurred once (ok, F1, ok, F2, ok, F3, in a seeded random order), each state
lasting ``state_seconds`` (the paper's 180 s MTBF by default). It is preceded
by a warm-up of normal operation, not scored, from which the generic model
learns its baseline exactly as the live diagnoser does.

What the component really does is simulated once a second: each observation
follows its state's level with AR(1) noise, levels and noise taken from
measurements of real processes put into those states on this machine
(``sim/fixtures/process_states.json``, made by ``python -m qbfd.sim.measure``).

What the monitor reports is not that signal but what an adaptive monitor
(CARE, [3] of the paper) sees: every observation is sampled on its own
schedule, between ``min_interval`` and ``max_interval`` seconds, shortening to
the minimum on a significant change and lengthening by a second while steady,
so observation vectors are incomplete. CPU and the rates (messages, console
lines) are averages over the sampling window, so they lag at transitions as
real ones do; memory, threads and liveness are read at the sampling instant.
While the process is crashed there is nothing to read: cpu, memory and
threads are missing and ``alive`` is 0.

Everything is deterministic from the seed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

OK = "ok"
FAILURE_TYPES = ("deadlock", "endless_loop", "crash")
OBSERVATIONS = ("cpu", "memory", "threads", "msg_rate", "console_rate", "alive")
#: Observations read as averages over the sampling window.
WINDOWED = frozenset({"cpu", "msg_rate", "console_rate"})
#: Observations a dead process does not have.
PROCESS_ONLY = frozenset({"cpu", "memory", "threads"})
FIXTURE = Path(__file__).with_name("fixtures") / "process_states.json"


@dataclass(frozen=True)
class Level:
    """Mean and standard deviation of one observation in one state."""

    mean: float
    std: float


#: levels[state][observation]; an observation absent for a state cannot be read in it.
Levels = Mapping[str, Mapping[str, Level]]


@dataclass(frozen=True)
class TraceSettings:
    """How a run is laid out and sampled."""

    state_seconds: float = 180.0
    warmup_seconds: float = 60.0
    slice_seconds: float = 1.0
    min_interval: float = 1.0
    max_interval: float = 5.0
    #: A sample differing from the previous one by more than this share of
    #: the previous value (or of the observation's scale) counts as a change.
    change_threshold: float = 0.25
    #: Correlation of the per-second noise (AR(1)); measured signals are not white.
    ar: float = 0.6
    failure_types: tuple[str, ...] = FAILURE_TYPES


@dataclass
class Trace:
    """One run, one value per slice and observation (NaN: not sampled in that slice).

    Attributes
    ----------
    names:
        Observation names, the columns of ``values``.
    truth:
        State name per slice, shape (n,).
    values:
        Reported values, shape (n, O).
    warmup:
        Number of leading warm-up slices (truth ok, not scored).
    schedule:
        The failure order of this run.
    """

    names: tuple[str, ...]
    truth: np.ndarray
    values: np.ndarray
    warmup: int
    schedule: tuple[str, ...] = field(default=())

    @property
    def scored(self) -> slice:
        return slice(self.warmup, None)

    def evidence(self, i: int, values: np.ndarray | None = None) -> dict[str, float]:
        row = (self.values if values is None else values)[i]
        return {n: float(v) for n, v in zip(self.names, row) if not np.isnan(v)}

    def to_jsonl(self, values: np.ndarray | None = None) -> str:
        """The trace in the format ``qbfd replay`` reads."""
        lines = []
        for i in range(len(self.truth)):
            lines.append(json.dumps({"t": float(i), "obs": self.evidence(i, values), "truth": str(self.truth[i])}))
        return "\n".join(lines) + "\n"


def load_levels(path: Path = FIXTURE, configuration: str | None = None) -> dict[str, dict[str, Level]]:
    """Levels per state from the measured fixture (one component configuration).

    The fixture holds, per configuration, state and observation, summary
    statistics of real processes; the generator uses the mean and standard
    deviation of the steady part of each state.
    """
    data = json.loads(Path(path).read_text())
    configs = data["configurations"]
    name = configuration or next(iter(configs))
    states = configs[name]["states"]
    units = data.get("metadata", {}).get("units", {})
    # the agent publishes memory in bytes; the fixture may record MiB
    scale = {"memory": 1048576.0} if str(units.get("memory", "")).startswith("MiB") else {}
    levels: dict[str, dict[str, Level]] = {}
    for state, per_obs in states.items():
        state = OK if state == "normal" else state
        levels[state] = {}
        for obs, stats in per_obs.items():
            if obs not in OBSERVATIONS or not stats or stats.get("n", 0) == 0 or stats.get("mean") is None:
                continue
            if state == "crash" and obs in PROCESS_ONLY:
                continue
            k = scale.get(obs, 1.0)
            levels[state][obs] = Level(float(stats["mean"]) * k, float(stats.get("std") or 0.0) * k)
    return levels


def _schedule(rng: np.random.Generator, failures: Sequence[str]) -> list[str]:
    order = list(rng.permutation(list(failures)))
    states = []
    for f in order:
        states += [OK, str(f)]
    return states


def _signal(levels: Levels, truth: np.ndarray, names: Sequence[str], ar: float, rng: np.random.Generator) -> np.ndarray:
    """The true per-second value of every observation (NaN where unreadable)."""
    n = len(truth)
    out = np.full((n, len(names)), np.nan)
    innovations = rng.standard_normal((n, len(names)))
    scale = np.sqrt(1.0 - ar * ar)
    for j, name in enumerate(names):
        noise = 0.0
        for i in range(n):
            noise = ar * noise + scale * innovations[i, j]
            level = levels[truth[i]].get(name)
            if level is None:
                continue
            out[i, j] = max(0.0, level.mean + level.std * noise)
    if "alive" in names:
        j = list(names).index("alive")
        out[:, j] = np.where(truth == "crash", 0.0, 1.0)
    return out


def _rate_scale(levels: Levels, name: str) -> float:
    ok = levels[OK].get(name)
    return max(ok.std * 3 if ok else 0.0, 1e-9)


def _sample(
    signal: np.ndarray, names: Sequence[str], levels: Levels, settings: TraceSettings, rng: np.random.Generator
) -> np.ndarray:
    """Adaptive monitoring: each observation reported on its own schedule."""
    n = signal.shape[0]
    reported = np.full_like(signal, np.nan)
    lo = max(1, int(round(settings.min_interval / settings.slice_seconds)))
    hi = max(lo, int(round(settings.max_interval / settings.slice_seconds)))
    for j, name in enumerate(names):
        windowed = name in WINDOWED
        scale = _rate_scale(levels, name)
        interval = lo
        i = int(rng.integers(0, lo + 1))  # schedules do not start in lock-step
        previous = np.nan
        while i < n:
            if windowed:
                window = signal[max(0, i - interval + 1) : i + 1, j]
                window = window[~np.isnan(window)]
                if name == "cpu" and np.isnan(signal[i, j]):
                    value = np.nan  # no process to read cpu time from
                else:
                    # a rate counter keeps counting (zero) while the process is gone
                    value = float(window.sum() / interval) if window.size else 0.0
            else:
                value = signal[i, j]
            reported[i, j] = value
            if np.isnan(value) != np.isnan(previous) or (
                not np.isnan(value) and abs(value - previous) > settings.change_threshold * max(abs(previous), scale)
            ):
                interval = lo
            else:
                interval = min(hi, interval + 1)
            previous = value
            i += interval
    return reported


def generate_run(
    levels: Levels, settings: TraceSettings = TraceSettings(), seed: int = 0, names: Sequence[str] = OBSERVATIONS
) -> Trace:
    """One run: warm-up, then ok and each failure type alternately (deterministic from ``seed``)."""
    rng = np.random.default_rng(seed)
    names = tuple(n for n in names if n in levels[OK])
    per_state = int(round(settings.state_seconds / settings.slice_seconds))
    warmup = int(round(settings.warmup_seconds / settings.slice_seconds))
    order = _schedule(rng, settings.failure_types)
    truth = np.array([OK] * warmup + [s for s in order for _ in range(per_state)])
    signal = _signal(levels, truth, names, settings.ar, rng)
    values = _sample(signal, names, levels, settings, rng)
    return Trace(names, truth, values, warmup, tuple(s for s in order if s != OK))
