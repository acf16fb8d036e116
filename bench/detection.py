"""Detection latency: from a failure injected into a simulated component to its diagnosis, qbfd against a Prometheus baseline.

::

    python -m qbfd.bench.detection [--injections 30] [--slots 8] [--settle 35] [--seed 1] [--quick]

Everything is real and runs on loopback, side by side on the same processes:

* ``--slots`` simulated components (:mod:`qbfd.sim.component`, the four
  kinds of the simulated robot in turn: sensor 20 Hz, perception 10 Hz with 3
  threads, planner 5 Hz with 2, controller 20 Hz), each a real process with
  zenoh output and console lines (into a log file), through a real router;
* **qbfd**: one ``qbfd agent`` watching them (``--watch`` by command line,
  ``--topic`` their output, ``--log`` their console; every setting its
  default: fast checks every 0.25 s, sampling every 1 to 2 s) and one
  ``qbfd diagnoser`` (default settings, its state in a fresh folder);
* **the Prometheus baseline**: Debian's ``prometheus-process-exporter`` with
  one group per component, and Debian's ``prometheus`` scraping it every
  1 s and evaluating ``deploy/prometheus/baseline-rules.yml`` every 1 s
  (two rule sets: ``rate`` over 3 s, the baseline, and ``irate``, the
  fastest a user could write; the file says why each rule is what it is).

Failures are injected one at a time, ``--injections`` of each of deadlock,
endless loop and crash, in a seeded random order, into a component that has
run for at least ``--settle`` seconds since it (re)started and that both
sides read as healthy (qbfd: diagnosis ``ok``; Prometheus: no alert of its
group), at a seeded random moment (so that it falls anywhere between the
agent's samples and Prometheus' scrapes). The injection is the component's
own signal (:data:`qbfd.sim.component.FAILURE_SIGNALS`): a real lock-order
deadlock, a real endless loop, a real ``abort()``, begun at its next cycle.
From the moment the signal is sent, on this process's monotonic clock:

``qbfd``        the arrival of the first estimate of the component whose
                diagnosis is the failure injected (``qbfd_error``: the first
                that is also a detection, level ERROR)
``prometheus``  the first poll of ``/api/v1/alerts`` (every 0.1 s) that
                shows the group's alert for that failure firing
                (``prometheus_evaluated``: the alert's ``activeAt``, the
                evaluation that fired it, against the wall clock of the
                injection: the same without the poll's delay)

The component is then killed and started again (as a supervisor would), and
waits its turn. A side that has not diagnosed a failure ``--timeout`` seconds
after it was injected missed it. False alarms are counted over the time
each component was healthy and settled: estimates with a detection, alerts
firing.

Median and p95 per failure type and side (p95 by nearest rank; a missed
injection counts as slower than every detection, and a p95 that falls on one
is reported as missed) go into the ``detection`` section of
``bench/results.json`` (:mod:`qbfd.bench.results`), with every injection's
figures, and are printed as a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qbfd.bench.agent import EXPORTER_PACKAGE, Exporter, Processes, debian_binary, start_router, wait_until
from qbfd.bench.results import RESULTS, record, table
from qbfd.common.errors import DecodeError
from qbfd.common.process import child_env
from qbfd.common.schema import Estimate, decode
from qbfd.common.transport import free_tcp_port, open_session
from qbfd.sim.component import FAILURE_KINDS, FAILURE_SIGNALS
from qbfd.sim.robot import DEFAULT_COMPONENTS, ComponentSpec, component_command, watch_selector

ROBOT = "benchdet"
RULES = Path(__file__).resolve().parents[1] / "deploy" / "prometheus" / "baseline-rules.yml"
SIGNALS = {kind: signum for signum, kind in FAILURE_SIGNALS.items()}
TARGETS = {"median_s": 1.5}
#: the sides compared, by the key of their figures; prometheus is the baseline of the targets
SIDES = ("qbfd", "qbfd_error", "prometheus", "prometheus_irate")
ALERT_POLL = 0.1


# ------------------------------------------------------------------ what each side says
@dataclass
class Estimates:
    """Every estimate of the robot's components as it arrives: (monotonic time, estimate) per component."""

    by_component: dict[str, list[tuple[float, Estimate]]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: Any) -> None:
        at = time.monotonic()
        try:
            estimate = decode(sample.payload.to_bytes(), "estimate")
        except DecodeError:
            return
        with self.lock:
            self.by_component.setdefault(estimate.component, []).append((at, estimate))

    def since(self, component: str, t: float) -> list[tuple[float, Estimate]]:
        with self.lock:
            return [(at, e) for at, e in self.by_component.get(component, ()) if at >= t]

    def latest(self, component: str) -> Estimate | None:
        with self.lock:
            found = self.by_component.get(component)
            return found[-1][1] if found else None


