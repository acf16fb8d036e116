"""Measure what real component processes look like in each state, on this machine.

::

    python -m qbfd.sim.measure --out sim/fixtures/process_states.json [--seconds-per-state 25]

For every configuration in :data:`CONFIGURATIONS` and every failure kind of
:mod:`qbfd.sim.component`, a fresh component process is started (peer mode on a
free loopback port; this script's own zenoh peer session connects to it, no
router), observed in normal operation, then the failure is injected through
the component's control topic and the process is observed in the failed
state. Once per second the script records, over the second just ended:

``cpu``           ``psutil.Process.cpu_percent``: percent of one core (all threads)
``memory``        resident set size, MiB
``threads``       ``psutil.Process.num_threads``
``msg_rate``      messages per second received on the component's out topic
``console_rate``  lines per second read from the component's stdout pipe
``alive``         1 while the process exists, 0 once it has ended

The first ``WARMUP_S`` seconds after an injection are not steady and are
left out of the statistics, and so are the first ``SETTLE_S`` seconds after
a process start: zenoh's runtime retires one idle thread about 10 s after
the session opens, and a component that fails after hours of operation has
long settled. Normal operation (state ``ok`` in the fixture, as in the
models) is pooled over the pre-injection phases of the three processes of a
configuration, each ``SETTLE_S + ceil(S / 3)`` seconds long, so that it has
about as many steady samples as a failure state (``S`` seconds, warm-up
included) and includes process-to-process variation. A crashed process is
observed for ``min(S, CRASH_OBSERVE_S)`` seconds only: nothing about it
changes any more. Once the process is gone, CPU, memory and threads are not
observable; they are recorded as absent (``n = 0``), not as zero.

Each configuration's entry also holds what its options predict for normal
operation (message and console rates, CPU of the work alone) and, per
failure, the lags after the injection.

The injection happens right after a sample, so the first post-injection
sample window starts at the injection; the lag to zero rates therefore has
a resolution of one sample period. The exact times of the last message and
the last console line relative to the injection are recorded too.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.metadata
import json
import math
import os
import platform
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil

from qbfd.sim.component import FAILURE_KINDS
from qbfd.sim.harness import ComponentProcess, TopicWatch, loopback_endpoint, observer_session

__all__ = ["CONFIGURATIONS", "OBSERVATIONS", "main", "measure_configuration", "summarise"]

#: Component configurations measured: name -> sim.component options.
CONFIGURATIONS: dict[str, dict[str, float | int]] = {
    # A light driver: fast, little work, prints a status line every 4th cycle.
    "sensor": {"rate": 20, "threads": 1, "work-ms": 2, "print-every": 4},
    # A heavier processing stage: slower, work spread over three threads.
    "perception": {"rate": 10, "threads": 3, "work-ms": 20, "print-every": 1},
}

OBSERVATIONS = ("cpu", "memory", "threads", "msg_rate", "console_rate", "alive")
UNITS = {
    "cpu": "percent of one core, all threads, over the sample period (resolution ~1 %: 10 ms clock ticks)",
    "memory": "MiB resident set size",
    "threads": "count",
    "msg_rate": "messages per second on sim/<robot>/<name>/out",
    "console_rate": "stdout lines per second",
    "alive": "1 process exists, 0 process gone",
}
#: Name of the failure-free state, as in the models (``common.model``: ``ok_state``).
OK_STATE = "ok"
ROBOT = "measure"
SAMPLE_PERIOD_S = 1.0
WARMUP_S = 3
SETTLE_S = 11
CRASH_OBSERVE_S = 6
START_TIMEOUT_S = 15.0


@dataclass
class Window:
    """One sample: observations over ``[start, end)`` (monotonic seconds)."""

    start: float
    end: float
    values: dict[str, float | None]


@dataclass
class Run:
    """One process: its samples, the injection time and what followed."""

    windows: list[Window] = field(default_factory=list)
    # Number of windows before the injection; windows[normal_count:] follow it.
    normal_count: int = 0
    injected: float = 0.0
    returncode: int | None = None
    eof: float | None = None
    last_message: float | None = None
    last_line: float | None = None


def _component_args(options: dict[str, float | int], name: str, endpoint: str) -> list[str]:
    args = ["--robot", ROBOT, "--name", name, "--listen", endpoint]
    for option, value in options.items():
        args += [f"--{option}", f"{value:g}"]
    return args


def _sample(proc: psutil.Process, component: ComponentProcess, watch: TopicWatch, start: float) -> Window:
    values: dict[str, float | None] = dict.fromkeys(OBSERVATIONS)
    alive = component.alive()
    if alive:
        try:
            with proc.oneshot():
                values["cpu"] = proc.cpu_percent(None)
                values["memory"] = proc.memory_info().rss / 2**20
                values["threads"] = float(proc.num_threads())
        except psutil.NoSuchProcess:
            alive = False
            values["cpu"] = values["memory"] = values["threads"] = None
    end = time.monotonic()
    length = end - start
    values["msg_rate"] = watch.count(start, end) / length
    values["console_rate"] = component.line_count(start, end) / length
    values["alive"] = 1.0 if alive else 0.0
    return Window(start, end, values)


def _observe_process(options: dict[str, float | int], name: str, kind: str, normal_s: int, failed_s: int) -> Run:
    """One fresh process: ``normal_s`` samples, inject ``kind``, ``failed_s`` samples."""
    endpoint = loopback_endpoint()
    component = ComponentProcess(_component_args(options, name, endpoint), robot=ROBOT, name=name)
    run = Run()
    try:
        if not component.wait_first_line(START_TIMEOUT_S):
            raise RuntimeError(f"{component.command}: no console line within {START_TIMEOUT_S} s")
        session = observer_session(connect=endpoint)
        try:
            watch = TopicWatch(session, component.out_key)
            deadline = time.monotonic() + START_TIMEOUT_S
            while watch.count() == 0:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{component.out_key}: no message within {START_TIMEOUT_S} s")
                time.sleep(0.01)
            proc = psutil.Process(component.pid)
            proc.cpu_percent(None)  # starts psutil's CPU interval
            run.normal_count = normal_s
            ready = start = time.monotonic()
            for k in range(1, normal_s + failed_s + 1):
                time.sleep(max(0.0, ready + k * SAMPLE_PERIOD_S - time.monotonic()))
                window = _sample(proc, component, watch, start)
                run.windows.append(window)
                start = window.end
                if k == normal_s:
                    run.injected = time.monotonic()
                    session.put(component.control_key, kind)
            run.last_message = watch.last_arrival()
            run.last_line = component.last_line_time()
        finally:
            session.close()
    finally:
        component.kill()
        run.returncode = component.proc.returncode if kind == "crash" else None
        run.eof = component.eof_time
    return run


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "mean": None, "std": None, "min": None, "p05": None, "median": None, "p95": None, "max": None}
    a = np.asarray(values, dtype=float)
    p05, median, p95 = np.percentile(a, [5, 50, 95])
    return {
        "n": int(a.size),
        "mean": _round(a.mean()),
        # Sample standard deviation (ddof = 1); 0 for a single sample.
        "std": _round(a.std(ddof=1) if a.size > 1 else 0.0),
        "min": _round(a.min()),
        "p05": _round(p05),
        "median": _round(median),
        "p95": _round(p95),
        "max": _round(a.max()),
    }


def _round(x: float) -> float:
    return float(f"{float(x):.4g}")


def summarise(windows: list[Window]) -> dict[str, dict[str, float | int | None]]:
    """Statistics of every observation over ``windows``, absent values left out."""
    return {
        obs: _stats([w.values[obs] for w in windows if w.values[obs] is not None]) for obs in OBSERVATIONS
    }


def _relative(t: float | None, origin: float) -> float | None:
    return None if t is None else round(t - origin, 3)


def _lag(run: Run, kind: str) -> dict[str, object]:
    after = run.windows[run.normal_count :]
    zero = next(
        (w for w in after if w.values["msg_rate"] == 0 and w.values["console_rate"] == 0), None
    )
    lag: dict[str, object] = {
        "rates_zero_after_s": None if zero is None else round(zero.end - run.injected, 3),
        "last_message_after_s": _relative(run.last_message, run.injected),
        "last_console_line_after_s": _relative(run.last_line, run.injected),
    }
    if kind == "crash":
        gone = next((w for w in after if w.values["alive"] == 0), None)
        lag["alive_zero_after_s"] = None if gone is None else round(gone.end - run.injected, 3)
        lag["stdout_eof_after_s"] = _relative(run.eof, run.injected)
        lag["returncode"] = run.returncode
        rc = run.returncode
        lag["exit_signal"] = _signal_name(-rc) if rc is not None and rc < 0 else None
    return lag


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


def measure_configuration(name: str, options: dict[str, float | int], seconds_per_state: int) -> dict[str, object]:
    """All states of one configuration: statistics per state and injection lags."""
    normal_s = SETTLE_S + math.ceil(seconds_per_state / len(FAILURE_KINDS))
    normal: list[Window] = []
    states: dict[str, object] = {}
    lags: dict[str, object] = {}
    for kind in FAILURE_KINDS:
        failed_s = min(seconds_per_state, CRASH_OBSERVE_S) if kind == "crash" else seconds_per_state
        _progress(f"{name}: {kind} ({normal_s} s normal + {failed_s} s failed)")
        run = _observe_process(options, name, kind, normal_s, failed_s)
        # Window i covers second i of its phase: skipping k windows skips k seconds.
        normal += run.windows[SETTLE_S : run.normal_count]
        failed = run.windows[run.normal_count + WARMUP_S :]
        states[kind] = summarise(failed)
        lags[kind] = _lag(run, kind)
    return {
        "component_args": _component_args(options, name, "tcp/127.0.0.1:<free port>"),
        "expected_normal": {
            "msg_rate": options["rate"],
            "console_rate": options["rate"] / options["print-every"],
            "cpu_work_percent": options["rate"] * options["work-ms"] / 10.0,
        },
        "states": {OK_STATE: summarise(normal), **states},
        "injection": lags,
    }


def _progress(text: str) -> None:
    print(f"sim.measure: {text}", file=sys.stderr, flush=True)


def _machine() -> dict[str, object]:
    return {
        "cpu_count": os.cpu_count(),
        "architecture": platform.machine(),
        "system": platform.system(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "psutil": psutil.__version__,
        "eclipse_zenoh": importlib.metadata.version("eclipse-zenoh"),
        "numpy": np.__version__,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Measure every configuration and write the fixture."""
    parser = argparse.ArgumentParser(prog="python -m qbfd.sim.measure", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("sim/fixtures/process_states.json"),
                        help="fixture to write (default sim/fixtures/process_states.json)")
    parser.add_argument("--seconds-per-state", type=int, default=25, metavar="S",
                        help="observation time of each state, warm-up included (default 25)")
    args = parser.parse_args(argv)
    if args.seconds_per_state < WARMUP_S + 2:
        parser.error(f"--seconds-per-state {args.seconds_per_state}: must be at least {WARMUP_S + 2}")
    started = time.monotonic()
    load_before = os.getloadavg()
    configurations = {
        name: measure_configuration(name, options, args.seconds_per_state) for name, options in CONFIGURATIONS.items()
    }
    duration = time.monotonic() - started
    fixture = {
        "metadata": {
            "description": "Observations of real sim.component processes in each state (see sim/measure.py).",
            "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "machine": _machine(),
            "load_average_1min_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
            "command": " ".join(["python -m qbfd.sim.measure", *(argv if argv is not None else sys.argv[1:])]),
            "seconds_per_state": args.seconds_per_state,
            "warmup_skipped_after_injection_s": WARMUP_S,
            "settle_skipped_after_start_s": SETTLE_S,
            "sample_period_s": SAMPLE_PERIOD_S,
            "crash_observed_s": min(args.seconds_per_state, CRASH_OBSERVE_S),
            "states": {OK_STATE: "normal operation", **{kind: f"after injecting {kind}" for kind in FAILURE_KINDS}},
            "ok_pooled_from": "the pre-injection phase of each of the failure runs",
            "statistics": "n, mean, sample std (ddof=1), min, p05, median, p95, max (numpy linear percentiles)",
            "absent_values": "cpu, memory and threads of a process that has ended are not observable: n = 0",
            "units": UNITS,
            "duration_s": round(duration, 1),
        },
        "configurations": configurations,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(fixture, indent=2) + "\n")
    _progress(f"wrote {args.out} in {duration:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
