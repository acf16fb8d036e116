"""The soak: a fleet of 100 robots × 10 components at 1 Hz through one diagnoser for 10 minutes.

::

    python -m qbfd.bench.soak [--minutes 10] [--robots 100] [--components 10]   (make soak)

A router opened in this process on a free loopback port; the diagnoser as
a user runs it (its own process, default settings, ``--metrics``); the
fleet (``qbfd.sim.fleet``, another process: each robot's liveliness
token, each component's advanced publisher) injecting a deadlock, an
endless loop or a crash into one component every 5 s, each for 10 s, after
a warm-up. A probe in this process subscribes to every estimate, asks
``zenoh get`` for one every second, reads the diagnoser's RSS and scrapes
its metrics. What it checks, after the first minute:

* zero sequence gaps and zero drops (the diagnoser's own counters);
* RSS growth under 10 %;
* event-loop lag p99 under 50 ms (the diagnoser's histogram);
* ``zenoh get`` p99 under 50 ms;
* every injected failure diagnosed: an estimate of its component with
  level ERROR and the injected diagnosis while it lasted (or within 5 s).

Prints a table and writes the figures under "soak" in bench/results.json;
exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from prometheus_client.parser import text_string_to_metric_families

from qbfd.common import keys
from qbfd.common.errors import DecodeError
from qbfd.common.schema import decode_estimate
from qbfd.common.transport import free_tcp_port, open_session

ROOT = Path(__file__).resolve().parents[1]
GRACE = 5.0  # s after an injection's end within which its diagnosis still counts
LAG_TARGET = 0.050
GET_TARGET = 0.050
RSS_GROWTH_TARGET = 0.10


#: What the soak reads of the diagnoser's metrics (asked for by name: the page of every component is large).
READ = ("qbfd_observations_received_total", "qbfd_observations_applied_total", "qbfd_observation_seq_gaps_total", "qbfd_observations_missed_total",
        "qbfd_queue_dropped_total", "qbfd_event_loop_lag_seconds_bucket", "qbfd_components")


def scrape(address: str) -> dict[tuple[str, tuple], float]:
    names = "&".join(f"name[]={n}" for n in READ)
    with urllib.request.urlopen(f"http://{address}/metrics?{names}", timeout=10.0) as reply:
        text = reply.read().decode()
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def total(samples: dict[tuple[str, tuple], float], name: str) -> float:
    return sum(v for (n, _), v in samples.items() if n == name)


def histogram_p99(before: dict, after: dict, name: str) -> float:
    """The 99th percentile of what a histogram counted between two scrapes: the upper bound of its bucket."""
    buckets = sorted(
        (float(dict(labels)["le"]), v - before.get((n, labels), 0.0))
        for (n, labels), v in after.items() if n == f"{name}_bucket"
    )
    count = buckets[-1][1] if buckets else 0.0
    for bound, cumulative in buckets:
        if count and cumulative >= 0.99 * count:
            return bound
    return float("inf")


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


@dataclass
class Probe:
    """Every estimate heard, per component: (wall arrival, level, diagnosis)."""

    heard: dict[tuple[str, str], list[tuple[float, str, str]]] = field(default_factory=dict)
    count: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            est = decode_estimate(sample.payload.to_bytes())
        except DecodeError:
            return
        with self.lock:
            self.heard.setdefault((est.robot, est.component), []).append((time.time(), est.level, est.diagnosis))
            self.count += 1

    def diagnosed(self, robot: str, component: str, failure: str, start: float, end: float) -> float | None:
        """Seconds from ``start`` to the first ERROR ``failure`` estimate before ``end`` + GRACE, or None."""
        with self.lock:
            seen = list(self.heard.get((robot, component), ()))
        for at, level, diagnosis in seen:
            if start <= at <= end + GRACE and level == "ERROR" and diagnosis == failure:
                return at - start
        return None


def run(minutes: float, robots: int, components: int, seed: int = 1, log=print) -> dict:
    duration = minutes * 60.0
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    address = f"127.0.0.1:{free_tcp_port()}"
    router = open_session("router", connect=[], listen=[endpoint])
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="qbfd-soak-") as tmp:
        truth = Path(tmp) / "truth.jsonl"
        try:
            diagnoser = subprocess.Popen(
                [sys.executable, "-m", "qbfd", "diagnoser", "--connect", endpoint, "--metrics", address, "--no-state",
                 "--log-level", "WARNING"], cwd=ROOT, env=env, start_new_session=True)
            procs.append(diagnoser)
            deadline = time.monotonic() + 60
            while True:
                try:
                    scrape(address)
                    break
                except OSError:
                    if time.monotonic() > deadline or diagnoser.poll() is not None:
                        raise RuntimeError("the diagnoser did not start") from None
                    time.sleep(0.2)  # polling its endpoint, with a deadline
            session = open_session("client", connect=[endpoint])
            probe = Probe()
            sub = session.declare_subscriber(keys.ALL_ESTIMATES, probe)
            fleet = subprocess.Popen(
                [sys.executable, "-m", "qbfd.sim.fleet", "--connect", endpoint, "--robots", str(robots),
                 "--components", str(components), "--duration", str(duration), "--seed", str(seed),
                 "--truth", str(truth)], cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.PIPE, text=True)
            procs.append(fleet)
            start = time.monotonic()
            gets: list[float] = []
            rss: list[tuple[float, float]] = []
            first_minute: dict | None = None
            rss_at_minute = None
            next_log = start + 60
            while fleet.poll() is None:
                elapsed = time.monotonic() - start
                t0 = time.monotonic()
                replies = list(session.get(keys.estimate_key("r0", "c0"), timeout=5.0))
                if any(r.ok is not None for r in replies):
                    gets.append(time.monotonic() - t0)
                rss.append((elapsed, rss_mib(diagnoser.pid)))
                if first_minute is None and elapsed >= 60.0:
                    first_minute, rss_at_minute = scrape(address), rss[-1][1]
                if time.monotonic() >= next_log:
                    next_log += 60
                    log(f"  {elapsed / 60:4.1f} min: {probe.count:,} estimates heard, RSS {rss[-1][1]:.0f} MiB")
                time.sleep(1.0)  # the probe's pace
            out, _ = fleet.communicate(timeout=30)
            ended = scrape(address)
            sub.undeclare()
            session.close()
            fleet_summary = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
            injections = [json.loads(line) for line in truth.read_text().splitlines()] if truth.exists() else []
        finally:
            for p in procs:
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGTERM)
                    try:
                        p.wait(10)
                    except subprocess.TimeoutExpired:
                        os.killpg(p.pid, signal.SIGKILL)
            router.close()
    measured = [i for i in injections if i["end"] <= time.time()]
    diagnosed = {f: [] for f in ("deadlock", "endless_loop", "crash")}
    missed = []
    for inj in measured:
        took = probe.diagnosed(inj["robot"], inj["component"], inj["failure"], inj["start"], inj["end"])
        if took is None:
            missed.append(inj)
        else:
            diagnosed[inj["failure"]].append(took)
    base = first_minute or {}
    late = [r for t, r in rss if t >= 60.0]
    gets_sorted = sorted(gets)
    result = {
        "minutes": minutes, "robots": robots, "components": robots * components,
        "observations_published": fleet_summary.get("published", 0),
        "observations_received": total(ended, "qbfd_observations_received_total"),
        "observations_applied": total(ended, "qbfd_observations_applied_total"),
        "seq_gaps": total(ended, "qbfd_observation_seq_gaps_total"),
        "missed": total(ended, "qbfd_observations_missed_total"),
        "dropped": total(ended, "qbfd_queue_dropped_total"),
        "rss_mib_at_1_min": rss_at_minute,
        "rss_mib_max_after": max(late) if late else None,
        "rss_growth": (max(late) - rss_at_minute) / rss_at_minute if late and rss_at_minute else None,
        "loop_lag_p99_s": histogram_p99(base, ended, "qbfd_event_loop_lag_seconds"),
        "get_p99_s": gets_sorted[int(0.99 * (len(gets_sorted) - 1))] if gets_sorted else None,
        "gets": len(gets),
        "injections": len(measured),
        "diagnosed": sum(len(v) for v in diagnosed.values()),
        "missed_injections": missed,
        "median_time_to_diagnosis_s": {
            f: (sorted(v)[len(v) // 2] if v else None) for f, v in diagnosed.items()
        },
    }
    result["passed"] = bool(
        result["seq_gaps"] == 0 and result["dropped"] == 0 and result["missed"] == 0
        and result["rss_growth"] is not None and result["rss_growth"] < RSS_GROWTH_TARGET
        and result["loop_lag_p99_s"] <= LAG_TARGET
        and result["get_p99_s"] is not None and result["get_p99_s"] < GET_TARGET
        and measured and not missed
    )
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.soak", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--components", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    print(f"soak: {args.robots} robots x {args.components} components at 1 Hz for {args.minutes:g} min")
    result = run(args.minutes, args.robots, args.components, args.seed)
    from qbfd.bench.results import record, table

    record("soak", {k: v for k, v in result.items() if k != "missed_injections"})
    rows = [
        ("sequence gaps / drops / missed", f"{result['seq_gaps']:.0f} / {result['dropped']:.0f} / {result['missed']:.0f}", "0"),
        ("RSS at 1 min -> max after", f"{result['rss_mib_at_1_min']:.0f} -> {result['rss_mib_max_after']:.0f} MiB "
         f"({100 * (result['rss_growth'] or 0):.1f} %)", "< 10 %"),
        ("event-loop lag p99", f"<= {1000 * result['loop_lag_p99_s']:.0f} ms", "< 50 ms"),
        ("zenoh get p99", f"{1000 * (result['get_p99_s'] or float('nan')):.1f} ms over {result['gets']}", "< 50 ms"),
        ("injected failures diagnosed", f"{result['diagnosed']} of {result['injections']}", "all"),
        ("median time to diagnosis", ", ".join(f"{f} {v:.1f} s" for f, v in
                                               result["median_time_to_diagnosis_s"].items() if v is not None), ""),
    ]
    print(table([("measure", "soak", "target"), *rows]))
    for inj in result["missed_injections"]:
        print(f"  not diagnosed: {inj}")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
