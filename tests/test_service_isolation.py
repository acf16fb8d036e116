"""The diagnoser service's own isolation, with a session double that records puts (no router, no network):
one failing publication or periodic task never stops the others, errors are logged rate-limited, and robot
states are recombined only for robots whose components changed."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qbfd.common import keys
from qbfd.common.client import WatchView
from qbfd.common.logs import RateLimitedLog
from qbfd.common.schema import (
    MAX_MESSAGE_BYTES,
    FleetState,
    Observation,
    RobotState,
    decode_fleet_state,
    decode_robot_state,
    encode,
)
from qbfd.diagnoser import service as service_module
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.service import DiagnoserService

NORMAL = {"cpu": 20.0, "memory": 30e6, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}


class Publisher:
    def __init__(self, session, key):
        self.session, self.key = session, key

    def put(self, payload):
        if self.key in self.session.broken:
            raise RuntimeError(f"put on {self.key} failed")
        self.session.puts.append((self.key, payload))

    def undeclare(self):
        pass


class Session:
    """What the service asks of a zenoh session to publish: declare_publisher and put; some keys fail."""

    def __init__(self, broken=()):
        self.broken = set(broken)
        self.puts: list[tuple[str, bytes]] = []
        self.declared: set[str] = set()  # keys with a declared publisher

    def declare_publisher(self, key, **_options):
        self.declared.add(key)
        return Publisher(self, key)

    def put(self, key, payload, **_options):
        Publisher(self, key).put(payload)

    def keys_put(self):
        return {k for k, _ in self.puts}


def service_with(session, clock, **overrides):
    config = load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1, "stale_after": 30.0, **overrides})
    return DiagnoserService(session, config, clock=lambda: clock[0], wall=lambda: clock[0])


def feed(service, robot, component, seq, now):
    obs = Observation(robot=robot, component=component, seq=seq, t=now, interval=1.0, alive=True, metrics=NORMAL)
    service._handle("obs", keys.obs_key(robot, component), encode(obs), now)


def test_a_failing_publication_stops_none_of_the_others_and_is_logged_rate_limited(caplog):
    """r1's state cannot be put: r2's state, the fleet and every estimate still are; each failure is counted,
    only the first few are logged."""
    session = Session(broken={keys.state_key("r1")})
    clock = [1000.0]
    service = service_with(session, clock)
    caplog.set_level(logging.ERROR, logger="qbfd.diagnoser")
    for step in range(50):
        clock[0] += 1.0
        session.puts.clear()
        for robot in ("r1", "r2"):
            feed(service, robot, "a", step, clock[0])
        service._emit_states(clock[0])
        assert {keys.state_key("r2"), keys.FLEET_KEY, keys.estimate_key("r1", "a")} <= session.keys_put()
    assert service.counters.publish_errors == 50
    assert decode_fleet_state(service._latest[keys.FLEET_KEY]).robots.keys() == {"r1", "r2"}
    assert 1 <= len([r for r in caplog.records if "publishing on" in r.getMessage()]) <= 3


def test_names_seen_once_get_no_declared_publisher():
    """A component observed fewer than PUBLISHER_AFTER times (all a flood of invented names ever is) is put
    without a declared publisher, and so is the state of a robot with no other; from its PUBLISHER_AFTER-th
    observation on, its estimates and its robot's state have declared publishers."""
    session, clock = Session(), [1000.0]
    service = service_with(session, clock, publish_change=0.0)
    after = service_module.PUBLISHER_AFTER
    estimate = keys.estimate_key("real", "a")
    for i in range(50):
        feed(service, "ghosts", f"ghost{i}", 0, clock[0])
    for seq in range(after):
        clock[0] += 1.0
        feed(service, "real", "a", seq, clock[0])
        assert (estimate in session.declared) == (seq + 1 >= after)
    service._emit_states(clock[0])
    assert set(session.declared) == {estimate, keys.state_key("real"), keys.FLEET_KEY}
    put = session.keys_put()
    assert keys.estimate_key("ghosts", "ghost7") in put and keys.state_key("ghosts") in put


