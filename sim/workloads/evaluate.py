"""Offline, deterministic evaluation of recorded workload traces through the diagnoser's engine.

Each trace is fed in time order to :class:`qbfd.diagnoser.engine.DiagnosisEngine`
(the live diagnoser's own logic: warm-up, staleness, defaults) with a fake
monotonic clock, the observation's source time; ``tick()`` runs at every
slice between observations. Once per method, with the configuration the
live service builds without a file (``load_config(None, ...)``).

Scored per slice (the latest estimate at every ``slice`` seconds), after the
component's warm-up (its estimate has a posterior), except in the
:data:`SETTLE` seconds after a failure ends: the program is back, but the
agent samples it at its own pace (an interval of up to 5 s) and the filter
needs a reading or two to see it well again (a leak's growth, a quarter
of its 45 s window), so an alarm lasting into that window is the tail of a
true one. How long that tail is, is reported
(``recovery``: from a failure's end to the first OK estimate):

* false ERROR episodes: maximal runs of ERROR slices while the truth is healthy;
  per hour of scored healthy time;
* healthy time not OK: share of healthy slices whose level is not OK;
* time to the right diagnosis of each failure: from the failure's start to
  the first estimate (any, not only slices) whose diagnosis is the failure
  type, searched until the next failure starts; ``within`` says whether it
  came before the failure ended;
* correctness: share of slices whose diagnosis equals the truth (ok for
  healthy phases).
"""

from __future__ import annotations

import json
import logging
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from qbfd.common.schema import Estimate, Observation
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import DiagnosisEngine
from qbfd.sim.workloads.base import HEALTHY

METHODS = ("qbfd", "qbfd_soft", "fault_signature", "mmae")
#: Seconds after a failure's end not scored (see the module docstring).
SETTLE = 15.0


@dataclass(frozen=True)
class Phase:
    phase: str
    truth: str
    start: float
    end: float


def load_trace(path: Path) -> tuple[list[dict[str, Any]], list[Phase]]:
    """The observation lines of a trace (time order) and its phases (from ``<name>.phases.json``)."""
    lines = [json.loads(text) for text in path.read_text().splitlines() if text.strip()]
    lines.sort(key=lambda d: d["t"])
    phases_file = path.with_name(path.name.removesuffix(".jsonl") + ".phases.json")
    if phases_file.exists():
        info = json.loads(phases_file.read_text())
        phases = [Phase(p["phase"], p["truth"], p["start"], p["end"]) for p in info["phases"]]
    else:  # a trace without its phases file: phases from the labels of consecutive lines
        phases = []
        for d in lines:
            if not phases or phases[-1].phase != d["phase"]:
                phases.append(Phase(d["phase"], d["truth"], d["t"], d["t"]))
            else:
                phases[-1] = Phase(d["phase"], d["truth"], phases[-1].start, d["t"])
    return lines, phases


def _observation(robot: str, d: dict[str, Any]) -> Observation:
    metrics = {k: float(v) for k, v in d["obs"].items() if k != "alive" and v is not None}
    return Observation(robot=robot, component=d["component"], seq=d["seq"], t=d["t"], interval=d["interval"],
                       alive=bool(d["obs"].get("alive", 1)), metrics=metrics)


def run_engine(
    lines: Sequence[dict[str, Any]], method: str, *, robot: str = "workloads", slice_seconds: float = 1.0
) -> tuple[list[tuple[float, Estimate]], list[tuple[float, Estimate]]]:
    """Every estimate the engine gives over the trace, and the latest one at each slice.

    The clock is the observations' source time, so the result depends on the
    trace alone.
    """
    config = load_config(None, overrides={"slice": slice_seconds}, default_model="generic", default_plugin=method)
    engine = DiagnosisEngine(config)
    # the engine says at warning level which observations the model leaves out, once per
    # component and method: the same lines four times per trace; errors still show
    logging.getLogger("qbfd.diagnoser").setLevel(logging.ERROR)
    every: list[tuple[float, Estimate]] = []
    slices: list[tuple[float, Estimate]] = []
    if not lines:
        return every, slices
    latest: Estimate | None = None
    t0 = lines[0]["t"]
    end = lines[-1]["t"]
    i = 0
    for k in range(int(math.ceil((end - t0) / slice_seconds)) + 1):
        g = t0 + k * slice_seconds
        while i < len(lines) and lines[i]["t"] <= g:
            d = lines[i]
            est = engine.observe(_observation(robot, d), d["t"])
            if est is not None:
                every.append((d["t"], est))
                latest = est
            i += 1
        for est in engine.tick(g):
            every.append((g, est))
            latest = est
        if latest is not None:
            slices.append((g, latest))
    return every, slices


