"""The paper's evaluation (section IV): every method over the disturbance grid.

For each run (a synthetic trace of :mod:`qbfd.sim.traces`) the built-in paper
model learns its baseline from the run's undisturbed warm-up, exactly as the
live diagnoser would, and is then fixed: the disturbance is measurement
trouble the model was not built for. For every cell (mu, v) of the grid the
run's reported values are disturbed (:mod:`qbfd.sim.disturbance`) and every method
sees the same disturbed values, slice by slice, through the plug-in interface
the live service uses.

Correctness is the share of scored slices whose MAP estimate equals the
truth: for diagnosis the exact root cause (ok included), for detection ok
versus failure (the plug-in's own detection, eq. 10).
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from qbfd.common.compiled import CompiledModel
from qbfd.common.model import Baseline, compile_model, load_builtin
from qbfd.diagnoser.plugins import create
from qbfd.sim.disturbance import MEAN_FACTORS, VARIANCE_FACTORS, disturb
from qbfd.sim.traces import FIXTURE, OK, Trace, TraceSettings, generate_run, load_levels

METHODS = ("qbfd", "qbfd_soft", "fault_signature", "mmae")
PAPER = {
    "disturbance_free": {
        "diagnosis": {"qbfd": 0.9605, "mmae": 0.9585, "fault_signature": 0.9639},
        "detection": {"qbfd": 0.9604, "mmae": 0.9705, "fault_signature": 0.9639},
    },
    "qbfd_by_state_duration": {"900": 0.99, "3600": 0.998},
}


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate; the defaults are the paper's protocol."""

    methods: tuple[str, ...] = METHODS
    mean_factors: tuple[float, ...] = MEAN_FACTORS
    variance_factors: tuple[float, ...] = VARIANCE_FACTORS
    runs: int = 5
    state_seconds: float = 180.0
    durations: tuple[float, ...] = (180.0, 900.0, 3600.0)
    duration_runs: int = 5
    seed: int = 2014
    fixture: str = str(FIXTURE)
    workers: int = 2

    @classmethod
    def quick(cls) -> "EvalConfig":
        """A coarse sub-grid that finishes in well under a minute."""
        return cls(
            mean_factors=(-1.0, -0.5, 0.0, 0.5, 1.0),
            variance_factors=(0.0, 0.5, 1.0, 2.0),
            runs=2,
            durations=(180.0, 900.0),
            duration_runs=1,
        )


@dataclass
class Run:
    """A clean run and the model compiled from its warm-up."""

    trace: Trace
    model: CompiledModel


@dataclass(frozen=True)
class Score:
    diagnosis: float
    detection: float
    slices: int


def score(truth: Sequence[str], diagnosis: Sequence[str], detection: Sequence[str], ok: str = OK) -> Score:
    """Share of slices whose diagnosis equals the truth, and whose detection matches ok/failure."""
    truth = np.asarray(truth)
    if truth.size == 0:
        raise ValueError("nothing to score: no slices")
    diag = float(np.mean(np.asarray(diagnosis) == truth))
    det = float(np.mean((np.asarray(detection) == "failure") == (truth != ok)))
    return Score(diag, det, int(truth.size))


def prepare_run(levels_by_config: list[dict], settings: TraceSettings, seed: int, index: int) -> Run:
    """Generate run ``index`` and compile the paper model from its clean warm-up."""
    levels = levels_by_config[index % len(levels_by_config)]
    trace = generate_run(levels, settings, seed=seed * 1000 + index)
    baseline = Baseline()
    for i in range(trace.warmup):
        baseline.add(trace.evidence(i))
    result = compile_model(load_builtin("paper"), baseline)
    return Run(trace, result.model)


def run_method(method: str, run: Run, values: np.ndarray) -> tuple[list[str], list[str]]:
    """Step one plug-in over the scored slices of a run; its diagnosis and detection per slice."""
    plugin = create(method, run.model)
    dt = run.model.slice_seconds
    diagnoses, detections = [], []
    trace = run.trace
    for i in range(trace.warmup, len(trace.truth)):
        est = plugin.step(trace.evidence(i, values) or None, dt)
        diagnoses.append(est.diagnosis)
        detections.append(est.detection)
    return diagnoses, detections


def evaluate_run(methods: Sequence[str], run: Run, values: np.ndarray) -> dict[str, Score]:
    truth = run.trace.truth[run.trace.warmup :]
    out = {}
    for m in methods:
        diag, det = run_method(m, run, values)
        out[m] = score(truth, diag, det)
    return out


# --------------------------------------------------------------- workers
_RUNS: list[Run] = []
_CONFIG: EvalConfig | None = None


def _init_worker(config: EvalConfig) -> None:
    global _RUNS, _CONFIG
    _CONFIG = config
    _RUNS = _prepare_runs(config, config.state_seconds, config.runs)


def _prepare_runs(config: EvalConfig, state_seconds: float, runs: int) -> list[Run]:
    levels = _levels(config)
    settings = TraceSettings(state_seconds=state_seconds)
    return [prepare_run(levels, settings, config.seed, r) for r in range(runs)]


def _levels(config: EvalConfig) -> list[dict]:
    data = json.loads(Path(config.fixture).read_text())
    return [load_levels(Path(config.fixture), name) for name in data["configurations"]]


def _cell(args: tuple[int, int]) -> tuple[int, int, dict[str, dict[str, float]]]:
    i, j = args
    assert _CONFIG is not None
    mu, v = _CONFIG.mean_factors[i], _CONFIG.variance_factors[j]
    totals: dict[str, list[Score]] = {m: [] for m in _CONFIG.methods}
    for r, run in enumerate(_RUNS):
        rng = np.random.default_rng([_CONFIG.seed, i, j, r])
        values = disturb(run.trace.values, run.model, run.trace.names, mu, v, rng)
        for m, s in evaluate_run(_CONFIG.methods, run, values).items():
            totals[m].append(s)
    return i, j, {m: _mean(scores) for m, scores in totals.items()}