def test_a_failing_periodic_part_leaves_the_others_running(caplog):
    """Hints raising on every tick: estimates and states are still published each slice, the error logged rate-limited."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock, slice=0.02)
    feed(service, "r1", "a", 0, clock[0])
    calls = []

    def broken_hints(now, components=None):
        calls.append(now)
        raise RuntimeError("hints broke")

    service.engine.hints = broken_hints
    caplog.set_level(logging.ERROR, logger="qbfd.diagnoser")

    async def run():
        service._loop = asyncio.get_running_loop()
        service._stop = asyncio.Event()
        task = asyncio.create_task(service._tick())
        deadline = time.monotonic() + 10.0
        while len(calls) < 20 and time.monotonic() < deadline:
            clock[0] += 0.02
            await asyncio.sleep(0.01)  # the ticker's period is what the test waits on, the deadline decides
        service._stop.set()
        await task

    session.puts.clear()
    asyncio.run(run())
    assert len(calls) >= 20
    states = [k for k, _ in session.puts if k == keys.state_key("r1")]
    assert len(states) >= len(calls) - 1
    assert 1 <= len([r for r in caplog.records if "(hints)" in r.getMessage()]) <= 3


def three_robots_published(session, clock):
    """A service with robots r1, r2, r3 of one component each, their states published once."""
    service = service_with(session, clock)
    for robot in ("r1", "r2", "r3"):
        feed(service, robot, "c", 0, clock[0])
    service._emit_states(clock[0])
    return service


def test_robots_beyond_the_recombination_budget_wait_for_the_next_publication(monkeypatch):
    """With no time for more than one robot per publication, the others keep their last state, re-stamped, and
    are recombined by the following publications, one each, until none is left due."""
    session, clock = Session(), [1000.0]
    service = three_robots_published(session, clock)
    monkeypatch.setattr(service_module, "STATES_BUDGET", -1.0)  # spent before it starts: one robot each time
    asked = []
    original = service.engine.robot_state_of
    service.engine.robot_state_of = lambda robot, comps, now: asked.append(robot) or original(robot, comps, now)
    clock[0] += 1.0
    service._dirty_robots, service._dirty_states = {"r1", "r2", "r3"}, True  # each had a component change
    rounds = []
    while service._dirty_states and len(rounds) < 5:
        states, _ = service._emit_states(clock[0])
        rounds.append(list(asked))
        asked.clear()
        assert [s.robot for s in states] == ["r1", "r2", "r3"] and all(s.t == clock[0] for s in states)
    assert sorted(r for done in rounds for r in done) == ["r1", "r2", "r3"] and all(len(d) == 1 for d in rounds)


def test_only_robots_whose_components_changed_are_recombined():
    """After a first full pass, a new estimate of r2's component recombines r2 alone; r1's state is re-stamped."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock)
    for i in range(3):
        for robot in ("r1", "r2", "r3"):
            feed(service, robot, f"c{i}", 0, clock[0])
    service._emit_states(clock[0])
    asked = []
    original = service.engine.robot_state_of
    service.engine.robot_state_of = lambda robot, comps, now: asked.append(robot) or original(robot, comps, now)
    clock[0] += 1.0
    feed(service, "r2", "c1", 1, clock[0])
    states, _ = service._emit_states(clock[0])
    assert asked == ["r2"]
    assert [s.robot for s in states] == ["r1", "r2", "r3"] and all(s.t == clock[0] for s in states)
    assert decode_robot_state(service._latest[keys.state_key("r1")]).t == clock[0]


def test_the_intake_publishes_changed_robots_only_and_the_heartbeat_restamps_the_others(monkeypatch):
    """A change in r2 between two ticks: the intake's publication puts r2's state and the fleet, not r1's or
    r3's; the tick's heartbeat then re-stamps and puts r1 and r3 (handing the loop over between them when its
    time is up), not r2 again, and every state the service answers with carries the heartbeat's time."""
    session, clock = Session(), [1000.0]
    service = three_robots_published(session, clock)
    clock[0] += 0.5
    feed(service, "r2", "c", 1, clock[0])
    session.puts.clear()
    before = service._robot_states
    service._emit_states(clock[0], every=False)
    assert session.keys_put() == {keys.state_key("r2"), keys.FLEET_KEY}
    assert decode_robot_state(service._latest[keys.state_key("r1")]).t == 1000.0  # not re-stamped yet

    fresh = [r for r, rs in service._robot_states.items() if before.get(r) is not rs]
    assert fresh == ["r2"]
    session.puts.clear()
    recombined_at = clock[0]
    clock[0] += 0.5
    monkeypatch.setattr(service_module, "YIELD_SECONDS", -1.0)  # always spent: a hand-over before each robot
    yields = []

    async def sleep(_delay):
        yields.append(_delay)

    monkeypatch.setattr(service_module.asyncio, "sleep", sleep)
    asyncio.run(service._restamp_states(recombined_at))  # as the tick's own recombination at its time
    assert session.keys_put() == {keys.state_key("r1"), keys.state_key("r3")} and len(yields) == 3
    for robot in ("r1", "r3"):
        assert decode_robot_state(service._latest[keys.state_key(robot)]).t == clock[0]
    assert [s.robot for s in service.states[0]] == ["r1", "r2", "r3"]
    assert [s.t for s in service.states[0]] == [clock[0], 1000.5, clock[0]]