def _phase_at(phases: Sequence[Phase], t: float) -> Phase | None:
    for p in phases:
        if p.start <= t < p.end:
            return p
    return None


def score(
    every: Sequence[tuple[float, Estimate]], slices: Sequence[tuple[float, Estimate]], phases: Sequence[Phase],
    slice_seconds: float = 1.0,
) -> dict[str, Any]:
    """The figures of one program and method (see the module docstring)."""
    healthy = not_ok = correct = scored = episodes = 0
    in_episode = False
    per_phase: dict[str, dict[str, float]] = {}
    failure_ends = [p.end for p in phases if p.truth != HEALTHY]
    for t, est in slices:
        phase = _phase_at(phases, t)
        if phase is None or not est.posterior:
            in_episode = False
            continue  # outside the phases, or still warming up
        if any(0.0 <= t - end < SETTLE for end in failure_ends):
            continue  # settling after a failure: an alarm still on is the end of a true one
        scored += 1
        hit = est.diagnosis == phase.truth
        correct += hit
        row = per_phase.setdefault(phase.phase, {"slices": 0, "correct": 0, "not_ok": 0, "error": 0})
        row["slices"] += 1
        row["correct"] += hit
        row["not_ok"] += est.level != "OK"
        row["error"] += est.level == "ERROR"
        if phase.truth == HEALTHY:
            healthy += 1
            not_ok += est.level != "OK"
            if est.level == "ERROR":
                if not in_episode:
                    episodes += 1
                in_episode = True
            else:
                in_episode = False
        else:
            in_episode = False
    failures = []
    failure_phases = [p for p in phases if p.truth != HEALTHY]
    for n, p in enumerate(failure_phases):
        search_end = failure_phases[n + 1].start if n + 1 < len(failure_phases) else math.inf
        first = next((t for t, est in every if p.start <= t < search_end and est.posterior
                      and est.diagnosis == p.truth), None)
        back = next((t for t, est in every if p.end <= t < search_end and est.posterior and est.level == "OK"), None)
        failures.append({
            "failure": p.truth,
            "phase": p.phase,
            "start": p.start,
            "seconds": p.end - p.start,
            "time_to_diagnosis": None if first is None else first - p.start,
            "within": first is not None and first < p.end,
            "recovery": None if back is None else back - p.end,
        })
    hours = healthy * slice_seconds / 3600.0
    times = [f["time_to_diagnosis"] for f in failures if f["within"]]
    for row in per_phase.values():
        n = row["slices"]
        row["correctness"] = row["correct"] / n
        row["not_ok_share"] = row["not_ok"] / n
    return {
        "healthy_seconds": healthy * slice_seconds,
        "false_error_episodes": episodes,
        "false_error_episodes_per_hour": episodes / hours if hours else None,
        "healthy_not_ok": not_ok / healthy if healthy else None,
        "correctness": correct / scored if scored else None,
        "scored_seconds": scored * slice_seconds,
        "failures": failures,
        "failures_diagnosed": sum(f["within"] for f in failures),
        "median_time_to_diagnosis": statistics.median(times) if times else None,
        "median_recovery": statistics.median(r) if (r := [f["recovery"] for f in failures if f["recovery"] is not None]) else None,
        "per_phase": per_phase,
    }


def evaluate_traces(traces: dict[str, Path], methods: Iterable[str] = METHODS) -> dict[str, Any]:
    """results[program][method] for every trace and method."""
    results: dict[str, Any] = {}
    for name, path in traces.items():
        lines, phases = load_trace(path)
        results[name] = {}
        for method in methods:
            every, slices = run_engine(lines, method)
            results[name][method] = score(every, slices, phases)
    return results
