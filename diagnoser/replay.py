"""Offline replay: run a filter over a recorded trace, line by line.

A trace is JSON lines ``{"t": <seconds>, "obs": {name: value, ...}}``; other
keys (``"truth"``, ...) are ignored. By default every line is one time
slice: one predict step and one update step. With ``slice_seconds`` lines are
grouped into slices of that length instead: the latest value of each
observation in a slice counts and an empty slice is a pure predict step.

A model whose bins are relative to a baseline learns it from the first
``warmup`` seconds of the trace, as the live diagnoser does: those lines (or
slices) are reported with ``"warmup": true`` and the prior belief, and
filtering starts from the prior at the first line after the warm-up.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Mapping

from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import TraceError
from qbfd.common.evidence import EvidenceDeriver, known_observation
from qbfd.common.model import LoadedModel, WarmUp
from qbfd.diagnoser.dbn import decide

#: As the live diagnoser's default (``warmup_min_samples``).
WARMUP_MIN_SAMPLES = 5
from qbfd.diagnoser.plugins import DiagnosisPlugin, create, plugin_class


@dataclass(frozen=True)
class TraceLine:
    """One validated line of a trace."""

    lineno: int
    t: float
    obs: dict[str, float]  # only present, finite values


def _number(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool):  # JSON true/false, e.g. "alive"
        return 1.0 if value else 0.0
    if isinstance(value, (int, float)):
        return float(value)
    raise TypeError(type(value).__name__)


def parse_trace(lines: Iterable[str], known: Iterable[str], source: str = "<trace>") -> Iterator[TraceLine]:
    """Validate trace lines; the first bad one raises :class:`TraceError` naming its number.

    An observation name must be one the model reads or one the built-in
    agent sends (a recorded trace carries every metric the agent measured,
    and derived observations are computed from some of them); anything else
    is a typo or a foreign trace. ``null`` is an explicitly missing value;
    NaN and inf are errors (a sensor reading cannot be either, and JSON has
    no such numbers).
    """
    known = set(known)
    last_t = -math.inf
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
        if t < last_t:
            raise TraceError(source, lineno, f"'t' goes backwards: {t} after {last_t}")
        last_t = float(t)
        obs = record.get("obs", {})
        if not isinstance(obs, dict):
            raise TraceError(source, lineno, f"'obs' must be an object, got {type(obs).__name__}")
        values: dict[str, float] = {}
        for name, raw in obs.items():
            if name not in known and not known_observation(name):
                raise TraceError(
                    source, lineno,
                    f"unknown observation {name!r}: neither read by the model ({', '.join(sorted(known))}) "
                    f"nor sent by the agent",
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
        yield TraceLine(lineno, float(t), values)


def _slices(trace: Iterator[TraceLine], slice_seconds: float) -> Iterator[tuple[float, dict[str, float]]]:
    """Group lines into consecutive slices [t0 + kS, t0 + (k+1)S), empty ones included."""
    start: float | None = None
    k = 0
    current: dict[str, float] = {}
    for line in trace:
        if start is None:
            start = line.t
        index = int((line.t - start) // slice_seconds)
        while k < index:
            yield start + k * slice_seconds, current
            current = {}
            k += 1
        current.update(line.obs)  # the latest value of each observation counts
    if start is not None:
        yield start + k * slice_seconds, current


def _warmup_output(t: float, model: CompiledModel) -> dict[str, Any]:
    d = decide(model, model.prior)
    return {
        "t": t,
        "posterior": d.posterior,
        "p_failure": d.p_failure,
        "detection": d.detection,
        "diagnosis": d.diagnosis,
        "warmup": True,
    }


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
) -> Iterator[dict[str, Any]]:
    """Yield one result per line (or per slice), as ``qbfd replay`` prints them.

    Each line (slice) is one step of the plug-in over one model time slice
    (``slice_seconds`` when grouping), whatever the spacing of ``t``.
    """
    plugin_class(plugin)  # an unknown plug-in fails before any line is read
    if loaded.compiled is not None:
        known = loaded.compiled.observation_names
    else:
        assert loaded.spec is not None
        known = tuple(loaded.spec.observations)
    trace = parse_trace(lines, known, source)
    if slice_seconds is None:
        steps: Iterator[tuple[float, dict[str, float]]] = ((ln.t, ln.obs) for ln in trace)
    else:
        steps = _slices(trace, slice_seconds)

    needs_baseline = bool(loaded.needs_baseline)
    method: DiagnosisPlugin | None = None
    if not needs_baseline:
        method = create(plugin, loaded.compile().model, settings)
    else:
        notify(
            f"model {loaded.source} has bins relative to a baseline ({', '.join(loaded.needs_baseline)}): "
            f"learning it from the first {warmup:g} s of the trace"
        )
    warm = WarmUp(warmup, WARMUP_MIN_SAMPLES)
    baseline = warm.baseline
    # derived observations and demand gating, exactly as the live diagnoser does
    deriver = EvidenceDeriver(known)
    if method is not None:
        deriver.use_model(method.model)
    seen = False
    prior_model: CompiledModel | None = None
    for t, evidence in steps:
        seen = True
        evidence = deriver.derive(t, evidence)
        if method is None:
            if not warm.done(t):
                # the slice that completes the warm-up is the first one filtered
                warm.add(evidence, evidence.get("alive", 1.0) != 0.0, t)
                if prior_model is None:
                    # any compile gives the states and prior; bins are not used
                    prior_model = loaded.compile(None).model
                yield _warmup_output(t, prior_model)
                continue
            result = loaded.compile(baseline)
            summary = ", ".join(f"{n}={v:.4g} (n={baseline.count(n)})" for n, v in baseline.summary().items())
            notify(f"baseline learned at t={t:g}: {summary or 'nothing seen'}")
            for name, why in result.dropped.items():
                notify(f"observation {name!r} left out of the model: {why}")
            method = create(plugin, result.model, settings)
            deriver.use_model(result.model)
        evidence = {k: v for k, v in deriver.gate(evidence).items() if k in method.model.observation_names}
        dt = slice_seconds if slice_seconds is not None else method.model.slice_seconds
        est = method.step(evidence or None, dt)
        yield {
            "t": t,
            "posterior": est.posterior,
            "p_failure": est.p_failure,
            "detection": est.detection,
            "diagnosis": est.diagnosis,
        }
    if method is None and seen:
        notify(f"the trace ended within the {warmup:g} s warm-up: no baseline, nothing diagnosed")
