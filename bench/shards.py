"""One diagnoser process against two shards, for the same offered load, side by side in one run.

::

    python -m qbfd.bench.shards [--robots 40] [--components 25] [--rate 20000] [--seconds 10] [--rounds 5] [--quick]

A router (``qbfd router``) and a load generator run in processes of their
own; the generator puts valid observations of ``robots x components``
components at ``--rate`` per second, paced every 10 ms. Each round runs
both set-ups one after the other, in alternating order, so that they share
the machine's noise:

``one``   ``qbfd diagnoser``: every robot and the fleet
``two``   ``qbfd diagnoser --shard 0/2 --fleet`` and ``--shard 1/2``

Every diagnoser uses the defaults but for a warm-up of one sample (the
filter steps from the start) and no state file. After a warm-in that
creates every component, the observations applied per second
(``qbfd_observations_applied_total``, summed over the set-up's processes)
are read from the metrics endpoints over ``--seconds``, with the puts the
generator made meanwhile and each process's CPU (``/proc/PID/stat``). The
figure is the ratio two / one of the observations handled per second, the
medians over rounds, and round by round; the offered load is above what
either set-up handles, so it says how much a second process on this
machine adds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

from qbfd.bench.agent import cpu_seconds
from qbfd.bench.results import RESULTS, record, table
from qbfd.common.metrics import read_metric
from qbfd.common.transport import free_tcp_port
from qbfd.sim.workloads.base import wait_until

#: the load generator: puts observations, every component in turn, at a slow rate that creates them all without
#: a backlog until told "go", then at the full rate; prints how many it put every time it is asked (a line on stdin)
_GENERATOR = """
import sys, threading, time
import msgpack, zenoh
from qbfd.common.transport import open_session

endpoint, robots, components, full = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
session = open_session("client", connect=[endpoint])
names = [(f"r{r}", f"c{c}") for r in range(robots) for c in range(components)]
publishers = [session.declare_publisher(f"qbfd/{r}/{c}/obs", congestion_control=zenoh.CongestionControl.DROP)
              for r, c in names]
metrics = {"cpu": 12.0, "memory": 3.0e7, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}
observations = [dict(v=1, robot=r, component=c, seq=0, t=0.0, interval=1.0, alive=True, metrics=metrics)
                for r, c in names]
sent = [0]
stop = threading.Event()
pace = [time.monotonic(), 0, min(full, 2.0 * len(names))]  # since when, puts then, rate

def put():
    while not stop.is_set():
        since, base, rate = pace
        due = base + int((time.monotonic() - since) * rate)
        while sent[0] < due:
            i = sent[0] % len(names)
            obs = observations[i]
            obs["seq"] += 1
            obs["t"] = time.time()
            publishers[i].put(msgpack.packb(obs))
            sent[0] += 1
        time.sleep(0.01)  # the generator's pace

thread = threading.Thread(target=put, daemon=True)
thread.start()
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "stop":
        break
    if line.strip() == "go":
        pace[:] = [time.monotonic(), sent[0], full]
    print(sent[0], flush=True)