class AlertPoller(threading.Thread):
    """Polls Prometheus' ``/api/v1/alerts`` every ``period``: when each alert of a group began to fire, what is active now."""

    def __init__(self, url: str, period: float = ALERT_POLL):
        super().__init__(name="alerts", daemon=True)
        self.url = f"{url}/api/v1/alerts"
        self.period = period
        #: (monotonic time first seen firing, group, failure, rules, its activeAt as unix s) each time an alert
        #: begins to fire
        self.firings: list[tuple[float, str, str, str, float | None]] = []
        #: groups with an alert pending or firing at the last poll
        self.active: set[str] = set()
        self.polls = 0
        self.errors = 0
        self._firing: set[tuple[str, str, str]] = set()
        self._halt = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        next_t = time.monotonic()
        while not self._halt.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period
            try:
                with urllib.request.urlopen(self.url, timeout=2) as response:
                    alerts = json.load(response)["data"]["alerts"]
            except (OSError, ValueError, KeyError):
                self.errors += 1
                continue
            at = time.monotonic()
            firing: dict[tuple[str, str, str], float | None] = {}
            active = set()
            for alert in alerts:
                labels = alert["labels"]
                group = labels.get("groupname", "")
                active.add(group)
                if alert["state"] == "firing":
                    key = (group, labels.get("failure", "?"), labels.get("rules", "?"))
                    firing[key] = unix_time(alert.get("activeAt"))
            with self.lock:
                self.firings += [(at, *key, firing[key]) for key in sorted(firing.keys() - self._firing)]
                self._firing = set(firing)
                self.active = active
                self.polls += 1

    def first(self, group: str, t: float, rules: tuple[str, ...]) -> list[tuple[float, str, float | None]]:
        """(time, failure, activeAt) of each firing of the group's alerts of ``rules`` begun at or after ``t``."""
        with self.lock:
            return [(at, failure, active_at) for at, g, failure, r, active_at in self.firings
                    if g == group and at >= t and r in rules]

    def is_active(self, group: str) -> bool:
        with self.lock:
            return group in self.active

    def stop(self) -> None:
        self._halt.set()
        self.join(10)


class Prometheus:
    """Debian's Prometheus on a free loopback port: scrape and rule evaluation every 1 s, storage in ``workdir``."""

    def __init__(self, binary: str, promtool: str, workdir: Path, targets: list[str], rules: Path):
        self.port = free_tcp_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.config = workdir / "prometheus.yml"
        self.config.write_text(json.dumps({  # YAML is a superset of JSON
            "global": {"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"},
            "rule_files": [str(rules.resolve())],
            "scrape_configs": [{"job_name": "process-exporter", "static_configs": [{"targets": targets}]}],
        }, indent=1))
        checked = subprocess.run([promtool, "check", "config", str(self.config)], capture_output=True, text=True,
                                 timeout=120)
        if checked.returncode != 0:
            raise RuntimeError(f"promtool check config: {checked.stdout}{checked.stderr}")
        self.command = [binary, f"--config.file={self.config}", f"--storage.tsdb.path={workdir / 'tsdb'}",
                        f"--web.listen-address=127.0.0.1:{self.port}", "--log.level=warn"]

    def start(self, procs: Processes) -> None:
        proc = procs.start("prometheus", self.command)
        wait_until(lambda: proc.poll() is not None or self._ready(), 60, "Prometheus ready", interval=0.2)
        if proc.poll() is not None:
            raise RuntimeError(f"prometheus exited with {proc.returncode}; see {procs.logs / 'prometheus.log'}")

    def _ready(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.url}/-/ready", timeout=2) as response:
                return response.status == 200
        except OSError:
            return False

    def query(self, expr: str) -> list[dict[str, Any]]:
        with urllib.request.urlopen(f"{self.url}/api/v1/query?{urllib.parse.urlencode({'query': expr})}",
                                    timeout=5) as response:
            return json.load(response)["data"]["result"]


