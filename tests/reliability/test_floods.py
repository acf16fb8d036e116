"""Floods against a real diagnoser on loopback: poison mixed into a valid stream.

Poison: a test client puts one valid stream of observations twice, to a
component ``clean`` and to a twin ``poisoned``, the same observation
(healthy, then an endless loop, healthy, a crash, healthy again) back to back
at 10 Hz; between them it puts 10,000 poison samples aimed at ``poisoned``:
random bytes, wrong types, NaN and inf, huge numbers, wrong schema versions,
messages over 64 KiB, wildcard keys and payloads that name another component
than their key. What the test sent decides how many of each the diagnoser
must count, by reason; the twin ``clean`` is the control: ``poisoned`` must
get an estimate for every valid observation, and the same estimate as
``clean`` for it.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import pytest
import zenoh

from qbfd.common import keys
from qbfd.common.errors import DecodeError
from qbfd.common.schema import Estimate, decode_estimate
from qbfd.common.transport import free_tcp_port
from qbfd.sim.poison import HEALTHY
from qbfd.sim.poison import samples as poison_samples
from tests.live import client, qbfd_process, router, wait_for
from tests.reliability.test_forgery import STEADY, metric, serving

pytestmark = pytest.mark.slow

ROBOT = "r1"
RATE = 10.0  # valid observations per second and component
POISON = 10_000
LOOP = {"cpu": 99.0, "memory": 3.0e7, "threads": 4.0, "ctx_voluntary_rate": 0.0, "ctx_involuntary_rate": 100.0,
        "threads_running": 1.0}
#: (seconds, what) of the valid stream: warm-up and healthy, an endless loop, healthy, a crash, healthy
SCHEDULE = [(8.0, "healthy"), (6.0, "loop"), (6.0, "healthy"), (6.0, "crash"), (8.0, "healthy")]


def valid_observation(component: str, seq: int, phase: str, rng: random.Random) -> dict:
    """One valid observation of ``phase``; the jitter is drawn by the caller, once for both twins."""
    if phase == "crash":
        metrics: dict[str, float] = {}
    else:
        base = HEALTHY if phase == "healthy" else LOOP
        metrics = {k: v * rng.uniform(0.9, 1.1) for k, v in base.items()}
    return dict(v=1, robot=ROBOT, component=component, seq=seq, t=time.time(), interval=1.0 / RATE,
                alive=phase != "crash", metrics=metrics)


@dataclass
class Heard:
    """Estimates of r1's components as a viewer receives them, the first one per observation kept."""

    first: dict[tuple[str, int], Estimate] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        try:  # a wildcard put of the poisoner reaches this subscriber too
            est = decode_estimate(sample.payload.to_bytes())
        except DecodeError:
            return
        if est.obs_seq is None:
            return
        with self.lock:
            self.first.setdefault((est.component, est.obs_seq), est)

    def of(self, component: str) -> dict[int, Estimate]:
        with self.lock:
            return {seq: est for (c, seq), est in self.first.items() if c == component}