stop.set()
thread.join()
session.close()
"""


def _run(endpoint: str, config: Path, shards: list[list[str]], args: argparse.Namespace) -> dict[str, float]:
    """One set-up under the offered load: observations applied per second, puts per second, CPU per process."""
    addresses = [f"127.0.0.1:{free_tcp_port()}" for _ in shards]
    with ExitStack() as stack:
        procs = []
        for flags, address in zip(shards, addresses):
            proc = subprocess.Popen(
                [sys.executable, "-m", "qbfd", "diagnoser", "--connect", endpoint, "--config", str(config),
                 "--no-state", "--metrics", address, "--log-level", "ERROR", *flags],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            )
            stack.callback(_stop, proc)
            procs.append(proc)
        for address in addresses:
            wait_until(lambda: read_metric(address, "qbfd_components") >= 0, 30, f"the diagnoser's metrics on {address}")
        time.sleep(1.0)  # the subscriptions reach the router (a benchmark, not a test)
        generator = subprocess.Popen(
            [sys.executable, "-c", _GENERATOR, endpoint, str(args.robots), str(args.components), str(args.rate)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        stack.callback(_stop, generator)
        assert generator.stdin is not None and generator.stdout is not None
        assert generator.stdout.readline().strip() == "ready"
        n = args.robots * args.components

        def created() -> bool:
            return sum(read_metric(a, "qbfd_components") for a in addresses) >= n

        wait_until(created, 60, f"{n} components")
        generator.stdin.write("go\n")
        generator.stdin.flush()
        generator.stdout.readline()
        time.sleep(args.warm_in)  # the rate settles (a benchmark, not a test)

        def sample() -> tuple[float, float, float, float, list[float]]:
            """(when, puts so far, observations applied, samples dropped, CPU seconds of each process)."""
            generator.stdin.write("count\n")
            generator.stdin.flush()
            puts = float(generator.stdout.readline())
            applied = sum(read_metric(a, "qbfd_observations_applied_total") for a in addresses)
            dropped = sum(read_metric(a, "qbfd_queue_dropped_total") for a in addresses)
            return time.monotonic(), puts, applied, dropped, [cpu_seconds(p.pid) for p in procs]

        t0, puts0, applied0, dropped0, cpu0 = sample()
        time.sleep(args.seconds)  # the measurement window
        t1, puts1, applied1, dropped1, cpu1 = sample()
        generator.stdin.write("stop\n")
        generator.stdin.flush()
        generator.wait(10)
    window = t1 - t0
    return {
        "offered_per_s": (puts1 - puts0) / window,
        "handled_per_s": (applied1 - applied0) / window,
        "dropped_per_s": (dropped1 - dropped0) / window,
        "cpu_per_process": [(b - a) / window for a, b in zip(cpu0, cpu1)],
    }


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


SETUPS = {"one": [[]], "two": [["--shard", "0/2", "--fleet"], ["--shard", "1/2"]]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.shards", description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=40)
    parser.add_argument("--components", type=int, default=25, help="per robot")
    parser.add_argument("--rate", type=float, default=20000.0, help="observations put per second")
    parser.add_argument("--seconds", type=float, default=10.0, help="the measurement window of each run")
    parser.add_argument("--warm-in", type=float, default=3.0, help="seconds after every component is created")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="a smoke test: a small load, short runs, one round")
    parser.add_argument("--results", type=Path, default=RESULTS, help="the results file (default bench/results.json)")
    args = parser.parse_args(argv)
    if args.quick:
        args.robots, args.components, args.rate, args.seconds, args.warm_in, args.rounds = 6, 4, 400.0, 2.0, 0.5, 1
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in SETUPS}
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "diagnoser.toml"
        config.write_text("[diagnoser]\nwarmup = 0.0\nwarmup_min_samples = 1\n")
        router = subprocess.Popen([sys.executable, "-m", "qbfd", "router", "--listen", endpoint],
                                  stdout=subprocess.PIPE, text=True)
        try:
            assert router.stdout is not None and "listening" in router.stdout.readline()
            for k in range(args.rounds):
                order = list(SETUPS) if k % 2 == 0 else list(reversed(SETUPS))
                for name in order:
                    runs[name].append(_run(endpoint, config, SETUPS[name], args))
        finally:
            _stop(router)

    def median(name: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[name])

    figures = {
        name: {
            "offered_per_s": median(name, "offered_per_s"),
            "handled_per_s": median(name, "handled_per_s"),
            "dropped_per_s": median(name, "dropped_per_s"),
            "cpu_per_process": [statistics.median(r["cpu_per_process"][i] for r in runs[name])
                                for i in range(len(SETUPS[name]))],
            "rounds": runs[name],
        }
        for name in SETUPS
    }
    ratio = figures["two"]["handled_per_s"] / figures["one"]["handled_per_s"]
    # each round's two set-ups ran back to back, under the same noise: their ratio, round by round
    per_round = [b["handled_per_s"] / a["handled_per_s"] for a, b in zip(runs["one"], runs["two"])]
    data = {
        "components": args.robots * args.components,
        "robots": args.robots,
        "rate": args.rate,
        "seconds": args.seconds,
        "rounds": args.rounds,
        "cpus": os.cpu_count(),
        "setups": figures,
        "two_vs_one_handled": ratio,
        "two_vs_one_per_round": per_round,
    }
    path = record("shards", data, args.results)
    print(f"one diagnoser against two shards: {data['components']:,} components of {args.robots} robots, "
          f"{args.rate:,.0f} observations/s offered, {args.seconds:g} s windows, {args.rounds} rounds (medians), "
          f"{os.cpu_count()} CPUs")
    rows = [["set-up", "offered/s", "handled/s", "dropped/s", "CPU per process (cores)"]]
    for name in SETUPS:
        f = figures[name]
        rows.append([name, f["offered_per_s"], f["handled_per_s"], f["dropped_per_s"],
                     " + ".join(f"{c:.2f}" for c in f["cpu_per_process"])])
    print(table(rows))
    print(f"two shards handle x{ratio:.2f} the observations one process does (round by round: "
          f"{', '.join(f'x{r:.2f}' for r in per_round)}); figures in {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