# ------------------------------------------------------------------ the components
@dataclass
class Slot:
    """One simulated component: restarted after each failure, under the same name."""

    spec: ComponentSpec
    log: Path
    endpoint: str
    proc: subprocess.Popen | None = None
    started: float = 0.0
    #: (from, to) monotonic spans during which it was healthy and settled
    healthy: list[tuple[float, float]] = field(default_factory=list)
    restarts: int = 0

    @property
    def name(self) -> str:
        return self.spec.name

    def start(self) -> None:
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(
                component_command(ROBOT, self.spec, [self.endpoint]), stdout=out, stderr=subprocess.DEVNULL,
                stdin=subprocess.DEVNULL, start_new_session=True, env=child_env(signal.SIGKILL),
            )
        # reaped as soon as it exits, as by a supervisor: a crash leaves no zombie behind
        threading.Thread(target=self.proc.wait, name=f"reap-{self.name}", daemon=True).start()
        self.started = time.monotonic()

    def kill(self) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()
        self.proc = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def slot_specs(n: int) -> list[ComponentSpec]:
    """``n`` components, the robot's four kinds in turn, numbered: sensor1, perception1, ..., sensor2, ..."""
    specs = []
    for i in range(n):
        base = DEFAULT_COMPONENTS[i % len(DEFAULT_COMPONENTS)]
        k = i // len(DEFAULT_COMPONENTS) + 1
        specs.append(dataclasses.replace(base, name=f"{base.name}{k}",
                                         upstream=f"{base.upstream}{k}" if base.upstream else None))
    return specs


# ------------------------------------------------------------------ one injection
def healthy(slot: Slot, estimates: Estimates, alerts: AlertPoller, settle: float) -> bool:
    """Settled since its (re)start, read ok by qbfd (after its warm-up, since the restart) and by Prometheus."""
    if not slot.alive() or time.monotonic() - slot.started < settle:
        return False
    latest = estimates.since(slot.name, slot.started)
    if not latest:
        return False
    estimate = latest[-1][1]
    return bool(estimate.posterior) and estimate.diagnosis == "ok" and estimate.detection == "ok" \
        and not alerts.is_active(slot.name)


def inject(slot: Slot, kind: str, estimates: Estimates, alerts: AlertPoller, timeout: float) -> dict[str, Any]:
    """Signal the failure, wait until both sides diagnosed it (or the timeout), and say when each did."""
    assert slot.proc is not None
    t0, wall = time.monotonic(), time.time()
    os.kill(slot.proc.pid, SIGNALS[kind])

    def qbfd_first(error: bool) -> float | None:
        for at, e in estimates.since(slot.name, t0):
            if e.diagnosis == kind and (not error or e.detection == "failure"):
                return at - t0
        return None

    def prometheus_first(rules: tuple[str, ...]) -> float | None:
        for at, failure, _ in alerts.first(slot.name, t0, rules):
            if failure == kind:
                return at - t0
        return None

    def figures() -> dict[str, float | None]:
        return {"qbfd": qbfd_first(False), "qbfd_error": qbfd_first(True),
                "prometheus": prometheus_first(("any", "rate")), "prometheus_irate": prometheus_first(("any", "irate"))}

    deadline = t0 + timeout
    while time.monotonic() < deadline and None in figures().values():
        time.sleep(0.02)  # polling period; the deadline decides
    found = figures()
    first_diagnosis = next(((e.diagnosis, at - t0) for at, e in estimates.since(slot.name, t0) if e.diagnosis != "ok"),
                           None)
    rate_alerts = alerts.first(slot.name, t0, ("any", "rate"))
    first_alert = next(((failure, at - t0) for at, failure, _ in rate_alerts), None)
    # the evaluation that made the right alert fire, by Prometheus' clock: the poll's share left out
    evaluated = next((active_at - wall for _, failure, active_at in rate_alerts
                      if failure == kind and active_at is not None), None)
    return {"kind": kind, "component": slot.name, "t": wall, "latency_s": found,
            "prometheus_active_at_s": evaluated, "load_1m": os.getloadavg()[0],
            "qbfd_first_diagnosis": first_diagnosis, "prometheus_first_alert": first_alert}


