"""Forged, huge, future and invented observations against real processes on loopback.

A router on a free port, a real diagnoser (with its metrics endpoint and a
configuration that forgets quickly) and a real agent supervising two real
processes, sampled every 0.5 s. A test client, with no more rights than
any other, puts what a careless or hostile publisher might: sequence
numbers of 2^63, source times 10^7 s ahead, names of 40,000 characters,
``.`` and ``..``, and thousands of invented components. The real
components must keep getting estimates of their own observations, on
time; the refusals are read from the diagnoser's counters; the robot's
state keeps fitting one message and forgets the invented names. Last, the
diagnoser flooded with invented components must end within 2 s of SIGTERM.
"""

from __future__ import annotations

import os
import random
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import msgpack
import pytest
import zenoh

from qbfd.common import keys
from qbfd.common.metrics import read_metric
from qbfd.common.schema import (
    MAX_MESSAGE_BYTES,
    Estimate,
    Observation,
    RobotState,
    decode_estimate,
    decode_observation,
    decode_robot_state,
    encode,
)
from qbfd.common.transport import free_tcp_port
from tests.live import client, qbfd_process, router, wait_for

pytestmark = pytest.mark.slow

ROBOT = "r1"
REAL = ("a", "b")
SAMPLE = 0.5  # the agent's sampling interval, s
STALE_AFTER = 3.0
FORGET_AFTER = 8.0
#: a real process with a steady life
STEADY = f"{sys.executable} -c 'import itertools, time; [time.sleep(0.02) for _ in itertools.count()]'"
NORMAL = {"cpu": 1.0, "memory": 1e7, "threads": 1.0}


def metric(address: str, name: str, **labels: str) -> float:
    """The value of one sample of the diagnoser's metrics endpoint (0 when it is not served)."""
    return read_metric(address, name, **labels)


def serving(address: str) -> bool:
    try:
        metric(address, "qbfd_components")
        return True
    except OSError:
        return False