def test_ten_thousand_poison_samples_lose_nothing_valid_and_are_counted_by_reason(tmp_path):
    config = tmp_path / "diagnoser.toml"
    # every step published (publish_change 0): each valid observation's own estimate is compared. The
    # warm-up ends at a count of samples, not at a time: the twins' observations of one instant may be
    # taken in by two passes of the intake, a clock tick apart, and a time would end one twin's a sample early
    config.write_text("[diagnoser]\nwarmup = 0.0\nwarmup_min_samples = 20\npublish_change = 0.0\n")
    address = f"127.0.0.1:{free_tcp_port()}"
    rng = random.Random(20261215)
    poison = poison_samples(rng, POISON)
    expected = Counter(reason for _, _, reason in poison)
    stream = list(enumerate(phase for seconds, phase in SCHEDULE for _ in range(int(seconds * RATE))))
    per_gap = POISON / (len(stream) - 1)
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--config", str(config), "--metrics", address, "--no-state",
        "--log-level", "WARNING",
    ), client(endpoint) as session:
        wait_for(lambda: serving(address), 30, "the diagnoser's metrics endpoint", interval=0.2)
        heard = Heard()
        subscriber = session.declare_subscriber(f"qbfd/{ROBOT}/*/estimate", heard)
        block = zenoh.CongestionControl.BLOCK  # the test's own puts must all arrive: it counts them
        sent, start = 0.0, time.monotonic()
        for i, (seq, phase) in enumerate(stream):
            jitter = random.Random(seq)  # the same draw for both twins
            for twin in ("clean", "poisoned"):
                obs = valid_observation(twin, seq, phase, random.Random(jitter.random()))
                session.put(keys.obs_key(ROBOT, twin), msgpack.packb(obs), congestion_control=block)
            if i < len(stream) - 1:
                upto = round((i + 1) * per_gap)
                for key, payload, _ in poison[int(sent):upto]:
                    session.put(key, payload, congestion_control=block)
                sent = upto
            # the pace of the publisher, not a synchronisation
            time.sleep(max(0.0, start + (i + 1) / RATE - time.monotonic()))
        last = stream[-1][0]
        wait_for(lambda: last in heard.of("clean") and last in heard.of("poisoned"), 15,
                 "the estimates of the last valid observation")
        counted = {}

        def all_counted() -> bool:
            counted.update({r: metric(address, "qbfd_observations_refused_total", reason=r) for r in expected})
            return all(counted[r] >= n for r, n in expected.items())

        wait_for(all_counted, 15, "every poison sample counted", interval=0.2)
        gaps = metric(address, "qbfd_observation_seq_gaps_total")
        dropped = metric(address, "qbfd_queue_dropped_total")
        subscriber.undeclare()

    print(f"\n{POISON} poison samples, by reason: {dict(sorted(expected.items()))}")
    assert counted == {r: float(n) for r, n in expected.items()}, "each poison sample counted once, under its reason"
    assert gaps == 0 and dropped == 0
    clean, poisoned = heard.of("clean"), heard.of("poisoned")
    valid = {seq for seq, _ in stream}
    assert set(poisoned) == valid and set(clean) == valid, "an estimate for every valid observation"
    differ = [seq for seq in valid if (clean[seq].level, clean[seq].diagnosis) != (poisoned[seq].level,
                                                                                 poisoned[seq].diagnosis)]
    worst = max(abs(clean[s].p_failure - poisoned[s].p_failure) for s in valid)
    print(f"valid observations {len(valid)} per twin; level or diagnosis differ on {len(differ)}; "
          f"largest p_failure difference {worst:.2e}")
    # the twins' observations arrive some µs apart, which the filter's prediction sees: nothing else may differ
    assert worst < 0.01 and not differ
    diagnosed = {poisoned[s].diagnosis for s in valid if poisoned[s].level == "ERROR"}
    assert {"endless_loop", "crash"} <= diagnosed, "the stream's failures are diagnosed through the poison"




INVENTED = 100_000
#: The cap of the flooded diagnoser: memory is bounded by it, whatever names are invented
#: (the default, 100,000, takes in all of them; its figures are in docs/operations.md)
CAP = 20_000
REAL = ("a", "b")


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


#: Puts argv[2] observations of invented components through argv[1], every one delivered (congestion BLOCK).
FLOODER = """
import sys, time, msgpack, zenoh
from qbfd.common import keys
from qbfd.common.transport import open_session
session = open_session("client", connect=[sys.argv[1]])
metrics = {"cpu": 3.0, "memory": 3.0e7, "threads": 4.0}
for i in range(int(sys.argv[2])):
    robot, name = f"flood{i % 100}", f"ghost{i}"
    obs = dict(v=1, robot=robot, component=name, seq=0, t=time.time(), interval=1.0, alive=True, metrics=metrics)
    session.put(keys.obs_key(robot, name), msgpack.packb(obs), congestion_control=zenoh.CongestionControl.BLOCK)
# a query after the puts, answered by the diagnoser: they have left this session when its answer is back
# (closing at once would drop what is still queued in it)
list(session.get(keys.FLEET_KEY, timeout=60.0))
session.close()
"""


def answer_lags(arrivals: dict[tuple[str, int], float], estimated: dict[tuple[str, int], float], since: float,
                until: float) -> tuple[list[float], list[tuple[str, int]]]:
    """For each observation that reached the client between ``since`` and ``until``, the delay to the first
    estimate of its component that took it into account (obs_seq at least its seq: a step whose change was too
    small is published with a later one); and those never taken into account."""
    lags, unanswered = [], []
    for (component, seq), at in arrivals.items():
        if not since <= at <= until:
            continue
        later = [t for (c, s), t in estimated.items() if c == component and s >= seq and t >= at]
        if later:
            lags.append(min(later) - at)
        else:
            unanswered.append((component, seq))
    return sorted(lags), unanswered


