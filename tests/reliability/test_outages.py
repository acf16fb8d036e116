"""Outages against real processes on loopback: nothing lost, delivery back at once, never read as a failure.

A router process on a free port, a real agent supervising two real
processes (sampled every 0.2 s, so that an outage spans many
observations), a real diagnoser with its metrics endpoint, and a viewer
client subscribed to the estimates. The router is killed (SIGKILL) and
started again on the same port 2 s and 10 s later. Counted: observations
the agent published against those the diagnoser received and the sequence
gaps it saw; timed: from the router's return to the first observation the
diagnoser takes in and to the first estimate the viewer gets with evidence
newer than the return. Read throughout: no component ERROR, the
diagnoser's ``qbfd_router_connected`` 0 during the outage and 1 after, and
``qbfd get`` during it one line saying there is no router.

An agent frozen (SIGSTOP) for longer than its session's lease is cut off by
the router; the observation it takes when it resumes, while its session
reconnects, reaches the diagnoser all the same.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from qbfd.agent.config import load_config
from qbfd.agent.service import CACHE_MAX_SAMPLES, Agent, cache_samples
from qbfd.common.client import WatchView
from qbfd.common.schema import Estimate, decode
from qbfd.common.transport import RECONNECT_RETRY, free_tcp_port, make_config, open_session
from tests.live import ROOT, stop_group, wait_for

pytestmark = pytest.mark.slow

ROBOT = "r1"
COMPONENTS = ("a", "b")
SAMPLE = 0.2  # the agent's fixed sampling interval, s
#: a real process with a steady life: wakes 50 times a second, does nothing
STEADY = f"{sys.executable} -c 'import itertools, time; [time.sleep(0.02) for _ in itertools.count()]'"


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "qbfd", *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def scrape(address: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample a metrics endpoint serves, by name and labels."""
    with urllib.request.urlopen(f"http://{address}/metrics", timeout=2.0) as reply:
        text = reply.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text) for s in family.samples
    }


def total(samples: dict, name: str) -> float:
    """The sum of ``name`` over its labels (0 when it is not served)."""
    return sum(v for (n, _), v in samples.items() if n == name)


def erroneous(samples: dict) -> list[str]:
    """The components whose level is ERROR."""
    return [dict(labels)["component"] for (n, labels), v in samples.items()
            if n == "qbfd_component_level" and dict(labels).get("level") == "ERROR" and v == 1.0]


