"""Record workload traces: programs, their agents, the load, and every observation with its truth.

One zenoh router runs in this process on a free loopback port; each program
gets a real ``qbfd agent`` subprocess connected to it, at the agent's
default sampling intervals; a subscriber on ``qbfd/<robot>/**/obs`` in this
process writes every observation as one JSON line, labelled with the phase
the program was in at the observation's source time. The programs run
concurrently, one driver thread each, through their own schedule of phases.

Trace lines (``traces/<program>.jsonl``) are in the trace format
(:mod:`qbfd.common.trace`, docs/traces.md) with the phase too::

    {"t": 1765790000.12, "robot": "workloads", "component": "redis", "seq": 17, "interval": 1.0,
     "obs": {"cpu": 0.4, ..., "alive": 1}, "truth": "ok", "phase": "steady"}

``traces/<program>.phases.json`` has the phases with their wall-clock start
and end, and what the load generator did.
"""

from __future__ import annotations

import json
import logging
import random
import signal
import subprocess
import sys
import threading
import time
from bisect import bisect_right
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from qbfd.common import keys
from qbfd.common.process import child_env
from qbfd.common.schema import decode_observation
from qbfd.common.trace import dumps, observation_line
from qbfd.common.transport import open_session
from qbfd.sim.workloads.base import FAILURES, HEALTHY, HEALTHY_PHASES, LoadCounters, Program, Server, run_phase
from qbfd.sim.workloads.base import loopback_port, wait_until

log = logging.getLogger("qbfd.workloads")

ROBOT = "workloads"
#: The first phase: steady traffic while the diagnoser learns its baseline (30 s by default).
WARMUP_PHASE = "warmup"


@dataclass(frozen=True)
class PhaseSpec:
    phase: str
    seconds: float

    @property
    def truth(self) -> str:
        return self.phase if self.phase in FAILURES else HEALTHY


#: A leak shows as steady growth over a minute or more, not in seconds: told
#: from a one-off step (a job that loads data once) only by lasting, it is
#: given this many failure lengths to be found in.
LEAK_FACTOR = 3


def schedule(
    failures: Sequence[str],
    *,
    healthy_seconds: float,
    seed: int,
    phase_seconds: float = 75.0,
    failure_seconds: float = 30.0,
    warmup_seconds: float = 45.0,
) -> list[PhaseSpec]:
    """Warm-up, then rounds of every healthy phase in a seeded order, a failure after every two.

    Ends once the healthy phases add up to ``healthy_seconds`` (the warm-up
    not counted) and every failure has happened at least once. A resource
    leak lasts :data:`LEAK_FACTOR` times ``failure_seconds``.
    """
    rng = random.Random(seed)
    phases = [PhaseSpec(WARMUP_PHASE, warmup_seconds)]
    healthy = 0.0
    n_failures = 0
    round_phases: list[str] = []
    # bounded: at most this many phases whatever the arguments
    for _ in range(10_000):
        if healthy >= healthy_seconds and n_failures >= len(failures):
            break
        if not round_phases:
            round_phases = list(HEALTHY_PHASES)
            rng.shuffle(round_phases)
        seconds = round(phase_seconds * rng.uniform(0.8, 1.2), 1)
        phases.append(PhaseSpec(round_phases.pop(), seconds))
        healthy += seconds
        if failures and len(phases) % 3 == 0:
            failure = failures[n_failures % len(failures)]
            phases.append(PhaseSpec(failure, failure_seconds * (LEAK_FACTOR if failure == "resource_leak" else 1)))
            n_failures += 1
    return phases


