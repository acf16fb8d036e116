"""Component-updates/s of the batched QBFD filter, next to a bare numpy floor and pgmpy, in the same run.

::

    python -m qbfd.bench.filter [--sizes 1000 10000 100000] [--rounds 9] [--pgmpy-slices 40] [--quick]

The model is the built-in generic one compiled as the diagnoser compiles it
(a warm-up of healthy readings of every observation, then ``compile_model``):
5 root-cause states, 10 observations. Evidence is drawn from the model
itself: each component has a root cause (nine in ten ok), each observation a
bin drawn from that cause's CPT row, or none (one in ten missing). Elapsed
times are 0.8 to 5 slices, one per component, as the live service steps a
component whenever its sample arrives.

Everything runs on one core (BLAS threads set to 1), and every round
measures every method at every size, one after the other, so that they share
the machine's noise. Figures are CPU time (``time.process_time``) per
component-update, medians over rounds:

``step``            ``BatchedQbfdFilter.step(bins, slices=elapsed)`` of all n
                    components: each row predicted by its own elapsed time,
                    then updated with its evidence bins
``step, 1 slice``   the same, one slice for every row (``slices=None``)
``step, rows``      ``step`` of a random half of 2n components (``rows=``)
``numpy floor``     ``belief @ T``, times the likelihood looked up in a table
                    (one row index per component, handed in ready),
                    normalised: one update's arithmetic and nothing else
``pgmpy``           ``DBNInference.forward_inference`` of the same DBN (same
                    states, transition and CPTs) for one component over
                    ``--pgmpy-slices`` slices in one call, per slice (it is
                    thousands of times slower: measured on a few hundred
                    updates); its last posterior must equal the batched
                    filter's on the same evidence to 1e-9

Ratios: step / floor (target at most 2) and pgmpy / step (target at least
1,000), each the median of the per-round ratios. The figures go into the
``filter`` section of ``bench/results.json`` (:mod:`qbfd.bench.results`) and
a table.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # one core: before numpy starts its BLAS threads
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_name] = "1"

import argparse
import contextlib
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from qbfd.bench.results import RESULTS, record, table
from qbfd.common.compiled import CompiledModel
from qbfd.common.model import WarmUp, compile_model, load_builtin
from qbfd.diagnoser.dbn import BatchedQbfdFilter

#: readings of a healthy server, the warm-up's centre (±10 % noise)
HEALTHY = {
    "cpu": 12.0, "msg_rate": 10.0, "console_rate": 2.0, "alive": 1.0, "ctx_voluntary_rate": 50.0,
    "threads_running": 0.25, "blocked": 0.5, "spin": 0.0, "stall": 0.0, "growth": 0.0,
}
TARGETS = {"updates_per_s": 5e6, "step_vs_floor": 2.0, "pgmpy_vs_step": 1000.0}
#: largest difference allowed between pgmpy's posterior and ours
AGREEMENT = 1e-9
P_OK, P_MISSING = 0.9, 0.1


def generic_model(seed: int = 1) -> CompiledModel:
    """The built-in generic model compiled from a warm-up of healthy readings, as the engine does."""
    rng = np.random.default_rng(seed)
    warm = WarmUp(30.0, 5)
    for t in range(30):
        warm.add({k: v * (1 + 0.1 * rng.standard_normal()) if v else v for k, v in HEALTHY.items()}, True, float(t))
    result = compile_model(load_builtin("generic"), warm.baseline)
    if result.dropped:
        raise RuntimeError(f"generic model compiled without {sorted(result.dropped)}")
    return result.model


def draw_bins(
    model: CompiledModel, causes: np.ndarray, rng: np.random.Generator, p_missing: float = P_MISSING
) -> np.ndarray:
    """Evidence bins (m, O) of components whose root causes are ``causes`` (m,): from their CPT rows, -1 missing."""
    out = np.empty((len(causes), len(model.observations)), dtype=np.int64)
    for i, o in enumerate(model.observations):
        cdf = np.cumsum(o.cpt, axis=1)[causes]
        out[:, i] = np.minimum((rng.random(len(causes))[:, None] > cdf).sum(axis=1), o.n_bins - 1)
    out[rng.random(out.shape) < p_missing] = BatchedQbfdFilter.MISSING
    return out


def random_causes(model: CompiledModel, m: int, rng: np.random.Generator) -> np.ndarray:
    return np.where(rng.random(m) < P_OK, 0, rng.integers(1, model.n_states, m))


class NumpyFloor:
    """The bare arithmetic of one update, for n components at once: the least a numpy filter can do.

    The likelihood table has one row per distinct evidence row of ``bins``
    (the product of its CPT columns), so each component's likelihood is one
    lookup of a row index computed once, outside the timing.
    """

    def __init__(self, model: CompiledModel, bins: np.ndarray):
        self.belief = np.tile(model.prior, (len(bins), 1))
        self.transition = model.transition
        distinct, index = np.unique(bins, axis=0, return_inverse=True)
        self.index = index.reshape(-1)
        self.likelihood = np.ones((len(distinct), model.n_states))
        for i, o in enumerate(model.observations):
            present = distinct[:, i] >= 0
            self.likelihood[present] *= o.cpt.T[distinct[present, i]]
        self.ones = np.ones(model.n_states)

    def step(self) -> None:
        posterior = self.belief @ self.transition
        posterior *= self.likelihood.take(self.index, axis=0)
        np.divide(posterior, (posterior @ self.ones)[:, None], out=self.belief)


# ------------------------------------------------------------------ pgmpy
def pgmpy_classes() -> tuple[Any, Any, Any]:
    """pgmpy's DynamicBayesianNetwork, DBNInference, TabularCPD (the ``bench`` extra installs it)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from pgmpy.factors.discrete import TabularCPD
            from pgmpy.inference import DBNInference
            from pgmpy.models import DynamicBayesianNetwork
    except ImportError as exc:
        raise SystemExit(f"pgmpy is not installed ({exc}): pip install -e '.[bench]'") from None
    return DynamicBayesianNetwork, DBNInference, TabularCPD


