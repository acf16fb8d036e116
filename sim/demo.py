"""``make demo`` / ``qbfd sim demo``: the whole product on loopback, with real failures.

Starts a zenoh router in-process on a free loopback port, the diagnoser, two
simulated robots (:mod:`qbfd.sim.robot`, four real component processes each, a
failure schedule of 30 s states) and one agent per robot that watches the
components from outside (process selectors, topic counters, console logs).
While it runs it draws the live view; at the end it prints the live
correctness (share of one-second slices whose diagnosis equals the ground
truth the robots publish) per component and per failure type, and the
detection latency of every injected failure. Ctrl-C stops everything; every
child runs in its own process group and is terminated, then killed.

Scoring starts once a component's warm-up is over (its estimate carries a
posterior), so the slices before the diagnoser could know anything do not
count, in either direction.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qbfd.common import keys
from qbfd.common.client import render
from qbfd.common.schema import Estimate, FleetState, RobotState, decode
from qbfd.common.errors import DecodeError
from qbfd.common.process import child_env
from qbfd.common.transport import free_tcp_port, open_session
from qbfd.sim.robot import DEFAULT_COMPONENTS, watch_selector



@dataclass
class Truth:
    state: str
    since: float


@dataclass
class Scorer:
    """Live correctness and detection latency from the truth and estimate streams."""

    truth: dict[tuple[str, str], Truth] = field(default_factory=dict)
    estimates: dict[tuple[str, str], Estimate] = field(default_factory=dict)
    states: dict[str, Any] = field(default_factory=dict)
    slices: dict[tuple[str, str], list[tuple[str, str]]] = field(default_factory=lambda: defaultdict(list))
    onsets: list[tuple[str, str, str, float]] = field(default_factory=list)  # robot, component, failure, since
    detected: dict[tuple[str, str, float], float] = field(default_factory=dict)  # onset -> first failure estimate t
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_truth(self, sample: Any) -> None:
        _, robot, component, _ = str(sample.key_expr).split("/")
        try:
            data = json.loads(sample.payload.to_string())
            t = Truth(str(data["state"]), float(data["since"]))
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            old = self.truth.get((robot, component))
            if old is not None and (old.state, old.since) != (t.state, t.since) and t.state != "ok":
                self.onsets.append((robot, component, t.state, t.since))
            self.truth[(robot, component)] = t

    def on_estimate(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            parsed = keys.parse_key(key)
            msg = decode(sample.payload.to_bytes(), parsed.kind)
        except Exception:
            return
        with self.lock:
            if isinstance(msg, Estimate):
                self.estimates[(msg.robot, msg.component)] = msg
                if msg.detection == "failure":
                    for robot, comp, _, since in self.onsets:
                        if (robot, comp) == (msg.robot, msg.component) and msg.t >= since:
                            self.detected.setdefault((robot, comp, since), msg.t)
            else:
                self.states[key] = msg

    def score_slice(self) -> None:
        """Once a second: does each component's diagnosis equal its truth?"""
        with self.lock:
            for k, truth in self.truth.items():
                est = self.estimates.get(k)
                if est is None or not est.posterior:
                    continue  # still warming up
                self.slices[k].append((truth.state, est.diagnosis))

    def report(self) -> dict[str, Any]:
        with self.lock:
            per_component = {}
            per_state: dict[str, list[bool]] = defaultdict(list)
            everything: list[bool] = []
            for (robot, comp), pairs in sorted(self.slices.items()):
                hits = [truth == diag for truth, diag in pairs]
                per_component[f"{robot}/{comp}"] = {"slices": len(hits), "correctness": _share(hits)}
                for (truth, _), hit in zip(pairs, hits):
                    per_state[truth].append(hit)
                everything.extend(hits)
            latencies = []
            missed = []
            for robot, comp, failure, since in self.onsets:
                t = self.detected.get((robot, comp, since))
                if t is None:
                    missed.append(f"{robot}/{comp} {failure}")
                else:
                    latencies.append({"component": f"{robot}/{comp}", "failure": failure, "latency": t - since})
        values = [x["latency"] for x in latencies]
        return {
            "correctness": _share(everything),
            "slices": len(everything),
            "per_state": {s: {"slices": len(h), "correctness": _share(h)} for s, h in sorted(per_state.items())},
            "per_component": per_component,
            "detections": latencies,
            "missed": missed,
            "median_latency": statistics.median(values) if values else None,
            "max_latency": max(values) if values else None,
        }


def _share(hits: list[bool]) -> float | None:
    return sum(hits) / len(hits) if hits else None


