"""The simulated robot: its failure schedule, and real injections and recovery over zenoh."""

from __future__ import annotations

import json
import time

import psutil

from qbfd.sim.robot import FAILURES, Schedule
from tests.live import client, qbfd_process, router, wait_for


def test_schedule_alternates_ok_and_each_failure_type_in_turn():
    """ok, then a failure, then ok; failure types and components come in turn, shifted by the offset."""
    s = Schedule(["a", "b", "c", "d"], state_seconds=30, offset=0, start_after=10)
    assert s.at(5) is None  # before the start
    assert s.at(10 + 15) is None  # first state: ok
    assert s.at(10 + 45) == ("a", "deadlock")
    assert s.at(10 + 75) is None
    assert s.at(10 + 105) == ("b", "endless_loop")
    assert s.at(10 + 165) == ("c", "crash")
    assert s.at(10 + 225) == ("d", "deadlock")
    shifted = Schedule(["a", "b", "c", "d"], state_seconds=30, offset=1)
    assert shifted.at(45) == ("b", "endless_loop")
    seen = {Schedule(["a"], 1.0).at(k + 1.5)[1] for k in range(0, 12, 2)}
    assert seen == set(FAILURES)


def test_robot_injects_real_failures_and_recovers_with_a_new_process():
    """A deadlock stops the component's messages while its process lives; recover restarts it (new pid); truth follows."""
    with router() as endpoint, client(endpoint) as session:
        truth, messages = {}, []
        subs = [
            session.declare_subscriber(
                "sim/r1/*/truth",
                lambda s: truth.__setitem__(str(s.key_expr).split("/")[2], json.loads(s.payload.to_string())["state"]),
            ),
            session.declare_subscriber("sim/r1/planner/out", lambda s: messages.append(time.monotonic())),
        ]
        with qbfd_process("sim", "robot", "--robot", "r1", "--connect", endpoint, "--run-dir", "out/test-sim") as robot:
            wait_for(lambda: len(truth) == 4 and len(messages) > 5, 20, "four components running")

            def planner():
                procs = [p for p in psutil.Process(robot.pid).children(recursive=True) if "planner" in p.cmdline()]
                return procs[0] if procs else None

            first = planner()
            assert first is not None
            with qbfd_process("sim", "inject", "r1", "planner", "deadlock", "--connect", endpoint) as inject:
                assert inject.wait(15) == 0
            wait_for(lambda: truth.get("planner") == "deadlock", 10, "truth says deadlock")
            n = len(messages)
            time.sleep(1.0)  # an observation window (not synchronisation): no message may arrive in it
            assert len(messages) - n <= 1 and first.is_running()
            with qbfd_process("sim", "inject", "r1", "planner", "recover", "--connect", endpoint) as inject:
                assert inject.wait(15) == 0
            wait_for(lambda: truth.get("planner") == "ok", 10, "truth back to ok")
            n = len(messages)
            wait_for(lambda: len(messages) > n + 3, 15, "messages again after recovery")
            second = planner()
            assert second is not None and second.pid != first.pid
            with qbfd_process("sim", "inject", "r1", "sensor", "crash", "--connect", endpoint) as inject:
                assert inject.wait(15) == 0
            wait_for(lambda: truth.get("sensor") == "crash", 10, "truth says crash")
        for s in subs:
            s.undeclare()
