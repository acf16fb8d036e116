"""End to end with real processes: router, diagnoser, a simulated robot and an agent, real injected failures.

Bounds: a failure must be diagnosed (MAP) within DIAGNOSIS_BOUND seconds of its
injection and recovery must read ok within RECOVERY_BOUND seconds, with the
agent sampling every 0.5 to 1 s.
"""

from __future__ import annotations

import json
import os
import signal
import site
import subprocess
import sys
import time
import pytest

from qbfd.common.client import query
from qbfd.common.schema import Estimate, FleetState, RobotState
from qbfd.sim.robot import DEFAULT_COMPONENTS, watch_selector
from tests.live import ROOT, client, qbfd_process, router, stop_group, wait_for

DIAGNOSIS_BOUND = 8.0
RECOVERY_BOUND = 12.0
COMPONENTS = [c.name for c in DEFAULT_COMPONENTS]


def agent_args(robot, endpoint, run_dir, extra=()):
    args = ["agent", "--robot", robot, "--connect", endpoint, "--min-interval", "0.5", "--max-interval", "1.0"]
    for name in COMPONENTS:
        args += [
            "--watch", f"{name}={watch_selector(robot, name)}",
            "--topic", f"{name}=sim/{robot}/{name}/out",
            "--log", f"{name}={run_dir / robot / (name + '.log')}",
        ]
    return [*args, *extra]


def estimate(session, robot, component):
    for key, msg in query(session, f"qbfd/{robot}/{component}/estimate", timeout=2.0):
        if isinstance(msg, Estimate):
            return msg
    return None