def test_every_message_fits_with_thousands_of_long_names():
    """3,000 components with 64-character names on one robot: every estimate, the state and the fleet are put,
    each within MAX_MESSAGE_BYTES, and none failed."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock)
    for i in range(3000):
        feed(service, "r1", f"c{i}".ljust(64, "x"), 0, clock[0])
    service._emit_states(clock[0])
    assert service.counters.publish_errors == 0
    assert max(len(p) for _, p in session.puts) <= MAX_MESSAGE_BYTES
    state = decode_robot_state(service._latest[keys.state_key("r1")])
    assert state.omitted > 0 and len(state.components) + state.omitted == 3000


def test_rate_limited_log_logs_the_first_then_one_per_period_with_the_count_left_out(caplog):
    """first=3, period 10 s: 3 lines, then one per 10 s saying how many were not logged."""
    clock = [0.0]
    logger = logging.getLogger("qbfd.test.ratelimit")
    limited = RateLimitedLog(logger, period=10.0, first=3, clock=lambda: clock[0])
    caplog.set_level(logging.ERROR, logger="qbfd.test.ratelimit")
    logged = []
    for i in range(100):
        clock[0] = i * 0.5  # 50 s
        logged.append(limited("tick", "tick failed %d", i, exc_info=False))
    assert sum(logged) == 3 + 4  # at 1.0 s (the third), then 11, 21, 31 and 41 s
    lines = [r.getMessage() for r in caplog.records]
    assert lines[:3] == ["tick failed 0", "tick failed 1", "tick failed 2"]
    assert lines[3] == "tick failed 22 (19 more like it not logged in the last 10 s)"
    assert limited("other", "another kind", exc_info=False)  # kinds are limited apart
    assert limited.counts["tick"] == 100


@pytest.mark.parametrize("failing", ["estimate", "state"])
def test_an_unencodable_message_is_isolated(failing, monkeypatch):
    """An encode that raises for one message (as an oversized one would) loses only that message."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock)
    real = service_module.encode

    def encode_or_fail(message):
        bad = getattr(message, "robot", None) == "r1" and (
            (failing == "estimate" and hasattr(message, "posterior")) or (failing == "state" and hasattr(message, "failed")))
        if bad:
            raise ValueError("encodes to 70000 bytes, more than MAX_MESSAGE_BYTES")
        return real(message)

    monkeypatch.setattr(service_module, "encode", encode_or_fail)
    for robot in ("r1", "r2"):
        try:
            feed(service, robot, "a", 0, clock[0])
        except ValueError:
            assert failing == "estimate" and robot == "r1"  # the drain loop catches and logs it
    service._emit_states(clock[0])
    assert {keys.estimate_key("r2", "a"), keys.state_key("r2"), keys.FLEET_KEY} <= session.keys_put()


def put_observation(service, component, seq):
    """An observation of r1/``component`` handed to the service as zenoh's thread would."""
    obs = Observation(robot="r1", component=component, seq=seq, t=time.time(), interval=1.0, alive=True,
                      metrics=NORMAL)
    service._enqueue("obs", keys.obs_key("r1", component), encode(obs))


@contextlib.asynccontextmanager
async def draining(service):
    """The service's intake (_drain) running on this loop, stopped and awaited on exit."""
    service._loop = asyncio.get_running_loop()
    service._wake, service._stop = asyncio.Event(), asyncio.Event()
    task = asyncio.create_task(service._drain())
    try:
        yield
    finally:
        service._stop.set()
        service._wake.set()
        await task


