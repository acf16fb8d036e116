"""A fleet of agents in one process: observations of many simulated components, through a real router.

For what a real fleet does to a diagnoser at scale (the soak, the pipeline
benchmark), without a hundred agent processes on one machine: each robot
declares its agent's liveliness token, each component publishes with the
agent's own advanced publisher (cache, sequence numbers, heartbeat) at
``rate`` Hz, and the readings are those an agent takes of a healthy server
(it listens, serves connections, switches voluntarily) or of one that
failed:

``deadlock``      requests wait unanswered, no CPU, no voluntary switch, threads wait on a lock
``endless_loop``  a core busy, no voluntary switch, one thread running
``crash``         the process is gone (``alive`` false, no metrics)

A failure schedule (seeded) injects one at a time into a random component,
each for ``failure_seconds``, then lets it recover; what was injected when
is the ground truth, kept in :attr:`FleetSimulator.injections` (wall
times) and written as JSON lines by ``--truth``.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack

from qbfd.common import keys
from qbfd.common.transport import open_session

FAILURES = ("deadlock", "endless_loop", "crash")

HEALTHY = {
    "cpu": 6.0, "memory": 4.0e7, "memory_private": 2.0e7, "threads": 6.0, "fds": 24.0,
    "ctx_voluntary_rate": 60.0, "ctx_involuntary_rate": 2.0, "threads_running": 0.0, "threads_event_wait": 0.9,
    "threads_lock_wait": 0.0, "listen_sockets": 1.0, "connections_served": 3.0, "socket_pending_bytes": 0.0,
    "requests_unanswered": 0.0, "write_bytes_rate": 2.0e3,
}
FAILED = {
    "deadlock": {"cpu": 0.0, "ctx_voluntary_rate": 0.0, "ctx_involuntary_rate": 0.0, "threads_event_wait": 0.1,
                 "threads_lock_wait": 0.9, "socket_pending_bytes": 900.0, "requests_unanswered": 3.0,
                 "write_bytes_rate": 0.0},
    "endless_loop": {"cpu": 99.0, "ctx_voluntary_rate": 0.0, "ctx_involuntary_rate": 120.0, "threads_running": 1.0,
                     "threads_event_wait": 0.0, "socket_pending_bytes": 300.0, "requests_unanswered": 2.0,
                     "write_bytes_rate": 0.0},
}
#: Metrics that jitter from sample to sample (relative), as a real reading does.
JITTER = {"cpu": 0.15, "ctx_voluntary_rate": 0.1, "ctx_involuntary_rate": 0.2, "write_bytes_rate": 0.2}


def readings(state: str, rng: random.Random) -> tuple[bool, dict[str, float]]:
    """(alive, metrics) of a component in ``state``: ok or one of :data:`FAILURES`."""
    if state == "crash":
        return False, {}
    metrics = dict(HEALTHY)
    metrics.update(FAILED.get(state, {}))
    for name, spread in JITTER.items():
        if metrics[name] > 0:
            metrics[name] *= 1.0 + rng.uniform(-spread, spread)
    return True, metrics


@dataclass
class Injection:
    robot: str
    component: str
    failure: str
    start: float  # wall time
    end: float


@dataclass
class _Component:
    robot: str
    name: str
    publisher: Any
    seq: int = 0
    state: str = "ok"
    due: float = 0.0


@dataclass
class FleetSimulator:
    """``robots`` × ``components`` simulated components on ``session``, stepped by :meth:`step`."""

    session: Any
    robots: int
    components: int
    rate: float = 1.0
    failure_every: float = 5.0  # s between the starts of two injections; 0: none
    failure_seconds: float = 10.0
    warmup: float = 40.0  # s before the first injection: the diagnoser learns its baselines
    seed: int = 1
    advanced: bool = True
    injections: list[Injection] = field(default_factory=list)
    published: int = 0

    def __post_init__(self) -> None:
        from zenoh.ext import CacheConfig, MissDetectionConfig, declare_advanced_publisher

        import zenoh

        self._rng = random.Random(self.seed)
        self._tokens = [self.session.liveliness().declare_token(keys.agent_key(f"r{r}")) for r in range(self.robots)]
        self._comps: list[_Component] = []
        start = time.monotonic()
        n = self.robots * self.components
        for r in range(self.robots):
            for c in range(self.components):
                robot, name = f"r{r}", f"c{c}"
                key = keys.obs_key(robot, name)
                if self.advanced:
                    pub = declare_advanced_publisher(
                        self.session, key, congestion_control=zenoh.CongestionControl.DROP,
                        cache=CacheConfig(max(1, int(30 * self.rate))),
                        sample_miss_detection=MissDetectionConfig(heartbeat=1.0),
                    )
                else:
                    pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
                # spread over the period, as independent agents are
                due = start + (len(self._comps) / n) / self.rate
                self._comps.append(_Component(robot, name, pub, due=due))
        self._started = time.time()
        self._next_failure = self._started + self.warmup if self.failure_every > 0 else float("inf")
        self._active: list[tuple[_Component, Injection]] = []
        self.incarnation = self._rng.getrandbits(63)

    def step(self) -> float:
        """Publish what is due, inject and end failures; returns the monotonic time of the next due sample."""
        now_wall = time.time()
        for comp, inj in list(self._active):
            if now_wall >= inj.end:
                comp.state = "ok"
                self._active.remove((comp, inj))
        if now_wall >= self._next_failure:
            healthy = [c for c in self._comps if c.state == "ok"]
            comp = self._rng.choice(healthy)
            failure = FAILURES[len(self.injections) % len(FAILURES)]
            inj = Injection(comp.robot, comp.name, failure, now_wall, now_wall + self.failure_seconds)
            comp.state = failure
            self.injections.append(inj)
            self._active.append((comp, inj))
            self._next_failure += self.failure_every
        now = time.monotonic()
        period = 1.0 / self.rate
        next_due = now + period
        for comp in self._comps:
            if comp.due <= now:
                alive, metrics = readings(comp.state, self._rng)
                obs = {"v": 1, "robot": comp.robot, "component": comp.name, "seq": comp.seq, "t": time.time(),
                       "interval": period, "alive": alive, "metrics": metrics, "incarnation": self.incarnation}
                comp.publisher.put(msgpack.packb(obs))
                comp.seq += 1
                self.published += 1
                comp.due += period
                if comp.due <= now:  # fell behind (a busy machine): no burst to catch up
                    comp.due = now + period
            next_due = min(next_due, comp.due)
        return next_due

    def close(self) -> None:
        for comp in self._comps:
            try:
                comp.publisher.undeclare()
            except Exception:
                pass
        for token in self._tokens:
            token.undeclare()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.sim.fleet", description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, metavar="ENDPOINT")
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--components", type=int, default=10)
    parser.add_argument("--rate", type=float, default=1.0, help="observations per second and component")
    parser.add_argument("--duration", type=float, default=600.0, metavar="S")
    parser.add_argument("--failure-every", type=float, default=5.0, metavar="S")
    parser.add_argument("--failure-seconds", type=float, default=10.0, metavar="S")
    parser.add_argument("--warmup", type=float, default=40.0, metavar="S")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--truth", metavar="FILE.jsonl", help="write the injections here as they end")
    args = parser.parse_args(argv)
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    session = open_session("client", connect=[args.connect])
    sim = FleetSimulator(session, args.robots, args.components, args.rate, args.failure_every,
                         args.failure_seconds, args.warmup, args.seed)
    end = time.monotonic() + args.duration
    try:
        while not stop[0] and time.monotonic() < end:
            wake = sim.step()
            time.sleep(max(0.0, min(wake, end) - time.monotonic()))  # the fleet's own pace
    except KeyboardInterrupt:
        pass
    finally:
        if args.truth:
            with open(args.truth, "w") as f:
                for inj in sim.injections:
                    f.write(json.dumps(inj.__dict__) + "\n")
        print(json.dumps({"published": sim.published, "injections": len(sim.injections)}), flush=True)
        sim.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