@dataclass
class Viewer:
    """Estimates as a client of the router receives them, with their arrival time (monotonic s)."""

    received: list[tuple[float, Estimate]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        estimate = decode(sample.payload.to_bytes(), "estimate")
        with self.lock:
            self.received.append((time.monotonic(), estimate))

    def since(self, t: float) -> list[tuple[float, Estimate]]:
        with self.lock:
            return [(at, e) for at, e in self.received if at >= t]


@dataclass
class Stack:
    port: int
    diagnoser_metrics: str
    agent_metrics: str
    viewer: Viewer
    router: subprocess.Popen
    agent: subprocess.Popen

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start_router(self) -> None:
        self.router = _start("router", "--listen", self.endpoint)
        wait_for(lambda: _listening(self.port), 15, "the router listening")

    def kill_router(self) -> None:
        os.killpg(self.router.pid, signal.SIGKILL)
        self.router.wait(5)

    def diagnoser(self) -> dict:
        return scrape(self.diagnoser_metrics)

    def published(self) -> float:
        return total(scrape(self.agent_metrics), "qbfd_agent_samples_total")


@contextmanager
def stack() -> Iterator[Stack]:
    port = free_tcp_port()
    diagnoser_metrics, agent_metrics = f"127.0.0.1:{free_tcp_port()}", f"127.0.0.1:{free_tcp_port()}"
    procs: list[subprocess.Popen] = []
    s = Stack(port, diagnoser_metrics, agent_metrics, Viewer(), None, None)  # type: ignore[arg-type]
    try:
        s.start_router()
        procs.append(_start("diagnoser", "--connect", s.endpoint, "--warmup", "2", "--log-level", "WARNING",
                            "--metrics", diagnoser_metrics))
        wait_for(lambda: _scrapes(diagnoser_metrics), 30, "the diagnoser's metrics endpoint")
        agent_args = ["agent", "--robot", ROBOT, "--connect", s.endpoint, "--min-interval", str(SAMPLE),
                      "--max-interval", str(SAMPLE), "--metrics", agent_metrics, "--log-level", "WARNING"]
        for name in COMPONENTS:
            agent_args += ["--exec", f"{name}={STEADY}"]
        s.agent = _start(*agent_args)
        procs.append(s.agent)
        session = open_session("client", connect=[s.endpoint])
        try:
            subscriber = session.declare_subscriber(f"qbfd/{ROBOT}/*/estimate", s.viewer)
            # past the warm-up: every component OK on fresh evidence
            wait_for(lambda: {e.component for _, e in s.viewer.since(0.0)[-20:] if e.level == "OK"} == set(COMPONENTS),
                     40, "every component OK", interval=0.1)
            yield s
            subscriber.undeclare()
        finally:
            session.close()
    finally:
        for proc in reversed(procs):
            stop_group(proc)
        if s.router is not None:
            stop_group(s.router)


def _scrapes(address: str) -> bool:
    try:
        scrape(address)
        return True
    except OSError:
        return False


@dataclass
class Outage:
    seconds: float
    published_during: float  # observations the agent took while the router was away
    published: float
    received: float
    seq_gaps: float
    missed: float
    to_delivery: float  # s from the router's return to the diagnoser's next observation
    to_fresh_estimate: float  # s from the router's return to an estimate on newer evidence at the viewer
    errors: list[str]
    connected_during: float | None
    connected_after: float | None
    get_output: str = ""
    get_status: int | None = None


def router_outage(s: Stack, seconds: float, ask: bool = False) -> Outage:
    """Kill the router, start it again ``seconds`` later on the same port, and count and time what follows."""
    before = s.diagnoser()
    published_at_kill = s.published()
    errors = set(erroneous(before))
    s.kill_router()
    killed = time.monotonic()
    get = None
    if ask:
        get = subprocess.Popen([sys.executable, "-m", "qbfd", "get", "qbfd/fleet", "--connect", s.endpoint], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    connected_during = None
    # the outage itself: read what the diagnoser shows until the router is due back
    while time.monotonic() < killed + seconds:
        during = s.diagnoser()
        errors.update(erroneous(during))
        connected_during = during.get(("qbfd_router_connected", ()), connected_during)
        time.sleep(0.1)  # the scenario's clock: how often the diagnoser is read while the router is away
    get_output, get_status = "", None
    if get is not None:
        out, err = get.communicate(timeout=max(0.1, killed + seconds - time.monotonic()))
        get_output, get_status = out + err, get.returncode
    received_at_return = total(s.diagnoser(), "qbfd_observations_received_total")
    published_at_return = s.published()
    s.start_router()
    back, back_wall = time.monotonic(), time.time()
    wait_for(lambda: total(s.diagnoser(), "qbfd_observations_received_total") > received_at_return, 20,
             "an observation after the router's return", interval=0.02)
    to_delivery = time.monotonic() - back
    fresh = wait_for(lambda: [at for at, e in s.viewer.since(back) if e.evidence_t and e.evidence_t > back_wall], 20,
                     "an estimate on evidence newer than the router's return", interval=0.02)
    to_fresh = fresh[0] - back
    # every observation published so far has arrived, or is counted as a gap
    published = s.published()

    def accounted() -> dict | None:
        now = s.diagnoser()
        errors.update(erroneous(now))
        got = total(now, "qbfd_observations_received_total") + total(now, "qbfd_observation_seq_gaps_total")
        return now if got >= published else None

    after = wait_for(accounted, 20, f"the diagnoser to account for {published:.0f} observations", interval=0.1)
    errors.update(e.component for _, e in s.viewer.since(0.0) if e.level == "ERROR")
    return Outage(
        seconds=seconds,
        published_during=published_at_return - published_at_kill,
        published=published,
        received=total(after, "qbfd_observations_received_total"),
        seq_gaps=total(after, "qbfd_observation_seq_gaps_total") - total(before, "qbfd_observation_seq_gaps_total"),
        missed=total(after, "qbfd_observations_missed_total") - total(before, "qbfd_observations_missed_total"),
        to_delivery=to_delivery,
        to_fresh_estimate=to_fresh,
        errors=sorted(errors),
        connected_during=connected_during,
        connected_after=after.get(("qbfd_router_connected", ())),
        get_output=get_output,
        get_status=get_status,
    )


def check(o: Outage) -> None:
    print(f"\nrouter outage of {o.seconds:g} s: {o.published_during:.0f} observations published during it; "
          f"seq gaps {o.seq_gaps:.0f}, missed {o.missed:.0f}; delivery {o.to_delivery:.2f} s and a fresh estimate "
          f"{o.to_fresh_estimate:.2f} s after the router's return; errors {o.errors}")
    # the outage spans many observations, and none is lost
    assert o.published_during >= 0.6 * o.seconds / SAMPLE, o
    assert o.seq_gaps == 0 and o.missed == 0, o
    assert o.received >= o.published, o
    assert o.to_delivery < 2.0 and o.to_fresh_estimate < 2.0, o
    # disconnected, never a failure
    assert o.errors == [], o
    assert o.connected_during == 0 and o.connected_after == 1, o


def test_a_router_outage_of_2_s_loses_no_observation():
    """Router down 2 s: every observation taken meanwhile arrives, delivery is back within 2 s, nothing reads ERROR."""
    with stack() as s:
        check(router_outage(s, 2.0))


def test_a_router_outage_of_10_s_loses_no_observation_and_get_says_no_router():
    """Router down 10 s: the same, and ``qbfd get`` during the outage says in one line that there is no router."""
    with stack() as s:
        o = router_outage(s, 10.0, ask=True)
        check(o)
        assert o.get_status == 2, o
        lines = o.get_output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"qbfd: error: no router at {s.endpoint}: "), o.get_output
        assert "Traceback" not in o.get_output and ".rs:" not in o.get_output


def test_a_frozen_agent_loses_nothing_when_it_resumes():
    """An agent stopped past its lease is cut off; what it observes on resuming, while it reconnects, arrives."""
    with stack() as s:
        before = s.diagnoser()
        os.killpg(s.agent.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            # the router closes the frozen agent's session when its lease (10 s) runs out
            wait_for(lambda: (n := s.diagnoser()) and total(n, "qbfd_component_stale") == len(COMPONENTS), 30,
                     "the frozen agent's components STALE", interval=0.2)
        finally:
            os.killpg(s.agent.pid, signal.SIGCONT)
        frozen_for = time.monotonic() - stopped
        wait_for(lambda: total(s.diagnoser(), "qbfd_component_stale") == 0, 20, "fresh evidence again", interval=0.1)
        published = s.published()
        after = wait_for(
            lambda: (n := s.diagnoser()) and total(n, "qbfd_observations_received_total")
            + total(n, "qbfd_observation_seq_gaps_total") >= published and n,
            20, "the diagnoser to account for every observation", interval=0.1,
        )
        gaps = total(after, "qbfd_observation_seq_gaps_total") - total(before, "qbfd_observation_seq_gaps_total")
        print(f"\nagent frozen {frozen_for:.1f} s: seq gaps {gaps:.0f}")
        assert frozen_for > 5.0
        assert gaps == 0 and total(after, "qbfd_observations_missed_total") == 0
        assert erroneous(after) == []


def test_watch_says_disconnected_while_its_router_is_gone():
    """The watch frame's first line says it has no router, not that the diagnoser left with the router's tokens."""
    view = WatchView(started=0.0)
    view.router("r", True, 0.0)
    view.token("qbfd/diagnoser", True, 0.0)
    view.add("qbfd/fleet", object(), 1.0)
    view.router("r", False, 2.0)
    view.token("qbfd/diagnoser", False, 2.0)  # the router took the diagnoser's token with it
    assert view.status(5.0) == "disconnected: no router for 3 s; showing what it published 4 s ago"
    view.router("r", True, 6.0)
    view.token("qbfd/diagnoser", True, 6.0)
    view.add("qbfd/fleet", object(), 6.5)
    assert view.status(7.0).startswith("diagnoser up")


def _router_event(connected: bool, zid: str = "r") -> SimpleNamespace:
    """A transport event as zenoh hands it to a listener: a router connection opened or closed."""
    kind = zenoh.SampleKind.PUT if connected else zenoh.SampleKind.DELETE
    return SimpleNamespace(kind=kind, transport=SimpleNamespace(whatami=zenoh.WhatAmI.ROUTER, zid=zid))


def test_an_agent_without_a_router_leaves_out_the_message_rates():
    """Messages on a component's topics come through the router: an interval without one has no msg_rate, not zero."""
    config = load_config(robot=ROBOT, watch=[("me", f"pid:{os.getpid()}")], topics=[("me", "demo/out")],
                         inputs=[("me", "demo/in")])
    clock = [100.0]
    agent = Agent(config, session=None, monotonic=lambda: clock[0])  # type: ignore[arg-type]  # start() is not called
    try:
        me = agent.components[0]
        agent._on_transport(_router_event(True))
        me.last_sample = clock[0]
        clock[0] += 1.0
        assert {"msg_rate", "input_rate"} <= set(agent._observe(me, clock[0])[1])
        me.last_sample = clock[0]
        agent._on_transport(_router_event(False))  # lost during the interval
        clock[0] += 1.0
        assert not {"msg_rate", "input_rate"} & set(agent._observe(me, clock[0])[1])
        me.last_sample = clock[0]
        clock[0] += 0.5
        agent._on_transport(_router_event(True))  # back during the next: still blind for it
        clock[0] += 0.5
        assert not {"msg_rate", "input_rate"} & set(agent._observe(me, clock[0])[1])
        me.last_sample = clock[0]
        clock[0] += 1.0
        assert {"msg_rate", "input_rate"} <= set(agent._observe(me, clock[0])[1])
    finally:
        agent.close()


def test_clients_retry_their_router_within_a_second_unless_the_file_says_otherwise(tmp_path):
    """The reconnection back-off of clients is capped at 1 s; a connect/retry of --zenoh-config is kept as it is."""
    config = make_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(config.get_json("connect/retry")) == {**RECONNECT_RETRY, "period_increase_factor": 2.0}
    assert RECONNECT_RETRY["period_max_ms"] <= 1000
    assert json.loads(make_config("router", listen=["tcp/127.0.0.1:7447"]).get_json("connect/retry")) is None
    own = tmp_path / "zenoh.json5"
    own.write_text("{connect: {retry: {period_max_ms: 8000}}}")
    kept = json.loads(make_config("client", config_file=own).get_json("connect/retry"))
    assert kept["period_max_ms"] == 8000 and kept["period_init_ms"] is None


def test_an_agent_caches_30_s_of_observations_at_its_fastest_rate_within_a_bound():
    """The cache holds an outage of 10 s with room to spare, and stays bounded at any rate."""
    assert cache_samples(1.0) == 30 and cache_samples(SAMPLE) == 150
    assert cache_samples(1e-6) == CACHE_MAX_SAMPLES and cache_samples(3600.0) == 1