@pytest.mark.alone
def test_a_hundred_thousand_invented_names_keep_real_estimates_on_time(tmp_path):
    """100,000 invented components, as fast as one client puts them, while a real agent's two components go on:
    CAP are taken in and the rest refused (counted), the real components' observations all reach an estimate
    within 1 s (p99), meanwhile and once the names are taken in, zenoh get answers
    within 1 s, the RSS stays within what CAP components cost, and SIGTERM ends the diagnoser within 2 s."""
    config = tmp_path / "diagnoser.toml"
    # every step published (publish_change 0): what is timed is the intake, not the holding back of small changes
    config.write_text(f"[diagnoser]\nmax_components = {CAP}\npublish_change = 0.0\n")
    address = f"127.0.0.1:{free_tcp_port()}"
    agent_args = ["agent", "--robot", ROBOT, "--min-interval", "0.5", "--max-interval", "0.5", "--log-level", "WARNING"]
    for name in REAL:
        agent_args += ["--exec", f"{name}={STEADY}"]
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--config", str(config), "--metrics", address, "--no-state",
        "--log-level", "WARNING",
    ) as diagnoser, client(endpoint) as session, qbfd_process(*agent_args, "--connect", endpoint):
        wait_for(lambda: serving(address), 30, "the diagnoser's metrics endpoint", interval=0.2)
        arrivals: dict[tuple[str, int], float] = {}
        estimated: dict[tuple[str, int], float] = {}
        lock = threading.Lock()

        def on_obs(sample: zenoh.Sample) -> None:
            obs = msgpack.unpackb(sample.payload.to_bytes())
            with lock:
                arrivals.setdefault((obs["component"], obs["seq"]), time.monotonic())

        def on_est(sample: zenoh.Sample) -> None:
            est = decode_estimate(sample.payload.to_bytes())
            if est.obs_seq is not None:
                with lock:
                    estimated.setdefault((est.component, est.obs_seq), time.monotonic())

        subs = [session.declare_subscriber(keys.obs_key(ROBOT, c), on_obs) for c in REAL]
        subs += [session.declare_subscriber(keys.estimate_key(ROBOT, c), on_est) for c in REAL]
        wait_for(lambda: len(estimated) >= 10, 40, "estimates of the real components")
        rss_before = rss_mib(diagnoser.pid)
        start = time.monotonic()
        # the flooder is a process of its own, as a careless or hostile client would be: this one only watches
        subprocess.run([sys.executable, "-c", FLOODER, endpoint, str(INVENTED)], check=True, timeout=120)
        flooded = time.monotonic() - start
        gets: list[float] = []
        rss: list[float] = []

        def taken_in() -> bool:
            t0 = time.monotonic()
            replies = [r for r in session.get(keys.estimate_key(ROBOT, "a"), timeout=10.0) if r.ok is not None]
            assert len(replies) == 1, "zenoh get answers, once"
            gets.append(time.monotonic() - t0)
            rss.append(rss_mib(diagnoser.pid))
            return metric(address, "qbfd_observations_refused_total", reason="too_many_components") >= (
                INVENTED - (CAP - len(REAL)))

        wait_for(taken_in, 240, "every invented name taken in or refused", interval=1.0)
        took_in = time.monotonic() - start
        assert metric(address, "qbfd_components") == CAP
        end = time.monotonic()
        wait_for(lambda: sum(1 for k in estimated if arrivals.get(k, 0) > end + 5.0) >= 4, 30, "real estimates after")
        with lock:
            lags, unanswered = answer_lags(arrivals, estimated, start, end)
            after, unanswered_after = answer_lags(arrivals, estimated, end, end + 5.0)
        sent = time.monotonic()
        os.killpg(diagnoser.pid, signal.SIGTERM)
        diagnoser.wait(10)
        stopped = time.monotonic() - sent
        for s in subs:
            s.undeclare()
    p99 = lags[int(0.99 * (len(lags) - 1))]
    print(f"\n{INVENTED:,} invented put in {flooded:.1f} s, taken in or refused after {took_in:.1f} s; real lags "
          f"p50 {lags[len(lags) // 2]:.3f} s p99 {p99:.3f} s max {lags[-1]:.3f} s over {len(lags)}, unanswered "
          f"{len(unanswered)}; get p50 {sorted(gets)[len(gets) // 2]:.3f} s max {max(gets):.3f} s; "
          f"RSS {rss_before:.0f} -> max {max(rss):.0f} MiB; SIGTERM {stopped:.2f} s")
    print(f"after the flood: real lags p50 {after[len(after) // 2]:.3f} s max {after[-1]:.3f} s over {len(after)}")
    # while the names are taken in (about 20 s on this machine): p99 0.04 to 0.14 s alone on a quiet machine. It
    # was 0.3 to 2.5 s while the diagnoser declared publishers for invented names, which zenoh's receive threads,
    # here and in the router, then walked for every sample of the flood (see DiagnoserService._established)
    assert p99 < 1.0 and not unanswered
    assert after and after[-1] < 1.0 and not unanswered_after
    assert max(gets) < 1.0
    # what CAP components cost, with room: about 13 KiB each was measured at 100,000
    assert max(rss) - rss_before < CAP * 40 / 1024
    assert stopped < 2.0
