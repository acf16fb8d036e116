"""What recombination costs at 3,000, 10,000 and 100,000 components, next to the previous implementation.

::

    python -m qbfd.bench.recombination [--sizes 3000 10000 100000] [--rounds 3] [--old-max 10000]

The previous implementation built the whole distribution of the number of
failed children for every gate (``poisson_binomial``, O(n²)) and summed its
tail; it is run side by side, in the same process and rounds, by handing
``evaluate`` that tail instead of :func:`p_at_least`. Above ``--old-max``
components it would take minutes (0.7 s at 3,000 grows with the square), so
there it is not run and its time is extrapolated from the largest size it ran
at, marked ``~``. CPU seconds per evaluation, median over rounds:

``any``         the default robot structure: a series gate over every component
``k_of_n k=2``  a voting gate that survives one failure
``all``         a redundant gate
``states``      the engine's robot states of a fleet of robots of 10 components
                each: one pass over the components for all robots, against one
                scan of every component per robot (before)
"""

from __future__ import annotations

import argparse
import logging
import math
import random
import statistics
import time
from contextlib import contextmanager
from typing import Callable, Iterator, Sequence
from unittest import mock

from qbfd.common.schema import Observation
from qbfd.diagnoser import recombination
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import DiagnosisEngine
from qbfd.diagnoser.recombination import ChildState, Gate, evaluate, poisson_binomial

NORMAL = {"cpu": 12.0, "memory": 3.0e7, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}


def old_tail(k: int, probabilities: Sequence[float]) -> float:
    """The previous p_at_least: the tail of the whole distribution."""
    if k <= 0:
        return 1.0
    return min(1.0, max(0.0, sum(poisson_binomial(probabilities)[k:])))


@contextmanager
def previous() -> Iterator[None]:
    with mock.patch.object(recombination, "p_at_least", old_tail):
        yield


def _cpu(fn: Callable[[], object]) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def children(n: int, rng: random.Random) -> dict[str, ChildState]:
    """Components as a fleet shows them: most healthy, a few uncertain, one in a hundred failed."""
    out = {}
    for i in range(n):
        roll = rng.random()
        p = 0.99 if roll < 0.01 else rng.uniform(0.05, 0.4) if roll < 0.05 else rng.uniform(0.0, 0.02)
        out[f"c{i}"] = ChildState(p, "ERROR" if p >= 0.5 else "OK")
    return out


def engine_with(n: int) -> tuple[DiagnosisEngine, list[str]]:
    logging.getLogger("qbfd.diagnoser").setLevel(logging.ERROR)  # each new component's model notes
    engine = DiagnosisEngine(load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1}))
    for i in range(n):
        engine.observe(Observation(robot=f"r{i // 10}", component=f"c{i % 10}", seq=0, t=1000.0, interval=1.0,
                                   alive=True, metrics=NORMAL), 1000.0)
    return engine, engine.robots()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.recombination", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[3000, 10_000, 100_000])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--old-max", type=int, default=10_000, help="largest size the previous implementation runs at")
    parser.add_argument("--states-max", type=int, default=10_000, help="largest size of the engine's robot states")
    args = parser.parse_args(argv)
    rng = random.Random(1)
    print(f"recombination, CPU s per evaluation (median of {args.rounds}); before = the whole distribution per gate")
    print(f"  {'gate':<12} {'components':>10} {'now':>10} {'before':>11} {'ratio':>9}")
    # the cost of the previous one per n^2, from the largest size it ran at, for the extrapolation
    per_n2: dict[str, float] = {}
    for n in args.sizes:
        kids = children(n, rng)
        names = list(kids)
        gates = {
            "any": Gate.model_construct(gate="any", k=None, children=names, name=""),
            "k_of_n k=2": Gate.model_construct(gate="k_of_n", k=2, children=names, name=""),
            "all": Gate.model_construct(gate="all", k=None, children=names, name=""),
        }
        for label, gate in gates.items():
            now, before = [], []
            for _ in range(args.rounds):
                now.append(_cpu(lambda: evaluate(gate, kids)))
                if n <= args.old_max:
                    with previous():
                        before.append(_cpu(lambda: evaluate(gate, kids)))
            new_s = statistics.median(now)
            if before:
                old_s = statistics.median(before)
                per_n2[label] = old_s / n**2
                shown = f"{old_s:10.4f}s"
            else:
                old_s = per_n2.get(label, math.nan) * n**2
                shown = f"~{old_s:9.3f}s"
            print(f"  {label:<12} {n:>10,} {new_s:9.5f}s {shown} {old_s / new_s:8.0f}x")
    for n in [s for s in args.sizes if s <= args.states_max]:
        engine, robots = engine_with(n)
        now = [_cpu(lambda: engine.robot_states(robots, 1001.0)) for _ in range(args.rounds)]
        before = [_cpu(lambda: [engine.robot_state(r, 1001.0) for r in robots]) for _ in range(args.rounds)]
        new_s, old_s = statistics.median(now), statistics.median(before)
        print(f"  {'states':<12} {n:>10,} {new_s:9.5f}s {old_s:10.4f}s {old_s / new_s:8.0f}x"
              f"   ({len(robots):,} robots of 10)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
