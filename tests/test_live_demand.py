"""Live, with default settings, on a real redis-server: clients going quiet is OK, demand that piles up is a deadlock.

A real router, diagnoser and agent (their defaults: 30 s warm-up, adaptive
1 to 5 s sampling), a real Debian redis-server (installed by the workload
set-up when missing) and real clients on loopback. This is the case that
made a monitor cry wolf: warmed up on steady traffic, then no requests.
"""

from __future__ import annotations

import random
import threading
import time

import pytest

from qbfd.common.schema import Estimate, decode_estimate
from qbfd.sim.workloads.redis_server import RedisServer
from tests.live import client, qbfd_process, router, wait_for


class Traffic(threading.Thread):
    """About ``rate`` requests a second on one connection while ``on`` is set; stops for good on ``done``."""

    def __init__(self, program: RedisServer, rate: float, seed: int):
        super().__init__(daemon=True)
        self.conn = program.client()
        self.rate, self.rng = rate, random.Random(seed)
        self.on, self.done = threading.Event(), threading.Event()

    def run(self) -> None:
        deadline = time.monotonic() + 300  # bounded whatever happens to the test
        while not self.done.is_set() and time.monotonic() < deadline:
            if self.on.is_set():
                try:
                    self.conn.request(self.rng)
                except Exception:  # a blocked server times requests out; keep sending, as clients do
                    pass
            self.done.wait(1.0 / self.rate)  # pacing the load, not synchronisation


@pytest.fixture
def redis_program(tmp_path):
    RedisServer.setup()
    program = RedisServer(tmp_path)
    program.start()
    try:
        yield program
    finally:
        program.stop()


def test_quiet_clients_read_ok_and_unserved_demand_reads_deadlock(redis_program, tmp_path):
    """Warmed up on 20 requests/s: 30 s without requests are all OK; DEBUG SLEEP while clients send is ERROR deadlock."""
    estimates: list[Estimate] = []
    with router() as endpoint, client(endpoint) as session:
        sub = session.declare_subscriber("qbfd/r1/redis/estimate", lambda s: estimates.append(decode_estimate(bytes(s.payload.to_bytes()))))
        traffic = Traffic(redis_program, 20.0, seed=3)
        traffic.on.set()
        traffic.start()
        with qbfd_process("diagnoser", "--connect", endpoint), \
                qbfd_process("agent", "--robot", "r1", "--connect", endpoint, *redis_program.agent_args()):
            try:
                wait_for(lambda: estimates and estimates[-1].level == "OK", 90, "redis OK after the default warm-up",
                         interval=0.5)
                traffic.on.clear()  # the clients go quiet, their connection stays open
                quiet_from = time.monotonic()
                seen = len(estimates)
                wait_for(lambda: time.monotonic() - quiet_from > 30, 40, "30 s of quiet clients", interval=0.5)
                quiet = estimates[seen:]
                assert len(quiet) >= 5
                assert [(e.level, e.diagnosis, round(e.p_failure, 2)) for e in quiet if e.level != "OK"] == []

                traffic.on.set()  # demand comes back, and the server blocks in one long command
                blocked_at = time.monotonic()
                redis_program.inject("deadlock", random.Random(5), time.monotonic() + 40)
                wait_for(lambda: estimates[-1].level == "ERROR" and estimates[-1].diagnosis == "deadlock", 20,
                         "redis ERROR deadlock while requests pile up", interval=0.2)
                assert time.monotonic() - blocked_at < 20
            finally:
                traffic.done.set()
                traffic.join(10)
                sub.undeclare()
