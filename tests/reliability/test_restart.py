"""Restarts of the diagnoser against real processes on loopback: what it learned and believes survives.

A router on a free port, a simulated robot of four real component
processes, a real agent watching them, and a real diagnoser with a state
directory of the test's. A real deadlock is injected into the planner; the
diagnoser is killed (SIGKILL, once the periodic save holds the deadlock)
and started again, then stopped (SIGTERM) and started again. Measured from
the start of each new diagnoser process: until ``zenoh get`` answers every
component, and until every component has an estimate from new evidence.
Read throughout: the planner is never anything but deadlocked, the healthy
components never warm up again and read OK, and once the planner recovers
it reads OK, so its baseline was not learned from the deadlock. Then
``qbfd baseline reset`` as a user types it.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from qbfd.common.client import query
from qbfd.common.schema import Estimate
from qbfd.diagnoser import state
from tests.live import ROOT, Received, client, qbfd_process, router, stop_group, wait_for
from tests.test_e2e import COMPONENTS, RECOVERY_BOUND, agent_args, inject

pytestmark = pytest.mark.slow

ROBOT = "r1"
FAILING = "planner"
HEALTHY = [c for c in COMPONENTS if c != FAILING]
WARMUP = 6.0
#: from the start of a new diagnoser process until every component has an estimate from new evidence
SERVED_BOUND = 3.0


@dataclass
class Robot:
    endpoint: str
    session: zenoh.Session
    received: Received
    run_dir: Path


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Robot]:
    """A router, the simulated robot r1 and its agent (sampling every 0.5 to 1 s), and a viewer subscribed to its estimates."""
    run_dir = tmp_path_factory.mktemp("restart")
    with router() as endpoint, qbfd_process(
        "sim", "robot", "--robot", ROBOT, "--connect", endpoint, "--run-dir", str(run_dir)
    ), qbfd_process(*agent_args(ROBOT, endpoint, run_dir)), client(endpoint) as session:
        received = Received()
        sub = session.declare_subscriber(f"qbfd/{ROBOT}/*/estimate", received)
        try:
            yield Robot(endpoint, session, received, run_dir)
        finally:
            sub.undeclare()


def start_diagnoser(r: Robot, state_dir: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "qbfd", "diagnoser", "--connect", r.endpoint, "--warmup", str(WARMUP),
         "--stale-after", "4", "--state-dir", str(state_dir), "--log-level", "WARNING"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )


def answers(r: Robot) -> dict[str, Estimate]:
    return {m.component: m for _, m in query(r.session, f"qbfd/{ROBOT}/*/estimate", timeout=1.0) if isinstance(m, Estimate)}


def diagnosed(r: Robot, since: float) -> dict[str, Estimate] | None:
    """The latest estimate of each component received since ``since``, once all are as expected: planner deadlocked, the others OK."""
    latest = {e.component: e for e in r.received.after(since)}
    fine = (
        set(latest) == set(COMPONENTS)
        and latest[FAILING].diagnosis == "deadlock"
        and all(latest[c].level == "OK" and latest[c].posterior for c in HEALTHY)
    )
    return latest if fine else None


def restart(r: Robot, old: subprocess.Popen, sig: signal.Signals, state_dir: Path) -> tuple[subprocess.Popen, float, float]:
    """Stop ``old`` with ``sig``, start a new diagnoser; returns it and the seconds until get answers and until fresh estimates of every component."""
    before = (state_dir / state.FILE_NAME).stat().st_ino  # each save is a new file renamed over the old
    os.killpg(old.pid, sig)
    assert old.wait(10) == (0 if sig == signal.SIGTERM else -signal.SIGKILL)
    if sig == signal.SIGTERM:  # it saved what it had when it stopped
        assert (state_dir / state.FILE_NAME).stat().st_ino != before
    started = time.monotonic()
    wall = time.time()
    new = start_diagnoser(r, state_dir)
    # stamped by the new process: restored, re-stamped, published
    wait_for(lambda: set(got := answers(r)) == set(COMPONENTS) and all(e.t >= wall for e in got.values()),
             10, "zenoh get answering every component", interval=0.02)
    answered = time.monotonic() - started

    def fresh() -> bool:
        latest = {e.component: e for e in r.received.after(started) if e.evidence_t and e.evidence_t > wall}
        return set(latest) == set(COMPONENTS)

    wait_for(fresh, 10, "an estimate from new evidence of every component", interval=0.02)
    served = time.monotonic() - started
    since = r.received.after(started)
    # the failing one stayed failing, the healthy ones never warmed up again
    assert all(e.diagnosis == "deadlock" and e.detection == "failure" for e in since if e.component == FAILING), since
    assert not [e for e in since if e.component in HEALTHY and (not e.posterior or "warming up" in e.message)]
    assert diagnosed(r, started), {e.component: (e.level, e.diagnosis) for e in since}
    return new, answered, served


def test_a_restarted_diagnoser_keeps_baselines_and_beliefs(robot, tmp_path, record_property):
    """After SIGKILL and after SIGTERM, the new diagnoser serves every component within 3 s, the deadlock still diagnosed, the others OK without warm-up."""
    r = robot
    state_dir = tmp_path / "state"
    path = state_dir / state.FILE_NAME
    first = start_diagnoser(r, state_dir)
    procs = [first]
    try:
        t0 = time.monotonic()
        wait_for(lambda: diagnosed_ok(r, t0), 40, "every component warmed up and OK", interval=0.2)
        inject(r.endpoint, ROBOT, FAILING, "deadlock")
        t1 = time.monotonic()
        wait_for(lambda: diagnosed(r, t1), 20, "the planner's deadlock diagnosed", interval=0.2)

        def saved_deadlock() -> bool:
            try:
                saved = state.load(path)
            except state.StateError:
                return False
            return any(c.component == FAILING and c.estimate and c.estimate.diagnosis == "deadlock" for c in saved.components)

        wait_for(saved_deadlock, state.SAVE_EVERY + 5, "the deadlock in the state file", interval=0.2)
        second, answered_kill, served_kill = restart(r, first, signal.SIGKILL, state_dir)
        procs.append(second)
        third, answered_term, served_term = restart(r, second, signal.SIGTERM, state_dir)
        procs.append(third)
        for name, value in (("get_after_sigkill_s", answered_kill), ("served_after_sigkill_s", served_kill),
                            ("get_after_sigterm_s", answered_term), ("served_after_sigterm_s", served_term)):
            record_property(name, round(value, 3))
        print(f"after SIGKILL: get answers {answered_kill:.2f} s, fresh estimates {served_kill:.2f} s; "
              f"after SIGTERM: {answered_term:.2f} s, {served_term:.2f} s")
        assert served_kill < SERVED_BOUND and served_term < SERVED_BOUND
        # recovered, it reads ok: the baseline in use is the one learned before the deadlock
        inject(r.endpoint, ROBOT, FAILING, "recover")
        t2 = time.monotonic()
        wait_for(lambda: (e := latest(r, t2, FAILING)) and e.level == "OK", RECOVERY_BOUND, "the planner OK again", interval=0.2)
    finally:
        for p in procs:
            stop_group(p)


def diagnosed_ok(r: Robot, since: float) -> bool:
    latest = {e.component: e for e in r.received.after(since)}
    return set(latest) == set(COMPONENTS) and all(e.level == "OK" and e.posterior for e in latest.values())


def latest(r: Robot, since: float, component: str) -> Estimate | None:
    got = r.received.after(since, component)
    return got[-1] if got else None


def qbfd_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qbfd", *args], cwd=ROOT, capture_output=True, text=True, timeout=30)


def test_baseline_reset_learns_again_while_the_model_goes_on(robot, tmp_path, record_property):
    """`qbfd baseline reset r1/sensor` says what it did; the sensor stays diagnosed, learns anew, then reads OK on its new baseline."""
    r = robot
    with qbfd_process("diagnoser", "--connect", r.endpoint, "--warmup", str(WARMUP), "--stale-after", "4",
                      "--state-dir", str(tmp_path / "state"), "--log-level", "WARNING"):
        t0 = time.monotonic()
        wait_for(lambda: diagnosed_ok(r, t0), 40, "every component warmed up and OK", interval=0.2)
        done = qbfd_cli("baseline", "reset", f"{ROBOT}/sensor", "--connect", r.endpoint)
        record_property("reset_output", done.stdout.strip())
        print(f"qbfd baseline reset {ROBOT}/sensor: exit {done.returncode}: {done.stdout.strip()}")
        assert done.returncode == 0, done.stderr
        assert done.stdout.startswith(f"baseline of {ROBOT}/sensor reset: the current model diagnoses"), done.stdout
        t1 = time.monotonic()
        learning = wait_for(lambda: (e := latest(r, t1, "sensor")) and "learning a new baseline" in e.message and e,
                            5, "the sensor learning a new baseline", interval=0.1)
        assert learning.level == "OK" and learning.posterior  # never blind meanwhile
        wait_for(lambda: (e := latest(r, t1, "sensor")) and e.level == "OK" and not e.message
                 and time.monotonic() - t1 >= WARMUP, WARMUP + 15, "the new baseline in use", interval=0.2)
        assert all(e.posterior and e.level == "OK" for e in r.received.after(t1, "sensor"))
        unknown = qbfd_cli("baseline", "reset", f"{ROBOT}/nosuch", "--connect", r.endpoint)
        assert unknown.returncode == 1 and f"no component {ROBOT}/nosuch is known" in unknown.stderr, unknown
        wildcard = qbfd_cli("baseline", "reset", f"{ROBOT}/*", "--connect", r.endpoint)
        assert wildcard.returncode == 2 and "'*'" in wildcard.stderr


def test_a_corrupt_state_file_is_moved_aside_and_the_diagnoser_starts_fresh(robot, tmp_path):
    """Random bytes in diagnoser.state: the diagnoser logs the file, moves it aside, diagnoses from a warm-up and saves anew."""
    r = robot
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    path = state_dir / state.FILE_NAME
    path.write_bytes(random.Random(9).randbytes(4096))
    log_path = tmp_path / "diagnoser.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "qbfd", "diagnoser", "--connect", r.endpoint, "--warmup", str(WARMUP),
             "--state-dir", str(state_dir), "--log-level", "WARNING"],
            cwd=ROOT, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
        )
    try:
        t0 = time.monotonic()
        first = wait_for(lambda: r.received.after(t0), 15, "estimates from the new diagnoser", interval=0.1)
        assert "warming up" in first[0].message
        aside = list(state_dir.glob(f"{state.FILE_NAME}.bad-*"))
        assert len(aside) == 1 and aside[0].read_bytes() == random.Random(9).randbytes(4096)
        logged = log_path.read_text()
        assert f"{path}: not a qbfd state file" in logged and f"moved to {aside[0]}" in logged, logged
        wait_for(lambda: path.exists() and state.load(path).components, state.SAVE_EVERY + 10, "a new state file")
        assert proc.poll() is None
    finally:
        stop_group(proc)