def test_a_burst_of_level_changes_publishes_costly_states_at_most_a_third_of_the_time(monkeypatch):
    """50 new components, one every 10 ms, states that take 20 ms to publish (a large robot): they are published
    at most once per 3 x 20 ms, and the last change still reaches them soon after the burst. States that cost
    nothing follow each change at once."""
    session = Session()
    config = load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1})
    service = DiagnoserService(session, config)  # real clocks: the intake's throttle runs on them
    emitted: list[float] = []
    real_emit = service._emit_states

    def costly_emit(now, **kw):
        emitted.append(time.monotonic())
        time.sleep(0.02)  # what recombining and encoding a robot of thousands of components takes
        return real_emit(now, **kw)

    async def run(n):
        async with draining(service):
            start = time.monotonic()
            for i in range(n):
                put_observation(service, f"c{n}-{i}", 0)
                await asyncio.sleep(0.01)  # the pace of the burst
            burst = time.monotonic() - start
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and (keys.state_key("r1") not in service._latest or len(
                    decode_robot_state(service._latest[keys.state_key("r1")]).components)
                    < len(service.engine.components)):
                await asyncio.sleep(0.01)  # polled with the deadline
            settled = time.monotonic() - start - burst
        return burst, settled

    monkeypatch.setattr(service, "_emit_states", costly_emit)
    burst, settled = asyncio.run(run(50))
    assert 1 <= len(emitted) <= burst / (3 * 0.02) + 2
    assert settled < 3 * 0.02 + 0.2
    monkeypatch.setattr(service, "_emit_states", lambda now, **kw: emitted.append(time.monotonic()) or real_emit(now, **kw))
    emitted.clear()
    asyncio.run(run(20))
    assert len(emitted) >= 15  # cheap: nearly every change at once


def test_qbfd_watch_counts_robots_a_fleet_state_left_out_and_marks_none_of_them_left():
    """A fleet state with omitted robots: the fleet line counts them, and an unlisted robot is not 'left'."""
    view = WatchView(started=0.0)
    view.add(keys.FLEET_KEY, FleetState(t=1000.0, p_failure=0.1, expected_failed=0.1, level="OK", robots={"r1": "OK"},
                                        omitted=4999), 1.0)
    for robot in ("r1", "r2"):
        view.add(keys.state_key(robot), RobotState(robot=robot, t=1000.0, p_failure=0.0, level="OK", detection="ok",
                                                   components={"a": "OK"}, failed=[], stale=[]), 1.0)
    frame = view.frame(now=2.0, wall=1001.0, width=120)
    assert "(5000 robots)" in frame and "left" not in frame


def test_a_stop_request_ends_the_process_after_the_deadline_and_a_second_one_at_once(monkeypatch, caplog):
    """The first SIGTERM asks the service to stop and, SHUTDOWN_SECONDS later, ends the process if it is still
    there; a second signal ends it at once. (os._exit is replaced: this process goes on.)"""
    exits: list[int] = []
    monkeypatch.setattr(service_module.os, "_exit", lambda code: exits.append(code))
    monkeypatch.setattr(service_module, "SHUTDOWN_SECONDS", 0.05)
    backstops: list[float] = []  # faulthandler's would end this process: recorded instead (see the next test)
    monkeypatch.setattr(service_module.faulthandler, "dump_traceback_later",
                        lambda timeout, exit=False: backstops.append(timeout) if exit else None)
    stops: list[bool] = []
    deadline = service_module._ShutdownDeadline(lambda: stops.append(True))
    caplog.set_level(logging.WARNING, logger="qbfd.diagnoser")
    deadline.request(signal.SIGTERM)
    assert stops == [True] and exits == []
    end = time.monotonic() + 5.0
    while not exits and time.monotonic() < end:
        time.sleep(0.01)  # polled with the deadline: the timer's thread ends the process
    assert exits == [0] and "still stopping 0.05 s after the stop request" in caplog.text
    deadline.request(signal.SIGINT)
    assert exits == [0, 0] and "a second SIGINT while stopping: exiting now" in caplog.text and stops == [True]
    assert backstops == [0.05 + service_module.SHUTDOWN_BACKSTOP]