def false_alarms(slots: list[Slot], estimates: Estimates, alerts: AlertPoller) -> dict[str, Any]:
    """Detections while healthy and settled (qbfd: an estimate turning to failure; Prometheus: an alert beginning to fire)."""
    counts = {"qbfd": 0, "prometheus": 0, "prometheus_irate": 0}
    seconds = 0.0
    for slot in slots:
        for start, end in slot.healthy:
            seconds += end - start
            previous = "ok"
            for at, e in estimates.since(slot.name, 0.0):
                if start <= at < end and e.detection == "failure" and previous != "failure":
                    counts["qbfd"] += 1
                previous = e.detection
            for key, rules in (("prometheus", ("any", "rate")), ("prometheus_irate", ("any", "irate"))):
                counts[key] += sum(1 for at, _, _ in alerts.first(slot.name, start, rules) if at < end)
    return {"healthy_s": seconds, "counts": counts}


_RFC3339 = re.compile(r"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)(\.\d+)?(Z|[+-]\d\d:\d\d)")


def unix_time(rfc3339: str | None) -> float | None:
    """Prometheus' ``2026-12-15T12:10:36.123456789Z`` (or ``+02:00``) as unix seconds; None when absent or unreadable.

    Its nanoseconds are more digits than :mod:`datetime` reads: the fraction is added apart.
    """
    match = _RFC3339.fullmatch(rfc3339 or "")
    if match is None:
        return None
    whole, fraction, zone = match.groups()
    moment = datetime.datetime.fromisoformat(whole + ("+00:00" if zone == "Z" else zone))
    return moment.timestamp() + (float(fraction) if fraction else 0.0)


# ------------------------------------------------------------------ figures
def percentile(values: list[float | None], q: float) -> float | None:
    """Nearest-rank percentile, a missed detection (None) slower than any: None when it falls on one."""
    if not values:
        return None
    ordered = sorted(values, key=lambda v: math.inf if v is None else v)
    return ordered[max(0, math.ceil(q * len(ordered)) - 1)]


def spread(values: list[float | None]) -> dict[str, Any]:
    """Median, p95, extremes and misses of one side's latencies."""
    found = [v for v in values if v is not None]
    return {"median_s": percentile(values, 0.5), "p95_s": percentile(values, 0.95),
            "min_s": min(found) if found else None, "max_s": max(found) if found else None,
            "missed": len(values) - len(found)}


def summarise(injections: list[dict[str, Any]]) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for kind in FAILURE_KINDS:
        rows = [i for i in injections if i["kind"] == kind]
        summary[kind] = {"injections": len(rows)}
        for side in SIDES:
            summary[kind][side] = spread([i["latency_s"][side] for i in rows])
        # the same alerts by the time of the evaluation that fired them (activeAt), without the poll's delay
        summary[kind]["prometheus_evaluated"] = spread([i.get("prometheus_active_at_s") for i in rows])
        q, p = summary[kind]["qbfd"]["median_s"], summary[kind]["prometheus"]["median_s"]
        summary[kind]["qbfd_vs_prometheus"] = q / p if q is not None and p else None
        summary[kind]["target_met"] = bool(q is not None and q <= TARGETS["median_s"] and (p is None or q < p))
    return summary