def pgmpy_dbn(model: CompiledModel) -> Any:
    """The same DBN in pgmpy: FT -> every observation within a slice, FT_t-1 -> FT_t across slices.

    Our first step predicts from the prior before using evidence, so pgmpy's
    slice 0 carries the already predicted belief Tᵀ·prior as its CPD.
    """
    DynamicBayesianNetwork, _, TabularCPD = pgmpy_classes()
    n = model.n_states
    dbn = DynamicBayesianNetwork()
    edges = [(("FT", 0), ("FT", 1))]
    for o in model.observations:
        edges += [(("FT", 0), (o.name, 0)), (("FT", 1), (o.name, 1))]
    dbn.add_edges_from(edges)
    cpds = [
        TabularCPD(("FT", 0), n, (model.prior @ model.transition).reshape(n, 1)),
        TabularCPD(("FT", 1), n, model.transition.T, evidence=[("FT", 0)], evidence_card=[n]),
    ]
    for o in model.observations:
        for t in (0, 1):
            cpds.append(TabularCPD((o.name, t), o.n_bins, o.cpt.T, evidence=[("FT", t)], evidence_card=[n]))
    dbn.add_cpds(*cpds)
    dbn.initialize_initial_state()
    return dbn


def pgmpy_posterior(inference: Any, model: CompiledModel, trace: np.ndarray) -> np.ndarray:
    """P(FT at the last slice | the bins of ``trace`` (slices, O), -1 missing), in one forward_inference call.

    One queried slice per call: pgmpy 1.1.2 returns wrong posteriors from
    t = 2 on when asked for several slices at once.
    """
    last = len(trace) - 1
    evidence = {(o.name, t): int(row[i])
                for t, row in enumerate(trace) for i, o in enumerate(model.observations) if row[i] >= 0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = inference.forward_inference([("FT", last)], evidence=evidence or None)
    return np.asarray(result[("FT", last)].values, dtype=float)


def batched_posterior(model: CompiledModel, trace: np.ndarray, elapsed: bool) -> np.ndarray:
    """The batched filter's belief after ``trace``, one slice a step (as ``slices=None`` or per-row ones)."""
    batch = BatchedQbfdFilter(model, 1)
    for row in trace:
        batch.step(row[None, :], slices=np.ones(1) if elapsed else None)
    return batch.belief[0].copy()


def failure_trace(model: CompiledModel, slices: int, cause: int, rng: np.random.Generator) -> np.ndarray:
    """Bins of one component, ok for the first half of ``slices`` and ``cause`` after."""
    causes = np.where(np.arange(slices) < slices // 2, 0, cause)
    return draw_bins(model, causes, rng)


# ---------------------------------------------------------------- measuring
def cpu_per_call(fn: Callable[[], object], reps: int) -> float:
    start = time.process_time()
    for _ in range(reps):
        fn()
    return (time.process_time() - start) / reps


def blas_limited() -> contextlib.AbstractContextManager:
    """BLAS limited to one thread also when numpy was imported before (threadpoolctl, when installed)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1)


def blas_threads() -> int | None:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    return max((lib.get("num_threads", 1) for lib in threadpool_info()), default=None)


class Case:
    """One batch size: its evidence, filters and floor, and the CPU time per update of every round."""

    METHODS = ("step", "step_one_slice", "step_rows", "floor")

    def __init__(self, model: CompiledModel, n: int, updates: int, rng: np.random.Generator):
        self.n = n
        self.bins = draw_bins(model, random_causes(model, n, rng), rng)
        self.elapsed = rng.uniform(0.8, 5.0, n)
        self.batch = BatchedQbfdFilter(model, n)
        self.floor = NumpyFloor(model, self.bins)
        self.wide = BatchedQbfdFilter(model, 2 * n)
        self.rows = np.sort(rng.choice(2 * n, n, replace=False))
        self.reps = max(1, updates // n)
        self.times: dict[str, list[float]] = {k: [] for k in self.METHODS}

    def floor_agrees(self) -> bool:
        """One slice from the same belief: the floor's posterior is the batched filter's (to round-off)."""
        self.batch.step(self.bins)
        self.floor.step()
        return bool(np.abs(self.batch.belief - self.floor.belief).max() <= 1e-12)

    def measure(self) -> None:
        batch, wide, bins, elapsed = self.batch, self.wide, self.bins, self.elapsed
        calls = {
            "step": lambda: batch.step(bins, slices=elapsed),
            "step_one_slice": lambda: batch.step(bins),
            "step_rows": lambda: wide.step(bins, self.rows, elapsed),
            "floor": self.floor.step,
        }
        for name, call in calls.items():
            self.times[name].append(cpu_per_call(call, self.reps) / self.n)

    def ratio(self, over: str, under: str, times: dict[str, list[float]] | None = None) -> float:
        """Median over rounds of this round's time of ``over`` / ``under`` (``times`` adds other methods)."""
        times = {**self.times, **(times or {})}
        return statistics.median(a / b for a, b in zip(times[over], times[under]))

    def figures(self, pgmpy_times: list[float]) -> dict[str, Any]:
        rate = {k: 1 / statistics.median(v) for k, v in self.times.items()}
        vs_pgmpy = self.ratio("pgmpy", "step", {"pgmpy": pgmpy_times})
        vs_floor = self.ratio("step", "floor")
        return {
            "step_updates_per_s": rate["step"],
            "step_one_slice_updates_per_s": rate["step_one_slice"],
            "step_rows_updates_per_s": rate["step_rows"],
            "floor_updates_per_s": rate["floor"],
            "step_vs_floor": vs_floor,
            "step_one_slice_vs_floor": self.ratio("step_one_slice", "floor"),
            "pgmpy_vs_step": vs_pgmpy,
            "targets_met": bool(rate["step"] >= TARGETS["updates_per_s"] and vs_floor <= TARGETS["step_vs_floor"]
                                and vs_pgmpy >= TARGETS["pgmpy_vs_step"]),
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.filter", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000], help="components per batch")
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--updates", type=int, default=2_000_000, help="component-updates per timing (at least one step)")
    parser.add_argument("--pgmpy-slices", type=int, default=40, help="slices of each round's pgmpy call")
    parser.add_argument("--quick", action="store_true", help="a smoke test: 1,000 components, 2 rounds, a short pgmpy call")
    parser.add_argument("--results", type=Path, default=RESULTS, help="results file (merged; default bench/results.json)")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.rounds, args.updates, args.pgmpy_slices = [1000], 2, 20_000, 3
    command = " ".join(["python -m qbfd.bench.filter", *(sys.argv[1:] if argv is None else argv)])
    _, DBNInference, _ = pgmpy_classes()  # its imports start thread pools: before the limit below
    with blas_limited():
        return run(args, DBNInference, command)


def run(args: argparse.Namespace, DBNInference: Any, command: str) -> int:
    rng = np.random.default_rng(7)
    model = generic_model()
    inference = DBNInference(pgmpy_dbn(model))
    cases = [Case(model, n, args.updates, rng) for n in args.sizes]
    for case in cases:
        if not case.floor_agrees():
            print(f"numpy floor and batched filter disagree at {case.n} components", file=sys.stderr)
            return 1

    pgmpy_times: list[float] = []
    worst = 0.0
    for r in range(args.rounds):
        for case in cases:
            case.measure()
        trace = failure_trace(model, args.pgmpy_slices, 1 + r % (model.n_states - 1), rng)
        start = time.process_time()
        theirs = pgmpy_posterior(inference, model, trace)
        pgmpy_times.append((time.process_time() - start) / len(trace))
        for elapsed in (False, True):
            worst = max(worst, float(np.abs(batched_posterior(model, trace, elapsed) - theirs).max()))
    if worst > AGREEMENT:
        print(f"pgmpy's posterior differs from the batched filter's by {worst:.3g} (allowed {AGREEMENT})",
              file=sys.stderr)
        return 1

    sizes = {str(case.n): case.figures(pgmpy_times) for case in cases}
    pgmpy_rate = 1 / statistics.median(pgmpy_times)
    data = {
        "command": command,
        "model": {"name": model.name, "states": model.n_states, "observations": len(model.observations)},
        "rounds": args.rounds,
        "blas_threads": blas_threads(),
        "unit": "component-updates per second of CPU time, one core; ratios are medians of per-round ratios",
        "sizes": sizes,
        "pgmpy": {"updates_per_s": pgmpy_rate, "updates_measured": args.rounds * args.pgmpy_slices,
                  "max_abs_difference": worst},
        "targets": TARGETS,
    }
    path = record("filter", data, args.results)

    rows: list[list[Any]] = [["components", "step/s", "1 slice/s", "rows/s", "floor/s", "step/floor", "1 slice/floor",
                              "pgmpy/step", "targets"]]
    for n, f in sizes.items():
        rows.append([int(n), f["step_updates_per_s"], f["step_one_slice_updates_per_s"], f["step_rows_updates_per_s"],
                     f["floor_updates_per_s"], f["step_vs_floor"], f["step_one_slice_vs_floor"], f["pgmpy_vs_step"],
                     "met" if f["targets_met"] else "not met"])
    print(f"batched QBFD filter, generic model ({model.n_states} states, {len(model.observations)} observations), "
          f"{args.rounds} rounds, one core (median component-updates/s of CPU time)")
    print(table(rows))
    print(f"pgmpy DBNInference: {pgmpy_rate:,.0f} updates/s over {args.rounds * args.pgmpy_slices} updates, "
          f"posterior within {worst:.1e} of the batched filter's")
    print(f"targets: step >= {TARGETS['updates_per_s']:,.0f}/s, step/floor <= {TARGETS['step_vs_floor']:g}, "
          f"pgmpy/step >= {TARGETS['pgmpy_vs_step']:,.0f}; written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