#: A stop requested, then the interpreter's lock held in one C call (as a long deallocation or the
#: interpreter's finalisation holds it): the deadline's Python timer cannot run.
HELD = """
import sys, time
from qbfd.diagnoser import service
deadline = service._ShutdownDeadline(lambda: None)
deadline.request(15)
print("requested", flush=True)
sum(range(10 ** 12))  # minutes of C, never giving the lock up
"""


def test_a_stop_request_ends_the_process_even_while_the_interpreter_lock_is_held():
    """faulthandler's watchdog (a C thread) ends a process whose Python timer cannot run, SHUTDOWN_SECONDS +
    SHUTDOWN_BACKSTOP after the request, with status 1 and where every thread was."""
    proc = subprocess.Popen([sys.executable, "-c", HELD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        assert proc.stdout.readline().strip() == "requested"
        started = time.monotonic()
        out, err = proc.communicate(timeout=30)
        took = time.monotonic() - started
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert "Timeout" in err and "in <module>" in err  # the dump says where it was stuck
    # the sum alone would take minutes; room for a loaded machine beyond the 1.5 s
    assert took < service_module.SHUTDOWN_SECONDS + service_module.SHUTDOWN_BACKSTOP + 3.0


def test_observations_of_known_components_go_before_those_of_new_ones():
    """500 new names queued before one observation of a known component: its estimate is put first; the new ones
    follow, NEWCOMERS_SECONDS of each pass, all of them in the end."""
    session = Session()
    # a slice of 1 ms: the known component's second estimate is due, whatever it changed
    config = load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1, "slice": 0.001})
    service = DiagnoserService(session, config)

    async def run():
        async with draining(service):
            put_observation(service, "real", 0)
            deadline = time.monotonic() + 5.0
            while keys.estimate_key("r1", "real") not in service._latest and time.monotonic() < deadline:
                await asyncio.sleep(0.01)  # polled with the deadline
            session.puts.clear()
            for i in range(500):
                put_observation(service, f"ghost{i}", 0)
            put_observation(service, "real", 1)
            while len(service.engine.components) < 501 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)

    asyncio.run(run())
    estimates = [k for k, _ in session.puts if k.endswith("/estimate")]
    assert estimates[0] == keys.estimate_key("r1", "real")
    assert len(service.engine.components) == 501


def test_a_component_created_from_the_newcomers_lane_takes_its_observations_in_order(monkeypatch):
    """Two observations of a new component wait in the newcomers' lane, another new one's between them; the pass
    that creates the first component takes both of its observations, then rests with the other waiting; the first
    one's third goes straight to the intake: applied after its second (neither out of order nor a gap), and not
    held behind the newcomer still waiting."""
    monkeypatch.setattr(service_module, "NEWCOMERS_SECONDS", 0.0)  # one newcomer a pass
    monkeypatch.setattr(service_module, "NEWCOMERS_REST", 5.0)  # then a rest the third arrives in
    session = Session()
    service = DiagnoserService(session, load_config(overrides={"warmup": 0.0, "warmup_min_samples": 1}))

    async def run():
        async with draining(service):
            put_observation(service, "new", 0)
            put_observation(service, "other", 0)
            put_observation(service, "new", 1)
            deadline = time.monotonic() + 10.0
            while ("r1", "new") not in service.engine.components and time.monotonic() < deadline:
                await asyncio.sleep(0.001)  # polled with the deadline
            comp = service.engine.components[("r1", "new")]
            assert comp.last_seq == 1 and list(service._newcomers) == [keys.obs_key("r1", "other")]
            put_observation(service, "new", 2)
            while comp.last_seq != 2 and time.monotonic() < deadline:
                await asyncio.sleep(0.001)
            still_waiting = ("r1", "other") not in service.engine.components
        return comp, still_waiting

    comp, still_waiting = asyncio.run(run())
    assert comp.last_seq == 2 and still_waiting
    assert comp.counters.out_of_order == 0 and comp.counters.seq_gaps == 0
    assert service._waiting_count == 1 and list(service._waiting) == [keys.obs_key("r1", "other")]


