"""The diagnoser as users run it: a real subprocess, a real router, observations over zenoh, answers to `zenoh get`."""

from __future__ import annotations

import time

import msgpack
import pytest

from qbfd.common import keys
from qbfd.common.client import query
from qbfd.common.schema import Estimate, FleetState, Observation, RobotState, encode
from tests.live import client, qbfd_process, router, wait_for

NORMAL = {"cpu": 20.0, "memory": 30e6, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}
DEADLOCK = {"cpu": 0.0, "memory": 30e6, "threads": 4.0, "msg_rate": 0.0, "console_rate": 0.0}


class FakeAgent:
    """Publishes observations for a few components, like an agent would (a test double for the agent only)."""

    def __init__(self, session, robot, components):
        self.session = session
        self.robot = robot
        self.components = components
        self.seq = {c: 0 for c in components}
        self.token = session.liveliness().declare_token(keys.agent_key(robot))

    def send(self, metrics_by_component, alive=True):
        for c in self.components:
            metrics = metrics_by_component.get(c, NORMAL)
            obs = Observation(
                robot=self.robot, component=c, seq=self.seq[c], t=time.time(), interval=0.2, alive=alive, metrics=metrics
            )
            self.seq[c] += 1
            self.session.put(keys.obs_key(self.robot, c), encode(obs))


def estimates(session, selector):
    return {k: m for k, m in query(session, selector, timeout=2.0) if isinstance(m, Estimate)}


@pytest.fixture
def live():
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--warmup", "2", "--stale-after", "2", "--log-level", "WARNING"
    ) as proc, client(endpoint) as session:
        yield endpoint, proc, session


def pump(agents, until, timeout, what, metrics=None, period=0.2):
    """Keep agents publishing until ``until()`` holds (polled with a deadline)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for a in agents:
            a.send(metrics or {})
        result = until()
        if result:
            return result
        time.sleep(period)  # publication period of the fake agents
    raise AssertionError(f"timed out after {timeout} s: {what}")


def test_estimates_states_and_wildcard_queries(live):
    """Components of two robots get estimates; a wildcard get returns exactly one robot's set; state and fleet answer."""
    _, proc, session = live
    r1 = FakeAgent(session, "r1", ["a", "b"])
    r2 = FakeAgent(session, "r2", ["c"])
    pump([r1, r2], lambda: len(estimates(session, "qbfd/*/*/estimate")) == 3, 20, "3 estimates")
    pump(
        [r1, r2],
        lambda: all(e.level == "OK" for e in estimates(session, "qbfd/*/*/estimate").values()),
        20,
        "all OK after warm-up",
    )
    got = estimates(session, "qbfd/r1/*/estimate")
    assert set(got) == {"qbfd/r1/a/estimate", "qbfd/r1/b/estimate"}
    states = {k: m for k, m in query(session, "qbfd/*/state") if isinstance(m, RobotState)}
    assert set(states) == {"qbfd/r1/state", "qbfd/r2/state"}
    assert states["qbfd/r1/state"].components == {"a": "OK", "b": "OK"}
    fleet = [m for _, m in query(session, keys.FLEET_KEY) if isinstance(m, FleetState)]
    assert len(fleet) == 1 and set(fleet[0].robots) == {"r1", "r2"}
    # published at least once a slice: five of them within a few seconds
    pump([r1, r2], lambda: len(query(session, "qbfd/r1/a/estimate?history=5")) == 5, 20, "5 estimates of a")
    history = [m for _, m in query(session, "qbfd/r1/a/estimate?history=5")]
    assert len(history) == 5 and all(isinstance(m, Estimate) and m.component == "a" for m in history)
    assert [m.t for m in history] == sorted(m.t for m in history)
    assert proc.poll() is None


def test_deadlock_is_diagnosed_and_robot_and_fleet_follow(live):
    """A component reporting deadlock readings is diagnosed deadlock; its robot and the fleet fail; recovery returns ok."""
    _, _, session = live
    r1 = FakeAgent(session, "r1", ["a", "b"])
    pump([r1], lambda: estimates(session, "qbfd/r1/a/estimate").get("qbfd/r1/a/estimate", None) and
         estimates(session, "qbfd/r1/a/estimate")["qbfd/r1/a/estimate"].level == "OK", 20, "warm-up done")
    pump(
        [r1],
        lambda: estimates(session, "qbfd/r1/a/estimate")["qbfd/r1/a/estimate"].diagnosis == "deadlock",
        10,
        "deadlock diagnosed",
        metrics={"a": DEADLOCK},
    )
    state = [m for _, m in query(session, "qbfd/r1/state") if isinstance(m, RobotState)][0]
    assert state.detection == "failure" and state.failed == ["a"]
    fleet = [m for _, m in query(session, keys.FLEET_KEY) if isinstance(m, FleetState)][0]
    assert fleet.level == "ERROR" and fleet.expected_failed > 0.5
    pump([r1], lambda: estimates(session, "qbfd/r1/a/estimate")["qbfd/r1/a/estimate"].diagnosis == "ok", 10, "recovered")


def test_poison_messages_do_not_kill_it_and_a_gone_agent_turns_stale(live):
    """Garbage, forged keys and mismatched payloads are refused; the service goes on; killing the agent's token makes STALE."""
    _, proc, session = live
    r1 = FakeAgent(session, "r1", ["a"])
    pump([r1], lambda: "qbfd/r1/a/estimate" in estimates(session, "qbfd/r1/*/estimate"), 20, "first estimate")
    for payload in (b"", b"\xc1", msgpack.packb({"v": 1, "robot": "r1"}), msgpack.packb([1] * 100), b"\x91" * 5000):
        session.put(keys.obs_key("r1", "a"), payload)
    # a payload that claims to be another component than its key
    wrong = Observation(robot="r1", component="zzz", seq=0, t=time.time(), interval=1.0, alive=True, metrics=NORMAL)
    session.put(keys.obs_key("r1", "a"), encode(wrong))
    pump([r1], lambda: estimates(session, "qbfd/r1/a/estimate")["qbfd/r1/a/estimate"].level == "OK", 20, "still OK")
    assert "qbfd/r1/zzz/estimate" not in estimates(session, "qbfd/r1/*/estimate")
    assert proc.poll() is None
    r1.token.undeclare()
    gone = wait_for(
        lambda: (e := estimates(session, "qbfd/r1/a/estimate")["qbfd/r1/a/estimate"]).level == "STALE" and e,
        5,
        "STALE after the agent's token went",
    )
    assert gone.message == "agent gone"  # the liveliness token, not the stale-after timeout
