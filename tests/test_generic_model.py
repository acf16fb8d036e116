"""The built-in generic model with demand, thread states and trends, through the diagnoser's pure engine.

The readings are shaped like the agent's for a request-driven server (a
listening socket, replies on a topic, a log) and for a periodic producer
(no demand measured). Expected behaviour comes from the issue's definition
of each case: idle is not a deadlock, demand without progress is.
"""

from __future__ import annotations

import random

import pytest

from qbfd.common.evidence import EvidenceDeriver, demand_driven, demand_present, known_observation
from qbfd.common.model import load_builtin
from qbfd.common.schema import Observation
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import DiagnosisEngine

SERVER_STEADY = {
    "cpu": 6.0, "memory": 40e6, "threads": 5.0, "fds": 30.0, "msg_rate": 20.0, "console_rate": 2.0,
    "read_bytes_rate": 4000.0, "write_bytes_rate": 9000.0, "ctx_voluntary_rate": 60.0, "ctx_involuntary_rate": 1.0,
    "threads_running": 0.0, "threads_event_wait": 0.2, "threads_lock_wait": 0.8, "threads_timer_sleep": 0.0,
    "threads_disk_wait": 0.0, "threads_stopped": 0.0,
    "socket_pending_bytes": 0.0, "socket_connections": 3.0, "listen_backlog": 0.0, "listen_sockets": 1.0,
}
# clients quiet: the main thread waits in epoll, a timer still wakes it 10 times a second
SERVER_IDLE = {**SERVER_STEADY, "cpu": 0.1, "msg_rate": 0.0, "console_rate": 0.0, "read_bytes_rate": 0.0,
               "write_bytes_rate": 0.0, "ctx_voluntary_rate": 10.0}
# blocked in a long command while clients keep sending: requests pile up unread
SERVER_BLOCKED = {**SERVER_IDLE, "ctx_voluntary_rate": 0.0, "socket_pending_bytes": 2400.0,
                  "threads_event_wait": 0.0, "threads_timer_sleep": 0.2}
# a database backend forked per connection: no listener of its own, one served connection, its
# log shared with every other backend (lines keep coming whatever it does); no topic
BACKEND_STEADY = {
    "cpu": 4.0, "memory": 20e6, "memory_private": 4e6, "threads": 1.0, "fds": 20.0, "console_rate": 8.0,
    "read_bytes_rate": 100.0, "write_bytes_rate": 800.0, "ctx_voluntary_rate": 20.0, "ctx_involuntary_rate": 1.0,
    "threads_running": 0.0, "threads_event_wait": 1.0, "threads_lock_wait": 0.0, "threads_timer_sleep": 0.0,
    "threads_disk_wait": 0.0, "threads_stopped": 0.0, "socket_pending_bytes": 0.0, "socket_connections": 1.0,
    "listen_backlog": 0.0, "listen_sockets": 0.0, "connections_served": 1.0, "requests_unanswered": 0.0,
}
# its client quiet: it waits in epoll for the next query
BACKEND_IDLE = {**BACKEND_STEADY, "cpu": 0.0, "read_bytes_rate": 0.0, "write_bytes_rate": 0.0, "ctx_voluntary_rate": 0.0}
# waiting for a table lock another session holds: also in epoll (on its latch), but a query is unanswered
BACKEND_LOCKED = {**BACKEND_IDLE, "requests_unanswered": 1.0}
PRODUCER = {"cpu": 12.0, "memory": 30e6, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0,
            "ctx_voluntary_rate": 25.0, "threads_running": 0.0, "threads_event_wait": 0.5, "threads_lock_wait": 0.5,
            "socket_pending_bytes": 0.0, "socket_connections": 1.0}
PRODUCER_DEADLOCK = {**PRODUCER, "cpu": 0.0, "msg_rate": 0.0, "console_rate": 0.0, "ctx_voluntary_rate": 0.0}


class Feed:
    """One component fed through the engine at 1 s intervals, with seeded jitter on the rates."""

    def __init__(self, engine: DiagnosisEngine, component: str = "kv", seed: int = 7):
        self.engine, self.component, self.rng = engine, component, random.Random(seed)
        self.t, self.seq = 1000.0, 0

    def run(self, metrics: dict, seconds: int, alive: bool = True) -> list:
        out = []
        for _ in range(seconds):
            jittered = {k: v * self.rng.uniform(0.85, 1.15) if k.endswith("rate") or k == "cpu" else v
                        for k, v in metrics.items()}
            o = Observation(robot="r1", component=self.component, seq=self.seq, t=self.t, interval=1.0,
                            alive=alive, metrics=jittered if alive else {})
            out.append(self.engine.observe(o, self.t))
            self.engine.tick(self.t)
            self.t += 1.0
            self.seq += 1
        return out