@dataclass
class Heard:
    """What a client of the router receives of robot r1, each with its arrival time (monotonic s)."""

    observations: list[tuple[float, Observation]] = field(default_factory=list)
    estimates: list[tuple[float, Estimate]] = field(default_factory=list)
    states: list[tuple[float, int, RobotState]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_observation(self, sample: zenoh.Sample) -> None:
        try:
            obs = decode_observation(sample.payload.to_bytes())
        except Exception:  # what the forger puts is not this client's business
            return
        with self.lock:
            self.observations.append((time.monotonic(), obs))

    def on_estimate(self, sample: zenoh.Sample) -> None:
        est = decode_estimate(sample.payload.to_bytes())
        with self.lock:
            self.estimates.append((time.monotonic(), est))

    def on_state(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self.lock:
            self.states.append((time.monotonic(), len(data), decode_robot_state(data)))

    def snapshot(self) -> tuple[list[tuple[float, Observation]], list[tuple[float, Estimate]], list[tuple[float, int, RobotState]]]:
        with self.lock:
            return list(self.observations), list(self.estimates), list(self.states)


@dataclass
class Stack:
    endpoint: str
    metrics: str
    session: zenoh.Session
    heard: Heard
    log: list[str]

    def refused(self, reason: str) -> float:
        return metric(self.metrics, "qbfd_observations_refused_total", reason=reason)


def _collect(stream, into: list[str]) -> None:
    for line in stream:
        into.append(line)


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Iterator[Stack]:
    config = tmp_path_factory.mktemp("forgery") / "diagnoser.toml"
    # every step published (publish_change 0): each real observation's own estimate is what is timed
    config.write_text(f"[diagnoser]\nwarmup = 2.0\nstale_after = {STALE_AFTER}\nforget_after = {FORGET_AFTER}\n"
                      "publish_change = 0.0\n")
    address = f"127.0.0.1:{free_tcp_port()}"
    agent_args = ["agent", "--robot", ROBOT, "--min-interval", str(SAMPLE), "--max-interval", str(SAMPLE),
                  "--log-level", "WARNING"]
    for name in REAL:
        agent_args += ["--exec", f"{name}={STEADY}"]
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--config", str(config), "--metrics", address, "--log-level", "INFO",
        capture=True,
    ) as diagnoser, client(endpoint) as session:
        log: list[str] = []
        threading.Thread(target=_collect, args=(diagnoser.stdout, log), daemon=True).start()
        wait_for(lambda: serving(address), 30, "the diagnoser's metrics endpoint", interval=0.2)
        heard = Heard()
        subscribers = [
            session.declare_subscriber(f"qbfd/{ROBOT}/*/obs", heard.on_observation),
            session.declare_subscriber(f"qbfd/{ROBOT}/*/estimate", heard.on_estimate),
            session.declare_subscriber(keys.state_key(ROBOT), heard.on_state),
        ]
        with qbfd_process(*agent_args, "--connect", endpoint):
            wait_for(lambda: {e.component for _, e in heard.snapshot()[1][-20:] if e.level == "OK"} >= set(REAL),
                     40, "the real components OK", interval=0.1)
            yield Stack(endpoint, address, session, heard, log)
        for s in subscribers:
            s.undeclare()
        assert diagnoser.poll() is None, "the diagnoser died"


def forge(session: zenoh.Session, component: str, seq: int, t: float, *, robot: str = ROBOT,
          incarnation: int | None = None, key: str | None = None, every_one: bool = False) -> None:
    """A forged observation; ``every_one``: congestion control BLOCK, so that none of a burst is dropped on the
    way (the default, DROP, loses some of thousands put at once, which then are never there to be forgotten)."""
    fields = dict(v=1, robot=robot, component=component, seq=seq, t=t, interval=1.0, alive=True, metrics=NORMAL)
    if incarnation is not None:
        fields["incarnation"] = incarnation
    congestion = zenoh.CongestionControl.BLOCK if every_one else zenoh.CongestionControl.DROP
    session.put(key or keys.obs_key(robot, component), msgpack.packb(fields), congestion_control=congestion)


def real_incarnation(heard: Heard, component: str) -> int | None:
    """The incarnation of the real agent: that of the first observation heard, before any forgery."""
    return next(o.incarnation for _, o in heard.snapshot()[0] if o.component == component)


def real_lags(heard: Heard, component: str, since: float) -> tuple[list[float], int, int]:
    """For the real agent's observations of ``component`` after ``since`` (and over 1 s ago: a younger one may
    still have its estimate on the way): the delay from the observation reaching the client to its estimate
    reaching it, how many got an estimate, how many there were."""
    observations, estimates, _ = heard.snapshot()
    agent = real_incarnation(heard, component)
    until = time.monotonic() - 1.0
    real = {o.seq: at for at, o in observations
            if o.component == component and since <= at <= until and o.incarnation == agent}
    answered: dict[int, float] = {}
    for at, est in estimates:
        if est.component == component and est.obs_seq in real and est.obs_seq not in answered:
            answered[est.obs_seq] = at - real[est.obs_seq]
    return sorted(answered.values()), len(answered), len(real)


def test_forged_sequence_numbers_and_times_are_refused_and_lock_nothing_out(stack):
    """seq 2^63, t 10^7 s ahead, 2^64-1 under another incarnation, and seeded random forgeries on a real component:
    the far ones are refused (future_time, seq_jump), the rest lock the real stream out for at most a resync; every
    other real observation of it gets its estimate within 1 s, and its neighbour is untouched."""
    session, heard = stack.session, stack.heard
    rng = random.Random(20261215)
    future_before, jump_before = stack.refused("future_time"), stack.refused("seq_jump")
    start = time.monotonic()
    forge(session, "a", 2**63, time.time())
    forge(session, "a", 2**63, time.time() + 1e7)
    forge(session, "a", 2**64 - 1, time.time() + 1e7, incarnation=12345)
    forgeries = 3
    deadline = start + 10.0
    agent = real_incarnation(heard, "a")
    while time.monotonic() < deadline:  # one forgery every 0.5 s for 10 s, among the real samples
        last_real = max(o.seq for _, o in heard.snapshot()[0] if o.component == "a" and o.incarnation == agent)
        seq = rng.choice([2**63, last_real + rng.randint(2, 900), last_real + 5000, 0])
        ahead = rng.choice([0.0, 20.0, 1e7])
        forge(session, "a", seq, time.time() + ahead, incarnation=rng.choice([None, 777]))
        forgeries += 1
        time.sleep(SAMPLE)  # the pace of the forger, not a synchronisation
    end = time.monotonic()
    wait_for(lambda: real_lags(heard, "a", end)[1] >= 4, 10, "estimates of a's real observations after the forgeries")
    assert stack.refused("future_time") - future_before >= 2
    assert stack.refused("seq_jump") - jump_before >= 1
    lags, answered, total = real_lags(heard, "a", start)
    refused_real = total - answered
    resyncs = metric(stack.metrics, "qbfd_observation_resyncs_total")
    print(f"\nforgeries {forgeries}; real observations of a {total}, with an estimate {answered}, "
          f"lag p50 {lags[len(lags) // 2]:.3f} s, max {lags[-1]:.3f} s; resyncs {resyncs:.0f}")
    assert lags[-1] < 1.0
    # only those refused until a resync (3 observations over 1 s each time) are lost
    assert refused_real <= 3 * max(resyncs, 1) + 2
    neighbour, answered_b, total_b = real_lags(heard, "b", start)
    assert answered_b >= total_b - 1 and neighbour[-1] < 1.0


@pytest.mark.parametrize("robot", [".", ".."])
def test_dot_robots_and_40000_character_names_are_refused_as_bad_keys(stack, robot):
    """'.'/'..' robots and a 40,000-character component name are bad keys (counted); nothing of them is published."""
    bad_before = stack.refused("bad_key")
    huge = "c" * 40_000
    # BLOCK: with DROP, a put can be lost on the way on a loaded host (seen in a full suite's run), and one that
    # never arrives is never refused
    forge(stack.session, "a", 0, time.time(), robot=robot, key=f"qbfd/{robot}/a/obs", every_one=True)
    forge(stack.session, huge, 0, time.time(), key=f"qbfd/{ROBOT}/{huge}/obs", every_one=True)
    wait_for(lambda: stack.refused("bad_key") - bad_before >= 2, 10, "both refused as bad keys")
    _, _, states = stack.heard.snapshot()
    assert all(huge not in s.components for _, _, s in states[-5:])


@pytest.mark.alone  # its 1 s bound on real lags measured a neighbour's load too (1.003 s beside another test)
def test_thousands_of_invented_names_keep_the_state_within_the_limit_and_are_forgotten(stack):
    """3,000 invented 64-character components: every robot state stays within MAX_MESSAGE_BYTES (counting the rest
    in omitted), the real components keep their estimates on time, no traceback floods the log, and FORGET_AFTER
    later the invented ones are forgotten (counted) and the robot is no longer STALE because of them."""
    session, heard = stack.session, stack.heard
    forgotten_before = metric(stack.metrics, "qbfd_components_forgotten_total")
    names = [f"ghost{i}".ljust(64, "g") for i in range(3000)]
    start = time.monotonic()
    for name in names:
        forge(session, name, 0, time.time(), every_one=True)
    wait_for(lambda: any(s.omitted > 0 for at, _, s in heard.snapshot()[2] if at >= start), 20,
             "a robot state counting components it could not list", interval=0.1)
    wait_for(lambda: any(s.level == "STALE" and s.omitted > 0 for at, _, s in heard.snapshot()[2] if at >= start),
             3 * STALE_AFTER + 5, "the invented components stale", interval=0.1)
    mid = time.monotonic()
    lags, answered, total = real_lags(heard, "a", start)
    assert lags and lags[-1] < 1.0 and answered >= total - 1
    wait_for(lambda: metric(stack.metrics, "qbfd_components_forgotten_total") - forgotten_before >= len(names),
             FORGET_AFTER + 3 * STALE_AFTER + 10, "the invented components forgotten", interval=0.5)
    wait_for(lambda: (s := heard.snapshot()[2]) and set(s[-1][2].components) == set(REAL) and s[-1][2].level == "OK",
             10, "the robot state back to its real components, OK", interval=0.1)
    _, _, states = heard.snapshot()
    sizes = [size for at, size, _ in states if at >= start]
    assert max(sizes) <= MAX_MESSAGE_BYTES
    lags, answered, total = real_lags(heard, "b", mid)
    assert lags and lags[-1] < 1.0 and answered >= total - 1
    tracebacks = sum("Traceback" in line for line in stack.log)
    assert tracebacks <= 3, "".join(stack.log[-40:])


def flood(endpoint: str, stop: threading.Event, count: list[int]) -> None:
    """Invented components, as fast as one client can put them, until ``stop``."""
    with client(endpoint) as session:
        i = 0
        while not stop.is_set():
            obs = Observation(robot=f"flood{i % 50}", component=f"c{i}", seq=0, t=time.time(), interval=1.0,
                              alive=True, metrics=NORMAL)
            session.put(keys.obs_key(obs.robot, obs.component), encode(obs))
            i += 1
            count[0] = i


def test_sigterm_ends_a_flooded_diagnoser_within_two_seconds():
    """A diagnoser taking in thousands of invented components, a flood of them waiting, ends within 2 s of SIGTERM."""
    address = f"127.0.0.1:{free_tcp_port()}"
    with router() as endpoint, qbfd_process("diagnoser", "--connect", endpoint, "--metrics", address,
                                            "--log-level", "WARNING") as proc:
        wait_for(lambda: serving(address), 30, "the diagnoser's metrics endpoint", interval=0.2)
        stop, count = threading.Event(), [0]
        flooders = [threading.Thread(target=flood, args=(endpoint, stop, count), daemon=True) for _ in range(1)]
        for f in flooders:
            f.start()
        try:
            # scraped seldom: a page of thousands of components costs the diagnoser a good part of a second
            wait_for(lambda: metric(address, "qbfd_components") >= 5_000, 120, "5,000 invented components taken in",
                     interval=2.0)
            busy = metric(address, "qbfd_queue_depth")
            sent = time.monotonic()
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(10)
            took = time.monotonic() - sent
        finally:
            stop.set()
            for f in flooders:
                f.join(10)
        print(f"\nSIGTERM under a flood of {count[0]:,} invented components ({busy:,.0f} waiting): ended in {took:.2f} s")
        assert took < 2.0
