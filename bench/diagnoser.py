"""What the diagnoser's hot path costs per observation, next to a baseline, in the same run.

::

    python -m qbfd.bench.diagnoser [--components 2000] [--rounds 7]

The machine is shared and noisy, so every figure is measured interleaved
with a baseline and reported as a ratio: the baseline is ``msgpack.unpackb``
of the same observation payloads (the least any diagnoser must do per
observation). Per observation, median over rounds, in µs of CPU:

``msgpack unpack``      the baseline
``decode``              common.schema.decode_observation_fast (msgpack + validation)
``filter step``         QbfdFilter.step of the compiled generic model (evidence dict)
``batched step``        BatchedQbfdFilter.step over all components at once, per component
``steps together``      dbn.step_filters over bursts of the service's BURST filters (evidence dicts)
``decode + engine``     decode, then DiagnosisEngine.observe (plug-in step and its result checked, estimate built)
``... in bursts``       the same through DiagnosisEngine.observe_many, BURST observations a call (the service's)
``+ encode estimate``   the above and msgpack encoding of the estimate to publish
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

import msgpack
import numpy as np

from qbfd.common.model import Baseline, compile_model, load_builtin
from qbfd.common.schema import Observation, decode_observation_fast, encode
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.dbn import BatchedQbfdFilter, QbfdFilter, step_filters
from qbfd.diagnoser.engine import DiagnosisEngine
from qbfd.diagnoser.service import BURST

NORMAL = {"cpu": 12.0, "memory": 3.0e7, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}


def _cpu(fn: Callable[[], None]) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.diagnoser", description=__doc__.splitlines()[0])
    parser.add_argument("--components", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args(argv)
    n = args.components
    rng = np.random.default_rng(1)

    engine = DiagnosisEngine(load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1}))
    t = [1000.0]
    seq = [0]

    def payloads() -> list[bytes]:
        seq[0] += 1
        out = []
        for i in range(n):
            metrics = {k: v * (1 + 0.05 * rng.standard_normal()) for k, v in NORMAL.items()}
            obs = Observation(robot=f"r{i % 100}", component=f"c{i}", seq=seq[0], t=t[0], interval=1.0, alive=True,
                              metrics={k: abs(v) for k, v in metrics.items()})
            out.append(encode(obs))
        return out

    for p in payloads():  # create and warm every component
        engine.observe(decode_observation_fast(p), t[0])

    baseline = Baseline()
    for _ in range(30):
        baseline.add({k: abs(v * (1 + 0.05 * rng.standard_normal())) for k, v in NORMAL.items()})
    model = compile_model(load_builtin(), baseline).model
    filters = [QbfdFilter(model) for _ in range(n)]
    batch = BatchedQbfdFilter(model, n)
    names = model.observation_names
    values = np.array([[NORMAL.get(k, 1.0) for k in names] for _ in range(n)])
    evidence = [{k: NORMAL.get(k, 1.0) for k in names} for _ in range(n)]

    results: dict[str, list[float]] = {k: [] for k in
                                       ("msgpack unpack", "decode", "filter step", "batched step", "steps together",
                                        "decode + engine", "... in bursts", "+ encode estimate")}
    ones = [1.0] * BURST

    def together() -> None:
        for i in range(0, n, BURST):
            step_filters(filters[i:i + BURST], evidence[i:i + BURST], ones[: min(BURST, n - i)])

    def in_bursts(data: list[bytes], now: float) -> None:
        for i in range(0, n, BURST):
            engine.observe_many([decode_observation_fast(p) for p in data[i:i + BURST]], now)

    for _ in range(args.rounds):
        data = payloads()
        t[0] += 1.0
        now = t[0]
        results["msgpack unpack"].append(_cpu(lambda: [msgpack.unpackb(p) for p in data]) / n)
        results["decode"].append(_cpu(lambda: [decode_observation_fast(p) for p in data]) / n)
        results["filter step"].append(_cpu(lambda: [f.step(e) for f, e in zip(filters, evidence)]) / n)
        results["batched step"].append(_cpu(lambda: batch.step(batch.bins(values))) / n)
        results["steps together"].append(_cpu(together) / n)
        results["decode + engine"].append(_cpu(lambda: [engine.observe(decode_observation_fast(p), now) for p in data]) / n)
        t[0] += 1.0
        now3 = t[0]
        data3 = payloads()
        results["... in bursts"].append(_cpu(lambda: in_bursts(data3, now3)) / n)
        t[0] += 1.0
        now2 = t[0]
        data2 = payloads()
        results["+ encode estimate"].append(
            _cpu(lambda: [encode(engine.observe(decode_observation_fast(p), now2)) for p in data2]) / n
        )
    base = statistics.median(results["msgpack unpack"])
    print(f"diagnoser hot path, {n} components, {args.rounds} rounds (µs CPU per observation, median; ratio to msgpack unpack)")
    for name, samples in results.items():
        med = statistics.median(samples)
        print(f"  {name:<20} {med * 1e6:8.2f} µs   x{med / base:6.1f}   ({1 / med:,.0f} obs/s on one core)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