def test_the_counter_line_warns_in_the_minute_a_trouble_count_grew_only(caplog):
    """An undecodable observation makes the next counter line a warning; the one after, with nothing new, is info."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock)
    caplog.set_level(logging.INFO, logger="qbfd.diagnoser")
    feed(service, "r1", "a", 0, clock[0])
    service._log_counters()
    service._handle("obs", keys.obs_key("r1", "a"), b"\xc1", clock[0])
    service._log_counters()
    service._log_counters()
    lines = [(r.levelname, r.getMessage()) for r in caplog.records if "components; received" in r.getMessage()]
    assert [level for level, _ in lines] == ["INFO", "WARNING", "INFO"]
    assert "undecodable 1," in lines[-1][1] and "out of order 0," in lines[-1][1]


def test_the_parsed_key_cache_holds_tracked_components_only_and_leaves_with_them():
    """Keys are parsed once per component the engine tracks: names beyond max_components, bad keys and keys whose
    payload names another component add nothing; a cached key still refuses a payload of another component; a
    forgotten component leaves the cache, and comes back parsed again."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock, max_components=3, forget_after=60.0)
    for name in ("a", "b", "c", "d", "e"):
        feed(service, "r1", name, 0, clock[0])
    assert set(service._obs_ids) == {keys.obs_key("r1", n) for n in ("a", "b", "c")}
    assert service.engine.refused_components == 2
    other = Observation(robot="r1", component="b", seq=1, t=clock[0], interval=1.0, alive=True, metrics=NORMAL)
    service._handle("obs", keys.obs_key("r1", "a"), encode(other), clock[0])  # a's key, b's payload
    service._handle("obs", "qbfd/r1/x*y/obs", encode(other), clock[0])
    service._handle("obs", keys.obs_key("r2", "z"), encode(other), clock[0])  # an untracked key, b's payload
    assert service.counters.mismatched_keys == 2 and service.counters.bad_keys == 1
    assert len(service._obs_ids) == 3 and keys.obs_key("r2", "z") not in service._obs_ids
    assert not service._new_component(keys.obs_key("r1", "a")) and service._new_component(keys.obs_key("r1", "d"))
    clock[0] += 30.0
    feed(service, "r1", "c", 1, clock[0])  # c stays fresh
    clock[0] += 45.0  # a and b: 75 s without evidence, stale and beyond forget_after
    service._forget(clock[0])
    assert set(service.engine.components) == {("r1", "c")}
    assert set(service._obs_ids) == {keys.obs_key("r1", "c")}
    feed(service, "r1", "d", 0, clock[0])  # room again: tracked, so cached
    assert keys.obs_key("r1", "d") in service._obs_ids and ("r1", "d") in service.engine.components


def test_the_parsed_key_cache_never_outgrows_the_engine_whatever_removed_a_component():
    """A component the engine dropped by another way than forgetting (a restore does) leaves the cache at the
    next forgetting pass."""
    session = Session()
    clock = [1000.0]
    service = service_with(session, clock)
    for name in ("a", "b"):
        feed(service, "r1", name, 0, clock[0])
    with service.engine._totals_lock:
        service.engine.remove("r1", "a")
    service._forget(clock[0])
    assert set(service._obs_ids) == {keys.obs_key("r1", "b")}


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_the_heap_policy_hides_long_lived_objects_from_the_collector_and_still_frees_their_cycles():
    """While the policy runs, what was alive is frozen (a collection does not even look at it, so a cycle among
    frozen objects survives it); its full collection thaws and frees such a cycle; cancelled, nothing stays frozen."""
    import gc
    import weakref

    policy = service_module.HeapPolicy(freeze_every=0.01, full_every=3600.0)

    async def run():
        task = asyncio.create_task(policy.run())
        deadline = time.monotonic() + 5.0
        while gc.get_freeze_count() == 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)  # polled with the deadline
        assert gc.get_freeze_count() > 0 and policy.full_collections == 1  # one when it starts
        cycle = _Cycle()
        alive = weakref.ref(cycle)
        gc.freeze()  # as the policy's next turn would
        del cycle
        gc.collect()
        assert alive() is not None  # frozen: out of the collector's sight
        policy.collect()
        assert alive() is None and policy.full_collections == 2
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    try:
        asyncio.run(run())
    finally:
        gc.unfreeze()
    assert gc.get_freeze_count() == 0
