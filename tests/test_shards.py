"""Splitting a fleet over diagnoser processes (``--shard``, ``--robots``, ``--fleet``, ``--fleet-only``).

The pure part (:mod:`qbfd.diagnoser.shards`) is tested with plain data;
the live part with real routers on loopback and real diagnoser processes:
two shards and two fleet processes give the same estimates, robot and
fleet states as one process fed the same observations, and a shard
publishes nothing of the robots it does not own.
"""

from __future__ import annotations

import fnmatch
import random
import re
import subprocess
import sys
import threading
import time
import zlib
from contextlib import ExitStack
from dataclasses import dataclass, field

import pytest
import zenoh

from qbfd.common import keys
from qbfd.common.errors import ConfigError, DecodeError
from qbfd.common.schema import Estimate, FleetState, Observation, RobotState, decode, encode
from qbfd.common.client import query
from qbfd.common.transport import free_tcp_port, open_session
from qbfd.diagnoser.shards import PublishedStates, Role, parse_shard, shard_of
from tests.live import ROOT, client, qbfd_process, router, stop_group, wait_for
from tests.reliability.test_floods import HEALTHY, LOOP
from tests.reliability.test_forgery import metric, serving

# --------------------------------------------------------------- pure part


def test_a_robots_shard_is_the_crc32_of_its_name_whatever_the_process():
    """The shard of a name is CRC-32 mod N, the same in a process with another hash seed (hash() is salted)."""
    names = [f"r{i}" for i in range(1, 9)] + ["warehouse-7.arm_2"]
    expected = [zlib.crc32(n.encode()) % 3 for n in names]
    assert [shard_of(n, 3) for n in names] == expected
    assert [shard_of(f"r{i}", 2) for i in range(1, 8)] == [1, 1, 1, 0, 0, 0, 0]  # as the live tests split their robots
    code = "import sys; from qbfd.diagnoser.shards import shard_of; print([shard_of(n, 3) for n in sys.argv[1:]])"
    for seed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True, check=True,
                             env={"PYTHONHASHSEED": seed, "PATH": ""}, cwd=ROOT).stdout
        assert out.strip() == str(expected)


@pytest.mark.parametrize("text, message", [
    ("2/2", "--shard 2/2: the shard I must be between 0 and N - 1 = 1"),
    ("0/0", "--shard 0/0: the number of shards N must be at least 1"),
    ("1", "--shard: expected I/N"),
    ("a/2", "--shard: expected I/N"),
    ("-1/2", "--shard -1/2: the shard I must be between 0 and N - 1 = 1"),
])
def test_a_bad_shard_is_refused_naming_the_flag(text, message):
    """I/N needs two whole numbers with 0 <= I < N; the message names --shard and the value."""
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        parse_shard(text)


@pytest.mark.parametrize("flags, message", [
    (dict(robots="r/1"), "--robots 'r/1': '/' is neither in a robot name"),
    (dict(robots=""), "--robots: the glob is empty"),
    (dict(robots=".."), "--robots: robot name '..' is refused"),
    (dict(fleet=True), "--fleet recombines the fleet"),
    (dict(fleet_only=True, shard=(0, 2)), "--fleet-only diagnoses no robot"),
    (dict(fleet_only=True, fleet=True), "--fleet-only diagnoses no robot"),
])
def test_a_role_that_makes_no_sense_is_refused_naming_the_flag(flags, message):
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        Role(**flags)