# ------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.detection", description=__doc__.splitlines()[0])
    parser.add_argument("--injections", type=int, default=None,
                        help="injections of each failure type (default 30, 2 with --quick)")
    parser.add_argument("--slots", type=int, default=None, help="simulated components (default 8, 4 with --quick)")
    parser.add_argument("--settle", type=float, default=35.0,
                        help="seconds a component runs after a (re)start before it may fail (default 35: past the "
                             "diagnoser's 30 s warm-up and the fast checks' 30 s of history)")
    parser.add_argument("--timeout", type=float, default=20.0,
                        help="seconds after which an undiagnosed failure is missed")
    parser.add_argument("--seed", type=int, default=1, help="seed of the order of the failures and of their moments")
    parser.add_argument("--rules", type=Path, default=RULES, help="the baseline's alert rules")
    parser.add_argument("--quick", action="store_true", help="a smoke test: 2 injections of each type on 4 components")
    parser.add_argument("--results", type=Path, default=RESULTS,
                        help="results file (merged; default bench/results.json)")
    args = parser.parse_args(argv)
    args.injections = args.injections if args.injections is not None else (2 if args.quick else 30)
    args.slots = args.slots if args.slots is not None else (4 if args.quick else 8)
    if args.injections < 1 or args.slots < 1 or not args.settle >= 0 or not args.timeout > 0:
        parser.error("--injections and --slots must be >= 1, --settle >= 0, --timeout > 0")
    command = " ".join(["python -m qbfd.bench.detection", *(sys.argv[1:] if argv is None else argv)])

    exporter_binary = debian_binary(EXPORTER_PACKAGE, EXPORTER_PACKAGE)
    prometheus_binary = debian_binary("prometheus", "prometheus")
    promtool = debian_binary("prometheus", "promtool")
    checked = subprocess.run([promtool, "check", "rules", str(args.rules)], capture_output=True, text=True, timeout=120)
    if checked.returncode != 0:
        raise SystemExit(f"promtool check rules {args.rules}: {checked.stdout}{checked.stderr}")
    rng = random.Random(args.seed)
    schedule = [kind for kind in FAILURE_KINDS for _ in range(args.injections)]
    rng.shuffle(schedule)

    with tempfile.TemporaryDirectory(prefix="qbfd-bench-detection-") as tmp:
        workdir = Path(tmp)
        procs = Processes(workdir)
        slots: list[Slot] = []
        try:
            endpoint = start_router(procs)
            procs.qbfd("diagnoser", "diagnoser", "--connect", endpoint, "--state-dir", str(workdir / "state"),
                       "--log-level", "WARNING")
            slots = [Slot(spec, workdir / f"{spec.name}.log", endpoint) for spec in slot_specs(args.slots)]
            for slot in slots:
                slot.log.touch()
                slot.start()
            watches = [a for s in slots for a in ("--watch", f"{s.name}={watch_selector(ROBOT, s.name)}",
                                                  "--topic", f"{s.name}=sim/{ROBOT}/{s.name}/out",
                                                  "--log", f"{s.name}={s.log}")]
            procs.qbfd("agent", "agent", "--robot", ROBOT, "--connect", endpoint, *watches, "--log-level", "WARNING")
            exporter = Exporter(exporter_binary, rf"qbfd\.sim\.component --robot {ROBOT} --name (?P<name>\S+)",
                                workdir).start(procs, "exporter")
            prometheus = Prometheus(prometheus_binary, promtool, workdir, [f"127.0.0.1:{exporter.port}"], args.rules)
            prometheus.start(procs)
            alerts = AlertPoller(prometheus.url)
            alerts.start()
            with open_session("client", connect=[endpoint]) as session:
                estimates = Estimates()
                subscriber = session.declare_subscriber(f"qbfd/{ROBOT}/*/estimate", estimates)
                print(f"{len(slots)} components warming up ({args.settle:g} s at least) ...", file=sys.stderr,
                      flush=True)
                injections = run_schedule(schedule, slots, estimates, alerts, args, rng)
                alarms = false_alarms(slots, estimates, alerts)
                subscriber.undeclare()
            alerts.stop()
            polls, poll_errors = alerts.polls, alerts.errors
        finally:
            for slot in slots:
                slot.kill()
            procs.stop()

    summary = summarise(injections)
    data = {
        "command": command,
        "seed": args.seed,
        "components": [s.name for s in slots],
        "settle_s": args.settle,
        "timeout_s": args.timeout,
        "unit": "seconds from the injection's signal to the first estimate with the right diagnosis (qbfd) or the "
                "first poll showing the right alert firing (prometheus: rate rules; prometheus_irate: irate rules)",
        "prometheus": {"scrape_interval_s": 1.0, "evaluation_interval_s": 1.0, "alert_poll_s": ALERT_POLL,
                       "rules": str(args.rules.name), "polls": polls, "poll_errors": poll_errors},
        # the machine is shared: how busy it was when the run ended (1, 5, 15 minutes)
        "load_average": list(os.getloadavg()),
        "per_type": summary,
        "false_alarms": alarms,
        "injections": injections,
        "targets": TARGETS,
        "targets_met": all(summary[k]["target_met"] for k in FAILURE_KINDS),
    }
    path = record("detection", data, args.results)
    print_report(data, path)
    return 0


