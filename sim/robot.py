"""A simulated robot: a small system of real component processes, with failures on command.

``qbfd sim robot --robot R`` starts four :mod:`qbfd.sim.component` processes that
form a pipeline, each publishing on its own zenoh key at its own rate, doing
real CPU work in a few threads and printing to its console::

    sensor (20 Hz) -> perception (10 Hz, 3 threads) -> planner (5 Hz, 2 threads) -> controller (20 Hz)

Each component's console output goes to ``<run-dir>/<robot>/<name>.log`` (the
agent counts its lines with ``--log``). The robot supervises its components:

* ``qbfd sim inject R COMPONENT deadlock|endless_loop|crash|recover`` puts the
  command on ``sim/<robot>/<component>/inject``; a failure is forwarded to the
  component (real deadlock, real endless loop, real SIGABRT), ``recover``
  kills the failed process and starts a fresh one, as a real recovery would.
* ``--schedule S`` alternates operation and each failure type, S seconds per
  state: ok, then one component fails (deadlock, endless loop and crash in
  turn, components in turn), then it is recovered, and so on.

Ground truth is published on ``sim/<robot>/<component>/truth`` (JSON
``{"state", "since", "t"}``) on every change and once a second, so live
correctness can be measured by anyone subscribed.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from qbfd.common import keys, transport
from qbfd.common.errors import ConfigError
from qbfd.common.process import child_env
from qbfd.common.trace import truth_key

log = logging.getLogger("qbfd.sim")

FAILURES = ("deadlock", "endless_loop", "crash")
COMMANDS = (*FAILURES, "recover")


@dataclass(frozen=True)
class ComponentSpec:
    name: str
    rate: float
    threads: int
    work_ms: float
    upstream: str | None = None
    print_every: int = 2


DEFAULT_COMPONENTS = (
    ComponentSpec("sensor", rate=20, threads=1, work_ms=2, print_every=4),
    ComponentSpec("perception", rate=10, threads=3, work_ms=20, upstream="sensor", print_every=1),
    ComponentSpec("planner", rate=5, threads=2, work_ms=10, upstream="perception", print_every=1),
    ComponentSpec("controller", rate=20, threads=1, work_ms=2, upstream="planner", print_every=4),
)


def inject_key(robot: str, component: str) -> str:
    return f"sim/{robot}/{component}/inject"


def component_command(robot: str, spec: ComponentSpec, connect: list[str]) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "qbfd.sim.component",
        "--robot",
        robot,
        "--name",
        spec.name,
        "--rate",
        str(spec.rate),
        "--threads",
        str(spec.threads),
        "--work-ms",
        str(spec.work_ms),
        "--print-every",
        str(spec.print_every),
        "--connect",
        connect[0],
    ]
    if spec.upstream:
        cmd += ["--listen-from", spec.upstream]
    return cmd


def watch_selector(robot: str, name: str) -> str:
    """The agent's selector that finds this component's process (and only it)."""
    return f"cmd:sim\\.component --robot {robot} --name {name} "


@dataclass
class Supervised:
    spec: ComponentSpec
    log_path: Path
    proc: subprocess.Popen | None = None
    state: str = "ok"
    since: float = field(default_factory=time.time)
    restarts: int = 0


class Robot:
    """Starts, fails, recovers and stops the components of one simulated robot."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        run_dir: Path,
        connect: list[str],
        components: tuple[ComponentSpec, ...] = DEFAULT_COMPONENTS,
    ):
        self.session = session
        self.robot = keys.validate_name(robot, "robot")
        self.connect = connect
        self.dir = run_dir / robot
        self.dir.mkdir(parents=True, exist_ok=True)
        self.components = {c.name: Supervised(c, self.dir / f"{c.name}.log") for c in components}
        self.lock = threading.Lock()
        self.commands: queue.Queue[tuple[str, str]] = queue.Queue()
        self._declared: list[Any] = []

    # -------------------------------------------------------------- processes
    def _start(self, sup: Supervised) -> None:
        out = open(sup.log_path, "a", buffering=1)
        sup.proc = subprocess.Popen(
            component_command(self.robot, sup.spec, self.connect),
            stdout=out,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            # a component in its own group is out of reach of a killpg of the
            # robot: the kernel kills it if the robot dies, however it dies
            env=child_env(signal.SIGKILL),
        )
        out.close()  # the child holds its own descriptor

    def _kill(self, sup: Supervised) -> None:
        proc = sup.proc
        if proc is None:
            return
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait()
        sup.proc = None

    def start(self) -> None:
        for sup in self.components.values():
            self._start(sup)
        for name in self.components:
            self._declared.append(
                self.session.declare_subscriber(inject_key(self.robot, name), self._on_inject)
            )
        self.publish_truth()

    def stop(self) -> None:
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:
                pass
        for sup in self.components.values():
            proc = sup.proc
            if proc is not None and proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 3.0
        for sup in self.components.values():
            if sup.proc is not None:
                try:
                    sup.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            self._kill(sup)

    # --------------------------------------------------------------- commands
    def _on_inject(self, sample: zenoh.Sample) -> None:
        """Runs on zenoh's thread: only queue the command; the main loop kills and spawns."""
        name = str(sample.key_expr).split("/")[2]
        self.commands.put((name, sample.payload.to_string().strip()))

    def handle_commands(self) -> None:
        """Carry out queued injections (on the main thread, which spawns every child)."""
        while True:
            try:
                name, command = self.commands.get_nowait()
            except queue.Empty:
                return
            try:
                self.command(name, command)
            except ConfigError as exc:
                log.warning("%s", exc)

    def command(self, name: str, command: str) -> None:
        if name not in self.components:
            raise ConfigError(f"robot {self.robot} has no component {name!r} (has {sorted(self.components)})")
        if command not in COMMANDS:
            raise ConfigError(f"unknown command {command!r}: expected one of {', '.join(COMMANDS)}")
        with self.lock:
            sup = self.components[name]
            if command == "recover":
                if sup.state == "ok" and sup.proc is not None and sup.proc.poll() is None:
                    return
                self._kill(sup)
                self._start(sup)
                sup.restarts += 1
                self._set(sup, "ok")
            else:
                if sup.state != "ok":
                    return  # one failure at a time (single fault)
                if sup.proc is not None and sup.proc.poll() is None:
                    self.session.put(f"sim/{self.robot}/{name}/control", command)
                self._set(sup, command)
        log.info("%s/%s: %s", self.robot, name, command)

    def _set(self, sup: Supervised, state: str) -> None:
        sup.state = state
        sup.since = time.time()
        self._put_truth(sup)

    def _put_truth(self, sup: Supervised) -> None:
        payload = json.dumps({"state": sup.state, "since": sup.since, "t": time.time()})
        self.session.put(truth_key(self.robot, sup.spec.name), payload)

    def publish_truth(self) -> None:
        with self.lock:
            for sup in self.components.values():
                self._put_truth(sup)

    def check_children(self) -> None:
        """A component that died without being told to is a crash, and says so in the truth."""
        with self.lock:
            for sup in self.components.values():
                if sup.proc is not None and sup.proc.poll() is not None and sup.state == "ok":
                    log.warning("%s/%s exited by itself (%s)", self.robot, sup.spec.name, sup.proc.returncode)
                    self._set(sup, "crash")