@pytest.fixture
def engine() -> DiagnosisEngine:
    return DiagnosisEngine(load_config(overrides={"warmup": 30.0}))


def test_generic_model_reads_only_what_agents_send_or_the_diagnoser_derives():
    """Every observation of the generic model is an agent metric or a derived one; resource_leak is a root cause."""
    spec = load_builtin("generic")
    assert spec.states == ("ok", "deadlock", "endless_loop", "crash", "resource_leak")
    assert [n for n in spec.observations if not known_observation(n)] == []
    assert {"stall", "blocked", "growth", "ctx_voluntary_rate"} <= set(spec.observations)


def test_stall_needs_demand_and_is_absent_without_it():
    """stall is 1 for unread demand without progress, 0 with progress, absent without demand or for a producer."""
    d = EvidenceDeriver(["stall"])
    assert d.derive(0, SERVER_BLOCKED)["stall"] == 1.0
    assert d.derive(1, {**SERVER_BLOCKED, "msg_rate": 3.0})["stall"] == 0.0
    assert "stall" not in d.derive(2, SERVER_IDLE)
    assert "stall" not in d.derive(3, {**PRODUCER, "socket_pending_bytes": 100.0})  # no demand measured
    # a zenoh component: its session keeps reading bytes, but the outputs the user named are what counts
    zenoh = {"input_rate": 5.0, "msg_rate": 0.0, "read_bytes_rate": 800.0, "write_bytes_rate": 300.0}
    assert d.derive(4, zenoh)["stall"] == 1.0
    assert demand_driven(SERVER_IDLE) and not demand_present(SERVER_IDLE) and not demand_driven(PRODUCER)
    # a server without a topic: its own voluntary switches are its progress, not a log other processes write too
    assert d.derive(5, BACKEND_LOCKED)["stall"] == 1.0
    assert d.derive(6, {**BACKEND_LOCKED, "ctx_voluntary_rate": 30.0})["stall"] == 0.0
    assert demand_driven(BACKEND_IDLE) and not demand_present(BACKEND_IDLE) and demand_present(BACKEND_LOCKED)


def test_spin_is_a_busy_core_without_a_single_voluntary_switch():
    """spin is 1 at a quarter of a core or more with no voluntary switch, 0 otherwise, absent without both metrics."""
    d = EvidenceDeriver(["spin"])
    assert d.derive(0, {"cpu": 97.0, "ctx_voluntary_rate": 0.0})["spin"] == 1.0
    assert d.derive(1, {"cpu": 25.0, "ctx_voluntary_rate": 0.0})["spin"] == 1.0
    assert d.derive(2, {"cpu": 97.0, "ctx_voluntary_rate": 12.0})["spin"] == 0.0  # a job that waits on its I/O
    assert d.derive(3, {"cpu": 3.0, "ctx_voluntary_rate": 0.0})["spin"] == 0.0  # idle, or blocked
    # a database loading rows never blocks, but writes tens of MB/s; a runaway script answering "busy" a few kB/s
    assert d.derive(5, {"cpu": 97.0, "ctx_voluntary_rate": 0.0, "write_bytes_rate": 3e7})["spin"] == 0.0
    assert d.derive(6, {"cpu": 97.0, "ctx_voluntary_rate": 0.0, "write_bytes_rate": 2.5e4})["spin"] == 1.0
    assert "spin" not in d.derive(4, {"cpu": 97.0})


def test_a_backend_waiting_for_its_client_is_ok_and_one_waiting_for_a_lock_is_a_deadlock(engine):
    """Both wait in epoll with no cpu and no switches; only the unanswered query tells them apart."""
    feed = Feed(engine, "backend")
    feed.run(BACKEND_STEADY, 40)
    idle = feed.run(BACKEND_IDLE, 120)
    assert [e.level for e in idle if e.level != "OK"] == []
    locked = feed.run(BACKEND_LOCKED, 10)
    first = next(i for i, e in enumerate(locked) if e.level == "ERROR")
    assert first <= 2 and all(e.diagnosis == "deadlock" for e in locked[first:])


def test_a_busy_job_that_keeps_waiting_on_io_is_not_an_endless_loop(engine):
    """A large job: a core busy for half a minute, but the server keeps switching (reads, writes): OK; a spin is not."""
    feed = Feed(engine, "backend")
    feed.run(BACKEND_STEADY, 40)
    job = {**BACKEND_STEADY, "cpu": 90.0, "threads_running": 1.0, "ctx_voluntary_rate": 25.0,
           "write_bytes_rate": 4e7, "requests_unanswered": 1.0}
    busy = feed.run(job, 30)
    assert [e.diagnosis for e in busy if e.level == "ERROR"] == []
    spin = feed.run({**job, "ctx_voluntary_rate": 0.0, "write_bytes_rate": 0.0}, 8)
    assert spin[-1].level == "ERROR" and spin[-1].diagnosis == "endless_loop"