def _duration(args: tuple[float, int]) -> tuple[float, dict[str, dict[str, float]]]:
    seconds, runs = args
    assert _CONFIG is not None
    totals: dict[str, list[Score]] = {m: [] for m in _CONFIG.methods}
    for run in _prepare_runs(_CONFIG, seconds, runs):
        for m, s in evaluate_run(_CONFIG.methods, run, run.trace.values).items():
            totals[m].append(s)
    return seconds, {m: _mean(scores) for m, scores in totals.items()}


def _mean(scores: list[Score]) -> dict[str, float]:
    # weighted by slices, so a run counts as much as its length
    n = sum(s.slices for s in scores)
    return {
        "diagnosis": sum(s.diagnosis * s.slices for s in scores) / n,
        "detection": sum(s.detection * s.slices for s in scores) / n,
    }


# ------------------------------------------------------------------ main
@dataclass
class EvalResult:
    config: EvalConfig
    grid: dict[str, dict[str, list[list[float]]]] = field(default_factory=dict)
    durations: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    seconds: float = 0.0

    def summary(self) -> dict[str, dict[str, float]]:
        cfg = self.config
        out: dict[str, dict[str, float]] = {}
        i0 = _index_of(cfg.mean_factors, 0.0)
        j0 = _index_of(cfg.variance_factors, 0.0)
        for m in cfg.methods:
            diag = np.array(self.grid[m]["diagnosis"])
            det = np.array(self.grid[m]["detection"])
            entry = {
                "share_cells_diagnosis_ge_90": float(np.mean(diag >= 0.9)),
                "share_cells_detection_ge_90": float(np.mean(det >= 0.9)),
                "mean_diagnosis": float(diag.mean()),
            }
            if i0 is not None and j0 is not None:
                entry["disturbance_free_diagnosis"] = float(diag[i0, j0])
                entry["disturbance_free_detection"] = float(det[i0, j0])
            out[m] = entry
        return out

    def to_dict(self) -> dict:
        return {
            "config": asdict(self.config),
            "paper": PAPER,
            "summary": self.summary(),
            "grid": self.grid,
            "durations": self.durations,
            "seconds": self.seconds,
        }


def _index_of(values: Sequence[float], target: float) -> int | None:
    for i, v in enumerate(values):
        if abs(v - target) < 1e-9:
            return i
    return None


def evaluate(config: EvalConfig, progress: Callable[[str], None] = lambda s: None) -> EvalResult:
    """Run the whole grid and the state-duration series."""
    start = time.monotonic()
    result = EvalResult(config)
    n_mu, n_v = len(config.mean_factors), len(config.variance_factors)
    for m in config.methods:
        result.grid[m] = {"diagnosis": [[0.0] * n_v for _ in range(n_mu)], "detection": [[0.0] * n_v for _ in range(n_mu)]}
    cells = [(i, j) for i in range(n_mu) for j in range(n_v)]
    jobs = len(cells) + len(config.durations)
    done = 0
    workers = max(1, min(config.workers, os.cpu_count() or 1))
    with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(config,)) as pool:
        # the long duration runs go first so they overlap with the grid
        durations = [pool.submit(_duration, (s, config.duration_runs)) for s in sorted(config.durations, reverse=True)]
        for i, j, scores in pool.map(_cell, cells, chunksize=max(1, len(cells) // (8 * workers))):
            for m, s in scores.items():
                result.grid[m]["diagnosis"][i][j] = s["diagnosis"]
                result.grid[m]["detection"][i][j] = s["detection"]
            done += 1
            _report(progress, done, jobs, start)
        for fut in durations:
            seconds, scores = fut.result()
            result.durations[str(int(seconds))] = scores
            done += 1
            _report(progress, done, jobs, start)
    result.seconds = time.monotonic() - start
    return result


def _report(progress: Callable[[str], None], done: int, jobs: int, start: float) -> None:
    elapsed = time.monotonic() - start
    eta = elapsed / done * (jobs - done)
    progress(f"eval: {done}/{jobs} jobs, {elapsed:.0f} s elapsed, about {eta:.0f} s to go")


def write_results(result: EvalResult, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(json.dumps(result.to_dict(), indent=1))
    return path


def main_eval(
    out: Path,
    quick: bool,
    methods: Sequence[str] | None = None,
    workers: int | None = None,
    fixture: str | None = None,
    figures: bool = True,
) -> int:
    config = EvalConfig.quick() if quick else EvalConfig()
    overrides = {}
    if methods:
        overrides["methods"] = tuple(methods)
    if workers:
        overrides["workers"] = workers
    if fixture:
        overrides["fixture"] = fixture
    if overrides:
        config = EvalConfig(**{**asdict(config), **overrides})
    result = evaluate(config, progress=lambda s: print(s, file=sys.stderr, flush=True))
    path = write_results(result, out)
    print(f"wrote {path} ({result.seconds:.0f} s)")
    if figures:
        from qbfd.sim.figures import write_figures

        for fig in write_figures(result.to_dict(), out):
            print(f"wrote {fig}")
    for m, s in result.summary().items():
        line = ", ".join(f"{k} {v:.4f}" for k, v in s.items())
        print(f"{m}: {line}")
    for seconds, scores in sorted(result.durations.items(), key=lambda kv: float(kv[0])):
        line = ", ".join(f"{m} {s['diagnosis']:.4f}" for m, s in scores.items())
        print(f"state duration {float(seconds) / 60:g} min, diagnosis: {line}")
    return 0