def test_the_flags_of_qbfd_diagnoser_are_checked_before_anything_starts():
    """A bad --shard ends `qbfd diagnoser` with status 2 and a message naming the flag, without a router."""
    done = subprocess.run([sys.executable, "-m", "qbfd", "diagnoser", "--shard", "2/2", "--no-state"],
                          capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert done.returncode == 2
    assert done.stderr.strip() == "qbfd: error: --shard 2/2: the shard I must be between 0 and N - 1 = 1"


def test_what_a_role_owns_subscribes_to_and_keeps_its_state_in():
    """Shard, glob, both (the robots matching both), fleet only; a plain name narrows the subscriptions."""
    names = [f"r{i}" for i in range(1, 9)] + ["s1", "s22"]
    default = Role()
    assert default.everything and default.publishes_fleet and not default.recombines_published
    assert all(default.owns(n) for n in names) and default.observations == keys.ALL_OBS
    shard = Role(shard=(1, 2))
    assert [n for n in names if shard.owns(n)] == [n for n in names if zlib.crc32(n.encode()) % 2 == 1]
    assert not shard.publishes_fleet and shard.observations == keys.ALL_OBS
    glob = Role(robots="s*")
    assert [n for n in names if glob.owns(n)] == ["s1", "s22"]
    both = Role(robots="r[1-6]", shard=(0, 2), fleet=True)
    assert [n for n in names if both.owns(n)] == [
        n for n in names if fnmatch.fnmatchcase(n, "r[1-6]") and zlib.crc32(n.encode()) % 2 == 0]
    assert both.publishes_fleet and both.recombines_published
    one = Role(robots="r3")
    assert one.observations == "qbfd/r3/*/obs" and one.agents == "qbfd/r3/agent"
    assert Role(robots="site1-**").observations == "qbfd/site1-$*/*/obs" and Role(robots="*").agents == keys.ALL_AGENTS
    assert Role(robots="a*b*").agents == "qbfd/a$*b$*/agent" and Role(robots="r?").observations == keys.ALL_OBS
    assert one.owns_key("qbfd/r3/a/obs") and not one.owns_key("qbfd/r33/a/obs") and not one.owns_key("qbfd")
    fleet = Role(fleet_only=True)
    assert fleet.publishes_fleet and not any(fleet.owns(n) for n in names)
    assert default.state_file_name("diagnoser.state") == "diagnoser.state"
    assert shard.state_file_name("diagnoser.state") == "diagnoser-shard-1-of-2.state"
    assert both.state_file_name("diagnoser.state") == "diagnoser-robots-r%5B1-6%5D-shard-0-of-2.state"
    assert fleet.state_file_name("diagnoser.state") is None


def robot_state(robot: str, level: str = "OK", p_failure: float = 0.01, t: float = 0.0) -> RobotState:
    detection = "failure" if p_failure >= 0.5 else "ok"
    return RobotState(robot=robot, t=t, p_failure=p_failure, level=level, detection=detection,
                      components={"a": level}, failed=["a"] if detection == "failure" else [], stale=[])


def test_published_states_go_stale_then_are_forgotten_and_say_when_the_fleet_is_due():
    """A state not published again for stale_after s is STALE with its last p_failure; forgotten after forget_after;
    a new robot, another level or detection, and a robot back from stale make the fleet due at once."""
    states = PublishedStates(stale_after=5.0, forget_after=60.0)
    assert states.put(robot_state("r2"), 0.0) and states.put(robot_state("r1"), 0.0)
    assert not states.put(robot_state("r1", p_failure=0.02), 1.0), "a new p_failure alone waits for the slice"
    assert states.put(robot_state("r1", "ERROR", 0.9), 2.0)
    assert [s.robot for s in states.current(4.0)] == ["r1", "r2"] and all(s.level != "STALE" for s in states.current(4.0))
    later = {s.robot: s for s in states.current(6.0)}
    assert later["r2"].level == "STALE" and later["r2"].p_failure == 0.01 and "not published it for 6 s" in later["r2"].message
    assert later["r1"].level == "ERROR"
    assert states.put(robot_state("r2"), 6.5), "back from stale"
    assert [s.robot for s in states.current(62.5)] == ["r2"], "r1 forgotten 60 s after its last state"
    assert states.remove("r2") and not states.remove("r2") and len(states) == 0


# --------------------------------------------------------------- live part

ROBOTS = [f"r{i}" for i in range(1, 7)]
COMPONENTS = ["driver", "planner", "camera"]
#: a robot whose agent is up and has sent nothing: STALE, in the fleet all the same
IDLE = "r7"
RATE = 10.0  # observations per second and component
STEPS = 230
#: (robot, component): (failure, first step, last step); everything else healthy
FAILURES = {
    ("r1", "planner"): ("loop", 60, 110),
    ("r2", "driver"): ("crash", 70, 130),
    ("r3", "camera"): ("loop", 90, STEPS),
    ("r4", "camera"): ("loop", 50, 90),
    ("r4", "driver"): ("crash", 120, 170),
    ("r6", "planner"): ("crash", 40, STEPS),
}
WARMUP_SAMPLES = 25
#: Warm-up by sample count, the baseline's adaptation off: both depend on when observations arrive, which
#: differs by milliseconds between processes. Every step is published (publish_change 0; by default a step that
#: changes little waits for the slice), so that estimates are compared per observation.
#: Everything else is what users run.
CONFIG = f"""
[diagnoser]
warmup = 0.0
warmup_min_samples = {WARMUP_SAMPLES}
adapt_every = 0.0
stale_after = 60.0
publish_change = 0.0

[robots.r2]
structure = {{ gate = "any", children = ["driver", {{ gate = "all", children = ["planner", "camera"] }}] }}

[fleet]
structure = {{ gate = "k_of_n", k = 2, children = {[*ROBOTS, IDLE]!r} }}
"""


def observation(robot: str, component: str, step: int) -> Observation:
    failure, first, last = FAILURES.get((robot, component), ("healthy", 0, -1))
    phase = failure if first <= step <= last else "healthy"
    rng = random.Random(f"{robot}/{component}/{step}")  # the same observation for every setup
    metrics = {} if phase == "crash" else {k: v * rng.uniform(0.9, 1.1) for k, v in (LOOP if phase == "loop" else HEALTHY).items()}
    return Observation(robot=robot, component=component, seq=step, t=time.time(), interval=1.0 / RATE,
                       alive=phase != "crash", metrics=metrics)


@dataclass
class Heard:
    """What one router's subscriber hears: the first estimate per observation, the latest state per robot, every fleet."""

    estimates: dict[tuple[str, str, int], Estimate] = field(default_factory=dict)
    states: dict[str, RobotState] = field(default_factory=dict)
    fleets: list[FleetState] = field(default_factory=list)
    other: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = keys.parse_key(key).kind
        try:
            msg = decode(sample.payload.to_bytes(), kind)
        except DecodeError:
            msg = None
        with self.lock:
            if isinstance(msg, Estimate):
                if msg.obs_seq is not None:
                    self.estimates.setdefault((msg.robot, msg.component, msg.obs_seq), msg)
            elif isinstance(msg, RobotState):
                self.states[msg.robot] = msg
            elif isinstance(msg, FleetState):
                self.fleets.append(msg)
            else:
                self.other.append(key)

    def listen(self, session: zenoh.Session) -> list:
        return [session.declare_subscriber(k, self) for k in (keys.ALL_ESTIMATES, keys.ALL_STATES, keys.FLEET_KEY)]

    def snapshot(self) -> tuple[dict, dict, list]:
        with self.lock:
            return dict(self.estimates), dict(self.states), list(self.fleets)


def _close(a: float, b: float, tolerance: float = 0.01) -> bool:
    return abs(a - b) <= tolerance


def same_state(a: RobotState, b: RobotState) -> bool:
    """Robot states equal but for their stamps and arrival jitter in p_failure."""
    fields = ("level", "detection", "components", "failed", "stale", "message", "omitted")
    return all(getattr(a, f) == getattr(b, f) for f in fields) and _close(a.p_failure, b.p_failure)


def same_fleet(a: FleetState, b: FleetState) -> bool:
    return (a.level, a.robots, a.omitted) == (b.level, b.robots, b.omitted) and _close(a.p_failure, b.p_failure) and \
        _close(a.expected_failed, b.expected_failed, 0.03)


def fleet_repliers(session: zenoh.Session) -> dict[str, FleetState]:
    """The fleet state each process answering ``qbfd/fleet`` holds, by the zenoh id of its session."""
    out = {}
    for reply in session.get(keys.FLEET_KEY, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            out[str(reply.replier_id)] = decode(reply.ok.payload.to_bytes(), "fleet")
    return out


@pytest.mark.slow
def test_two_shards_and_two_fleet_processes_agree_with_one_process(tmp_path):
    """One observation stream, put to two routers: one process behind the first; shards 0/2 (with --fleet) and 1/2
    and a --fleet-only standby behind the second. Per observation the estimates' level, detection, diagnosis and
    p_failure agree, and so do the robot states and the fleet state both fleet processes publish and answer."""
    config = tmp_path / "diagnoser.toml"
    config.write_text(CONFIG)
    common = ("--config", str(config), "--no-state", "--log-level", "WARNING")
    one_heard, split_heard = Heard(), Heard()
    with router() as one, router() as split, client(one) as to_one, client(split) as to_split, \
            qbfd_process("diagnoser", "--connect", one, *common), \
            qbfd_process("diagnoser", "--connect", split, "--shard", "0/2", "--fleet", *common), \
            qbfd_process("diagnoser", "--connect", split, "--shard", "1/2", *common), \
            qbfd_process("diagnoser", "--connect", split, "--fleet-only", *common):
        subscribers = one_heard.listen(to_one) + split_heard.listen(to_split)
        tokens = [s.liveliness().declare_token(keys.agent_key(r)) for s in (to_one, to_split) for r in [*ROBOTS, IDLE]]
        # every process is subscribed once it has published the state of every robot whose agent is up (each
        # shard its own), and answers for the fleet (two on the split side)
        wait_for(lambda: len(one_heard.snapshot()[1]) == 7 and len(split_heard.snapshot()[1]) == 7, 30,
                 "every robot's state from one process and from the shards", interval=0.2)
        wait_for(lambda: len(fleet_repliers(to_one)) == 1 and len(fleet_repliers(to_split)) == 2, 15,
                 "the fleet from one process, and from the two fleet processes", interval=0.2)

        block = zenoh.CongestionControl.BLOCK  # every put must arrive: estimates are compared per observation
        start = time.monotonic()
        for step in range(STEPS):
            for robot in ROBOTS:
                for component in COMPONENTS:
                    payload = encode(observation(robot, component, step))
                    for session in (to_one, to_split):
                        session.put(keys.obs_key(robot, component), payload, congestion_control=block)
            # the pace of the publisher, not a synchronisation
            time.sleep(max(0.0, start + (step + 1) / RATE - time.monotonic()))
        last = {(r, c, STEPS - 1) for r in ROBOTS for c in COMPONENTS}
        wait_for(lambda: last <= set(one_heard.snapshot()[0]) and last <= set(split_heard.snapshot()[0]),
                 20, "the estimates of the last observations on both sides")

        def states_agree() -> bool:
            _, a, _ = one_heard.snapshot()
            _, b, _ = split_heard.snapshot()
            return a.keys() == b.keys() and all(same_state(a[r], b[r]) for r in a)

        # the last observations reach robot states at once (a change of level) or within a slice
        wait_for(states_agree, 10, "the same robot states", interval=0.2)

        def fleets_agree() -> bool:
            a, b = one_heard.snapshot()[2], split_heard.snapshot()[2]
            return bool(a) and len(b) >= 4 and all(same_fleet(a[-1], f) for f in b[-4:])

        wait_for(fleets_agree, 10, "the same fleet state from both fleet processes", interval=0.2)
        answers = fleet_repliers(to_split)
        reference = fleet_repliers(to_one)
        for s in subscribers + tokens:
            s.undeclare()

    one_estimates, one_states, one_fleets = one_heard.snapshot()
    split_estimates, split_states, _ = split_heard.snapshot()
    everything = {(r, c, s) for r in ROBOTS for c in COMPONENTS for s in range(STEPS)}
    assert set(one_estimates) == everything == set(split_estimates), "an estimate of every observation on each side"

    def changes(estimates: dict) -> dict[tuple[str, str], list[tuple]]:
        """Per component, each published step whose level, detection or diagnosis differs from the one before."""
        out: dict[tuple[str, str], list[tuple]] = {}
        for (robot, component, seq), est in sorted(estimates.items()):
            marks = out.setdefault((robot, component), [])
            if not marks or marks[-1][1:] != (est.level, est.detection, est.diagnosis):
                marks.append((seq, est.level, est.detection, est.diagnosis))
        return out

    # a change is published at the step that makes it, whatever publish_change: the same steps on both sides
    # (implied by the comparison per observation below; said here by component, as a failure reads it)
    assert changes(one_estimates) == changes(split_estimates)
    differ = [k for k in everything if (one_estimates[k].level, one_estimates[k].detection, one_estimates[k].diagnosis)
              != (split_estimates[k].level, split_estimates[k].detection, split_estimates[k].diagnosis)]
    worst = max(abs(one_estimates[k].p_failure - split_estimates[k].p_failure) for k in everything)
    print(f"\n{len(everything)} observations; level, detection or diagnosis differ on {len(differ)}; largest "
          f"p_failure difference {worst:.2e}")
    # each process measures the time elapsed between observations on its own clock, and the step is predicted
    # over it: their clocks see arrivals milliseconds apart, tens on a loaded machine (100 ms between two). That
    # shows where a failure begins: P(failure) jumps from a few hundredths to about 0.36 in proportion to the
    # time elapsed, so the processes may differ there as much, relatively, as their elapsed times (up to a
    # quarter is allowed, and 1e-3 for the smallest); elsewhere they agree to about 1e-6
    apart = {k: abs(one_estimates[k].p_failure - split_estimates[k].p_failure) for k in everything}
    allowed = {k: 0.25 * max(one_estimates[k].p_failure, split_estimates[k].p_failure) + 1e-3 for k in everything}
    jumps = sorted((k for k, d in apart.items() if d > 1e-3), key=lambda k: -apart[k])
    median = sorted(apart.values())[len(apart) // 2]
    print(f"p_failure differences: median {median:.1e}, over 1e-3 on {len(jumps)} observations: "
          + ", ".join(f"{'/'.join(map(str, k))} {one_estimates[k].p_failure:.3f} against "
                      f"{split_estimates[k].p_failure:.3f}" for k in jumps[:4]))
    assert not differ and all(apart[k] <= allowed[k] for k in everything) and median < 1e-4
    assert len(jumps) <= 4 * 2 * len(FAILURES), "a few observations after each change only"
    diagnosed = {(k[0], k[1]): one_estimates[k].diagnosis for k in everything if one_estimates[k].level == "ERROR"}
    assert {("r1", "planner"), ("r2", "driver"), ("r6", "planner")} <= set(diagnosed), "the failures are diagnosed"
    assert {"endless_loop", "crash"} <= set(diagnosed.values())
    assert one_states[IDLE].level == "STALE" and one_states["r6"].level == "ERROR"
    assert len(answers) == 2 and len(reference) == 1
    (expected,) = reference.values()
    assert all(same_fleet(expected, f) for f in answers.values()), "the standby answers what the other does"
    assert set(expected.robots) == {*ROBOTS, IDLE}


def owned(robot: str, flags: tuple[str, ...]) -> bool:
    """What the flags mean, written out (the oracle of the test below): CRC-32 mod N, fnmatch, both."""
    args = dict(zip(flags[::2], flags[1::2]))
    if "--shard" in args:
        i, n = map(int, args["--shard"].split("/"))
        if zlib.crc32(robot.encode()) % n != i:
            return False
    return "--robots" not in args or fnmatch.fnmatchcase(robot, args["--robots"])


def arrives(robot: str, flags: tuple[str, ...]) -> bool:
    """Whether the robot's observations reach the process at all: a glob of names and ``*`` narrows its
    subscription (zenoh's ``$*`` is fnmatch's ``*`` within a key chunk), one with ``?`` or ``[...]`` cannot."""
    glob = dict(zip(flags[::2], flags[1::2])).get("--robots", "*")
    return "?" in glob or "[" in glob or fnmatch.fnmatchcase(robot, glob)


@pytest.mark.slow
@pytest.mark.parametrize("flags", [("--shard", "0/2"), ("--robots", "r[25]"), ("--robots", "r3"), ("--robots", "*3"),
                                   ("--robots", "r*", "--shard", "1/3")])
def test_a_shard_publishes_and_answers_nothing_of_robots_it_does_not_own(tmp_path, flags):
    """Observations and agent tokens of every robot: estimates and states come only for the robots the flags own,
    no fleet at all; the others' observations are counted as not owned (those it subscribed to: a glob of names
    and * narrows that); a baseline reset of a robot it does not own gets no answer from it."""
    # shard 0/2: r4-r7; a glob of two names; a plain name and *3 narrow the subscriptions to r3's keys
    config = tmp_path / "diagnoser.toml"
    config.write_text(CONFIG)
    address = f"127.0.0.1:{free_tcp_port()}"
    mine = {r for r in [*ROBOTS, IDLE] if owned(r, flags)}
    assert mine and mine != {*ROBOTS, IDLE}, "the case owns some robots and not others"
    heard = Heard()
    with router() as endpoint, client(endpoint) as session, qbfd_process(
        "diagnoser", "--connect", endpoint, *flags, "--config", str(config), "--no-state", "--metrics", address,
        "--log-level", "WARNING",
    ):
        subscribers = heard.listen(session)
        tokens = [session.liveliness().declare_token(keys.agent_key(r)) for r in [*ROBOTS, IDLE]]
        wait_for(lambda: serving(address) and set(heard.snapshot()[1]) >= mine, 30, "the states of its robots",
                 interval=0.2)
        block = zenoh.CongestionControl.BLOCK
        for step in range(30):
            for robot in ROBOTS:
                for component in COMPONENTS:
                    session.put(keys.obs_key(robot, component), encode(observation(robot, component, step)),
                                congestion_control=block)
            time.sleep(0.02)  # a pace, not a synchronisation
        others = [r for r in ROBOTS if r not in mine]
        expected_not_owned = 30 * len(COMPONENTS) * len([r for r in others if arrives(r, flags)])
        last = {(r, c, 29) for r in mine if r != IDLE for c in COMPONENTS}
        wait_for(lambda: last <= set(heard.snapshot()[0]) and
                 metric(address, "qbfd_observations_not_owned_total") == expected_not_owned, 20,
                 "the last estimates of its robots, the others' observations counted", interval=0.2)
        received = metric(address, "qbfd_observations_received_total")
        resets = {r: [reply.ok is not None for reply in session.get(keys.baseline_reset_key(r, "driver"), timeout=1.0)]
                  for r in (min(mine - {IDLE}), others[0])}
        fleet = fleet_repliers(session)
        answered = {str(reply.ok.key_expr) for reply in session.get("qbfd/**", timeout=2.0) if reply.ok is not None}
        for s in subscribers + tokens:
            s.undeclare()

    estimates, states, fleets = heard.snapshot()
    assert {r for r, _, _ in estimates} == mine - {IDLE} and set(states) == mine
    assert not fleets and not fleet and keys.FLEET_KEY not in answered
    assert {keys.parse_key(k).robot for k in answered} == mine
    assert received == 30 * len(COMPONENTS) * len(mine - {IDLE}), "only its own robots' observations are taken"
    assert resets[min(mine - {IDLE})] == [True] and resets[others[0]] == [], "only the owner answers a reset"


@pytest.mark.slow
def test_the_fleet_process_shows_a_stopped_shards_robots_stale_and_drops_a_forgotten_robot_at_once(tmp_path):
    """Shard 1/2 stops: its robot reads STALE in the fleet within a few slices. Shard 0/2 forgets a robot whose
    agent left: it deletes the robot's state and the fleet drops it, long before the fleet's own forget_after."""
    shards = tmp_path / "shards.toml"
    shards.write_text("[diagnoser]\nwarmup = 0.0\nwarmup_min_samples = 1\nstale_after = 1.5\nforget_after = 3.0\n")
    gone, stays, forgotten = "r1", "r4", "r5"  # shard 1, 0, 0 of 2
    assert [zlib.crc32(r.encode()) % 2 for r in (gone, stays, forgotten)] == [1, 0, 0]
    common = ("--no-state", "--log-level", "WARNING")
    heard = Heard()
    with router() as endpoint, client(endpoint) as session, \
            qbfd_process("diagnoser", "--connect", endpoint, "--fleet-only", *common), \
            qbfd_process("diagnoser", "--connect", endpoint, "--shard", "0/2", "--config", str(shards), *common), \
            qbfd_process("diagnoser", "--connect", endpoint, "--shard", "1/2", "--config", str(shards), *common) as one:
        subscribers = heard.listen(session)
        tokens = {r: session.liveliness().declare_token(keys.agent_key(r)) for r in (gone, stays, forgotten)}
        sending = {gone, stays, forgotten}
        seq = [0]

        def fleet_after(until, timeout: float, what: str) -> FleetState:
            """Keep the agents' observations coming until the latest fleet state satisfies ``until``."""
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                seq[0] += 1
                for robot in sending:
                    session.put(keys.obs_key(robot, "a"), encode(observation(robot, "a", seq[0])))
                fleets = heard.snapshot()[2]
                if fleets and until(fleets[-1]):
                    return fleets[-1]
                time.sleep(0.1)  # the agents' period
            raise AssertionError(f"timed out after {timeout} s: {what} (last: {heard.snapshot()[2][-1:]})")

        fleet_after(lambda f: f.robots == {gone: "OK", stays: "OK", forgotten: "OK"}, 30, "three robots OK")
        stopped = time.monotonic()
        stop_group(one)
        fleet_after(lambda f: f.robots.get(gone) == "STALE" and f.robots.get(stays) == "OK", 15, f"{gone} STALE")
        took = time.monotonic() - stopped
        tokens.pop(forgotten).undeclare()
        sending.discard(forgotten)
        left = time.monotonic()
        fleet = fleet_after(lambda f: forgotten not in f.robots, 20, f"{forgotten} dropped")
        dropped = time.monotonic() - left
        for s in subscribers + list(tokens.values()):
            s.undeclare()
    print(f"\n{gone} STALE in the fleet {took:.1f} s after its shard stopped; {forgotten} dropped {dropped:.1f} s "
          f"after its agent left")
    # 5 slices without a state (plus the slice the fleet is published on), not the 15 s a component takes
    assert took < 5.0 + 3.0
    assert fleet.robots == {gone: "STALE", stays: "OK"} and fleet.level == "STALE"


@pytest.mark.slow
def test_a_router_per_site_shards_per_router_and_the_fleet_on_a_central_router(tmp_path):
    """Site routers A and B connected to a central one; A's robots diagnosed by `--robots 'a-*'` on A, B's by two
    shards of `--robots 'b-*'` on B, the fleet by `--fleet-only` on the central router: a viewer there sees every
    robot's state and the whole fleet, and a site shard takes no other site's observations."""
    config = tmp_path / "diagnoser.toml"
    config.write_text("[diagnoser]\nwarmup = 0.0\nwarmup_min_samples = 1\n")
    common = ("--config", str(config), "--no-state", "--log-level", "WARNING")
    sites = {"a": ["a-r1", "a-r2"], "b": ["b-r1", "b-r4"]}  # b-r1 in shard 1 of 2, b-r4 in shard 0
    assert [zlib.crc32(r.encode()) % 2 for r in sites["b"]] == [1, 0]
    metrics = {name: f"127.0.0.1:{free_tcp_port()}" for name in ("a", "b0", "b1")}
    heard = Heard()
    with ExitStack() as stack:
        central = stack.enter_context(router())
        site = {}
        for name in sites:
            site[name] = f"tcp/127.0.0.1:{free_tcp_port()}"
            stack.callback(open_session("router", connect=[central], listen=[site[name]]).close)
        stack.enter_context(qbfd_process("diagnoser", "--connect", site["a"], "--robots", "a-*",
                                         "--metrics", metrics["a"], *common))
        for i in (0, 1):
            stack.enter_context(qbfd_process("diagnoser", "--connect", site["b"], "--robots", "b-*", "--shard",
                                             f"{i}/2", "--metrics", metrics[f"b{i}"], *common))
        stack.enter_context(qbfd_process("diagnoser", "--connect", central, "--fleet-only", *common))
        agents = {name: stack.enter_context(client(site[name])) for name in sites}
        viewer = stack.enter_context(client(central))
        subscribers = heard.listen(viewer)
        tokens = [agents[name].liveliness().declare_token(keys.agent_key(r)) for name, rs in sites.items() for r in rs]
        everyone = {r: "OK" for rs in sites.values() for r in rs}
        deadline, seq, put = time.monotonic() + 40, 0, {r: 0 for r in everyone}
        while not (heard.snapshot()[2] and heard.snapshot()[2][-1].robots == everyone):
            assert time.monotonic() < deadline, f"the whole fleet OK at the centre (last: {heard.snapshot()[2][-1:]})"
            seq += 1
            for name, robots in sites.items():
                for robot in robots:
                    for component in ("x", "y"):
                        agents[name].put(keys.obs_key(robot, component), encode(observation(robot, component, seq)))
                        put[robot] += 1
            time.sleep(0.1)  # the agents' period
        states = {k for k, m in query(viewer, "qbfd/*/state") if isinstance(m, RobotState)}
        not_owned = {name: metric(address, "qbfd_observations_not_owned_total") for name, address in metrics.items()}
        for s in subscribers + tokens:
            s.undeclare()
    assert states == {keys.state_key(r) for r in everyone}
    assert set(heard.snapshot()[1]) == set(everyone)
    assert not_owned["a"] == 0, "site A's shard subscribed to a-* only: no other robot's observation reached it"
    # each of B's shards leaves the other's robot: at most what was put of it, so none of A's came
    assert 0 < not_owned["b0"] <= put["b-r1"] and 0 < not_owned["b1"] <= put["b-r4"]