class Timeline:
    """The phases one program went through, with wall-clock starts (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.starts: list[float] = []
        self.phases: list[PhaseSpec] = []
        self.end: float | None = None

    def begin(self, spec: PhaseSpec) -> None:
        with self._lock:
            self.starts.append(time.time())
            self.phases.append(spec)

    def finish(self) -> None:
        with self._lock:
            self.end = time.time()

    def label(self, t: float) -> PhaseSpec | None:
        """The phase at wall time ``t``; the first one before it began, None after the end."""
        with self._lock:
            if not self.phases or (self.end is not None and t >= self.end):
                return None
            return self.phases[max(0, bisect_right(self.starts, t) - 1)]

    def as_json(self) -> list[dict[str, Any]]:
        with self._lock:
            ends = self.starts[1:] + [self.end if self.end is not None else time.time()]
            return [
                {"phase": p.phase, "truth": p.truth, "start": s, "end": e, "planned_seconds": p.seconds}
                for p, s, e in zip(self.phases, self.starts, ends)
            ]


class Recorder:
    """Writes every observation of the watched programs as a labelled JSON line."""

    def __init__(self, session: Any, traces: Path, timelines: dict[str, Timeline]):
        self.timelines = timelines
        self._lock = threading.Lock()
        self._files = {name: open(traces / f"{name}.jsonl", "w") for name in timelines}
        self.counts = {name: 0 for name in timelines}
        self.refused = 0
        self.seen: set[str] = set()  # components heard from, labelled or not
        self._subscriber = session.declare_subscriber(f"{keys.PREFIX}/{ROBOT}/**/obs", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            obs = decode_observation(sample.payload.to_bytes())
        except Exception:
            self.refused += 1
            return
        self.seen.add(obs.component)
        timeline = self.timelines.get(obs.component)
        spec = timeline.label(obs.t) if timeline is not None else None
        if spec is None:
            return  # before the agent was asked for, or after the program's last phase
        line = observation_line(obs, spec.truth, spec.phase)
        with self._lock:
            f = self._files.get(obs.component)
            if f is None or f.closed:
                return
            f.write(dumps(line))
            f.flush()
            self.counts[obs.component] += 1

    def close(self) -> None:
        self._subscriber.undeclare()
        with self._lock:
            for f in self._files.values():
                f.close()


def start_agent(program: Program, endpoint: str, run_dir: Path) -> Server:
    """A real ``qbfd agent`` subprocess watching ``program`` (default sampling intervals)."""
    command = [sys.executable, "-m", "qbfd", "agent", "--robot", ROBOT, "--connect", endpoint, *program.agent_args()]
    return Server(f"agent-{program.name}", command, run_dir / f"agent-{program.name}.log", env=child_env(signal.SIGKILL))


def drive(
    program: Program, phases: list[PhaseSpec], timeline: Timeline, seed: int, stop: threading.Event,
    counters: LoadCounters, errors: list[str],
) -> None:
    """One program's schedule, phase after phase (a driver thread)."""
    rng = random.Random(seed)
    try:
        for spec in phases:
            if stop.is_set():
                break
            timeline.begin(spec)
            log.info("%s: %s for %.0f s", program.name, spec.phase, spec.seconds)
            run_phase(program, spec.phase, spec.seconds, rng, counters, stop)
    except Exception as exc:
        errors.append(f"{program.name}: {type(exc).__name__}: {exc}")
        log.exception("%s: the driver failed", program.name)
        stop.set()
    finally:
        timeline.finish()


def record(
    programs: Sequence[type[Program]],
    out: Path,
    schedules: dict[str, list[PhaseSpec]],
    *,
    seed: int = 2014,
    first_obs_timeout: float = 30.0,
) -> dict[str, Any]:
    """Run every program through its schedule concurrently; traces into ``out/traces``.

    Every process started here (programs, agents) is stopped and reaped on
    the way out, also after an error or Ctrl-C.
    """
    out = out.resolve()  # the programs change directory; their paths must not depend on ours
    traces = out / "traces"
    traces.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    for cls in programs:
        cls.setup()
    timelines = {cls.name: Timeline() for cls in programs}
    counters = {cls.name: LoadCounters() for cls in programs}
    stop = threading.Event()
    errors: list[str] = []
    with ExitStack() as stack:
        endpoint = f"tcp/127.0.0.1:{loopback_port()}"
        session = open_session("router", connect=[], listen=[endpoint])
        stack.callback(session.close)
        recorder = Recorder(session, traces, timelines)
        stack.callback(recorder.close)
        instances: list[Program] = []
        for cls in programs:
            program = cls(run_dir)
            stack.callback(program.stop)
            program.start()
            instances.append(program)
        for program in instances:
            stack.callback(start_agent(program, endpoint, run_dir).stop)
        for program in instances:
            wait_until(lambda: program.name in recorder.seen, first_obs_timeout,
                       f"the first observation of {program.name} from its agent")
        threads = [
            threading.Thread(
                target=drive,
                args=(p, schedules[p.name], timelines[p.name], seed + i, stop, counters[p.name], errors),
                name=f"drive-{p.name}",
                daemon=True,
            )
            for i, p in enumerate(instances)
        ]
        for t in threads:
            t.start()
        try:
            for t in threads:
                while t.is_alive():
                    t.join(1.0)
        except KeyboardInterrupt:
            stop.set()
            for t in threads:
                t.join(30.0)
            raise
    summary: dict[str, Any] = {"robot": ROBOT, "errors": errors, "programs": {}}
    for cls in programs:
        name = cls.name
        phases = timelines[name].as_json()
        info = {
            "trace": str(traces / f"{name}.jsonl"),
            "observations": recorder.counts[name],
            "requests": counters[name].requests,
            "request_errors": counters[name].errors,
            "phases": phases,
        }
        (traces / f"{name}.phases.json").write_text(json.dumps(info, indent=1) + "\n")
        summary["programs"][name] = info
    return summary
