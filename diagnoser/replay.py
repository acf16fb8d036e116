"""Offline replay: run a filter over a recorded trace, line by line.

A trace is JSON lines ``{"t": <seconds>, "obs": {name: value, ...}}``
(docs/traces.md has the whole format, as ``qbfd record`` writes it). By
default every line is one time slice: one predict step and one update step.
With ``slice_seconds`` lines are grouped into slices of that length instead:
the latest value of each observation in a slice counts and an empty slice is
a pure predict step.

A trace whose lines name their ``component`` (and ``robot``) holds several
components: each gets a filter of its own, fed its own lines in order, and
its results carry its names. ``"truth"`` (the ground truth, a state of the
model) is copied to the results and scored by :class:`Summary`; other keys
(``"seq"``, ``"phase"``, ...) are ignored.

An observation may be one of the model's or any metric the built-in agent
sends (:data:`qbfd.common.evidence.AGENT_METRICS`): the derived
observations are computed from those, as the live diagnoser does, and only
the model's own reach the filter.

A model whose bins are relative to a baseline learns it from the first
``warmup`` seconds of each component's lines, as the live diagnoser does:
those lines (or slices) are reported with ``"warmup": true`` and the prior
belief, and filtering starts from the prior at the first line after the
warm-up.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Mapping

from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import TraceError
from qbfd.common.evidence import AGENT_METRICS, EvidenceDeriver
from qbfd.common.model import LoadedModel, WarmUp
from qbfd.diagnoser.dbn import decide
from qbfd.diagnoser.plugins import DiagnosisPlugin, create, plugin_class

#: As the live diagnoser's default (``warmup_min_samples``).
WARMUP_MIN_SAMPLES = 5

#: The names a trace line may give its component by: robot, component (None when absent).
StreamKey = tuple[str | None, str | None]


@dataclass(frozen=True)
class TraceLine:
    """One validated line of a trace."""

    lineno: int
    t: float
    obs: dict[str, float]  # only present, finite values
    robot: str | None = None
    component: str | None = None
    truth: str | None = None

    @property
    def key(self) -> StreamKey:
        return (self.robot, self.component)


def _number(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool):  # JSON true/false, e.g. "alive"
        return 1.0 if value else 0.0
    if isinstance(value, (int, float)):
        return float(value)
    raise TypeError(type(value).__name__)


def _name(record: dict[str, Any], field_name: str, source: str, lineno: int) -> str | None:
    value = record.get(field_name)
    if value is None or isinstance(value, str):
        return value
    raise TraceError(source, lineno, f"{field_name!r} must be a string, got {type(value).__name__}")


def parse_trace(lines: Iterable[str], known: Iterable[str], source: str = "<trace>") -> Iterator[TraceLine]:
    """Validate trace lines; the first bad one raises :class:`TraceError` naming its number.

    ``known`` are the model's observations; the agent's metrics are taken
    as well (raw evidence for the derived observations). ``null`` is an
    explicitly missing value; NaN and inf are errors (a sensor reading
    cannot be either, and JSON has no such numbers). Time may not go
    backwards within one component's lines.
    """
    model_names = sorted(set(known))
    accepted = set(model_names) | AGENT_METRICS
    last_t: dict[StreamKey, float] = {}
    for lineno, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        try:
            record = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TraceError(source, lineno, f"not JSON: {exc.msg} at column {exc.colno}") from None
        if not isinstance(record, dict):
            raise TraceError(source, lineno, f"expected an object, got {type(record).__name__}")
        t = record.get("t")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            raise TraceError(source, lineno, f"'t' must be a finite number of seconds, got {t!r}")
        robot = _name(record, "robot", source, lineno)
        component = _name(record, "component", source, lineno)
        truth = _name(record, "truth", source, lineno)
        key = (robot, component)
        before = last_t.get(key, -math.inf)
        if t < before:
            whose = f" of {'/'.join(n for n in key if n)}" if component else ""
            raise TraceError(source, lineno, f"'t' goes backwards{whose}: {t} after {before}")
        last_t[key] = float(t)
        obs = record.get("obs", {})
        if not isinstance(obs, dict):
            raise TraceError(source, lineno, f"'obs' must be an object, got {type(obs).__name__}")
        values: dict[str, float] = {}
        for name, raw in obs.items():
            if name not in accepted:
                raise TraceError(
                    source, lineno,
                    f"unknown observation {name!r} (the model has {model_names}; any metric of the agent is read too)",
                )
            try:
                value = _number(raw)
            except TypeError as exc:
                raise TraceError(source, lineno, f"obs.{name}: expected a number, got {exc}") from None
            if value is None:
                continue
            if not math.isfinite(value):
                raise TraceError(source, lineno, f"obs.{name}: non-finite value {raw!r}")
            values[name] = value
        yield TraceLine(lineno, float(t), values, robot, component, truth)


@dataclass
class _Slicer:
    """Groups one component's lines into consecutive slices [t0 + kS, t0 + (k+1)S), empty ones included.

    A slice's truth is that of its latest line; an empty slice keeps the
    truth of the slice before it (the state goes on).
    """

    seconds: float
    start: float | None = None
    k: int = 0
    current: dict[str, float] = field(default_factory=dict)
    truth: str | None = None

    def add(self, line: TraceLine) -> Iterator[tuple[float, dict[str, float], str | None]]:
        if self.start is None:
            self.start = line.t
        index = int((line.t - self.start) // self.seconds)
        while self.k < index:
            yield self.start + self.k * self.seconds, self.current, self.truth
            self.current = {}
            self.k += 1
        self.current.update(line.obs)  # the latest value of each observation counts
        if line.truth is not None:
            self.truth = line.truth

    def finish(self) -> Iterator[tuple[float, dict[str, float], str | None]]:
        if self.start is not None:
            yield self.start + self.k * self.seconds, self.current, self.truth


class _Stream:
    """The filter of one component of the trace, step after step."""

    def __init__(self, loaded: LoadedModel, known: tuple[str, ...], plugin: str, settings: Mapping[str, Any] | None,
                 warmup: float, slice_seconds: float | None, notify: Callable[[str], None], name: str):
        self.loaded = loaded
        self.known = known
        self.plugin = plugin
        self.settings = settings
        self.warmup = warmup
        self.slice_seconds = slice_seconds
        self.notify = notify
        self.name = name  # "" for a trace of one unnamed component; else "robot/component: "
        self.slicer = _Slicer(slice_seconds) if slice_seconds is not None else None
        self.method: DiagnosisPlugin | None = None
        if not loaded.needs_baseline:
            self.method = create(plugin, loaded.compile().model, settings)
        self.warm = WarmUp(warmup, WARMUP_MIN_SAMPLES)
        # derived observations and demand gating, exactly as the live diagnoser does
        self.deriver = EvidenceDeriver(known)
        if self.method is not None:
            self.deriver.use_model(self.method.model)
        self.prior_model: CompiledModel | None = None
        self.seen = False

    def steps(self, line: TraceLine) -> Iterator[tuple[float, dict[str, float], str | None]]:
        if self.slicer is None:
            yield line.t, line.obs, line.truth
        else:
            yield from self.slicer.add(line)

    def finish(self) -> Iterator[tuple[float, dict[str, float], str | None]]:
        if self.slicer is not None:
            yield from self.slicer.finish()

    def step(self, t: float, evidence: dict[str, float]) -> dict[str, Any]:
        self.seen = True
        evidence = self.deriver.derive(t, evidence)
        if self.method is None:
            if not self.warm.done(t):
                # the slice that completes the warm-up is the first one filtered
                self.warm.add(evidence, evidence.get("alive", 1.0) != 0.0, t)
                if self.prior_model is None:
                    # any compile gives the states and prior; bins are not used
                    self.prior_model = self.loaded.compile(None).model
                d = decide(self.prior_model, self.prior_model.prior)
                return {"t": t, "posterior": d.posterior, "p_failure": d.p_failure, "detection": d.detection,
                        "diagnosis": d.diagnosis, "warmup": True}
            baseline = self.warm.baseline
            result = self.loaded.compile(baseline)
            summary = ", ".join(
                f"{n}={v:.4g} (n={baseline.count(n)})" for n, v in baseline.summary().items() if n in self.known
            )
            self.notify(f"{self.name}baseline learned at t={t:.10g}: {summary or 'nothing seen'}")
            for name, why in result.dropped.items():
                self.notify(f"{self.name}observation {name!r} left out of the model: {why}")
            self.method = create(self.plugin, result.model, self.settings)
            self.deriver.use_model(result.model)
        names = self.method.model.observation_names
        evidence = {k: v for k, v in self.deriver.gate(evidence).items() if k in names}
        dt = self.slice_seconds if self.slice_seconds is not None else self.method.model.slice_seconds
        est = self.method.step(evidence or None, dt)
        return {"t": t, "posterior": est.posterior, "p_failure": est.p_failure, "detection": est.detection,
                "diagnosis": est.diagnosis}


@dataclass
class ComponentSummary:
    """What replay did with one component's lines."""

    lines: int = 0
    slices: int = 0
    warmup: int = 0
    #: diagnosis -> slices after the warm-up with that diagnosis
    diagnoses: Counter = field(default_factory=Counter)
    #: truth -> [slices after the warm-up with that truth, of which diagnosed as it]
    scored: dict[str, list[int]] = field(default_factory=dict)

    def add(self, result: Mapping[str, Any]) -> None:
        self.slices += 1
        if result.get("warmup"):
            self.warmup += 1
            return
        self.diagnoses[result["diagnosis"]] += 1
        truth = result.get("truth")
        if truth is not None:
            n = self.scored.setdefault(truth, [0, 0])
            n[0] += 1
            n[1] += result["diagnosis"] == truth

    def merge(self, other: "ComponentSummary") -> None:
        self.lines += other.lines
        self.slices += other.slices
        self.warmup += other.warmup
        self.diagnoses.update(other.diagnoses)
        for truth, (n, hit) in other.scored.items():
            mine = self.scored.setdefault(truth, [0, 0])
            mine[0] += n
            mine[1] += hit

    @property
    def diagnosed(self) -> int:
        return self.slices - self.warmup

    def correctness(self) -> tuple[float | None, int]:
        """Share of the diagnosed slices with a truth whose diagnosis is it, and their number."""
        n = sum(v[0] for v in self.scored.values())
        return (sum(v[1] for v in self.scored.values()) / n if n else None), n

    def describe(self, order: Iterable[str] = ()) -> str:
        text = f"{self.lines} lines, {self.slices} slices ({self.warmup} warm-up, {self.diagnosed} diagnosed)"
        if self.diagnosed:
            ranked = sorted(self.diagnoses, key=lambda d: (-self.diagnoses[d], d))
            text += "; diagnosis " + ", ".join(f"{d} {self.diagnoses[d] / self.diagnosed:.1%}" for d in ranked)
        share, n = self.correctness()
        if share is not None:
            states = [s for s in order if s in self.scored] + sorted(s for s in self.scored if s not in set(order))
            per_truth = ", ".join(f"{s} {self.scored[s][1] / self.scored[s][0]:.1%} of {self.scored[s][0]}" for s in states)
            text += f"; correct {share:.1%} of {n} slices with truth ({per_truth})"
        return text