def test_a_request_driven_server_that_goes_idle_or_slow_stays_ok(engine):
    """Warmed up on steady traffic, ten minutes of idle and slow traffic read OK every second."""
    feed = Feed(engine)
    feed.run(SERVER_STEADY, 40)
    slow = {**SERVER_STEADY, "msg_rate": 2.0, "console_rate": 0.2, "cpu": 0.8, "ctx_voluntary_rate": 14.0}
    estimates = feed.run(SERVER_IDLE, 300) + feed.run(slow, 150) + feed.run(SERVER_IDLE, 150)
    not_ok = [(e.level, e.diagnosis, round(e.p_failure, 2)) for e in estimates if e.level != "OK"]
    assert not_ok == []


def test_demand_without_progress_is_a_deadlock(engine):
    """Requests piling up unread while nothing moves is ERROR deadlock within 3 s, and OK again after."""
    feed = Feed(engine)
    feed.run(SERVER_STEADY, 40)
    feed.run(SERVER_IDLE, 60)
    blocked = feed.run(SERVER_BLOCKED, 10)
    first = next(i for i, e in enumerate(blocked) if e.level == "ERROR")
    assert first <= 3 and blocked[first].diagnosis == "deadlock"
    assert all(e.diagnosis == "deadlock" for e in blocked[first:])
    assert feed.run(SERVER_STEADY, 15)[-1].level == "OK"


def test_a_producer_that_falls_silent_is_still_a_deadlock(engine):
    """Without demand to measure, silence remains evidence: a periodic producer's deadlock is found."""
    feed = Feed(engine, "sensor")
    feed.run(PRODUCER, 40)
    estimates = feed.run(PRODUCER_DEADLOCK, 6)
    assert estimates[-1].level == "ERROR" and estimates[-1].diagnosis == "deadlock"


def test_an_idle_server_that_spins_is_an_endless_loop(engine):
    """No demand, but a core busy: cpu at its high level is kept and reads endless_loop."""
    feed = Feed(engine)
    feed.run(SERVER_STEADY, 40)
    feed.run(SERVER_IDLE, 30)
    spinning = feed.run({**SERVER_IDLE, "cpu": 99.0, "threads_running": 0.2, "ctx_voluntary_rate": 0.0}, 8)
    assert spinning[-1].level == "ERROR" and spinning[-1].diagnosis == "endless_loop"


def test_steady_memory_growth_is_a_leak_and_a_one_off_job_is_not(engine):
    """Private memory growing 12 % a minute for minutes is resource_leak; one bulk import that doubles it once is not."""
    feed = Feed(engine)
    feed.run(SERVER_STEADY, 40)
    memory = 30e6
    import_job = []
    for i in range(20):  # a bulk import: busy, memory doubles within 20 s, then stays
        grown = memory * (1 + (i + 1) / 20)
        import_job += feed.run({**SERVER_STEADY, "cpu": 60.0, "memory_private": grown, "memory": grown + 10e6}, 1)
    import_job += feed.run({**SERVER_STEADY, "memory_private": 2 * memory, "memory": 2 * memory + 10e6}, 200)
    assert [e.diagnosis for e in import_job if e.level != "OK"] == []
    leak = []
    base = 2 * memory
    for i in range(240):
        grown = base * (1 + 0.12 * i / 60)
        leak += feed.run({**SERVER_STEADY, "memory_private": grown, "memory": grown + 10e6}, 1)
    first = next(i for i, e in enumerate(leak) if e.level == "ERROR")
    assert leak[first].diagnosis == "resource_leak" and first <= 90
    assert all(e.diagnosis == "resource_leak" for e in leak[first + 5:])


def test_baseline_adapts_to_a_new_normal_only_while_confidently_ok(engine):
    """A permanent change of operating mode is learned; a failure in progress is never learned as normal."""
    feed = Feed(engine)
    feed.run(SERVER_STEADY, 40)
    comp = engine.components[("r1", "kv")]
    before = comp.plugin.model.observation("msg_rate").edges.copy()
    busier = {**SERVER_STEADY, "msg_rate": 60.0, "cpu": 15.0, "ctx_voluntary_rate": 160.0}
    feed.run(busier, 1200)
    after = comp.plugin.model.observation("msg_rate").edges
    assert after[1] > 2 * before[1]  # the baseline followed the new rate
    samples, offered = comp.adapted.count("msg_rate"), comp.adapted.offered
    feed.run(SERVER_BLOCKED, 120)  # deadlocked: none of this joins the baseline, not even to be left out
    assert (comp.adapted.count("msg_rate"), comp.adapted.offered) == (samples, offered)