def run_schedule(schedule: list[str], slots: list[Slot], estimates: Estimates, alerts: AlertPoller,
                 args: argparse.Namespace, rng: random.Random) -> list[dict[str, Any]]:
    """Each failure of ``schedule`` in turn, into the component that has waited healthy longest."""
    injections = []
    for number, kind in enumerate(schedule, 1):
        while True:
            # the longest wait: the start-up of every component, the diagnoser's warm-up and the settling
            ready = wait_until(lambda: [s for s in slots if healthy(s, estimates, alerts, args.settle)],
                               args.settle + 180, "a healthy, settled component", interval=0.05)
            slot = min(ready, key=lambda s: s.started)
            moment = time.monotonic() + rng.uniform(0.0, 1.0)
            wait_until(lambda: time.monotonic() >= moment, 5, "the moment of the injection", interval=0.01)
            if healthy(slot, estimates, alerts, args.settle):
                break  # else it turned unhealthy meanwhile (a false alarm): choose again
        slot.healthy.append((slot.started + args.settle, time.monotonic()))
        found = inject(slot, kind, estimates, alerts, args.timeout)
        injections.append(found)
        print(f"  {number:3d}/{len(schedule)} {kind:<12} {slot.name:<12} " + "  ".join(
            f"{side} {'missed' if v is None else f'{v:.2f} s'}" for side, v in found["latency_s"].items()),
            file=sys.stderr, flush=True)
        slot.kill()  # and started again, as its supervisor would
        slot.start()
        slot.restarts += 1
    return injections


def print_report(data: dict[str, Any], path: Path) -> None:
    names = {"qbfd": "qbfd (diagnosis)", "qbfd_error": "qbfd (ERROR level)",
             "prometheus": "Prometheus, rate rules", "prometheus_evaluated": "  (by activeAt)",
             "prometheus_irate": "Prometheus, irate rules"}
    rows: list[list[Any]] = [["failure", "side", "injections", "median s", "p95 s", "min s", "max s", "missed"]]
    for kind, per in data["per_type"].items():
        for side in ("qbfd", "qbfd_error", "prometheus", "prometheus_evaluated", "prometheus_irate"):
            f = per[side]
            rows.append([kind, names[side], per["injections"], _num(f["median_s"]), _num(f["p95_s"]),
                         _num(f["min_s"]), _num(f["max_s"]), f["missed"]])
    print(f"detection latency over {len(data['injections'])} injections into {len(data['components'])} simulated "
          f"components, qbfd and the Prometheus baseline side by side (from the injection's signal; load average "
          f"{data['load_average'][1]:.1f} over the last 5 minutes)")
    print(table(rows))
    alarms = data["false_alarms"]
    print(f"false alarms over {alarms['healthy_s']:.0f} s of healthy, settled components: " + ", ".join(
        f"{names[k]} {v}" for k, v in alarms["counts"].items()))
    met = "met" if data["targets_met"] else "NOT met"
    print(f"target ({met}): qbfd's median at most {TARGETS['median_s']:g} s for each type and below the Prometheus "
          f"baseline's (rate rules); written to {path}")


def _num(value: float | None) -> Any:
    return "missed" if value is None else value


if __name__ == "__main__":
    sys.exit(main())