def inject(endpoint, robot, component, command):
    with qbfd_process("sim", "inject", robot, component, command, "--connect", endpoint) as p:
        assert p.wait(15) == 0


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("e2e")
    with router() as endpoint:
        diag = subprocess.Popen(
            [sys.executable, "-m", "qbfd", "diagnoser", "--connect", endpoint, "--warmup", "6",
             "--stale-after", "4", "--log-level", "WARNING"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        robot = subprocess.Popen(
            [sys.executable, "-m", "qbfd", "sim", "robot", "--robot", "r1", "--connect", endpoint,
             "--run-dir", str(run_dir)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        agent = subprocess.Popen(
            [sys.executable, "-m", "qbfd", *agent_args("r1", endpoint, run_dir)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        try:
            with client(endpoint) as session:
                wait_for(
                    lambda: all(
                        (e := estimate(session, "r1", c)) is not None and e.posterior and e.diagnosis == "ok"
                        for c in COMPONENTS
                    ),
                    40,
                    "every component warmed up and ok",
                    interval=0.5,
                )
                yield endpoint, session, run_dir, {"diagnoser": diag, "robot": robot, "agent": agent}
        finally:
            for p in (agent, robot, diag):
                stop_group(p)


@pytest.mark.parametrize(
    "component, failure",
    [("planner", "deadlock"), ("perception", "endless_loop"), ("controller", "crash")],
)
def test_each_failure_type_is_diagnosed_and_recovery_returns_ok(system, component, failure):
    """A real failure is the MAP diagnosis within the bound, fails the robot and the fleet; recovery reads ok again."""
    endpoint, session, _, _ = system
    injected = time.monotonic()
    inject(endpoint, "r1", component, failure)
    wait_for(lambda: (e := estimate(session, "r1", component)) and e.diagnosis == failure, DIAGNOSIS_BOUND,
             f"{component} diagnosed {failure}", interval=0.2)
    assert time.monotonic() - injected <= DIAGNOSIS_BOUND
    state = [m for _, m in query(session, "qbfd/r1/state") if isinstance(m, RobotState)][0]
    assert state.detection == "failure" and component in state.failed
    fleet = [m for _, m in query(session, "qbfd/fleet") if isinstance(m, FleetState)][0]
    assert fleet.level == "ERROR" and fleet.robots["r1"] == "ERROR"
    others = [c for c in COMPONENTS if c != component]
    inject(endpoint, "r1", component, "recover")
    wait_for(lambda: (e := estimate(session, "r1", component)) and e.diagnosis == "ok" and e.level == "OK",
             RECOVERY_BOUND, f"{component} back to ok", interval=0.2)
    wait_for(lambda: all(estimate(session, "r1", c).diagnosis == "ok" for c in others), RECOVERY_BOUND,
             "others ok", interval=0.5)


def test_wildcard_get_returns_exactly_the_robots_components(system):
    """`qbfd get 'qbfd/r1/*/estimate' --json` returns one line per component of r1 and nothing else."""
    endpoint, _, _, _ = system
    proc = subprocess.run(
        [sys.executable, "-m", "qbfd", "get", "qbfd/r1/*/estimate", "--json", "--connect", endpoint],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert sorted(x["key"] for x in lines) == sorted(f"qbfd/r1/{c}/estimate" for c in COMPONENTS)
    table = subprocess.run(
        [sys.executable, "-m", "qbfd", "get", "qbfd/**", "--connect", endpoint],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )
    assert "fleet:" in table.stdout and "planner" in table.stdout and "r1" in table.stdout
    watch = subprocess.run(
        [sys.executable, "-m", "qbfd", "watch", "--once", "--connect", endpoint],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )
    assert watch.returncode == 0, watch.stderr
    assert "EVIDENCE AGE" in watch.stdout and all(c in watch.stdout for c in COMPONENTS)


def test_agent_watches_a_process_it_did_not_start_by_name(system, tmp_path):
    """A process started outside the agent, found by its process name, gets estimates; killed and restarted, it is found again."""
    endpoint, session, run_dir, _ = system
    exe = tmp_path / "qbfd-e2e-comp"
    exe.symlink_to(sys.executable)  # the process name (comm) is the name it is executed by
    # run through the symlink, python does not find its virtual environment by
    # itself: a sitecustomize adds its site-packages as site directories, so
    # that their .pth files (the editable install's import hook) run too
    hook = tmp_path / "site-hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        "import site\n" + "".join(f"site.addsitedir({p!r})\n" for p in site.getsitepackages())
    )
    env = {**os.environ, "PYTHONPATH": str(hook)}
    cmd = [str(exe), "-m", "qbfd.sim.component", "--robot", "r2", "--name", "solo", "--rate", "10", "--threads", "1",
           "--work-ms", "5", "--connect", endpoint]

    def start():
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)

    first = start()
    with qbfd_process("agent", "--robot", "r2", "--connect", endpoint, "--min-interval", "0.5", "--max-interval", "1.0",
                      "--watch", "solo=name:qbfd-e2e-comp", "--topic", "solo=sim/r2/solo/out"):
        try:
            wait_for(lambda: (e := estimate(session, "r2", "solo")) and e.posterior and e.diagnosis == "ok",
                     30, "solo watched by name and ok", interval=0.5)
            first.kill()
            first.wait()
            wait_for(lambda: (e := estimate(session, "r2", "solo")) and e.diagnosis == "crash", DIAGNOSIS_BOUND,
                     "killed process diagnosed as crash", interval=0.2)
            second = start()
            try:
                assert second.pid != first.pid
                wait_for(lambda: (e := estimate(session, "r2", "solo")) and e.diagnosis == "ok", RECOVERY_BOUND,
                         "restarted process (new pid) found again", interval=0.2)
            finally:
                second.kill()
                second.wait()
        finally:
            if first.poll() is None:
                first.kill()
                first.wait()


def test_killed_agent_turns_its_components_stale(system):
    """SIGKILL of the agent: its liveliness token goes and every component of its robot reads STALE.

    It kills the module's agent, so it comes last in this file.
    """
    _, session, _, procs = system
    agent = procs["agent"]
    os.killpg(agent.pid, signal.SIGKILL)
    agent.wait()
    wait_for(lambda: all((e := estimate(session, "r1", c)) and e.level == "STALE" for c in COMPONENTS), 10,
             "every r1 component STALE", interval=0.2)
    # the liveliness token said so, not the stale-after timeout
    assert all(estimate(session, "r1", c).message == "agent gone" for c in COMPONENTS)
    state = [m for _, m in query(session, "qbfd/r1/state") if isinstance(m, RobotState)][0]
    assert state.level == "STALE" and sorted(state.stale) == sorted(COMPONENTS)