class Children:
    """Child processes, each in its own process group, stopped in reverse order."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        out = open(self.run_dir / f"{name}.log", "w")
        proc = subprocess.Popen(
            [sys.executable, "-m", "qbfd", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            # if the demo itself is killed, the kernel stops its children too
            env=child_env(signal.SIGTERM),
        )
        out.close()
        self.procs.append((name, proc))
        return proc

    def stop(self) -> None:
        for _, proc in reversed(self.procs):
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 8.0
        for _, proc in reversed(self.procs):
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # the whole group: no orphan survives
            except ProcessLookupError:
                pass
            proc.wait()


def agent_args(robot: str, endpoint: str, run_dir: Path) -> list[str]:
    args = ["agent", "--robot", robot, "--connect", endpoint, "--min-interval", "0.5", "--max-interval", "2.0"]
    for spec in DEFAULT_COMPONENTS:
        name = spec.name
        args += [
            "--watch",
            f"{name}={watch_selector(robot, name)}",
            "--topic",
            f"{name}=sim/{robot}/{name}/out",
            "--log",
            f"{name}={run_dir / robot / (name + '.log')}",
        ]
    return args


def print_report(report: dict[str, Any], out: Any = sys.stdout) -> None:
    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f} %"

    print("\n=== qbfd demo: live results ===", file=out)
    print(f"live correctness (diagnosis = truth, 1 s slices): {pct(report['correctness'])} over {report['slices']} slices", file=out)
    print("per ground-truth state:", file=out)
    for state, s in report["per_state"].items():
        print(f"  {state:<14} {pct(s['correctness']):>8}  ({s['slices']} slices)", file=out)
    print("per component:", file=out)
    for comp, s in report["per_component"].items():
        print(f"  {comp:<22} {pct(s['correctness']):>8}  ({s['slices']} slices)", file=out)
    print("detections (injection -> first failure estimate):", file=out)
    for d in report["detections"]:
        print(f"  {d['component']:<22} {d['failure']:<13} {d['latency']:.2f} s", file=out)
    for m in report["missed"]:
        print(f"  {m:<36} not detected", file=out)
    med = report["median_latency"]
    print(f"median detection latency: {'-' if med is None else f'{med:.2f} s'}", file=out)


def run_demo(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    port = args.port or free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    router = open_session("router", connect=[], listen=[endpoint])
    children = Children(run_dir)
    scorer = Scorer()
    observer = None
    started = time.monotonic()
    try:
        print(f"qbfd demo: router on {endpoint}; logs in {run_dir}", flush=True)
        children.start(
            "diagnoser",
            # --no-state: each demo is scored from its own warm-up, not from what an earlier one learned
            ["diagnoser", "--connect", endpoint, "--warmup", str(args.warmup), "--no-state", "--log-level", "WARNING"],
        )
        robots = [f"robot{i + 1}" for i in range(args.robots)]
        for i, robot in enumerate(robots):
            children.start(
                robot,
                [
                    "sim",
                    "robot",
                    "--robot",
                    robot,
                    "--connect",
                    endpoint,
                    "--run-dir",
                    str(run_dir),
                    "--schedule",
                    str(args.state_seconds),
                    "--schedule-offset",
                    str(i),
                    # operation first for the warm-up and a state's worth of ok
                    "--schedule-start",
                    str(args.warmup + 5),
                ],
            )
            children.start(f"agent-{robot}", agent_args(robot, endpoint, run_dir))
        if args.web is not None:
            children.start("web", ["web", "--listen", str(args.web), "--connect", endpoint])
            print(f"qbfd demo: live page on http://{args.web}/", flush=True)
        observer = open_session("client", connect=[endpoint])
        subs = [
            observer.declare_subscriber("sim/*/*/truth", scorer.on_truth),
            observer.declare_subscriber(keys.ALL_ESTIMATES, scorer.on_estimate),
            observer.declare_subscriber(keys.ALL_STATES, scorer.on_estimate),
            observer.declare_subscriber(keys.FLEET_KEY, scorer.on_estimate),
        ]
        next_slice = time.monotonic() + 1.0
        next_view = time.monotonic()
        while not stop.is_set() and time.monotonic() - started < args.duration:
            stop.wait(max(0.0, next_slice - time.monotonic()))
            next_slice += 1.0
            scorer.score_slice()
            for name, proc in children.procs:
                if proc.poll() is not None:
                    raise RuntimeError(f"{name} exited with {proc.returncode}; see {run_dir / (name + '.log')}")
            if not args.no_view and time.monotonic() >= next_view:
                next_view += 2.0
                _draw(scorer, time.monotonic() - started, args.duration)
        for s in subs:
            s.undeclare()
    finally:
        children.stop()
        if observer is not None:
            observer.close()
        router.close()
    report = scorer.report()
    (run_dir / "results.json").write_text(json.dumps(report, indent=1))
    print_report(report)
    print(f"(results in {run_dir / 'results.json'})")
    return 0


def _draw(scorer: Scorer, elapsed: float, duration: float) -> None:
    with scorer.lock:
        messages = [*scorer.states.values(), *scorer.estimates.values()]
        truth = {f"{r}/{c}": t.state for (r, c), t in scorer.truth.items()}
    frame = render(messages, time.time(), colour=sys.stdout.isatty())
    failing = ", ".join(f"{k}={v}" for k, v in sorted(truth.items()) if v != "ok") or "none"
    head = f"qbfd demo  {elapsed:5.0f} / {duration:.0f} s   injected now: {failing}\n\n"
    if sys.stdout.isatty():
        sys.stdout.write("\033[H\033[2J" + head + frame + "\n")
    else:
        sys.stdout.write(head + frame + "\n\n")
    sys.stdout.flush()