class Schedule:
    """Alternates operation and failures: ok, fail one component, ok (recovered), fail the next, ...

    Failure types come in turn (deadlock, endless loop, crash) and so do the
    components, offset by ``offset`` so that several robots fail different
    things at different times.
    """

    def __init__(self, components: list[str], state_seconds: float, offset: int = 0, start_after: float = 0.0):
        self.components = components
        self.state_seconds = state_seconds
        self.offset = offset
        self.start_after = start_after

    def at(self, elapsed: float) -> tuple[str, str] | None:
        """(component, failure) that should be failing ``elapsed`` seconds in, or None for all ok."""
        if elapsed < self.start_after:
            return None
        k = int((elapsed - self.start_after) // self.state_seconds)
        if k % 2 == 0:
            return None
        i = k // 2 + self.offset
        return self.components[i % len(self.components)], FAILURES[i % len(FAILURES)]


def run_inject(args: argparse.Namespace) -> int:
    keys.validate_name(args.robot, "robot")
    keys.validate_name(args.component, "component")
    session = transport.session_from_args(args)
    try:
        session.put(inject_key(args.robot, args.component), args.command)
    finally:
        session.close()
    print(f"sent {args.command} to {args.robot}/{args.component}")
    return 0


def run_robot(args: argparse.Namespace) -> int:
    connect = args.connect or [transport.DEFAULT_ENDPOINT]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = transport.open_session("client", connect=connect, config_file=args.zenoh_config)
    robot = Robot(session, args.robot, Path(args.run_dir), connect)
    schedule = (
        Schedule(list(robot.components), args.schedule, args.schedule_offset, args.schedule_start)
        if args.schedule
        else None
    )
    started = last_truth = time.monotonic()
    current: tuple[str, str] | None = None
    try:
        robot.start()
        print(f"robot {args.robot}: {', '.join(robot.components)} running; logs in {robot.dir}", flush=True)
        while not stop.wait(0.2):  # supervision period
            elapsed = time.monotonic() - started
            if args.duration is not None and elapsed >= args.duration:
                break
            if schedule is not None:
                wanted = schedule.at(elapsed)
                if wanted != current:
                    if current is not None:
                        robot.command(current[0], "recover")
                    if wanted is not None:
                        robot.command(*wanted)
                    current = wanted
            robot.handle_commands()
            robot.check_children()
            if time.monotonic() - last_truth >= 1.0:
                last_truth = time.monotonic()
                robot.publish_truth()
    finally:
        robot.stop()
        session.close()
    return 0