@dataclass
class Summary:
    """Lines, slices, share of slices per diagnosis and correctness, per component and in all.

    Filled in by :func:`replay`; the shares count the slices after each
    component's warm-up (with ``slice_seconds``, shares of time), and
    correctness those of them whose line says its truth.
    """

    components: dict[str, ComponentSummary] = field(default_factory=dict)
    states: tuple[str, ...] = ()

    def component(self, name: str) -> ComponentSummary:
        return self.components.setdefault(name, ComponentSummary())

    def total(self) -> ComponentSummary:
        out = ComponentSummary()
        for c in self.components.values():
            out.merge(c)
        return out

    @property
    def lines(self) -> int:
        return sum(c.lines for c in self.components.values())

    def format(self) -> str:
        rows = [f"{name or 'trace'}: {c.describe(self.states)}" for name, c in self.components.items()]
        if len(self.components) > 1:
            rows.append(f"all: {len(self.components)} components, {self.total().describe(self.states)}")
        return "\n".join(rows) if rows else "no trace lines"


def replay(
    loaded: LoadedModel,
    lines: Iterable[str],
    *,
    source: str = "<trace>",
    slice_seconds: float | None = None,
    warmup: float = 30.0,
    plugin: str = "qbfd",
    settings: Mapping[str, Any] | None = None,
    notify: Callable[[str], None] = lambda msg: None,
    summary: Summary | None = None,
) -> Iterator[dict[str, Any]]:
    """Yield one result per line (or per slice), as ``qbfd replay`` prints them.

    Each line (slice) is one step of the plug-in over one model time slice
    (``slice_seconds`` when grouping), whatever the spacing of ``t``. The
    results of a component named in the trace carry its ``robot`` and
    ``component``; those of a line (slice) with a truth carry ``truth``.
    ``summary``, if given, is filled in as the results are yielded.
    """
    plugin_class(plugin)  # an unknown plug-in fails before any line is read
    if loaded.compiled is not None:
        known = loaded.compiled.observation_names
    else:
        assert loaded.spec is not None
        known = tuple(loaded.spec.observations)
    if loaded.needs_baseline:
        notify(
            f"model {loaded.source} has bins relative to a baseline ({', '.join(loaded.needs_baseline)}): "
            f"learning it from the first {warmup:g} s of the trace"
        )
    if summary is not None:
        summary.states = tuple(loaded.compiled.states if loaded.compiled is not None else loaded.spec.states)
    streams: dict[StreamKey, _Stream] = {}

    def result(key: StreamKey, stream: _Stream, t: float, evidence: dict[str, float], truth: str | None):
        out = stream.step(t, evidence)
        if key[0] is not None:
            out["robot"] = key[0]
        if key[1] is not None:
            out["component"] = key[1]
        if truth is not None:
            out["truth"] = truth
        if summary is not None:
            summary.component(_label(key)).add(out)
        return out

    for line in parse_trace(lines, known, source):
        stream = streams.get(line.key)
        if stream is None:
            name = _label(line.key)
            stream = streams[line.key] = _Stream(loaded, known, plugin, settings, warmup, slice_seconds, notify,
                                                 f"{name}: " if name else "")
        if summary is not None:
            summary.component(_label(line.key)).lines += 1
        for t, evidence, truth in stream.steps(line):
            yield result(line.key, stream, t, evidence, truth)
    for key, stream in streams.items():
        for t, evidence, truth in stream.finish():
            yield result(key, stream, t, evidence, truth)
        if stream.method is None and stream.seen:
            notify(f"{stream.name}the trace ended within the {warmup:g} s warm-up: no baseline, nothing diagnosed")


def _label(key: StreamKey) -> str:
    """``robot/component``, ``component`` or "" (a trace of one unnamed component)."""
    return "/".join(n for n in key if n is not None)
