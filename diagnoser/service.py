"""The diagnoser service: zenoh around the pure :class:`~diagnoser.engine.DiagnosisEngine`.

Zenoh hands observations to a FIFO channel; an intake thread of ours takes
them from it a batch per hold of the interpreter's lock (a Python callback
gives the lock up and waits for it again at every sample, and real
observations then queued behind a flood while the loop was busy, see
:meth:`DiagnoserService._take_observations`), appends the raw bytes to a
bounded deque and wakes the event loop once per batch; other samples (agent
tokens, robot states) come through callbacks that do the same. When the
deque is full, samples are dropped and counted, so memory stays bounded
whatever the publishers do. All
decoding, filtering and publishing happens on the event loop; nothing on it
blocks on the network (puts use congestion control DROP, queries are answered
from zenoh's threads out of immutable snapshots). What concerns components
seen fewer than :data:`PUBLISHER_AFTER` times (a flood of invented names) is
put without a declared publisher (see :meth:`_established`).

Published: ``qbfd/<robot>/<component>/estimate`` at the step that changes its
level, detection, diagnosis or staleness or moves p_failure by more than
``publish_change``, otherwise at most once a slice, and again every
``republish_every`` s when nothing changes (queries always answer the latest
step); the periodic step goes over the components in chunks of
:data:`TICK_CHUNK`, so that with very many the intake is never held long;
``qbfd/<robot>/state`` and ``qbfd/fleet`` every slice and whenever a level
or a detection changes (at most a third of the time, see :meth:`_drain`), hints on
``qbfd/<robot>/<component>/hint``.
Queryable: every one of those keys (wildcards included) from the latest
values; ``?history=N`` on estimate keys returns the last N estimates.

A :class:`~qbfd.diagnoser.shards.Role` other than the default splits this
between processes: a shard takes only the observations, agent tokens and
baseline resets of its own robots and publishes their estimates and states;
the fleet comes from a process that recombines the robot states all of
them publish (``--fleet``, ``--fleet-only``).
"""

from __future__ import annotations

import asyncio
import faulthandler
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import zenoh
from zenoh.ext import AdvancedSubscriber, HistoryConfig, Miss, RecoveryConfig, declare_advanced_subscriber

from qbfd.common import keys
from qbfd.common.errors import DecodeError, InvalidNameError
from qbfd.common.logs import RateLimitedLog, worth_logging
from qbfd.common.schema import (
    Estimate,
    FleetState,
    Observation,
    RobotState,
    decode_observation_fast,
    decode_robot_state,
    encode,
)
from qbfd.diagnoser import state as state_file
from qbfd.diagnoser.config import LoadedConfig
from qbfd.diagnoser.engine import DiagnosisEngine
from qbfd.diagnoser.history import EstimateHistory
from qbfd.diagnoser.shards import STALE_AFTER_SLICES, PublishedStates, Role

if TYPE_CHECKING:
    from qbfd.common.metrics import MetricsServer

log = logging.getLogger("qbfd.diagnoser")

#: A stop request ends the process within this long, under any load (see _ShutdownDeadline).
SHUTDOWN_SECONDS = 1.0
#: ... and if the interpreter cannot even run the timer that ends it, this long after that (exit status 1).
SHUTDOWN_BACKSTOP = 0.5
#: Seconds of each pass of the intake given to observations of new components, once the known ones are
#: done: creating one costs 0.3 to 2 ms, and a hundred of them in a row held real estimates up to 0.2 s.
NEWCOMERS_SECONDS = 0.01
#: ... and then rests this long while more wait: see _drain.
NEWCOMERS_REST = 0.01
#: Observations zenoh's channel holds for the intake thread; when it is full, zenoh's network thread waits.
INTAKE_CHANNEL = 4096
#: Observations the intake thread takes from that channel at most per hold of the interpreter's lock.
INTAKE_BATCH = 256
#: Robot and fleet states follow a change of level at once, but never more than twice their cost, nor
#: this long, after the last time (and every slice anyway).
STATES_EVERY = 0.1
#: Keys with a declared publisher (a put through one costs 0.7 µs, a session put 3 µs); beyond, session
#: puts: declaring one costs the more the more there are (60 µs at 2,000, 0.5 ms at 12,000 on this machine).
MAX_PUBLISHERS = 2000
#: ... declared for components observed this many times (see _established); the others' by session puts.
PUBLISHER_AFTER = 3
#: Observations of known components taken in, and their filters stepped, together (at most): a
#: burst is what arrived since the last pass, so under light load it is one observation. One costs
#: 0.2 to 0.5 ms with the rest of the host busy (the soak): 64 held the loop 15 to 30 ms in one step.
BURST = 16
#: The intake, the tick and the states' heartbeat hand the loop over at least this often (s) while
#: work lasts: the wait of a timer is the sum of the steps ready before it, and the soak's fleet
#: (1,000 components at 1 Hz) made 10 ms steps add up to a lag p99 of 100 ms.
YIELD_SECONDS = 0.005
#: Seconds of recombination per publication of the states: robots beyond it wait for the next one.
STATES_BUDGET = 0.02
#: The interpreter's thread switch interval in the diagnoser process, s (Python's default is 0.005); in a
#: flood of 100,000 invented names real observations waited a median of 0.3 s at 0.5 ms, 0.9 s at 5 ms.
SWITCH_INTERVAL = 0.001
#: Components the periodic step takes at a time; between two chunks the intake runs once the step has
#: had YIELD_SECONDS: with very many components, one step over them all would hold real estimates back
#: (100 cost 8 to 20 ms in the soak, where most estimates are held back for the tick to publish).
TICK_CHUNK = 25
#: At most this long undeclaring publishers when stopping; the session's close takes the rest.
UNDECLARE_SECONDS = 0.3


def subscribe_observations(session: zenoh.Session, handler: Any, selector: str = keys.ALL_OBS) -> AdvancedSubscriber:
    """The subscriber of every agent's observations, delivered to ``handler`` (a callable or a zenoh channel).

    Zenoh's advanced subscriber delivers each agent publisher's samples in
    order; it fetches those it missed (a gap in their sequence numbers, or a
    heartbeat ahead of the last one received) from the publisher's cache,
    and asks a publisher that appears, or appears again after an outage,
    for all it cached. What can no longer be fetched is reported to its
    sample miss listener.
    """
    return declare_advanced_subscriber(
        session,
        selector,
        handler,
        history=HistoryConfig(detect_late_publishers=True),
        recovery=RecoveryConfig(heartbeat=True),
    )


@dataclass
class ServiceCounters:
    received: int = 0
    dropped_queue_full: int = 0
    #: observations that did not decode, by DecodeError.reason
    undecodable: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DecodeError.REASONS, 0))
    bad_keys: int = 0
    mismatched_keys: int = 0  # payload names another robot/component than its key
    estimates_published: int = 0
    #: steps whose estimate was not published at once, the change too small (see DiagnosisEngine.due)
    estimates_held: int = 0
    queries: int = 0
    publish_errors: int = 0  # publications that raised: each is isolated from the others
    #: observations zenoh reported lost for good (not in their publisher's cache any more)
    missed: int = 0
    #: times the session lost its last router
    router_losses: int = 0
    #: observations of robots another shard owns, left to it
    not_owned: int = 0
    #: robot states heard for the fleet and not used: undecodable, another robot than their key, or one this
    #: process owns (two processes own it)
    refused_states: int = 0

    @property
    def decode_errors(self) -> int:
        return sum(self.undecodable.values())


class DiagnoserService:
    """Runs the engine on an asyncio loop with a zenoh session it is given (and does not close)."""

    def __init__(
        self,
        session: zenoh.Session,
        config: LoadedConfig,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        state_path: Path | None = None,
        role: Role | None = None,
    ):
        self.session = session
        #: which robots this process diagnoses, and whether it publishes the fleet
        self.role = role or Role()
        self.config = config
        self.settings = config.settings
        self.engine = DiagnosisEngine(config)
        self.clock = clock  # elapsed time and staleness: monotonic
        self.wall = wall  # stamps of what is published
        self.engine.wall_offset = wall() - clock()
        self.counters = ServiceCounters()
        self._queue: deque[tuple[str, Any, bytes]] = deque()
        #: the newcomers' lane: keys of components not tracked yet, in the order their first observation
        #: came, taken after the queue (see _drain); their observations wait in _waiting. A deque beside
        #: the dict, not the dict's own order: taking a dict's first key again and again scans the slots
        #: its deletions left, quadratic over a flood's lane
        self._newcomers: deque[str] = deque()
        #: the observations waiting in the lane, by key, in order: a key's are taken together (the first
        #: creates the component), so none of them is left behind one that goes straight to the intake
        #: after the component exists (that was its third taken before its second: out of order)
        self._waiting: dict[str, list[tuple[str, Any, bytes]]] = {}
        self._waiting_count = 0  # observations in _waiting, bounded by the queue's size
        #: robots with a component observed PUBLISHER_AFTER times: their state has a declared publisher
        self._established_robots: set[str] = set()
        self._newcomers_after = 0.0  # the newcomers' lane rests until then (monotonic)
        #: (robot, component) by observation key, for components the engine tracks only: parsed and validated
        #: once, not every observation; no larger than the engine's components (see _forget), so invented
        #: names, which the engine bounds, bound it too
        self._obs_ids: dict[str, tuple[str, str]] = {}
        self._queue_limit = self.settings.queue_size
        self._wake: asyncio.Event | None = None
        self._wake_pending = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        #: publishers of forgotten components, undeclared a few at a time (see _undeclare_some)
        self._undeclare: deque[tuple[str, zenoh.Publisher]] = deque()
        # read by the queryable on zenoh's threads: list(d.items()) and list(deque)
        # copy under the GIL in one C call, so a reader never sees a torn state
        self._latest: dict[str, bytes] = {}
        #: published estimates per estimate key, compact (see diagnoser.history)
        self._history: dict[str, EstimateHistory] = {}
        #: the latest estimate of a component when it was held back (see DiagnosisEngine.due): what
        #: queries answer instead of the last published one, until the tick publishes it
        self._held: dict[str, Estimate] = {}
        self._levels: dict[tuple[str, str], tuple[str, str]] = {}
        self._dirty_states = True
        #: robots whose components changed since their state was last computed
        self._dirty_robots: set[str] = set()
        self._robot_states: dict[str, RobotState] = {}  # the last computed, re-stamped while nothing changes
        self._p_failures: dict[tuple[str, str], float] = {}
        #: errors of periodic tasks, of publications and of handling messages, logged rate-limited
        self._errors = RateLimitedLog(log)
        self._states_at = -float("inf")  # when the intake last published the states
        self._states_cost = 0.0  # how long that took, s
        self._states_wake = False  # a wake-up of the intake is due for them
        #: the robot and fleet states last published, read by the metrics endpoint's thread
        self.states: tuple[tuple[RobotState, ...], FleetState | None] | None = None
        self._stop: asyncio.Event | None = None
        self._declared: list[Any] = []
        #: where the engine's components are saved and restored from (None: nowhere)
        self.state_path = state_path
        self._save_failures = 0
        self._capture_cache = state_file.CaptureCache()
        #: the routers this session is connected to (transport events), read by the metrics endpoint
        self.routers: set[str] = set()
        self._router_lost_at: float | None = None
        #: the trouble counters of the last counter line: a warning only when one grew since
        self._trouble_logged: tuple[int, ...] = (0,) * 12
        #: the robot states the shards publish, when this process recombines the fleet from them
        self._published = (
            PublishedStates(STALE_AFTER_SLICES * self.settings.slice, self.settings.forget_after)
            if self.role.recombines_published else None
        )

    # --------------------------------------------------------- zenoh side
    def _enqueue(self, kind: str, key: Any, payload: bytes) -> None:
        """Runs on zenoh's threads: only bounded append and a wake-up per burst."""
        self._enqueue_many([(kind, key, payload)])

    def _enqueue_many(self, batch: list[tuple[str, Any, bytes]]) -> None:
        """Zenoh's threads and the intake's: what fits in the queue appended (the rest dropped and counted),
        and the loop woken once for whatever it finds then."""
        room = self._queue_limit - len(self._queue)
        if room < len(batch):
            self.counters.dropped_queue_full += len(batch) - max(0, room)
            batch = batch[:max(0, room)]
            if not batch:
                return
        self._queue.extend(batch)
        if not self._wake_pending and self._loop is not None:
            self._wake_pending = True
            try:
                self._loop.call_soon_threadsafe(self._wake_set)
            except RuntimeError:  # loop closed during shutdown
                pass

    def _wake_set(self) -> None:
        if self._wake is not None:
            self._wake.set()

    def _take_observations(self, channel: Any) -> None:
        """The observations' intake thread: what zenoh's channel holds, taken a batch per hold of the lock.

        ``recv`` waits without the interpreter's lock; once a sample is there,
        ``try_recv`` takes up to INTAKE_BATCH more without giving the lock
        up. A Python callback instead gives it up and waits for it again at
        every sample, up to a switch interval each while the loop is busy:
        in three floods of new names real estimates came p99 0.04, 0.33 and
        2.2 s late with one, 0.03, 0.04 and 1.04 s with this thread.
        """
        recv, try_recv = channel.recv, channel.try_recv
        owns = None if self.role.everything else self.role.owns_key
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared: the service stops
                return
            batch = []
            try:
                while sample is not None:
                    key = str(sample.key_expr)
                    if owns is not None and not owns(key):
                        # a shard's: robots it does not own are counted and left, before the queue
                        self.counters.not_owned += 1
                    else:
                        batch.append(("obs", key, sample.payload.to_bytes()))
                    if len(batch) >= INTAKE_BATCH:
                        break
                    sample = try_recv()
            except zenoh.ZError:
                pass
            except Exception:  # never the end of the intake
                self._errors("intake", "while taking in observations")
            if batch:
                self._enqueue_many(batch)

    def _on_robot_state(self, sample: zenoh.Sample) -> None:
        """A robot state another process published, for the fleet; deleted (its robot forgotten): empty."""
        payload = sample.payload.to_bytes() if sample.kind == zenoh.SampleKind.PUT else b""
        self._enqueue("state", str(sample.key_expr), payload)

    def _on_miss(self, miss: Miss) -> None:
        """Zenoh callback: observations its recovery could not fetch again; the engine counts them as seq gaps too."""
        self.counters.missed += miss.nb

    def _on_transport(self, event: Any) -> None:
        if event.transport.whatami == zenoh.WhatAmI.ROUTER:
            up = event.kind == zenoh.SampleKind.PUT
            self._enqueue("router", str(event.transport.zid), b"1" if up else b"0")

    def _on_agent(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        self._enqueue("agent", str(sample.key_expr), b"1" if alive else b"0")

    def _on_query(self, query: zenoh.Query) -> None:
        """Runs on zenoh's threads: answer from the snapshots, never touch the engine."""
        self.counters.queries += 1
        try:
            reset = keys.parse_baseline_reset(str(query.key_expr))
        except InvalidNameError as exc:
            query.reply_err(f"a baseline reset names one component: {exc}".encode())
            return
        if reset is not None:
            if not self.role.owns(reset[0]):
                return  # the robot's own shard answers
            # answered by the loop, which owns the engine; the query stays open until then
            self._enqueue("reset", query, "/".join(reset).encode())
            return
        try:
            selector = zenoh.KeyExpr(str(query.key_expr))
            history = query.parameters.get("history")
            n_history = int(history) if history is not None else 0
        except (ValueError, zenoh.ZError) as exc:
            query.reply_err(f"bad query: {exc}".encode())
            return
        wanted = str(selector)
        if "*" in wanted:
            candidates = list(self._latest)
        else:  # one key asked for (what `qbfd get` and viewers mostly do): looked up, not matched with every key
            candidates = [wanted] if wanted in self._latest else []
        for key in candidates:
            if not selector.intersects(zenoh.KeyExpr(key)):
                continue
            if n_history > 0 and key.endswith("/estimate"):
                for one in self.history(key, n_history):
                    query.reply(key, one)
            else:
                payload = self.latest(key)
                if payload is not None:
                    query.reply(key, payload)

    def latest(self, key: str) -> bytes | None:
        """What a query of ``key`` is answered: the latest step, even one held back from publication."""
        held = self._held.get(key)
        if held is not None:
            try:
                return encode(held)
            except ValueError:  # cannot be (an estimate fits), but a query must not fail on it
                pass
        return self._latest.get(key)

    def history(self, key: str, n: int) -> list[bytes]:
        """The last ``n`` estimates published on ``key``, oldest first, the latest step last if it was held back."""
        held = self._held.get(key)
        past = self._history.get(key)
        out = past.last(n - (held is not None)) if past is not None else []
        if held is not None:
            out.append(encode(held))
        return out

    # ---------------------------------------------------------- loop side
    def _put(self, key: str, payload: bytes, established: bool = True) -> None:
        """Put through the key's declared publisher, declared if ``established`` and there is room (see
        _established: a component seen fewer than PUBLISHER_AFTER times goes by session puts)."""
        pub = self._publishers.get(key)
        if pub is None:
            if not established or len(self._publishers) >= MAX_PUBLISHERS:
                self.session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP)
                return
            # declared once per key and kept: a local call, no network round trip
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
            self._publishers[key] = pub
        pub.put(payload)

    def _step_estimate(self, est: Estimate) -> None:
        """The estimate of a step: published if due (see DiagnosisEngine.due), held back otherwise."""
        if self.engine.due(est):
            self._emit_estimate(est)
            return
        self._held[keys.estimate_key(est.robot, est.component)] = est
        self.counters.estimates_held += 1
        self._follow(est)

    def _emit_estimate(self, est: Estimate) -> None:
        key = keys.estimate_key(est.robot, est.component)
        payload = encode(est)
        self._latest[key] = payload
        past = self._history.get(key)
        if past is None:
            past = self._history[key] = EstimateHistory(self.settings.history)
        past.append(est)
        self._held.pop(key, None)
        established = self._established(est.robot, est.component)
        if established:
            self._established_robots.add(est.robot)
        self._publish(key, payload, established)
        self.engine.published(est)
        self.counters.estimates_published += 1
        self._follow(est)

    def _established(self, robot: str, component: str) -> bool:
        """Whether a component may have a declared publisher (and its robot's state): observed
        PUBLISHER_AFTER times. Each declared key is a resource in this session's and the router's key tree,
        which zenoh walks for every sample on a key nobody declared: the publishers of the first 2,000 names
        of a flood of invented ones (each seen once), and of their robots' states, had zenoh's receive
        threads spend most of their time there, and real observations queued behind the flood in the
        network for up to 2 s."""
        comp = self.engine.components.get((robot, component))
        return comp is not None and comp.counters.observations >= PUBLISHER_AFTER

    def _follow(self, est: Estimate) -> None:
        """The robot and fleet states follow the latest estimates, published or held back."""
        ids = (est.robot, est.component)
        marker = (est.level, est.detection)
        if self._levels.get(ids) != marker:
            self._levels[ids] = marker
            self._dirty_states = True
            self._dirty_robots.add(est.robot)
        elif self._p_failures.get(ids) != est.p_failure:
            self._dirty_robots.add(est.robot)
        self._p_failures[ids] = est.p_failure

    def _publish(self, key: str, payload: bytes, established: bool = True) -> bool:
        """Put one message; one that fails is counted and logged (rate-limited), never stops the others."""
        try:
            self._put(key, payload, established)
            return True
        except Exception:
            self.counters.publish_errors += 1
            self._errors("publish", "publishing on %s failed (%d publications failed so far)",
                         key, self.counters.publish_errors)
            return False

    def _emit_states(self, now: float, every: bool = True) -> tuple[list[RobotState], FleetState | None]:
        """Publish the states of the robots whose components changed, recombined, and the fleet's; with
        ``every``, the other robots' states too, re-stamped (see :meth:`_restamp_states` for the tick's form).

        A shard publishes its own robots only, and the fleet only if its role says so.
        """
        robots = self.engine.robots()
        if not self.role.everything:
            robots = [r for r in robots if self.role.owns(r)]  # the configuration names every shard's
        cached = self._robot_states
        changed = [r for r in robots if r in self._dirty_robots or r not in cached]
        # recombined within a budget: robots left over stay due (their last state re-stamped meanwhile),
        # so that a flood of components in many robots never holds the intake for long
        until = time.monotonic() + STATES_BUDGET
        fresh: dict[str, RobotState] = {}
        left: set[str] = set()
        groups = self.engine.components_of(changed) if changed else {}
        for robot, comps in groups.items():
            if fresh and time.monotonic() > until:
                left.add(robot)
                continue
            fresh[robot] = self.engine.robot_state_of(robot, comps, now)
        self._dirty_robots = left
        t = now + self.engine.wall_offset
        robot_states = []
        for robot in robots:
            rs = fresh.get(robot)
            if rs is None:
                last = cached.get(robot)
                if last is None:  # never computed yet: the next publication has it
                    continue
                if not every:  # unchanged: the tick re-stamps it
                    robot_states.append(last)
                    continue
                rs = last.model_copy(update={"t": t})
            robot_states.append(rs)
            self._publish_state(rs)
        self._robot_states = {rs.robot: rs for rs in robot_states}
        if not self.role.everything:
            # forgotten, or its agent gone without a component: the fleet is recombined elsewhere, from what
            # was published, and forgets the robot too
            for robot in cached.keys() - self._robot_states.keys():
                self._latest.pop(keys.state_key(robot), None)
                self._publish_delete(keys.state_key(robot))
        fleet = self._emit_fleet(robot_states, now) if self.role.publishes_fleet else None
        self.states = (tuple(robot_states), fleet)  # one assignment: a reader sees the old pair or the new
        self._dirty_states = bool(left)
        return robot_states, fleet

    def _publish_state(self, rs: RobotState) -> None:
        key = keys.state_key(rs.robot)
        try:
            payload = encode(rs)
        except ValueError:  # over the message limit: the engine bounds what it lists, so a bug; the others go on
            self.counters.publish_errors += 1
            self._errors("encode state", "state of %s not published", rs.robot)
            return
        self._latest[key] = payload
        self._publish(key, payload, rs.robot in self._established_robots)

    async def _restamp_states(self, since: float) -> None:
        """The tick's heartbeat of the robot states nothing changed: each stamped before ``since`` (wall
        time; those recombined since carry a later stamp) re-stamped and published, the intake running
        whenever this has had YIELD_SECONDS.

        One costs 50 to 150 µs (a copy, its encoding and a put): 100 robots in one step held the loop
        for up to 18 ms, beside the tick's other work in the same step.
        """
        until = time.monotonic() + YIELD_SECONDS
        for robot in list(self._robot_states):
            if time.monotonic() > until:
                await asyncio.sleep(0)
                until = time.monotonic() + YIELD_SECONDS
            # read again at each: the intake may have published states meanwhile (a new dict), or forgotten one
            last = self._robot_states.get(robot)
            if last is None or last.t >= since:
                continue
            rs = last.model_copy(update={"t": self.clock() + self.engine.wall_offset})
            self._robot_states[robot] = rs
            self._publish_state(rs)
        if self.states is not None:
            self.states = (tuple(self._robot_states.values()), self.states[1])

    def _emit_fleet(self, robot_states: list[RobotState], now: float) -> FleetState:
        """Recombine and publish the fleet: from this process's robot states, and the others' as they published them."""
        if self._published is not None:
            # the others' never include this process's robots (_heard_state): each robot once, by name as the engine's
            robot_states = sorted([*robot_states, *self._published.current(now)], key=lambda rs: rs.robot)
        fleet = self.engine.fleet_state(robot_states, now)
        payload = encode(fleet)
        self._latest[keys.FLEET_KEY] = payload
        self._publish(keys.FLEET_KEY, payload)
        return fleet

    def _heard_state(self, key: str, payload: bytes, now: float) -> None:
        """A robot state another process published (empty: deleted, its robot forgotten), kept for the fleet."""
        assert self._published is not None
        try:
            robot = keys.parse_key(key).robot
        except InvalidNameError:
            robot = None
        if robot is None:
            self.counters.refused_states += 1
            return
        if self.role.owns(robot):
            # this process's own puts never come back (Locality.REMOTE): another process owns the robot too
            self.counters.refused_states += 1
            self._errors("owned twice", "another diagnoser publishes the state of %s, which this one owns: give the "
                         "processes disjoint --shard and --robots", robot, level=logging.WARNING, exc_info=False)
            return
        if not payload:
            if self._published.remove(robot):
                self._dirty_states = True
            return
        try:
            state = decode_robot_state(payload)
        except DecodeError as exc:
            self.counters.refused_states += 1
            self._errors("robot state", "refused the robot state on %.200s: %s", key, exc, level=logging.WARNING,
                         exc_info=False)
            return
        if state.robot != robot:
            self.counters.refused_states += 1
            return
        if self._published.put(state, now):
            self._dirty_states = True

    def _forget(self, now: float) -> None:
        """Components the engine forgets leave the answers to queries too; so do robots left with none."""
        gone = self.engine.forget(now)
        for comp in gone:
            self._obs_ids.pop(keys.obs_key(comp.robot, comp.name), None)
        tracked = self.engine.components
        if len(self._obs_ids) > len(tracked):  # components that left the engine another way
            self._obs_ids = {k: ids for k, ids in self._obs_ids.items() if ids in tracked}
        if not gone:
            return
        robots = set(self.engine.robots())
        for comp in gone:
            key = keys.estimate_key(comp.robot, comp.name)
            self._latest.pop(key, None)
            self._history.pop(key, None)
            self._held.pop(key, None)
            self._levels.pop((comp.robot, comp.name), None)
            self._p_failures.pop((comp.robot, comp.name), None)
            self._dirty_robots.add(comp.robot)
            drop = [key, keys.hint_key(comp.robot, comp.name)]
            if comp.robot not in robots:
                self._latest.pop(keys.state_key(comp.robot), None)
                self._established_robots.discard(comp.robot)
                drop.append(keys.state_key(comp.robot))
            for k in drop:
                pub = self._publishers.pop(k, None)
                if pub is not None:
                    self._undeclare.append((k, pub))
        self._dirty_states = True
        self._undeclare_some()

    def _undeclare_some(self) -> None:
        """Undeclare the publishers of forgotten components for at most YIELD_SECONDS; the rest at the next tick.

        Undeclaring one costs up to a millisecond with a couple of thousand declared, so a few thousand
        components forgotten at once (invented names) held the loop, and real estimates, for seconds.
        """
        until = time.monotonic() + YIELD_SECONDS
        while self._undeclare and time.monotonic() < until:
            k, pub = self._undeclare.popleft()
            try:
                pub.undeclare()
            except Exception:
                self._errors("undeclare", "undeclaring the publisher of %s failed", k)

    def _publish_delete(self, key: str) -> None:
        try:
            self.session.delete(key, congestion_control=zenoh.CongestionControl.DROP)
        except Exception:
            self.counters.publish_errors += 1
            self._errors("publish", "deleting %s failed", key)

    def _router(self, zid: str, up: bool, now: float) -> None:
        """A router connection opened or closed: while there is none, nothing comes in and nothing goes out."""
        had = bool(self.routers)
        (self.routers.add if up else self.routers.discard)(zid)
        if had and not self.routers:
            self.counters.router_losses += 1
            self._router_lost_at = now
            log.warning("no router: disconnected from router %s; components go STALE until it is back", zid)
        elif up and not had and self._router_lost_at is not None:
            log.info("router %s connected, %.1f s after the last one was lost", zid, now - self._router_lost_at)
            self._router_lost_at = None

    def _reset(self, query: zenoh.Query, target: str, now: float) -> None:
        """A baseline reset asked for by a query: done on the loop, the reply says what was done."""
        robot, component = target.split("/", 1)
        try:
            done = self.engine.reset_baseline(robot, component, now)
            if done is None:
                query.reply_err(f"no component {target} is known to the diagnoser".encode())
            else:
                query.reply(query.key_expr, done.encode())
        finally:
            query.drop()

    # ------------------------------------------------------------- state
    def _restore(self) -> None:
        """Components back from the state file, their estimates published at once; a bad file is moved aside."""
        path = self.state_path
        if path is None or not path.exists():
            return
        started = time.monotonic()
        try:
            saved = state_file.load(path)
        except state_file.StateError as exc:
            try:
                aside = state_file.move_aside(path)
            except OSError as move_exc:
                log.error("%s; cannot move it aside (%s): starting fresh", exc, move_exc)
            else:
                log.error("%s; moved to %s, starting fresh", exc, aside)
            return
        restored = state_file.restore(self.engine, saved, self.clock(), self.wall(), self._capture_cache)
        for est in restored:
            self._emit_estimate(est)
        log.info(
            "restored %d components from %s (saved %.1f s ago) in %.3f s",
            len(restored), path, max(0.0, self.wall() - saved.written), time.monotonic() - started,
        )

    def _save(self, captured: list[dict[str, Any]], written: float) -> None:
        """Encode and write a state captured on the loop (in a thread, or at shutdown)."""
        assert self.state_path is not None
        try:
            state_file.write_atomic(self.state_path, state_file.encode(captured, written))
        except Exception as exc:  # a full disk must not stop the diagnosis
            self._save_failures += 1
            if self._save_failures <= 3 or self._save_failures % 100 == 0:
                log.error("cannot save the state to %s (%d failures): %s", self.state_path, self._save_failures, exc)

    async def _persist(self) -> None:
        assert self._stop is not None
        pause = state_file.SAVE_EVERY
        while not self._stop.is_set():
            try:
                await asyncio.wait_for(self._stop.wait(), timeout=pause)
                return
            except asyncio.TimeoutError:
                pass
            started = time.monotonic()
            try:
                captured = state_file.capture(self.engine, self.clock(), self._capture_cache)
            except Exception:  # a bug, not the disk: the diagnosis goes on, the next save tries again
                self._save_failures += 1
                log.exception("cannot capture the state to save (%d failures)", self._save_failures)
                continue
            await asyncio.to_thread(self._save, captured, self.wall())
            # a save that takes long (very many components) is made less often: at most 5 % of the time
            pause = max(state_file.SAVE_EVERY, 20.0 * (time.monotonic() - started))

    def _handle(self, kind: str, key: str, payload: bytes, now: float) -> None:
        if kind == "reset":
            self._reset(key, payload.decode(), now)  # type: ignore[arg-type]
            return
        if kind == "router":
            self._router(key, payload == b"1", now)
            return
        if kind == "state":
            self._heard_state(key, payload, now)
            return
        if kind == "agent":
            try:
                parsed = keys.parse_key(key)
            except InvalidNameError:
                return
            if parsed.kind == "agent" and parsed.robot and self.role.owns(parsed.robot):
                log.info("agent of %s %s", parsed.robot, "is up" if payload == b"1" else "is gone")
                for est in self.engine.agent_alive(parsed.robot, payload == b"1", now):
                    self._emit_estimate(est)
            return
        obs = self._decode(key, payload)
        if obs is None:
            return
        est = self.engine.observe(obs, now)
        self._observed(key, obs, est)

    def _decode(self, key: str, payload: bytes) -> Observation | None:
        """The observation put on ``key``, None (counted and logged rate-limited) when refused."""
        self.counters.received += 1
        ids = self._obs_ids.get(key)
        if ids is None:
            try:
                parsed = keys.parse_key(key)
            except InvalidNameError:
                self.counters.bad_keys += 1
                return None
            ids = (parsed.robot, parsed.component)  # type: ignore[assignment]
        try:
            obs = decode_observation_fast(payload)
        except DecodeError as exc:
            undecodable = self.counters.undecodable
            undecodable[exc.reason] = undecodable.get(exc.reason, 0) + 1
            if worth_logging(self.counters.decode_errors):
                log.warning("refused observation on %.200s (%d so far): %s", key, self.counters.decode_errors, exc)
            return None
        if (obs.robot, obs.component) != ids:
            # a payload must not speak for another component than its key
            self.counters.mismatched_keys += 1
            return None
        return obs

    def _observed(self, key: str, obs: Observation, est: Estimate | None) -> None:
        """After the engine took ``obs`` in: its key remembered once its component exists, ``est`` published or held."""
        if key not in self._obs_ids:
            ids = (obs.robot, obs.component)
            if ids in self.engine.components:
                self._obs_ids[key] = ids
        if est is not None:
            self._step_estimate(est)

    def _handle_burst(self, burst: list[tuple[str, Any, bytes]]) -> None:
        """Observations of known components, in order, their plug-ins stepped together (engine.observe_many)."""
        decoded: list[tuple[str, Observation]] = []
        for _, key, payload in burst:
            try:
                obs = self._decode(key, payload)
            except Exception:  # one bad message never kills the service
                self._errors("handle", "while handling obs on %.200s", key)
                continue
            if obs is not None:
                decoded.append((key, obs))
        if not decoded:
            return

        def failed(obs: Observation, _exc: Exception) -> None:
            self._errors("handle", "while handling obs of %.200s/%.200s", obs.robot, obs.component)

        try:
            estimates = self.engine.observe_many([obs for _, obs in decoded], self.clock(), failed)
        except Exception:  # one bad burst never stops the intake (each observation's own errors go to failed)
            self._errors("handle", "while handling a burst of %d observations", len(decoded))
            return
        for (key, obs), est in zip(decoded, estimates):
            try:
                self._observed(key, obs, est)
            except Exception:
                self._errors("handle", "while publishing the estimate of %.200s", key)

    async def _drain(self) -> None:
        assert self._wake is not None and self._stop is not None
        while not self._stop.is_set():
            await self._wake.wait()
            self._wake.clear()
            self._wake_pending = False
            since = time.monotonic()
            queue, burst = self._queue, []
            while queue:
                kind, key, payload = item = queue.popleft()
                if kind == "obs":
                    waiting = self._waiting.get(key)
                    if waiting is not None or self._new_component(key):
                        if waiting is None and len(self.engine.components) >= self.settings.max_components:
                            # refused at once (counted as the engine counts it), not queued as a newcomer:
                            # the refusal costs microseconds, a pass of the newcomers' lane far more
                            self._handle_safely(kind, key, payload)
                            continue
                        # a component seen for the first time waits behind the known ones: a burst of
                        # invented names costs their creation, which must not delay real estimates
                        if self._waiting_count < self._queue_limit:
                            if waiting is None:
                                self._waiting[key] = [item]
                                self._newcomers.append(key)
                            else:
                                waiting.append(item)
                            self._waiting_count += 1
                        else:
                            self.counters.dropped_queue_full += 1
                        continue
                    burst.append(item)
                    if len(burst) < BURST and queue and time.monotonic() - since <= YIELD_SECONDS:
                        continue
                    self._handle_burst(burst)
                    burst = []
                else:
                    if burst:  # what came before it first: order is kept
                        self._handle_burst(burst)
                        burst = []
                    self._handle_safely(kind, key, payload)
                if time.monotonic() - since > YIELD_SECONDS:
                    # the ticker, the states, queries' resets and shutdown run between: a backlog
                    # of observations never holds them for longer than this
                    await asyncio.sleep(0)
                    since = time.monotonic()
            if burst:
                self._handle_burst(burst)
            # the newcomers' lane, for at most NEWCOMERS_SECONDS a pass: then what arrived meanwhile. Not
            # longer when nothing seems to wait: while this thread holds the interpreter's lock, zenoh's
            # cannot hand over what did arrive (50 ms then made real estimates p99 1.6 s late in a flood)
            newcomers, started = self._newcomers, time.monotonic()
            if newcomers and started >= self._newcomers_after:
                until = started + NEWCOMERS_SECONDS
                waiting = self._waiting
                while newcomers:
                    items = waiting.pop(newcomers.popleft())
                    self._waiting_count -= len(items)
                    for item in items:  # the first creates the component, the others follow it in order
                        self._handle_safely(*item)
                    if time.monotonic() > until:
                        break
                if newcomers:
                    # then a rest as long: the loop leaves a core to zenoh's threads (and, on a small
                    # host, to the router), so that real observations are not queued in the network
                    # behind the flood that brought these
                    self._newcomers_after = time.monotonic() + NEWCOMERS_REST
                    assert self._loop is not None
                    self._loop.call_later(NEWCOMERS_REST, self._wake_set)
            if self._dirty_states:
                # at once, unless the last publication ended less than twice its own cost ago (at most
                # STATES_EVERY s): a flood of new components changes levels in every burst, and each
                # publication of the states costs as much as the robots' components; so it takes at
                # most a third of the loop's time
                now = self.clock()
                due = self._states_at + min(STATES_EVERY, 2.0 * self._states_cost)
                if now < due:
                    if not self._states_wake:
                        self._states_wake = True
                        assert self._loop is not None
                        self._loop.call_later(due - now, self._states_due)
                    continue
                try:
                    self._emit_states(now, every=False)  # the tick re-stamps the others
                except Exception:  # recombination trouble must not stop the intake
                    self._errors("states", "while publishing robot and fleet states")
                self._states_at = self.clock()
                self._states_cost = self._states_at - now

    def _new_component(self, key: str) -> bool:
        if key in self._obs_ids:
            return False
        parts = key.split("/")
        return len(parts) == 4 and (parts[1], parts[2]) not in self.engine.components

    def _handle_safely(self, kind: str, key: str, payload: Any) -> None:
        try:
            self._handle(kind, key, payload, self.clock())
        except Exception:  # one bad message never kills the service
            self._errors("handle", "while handling %s on %.200s", kind, key)

    def _states_due(self) -> None:
        self._states_wake = False
        self._wake_set()

    def _log_counters(self) -> None:
        """Totals since start, every minute; a warning when trouble grew during the minute, else info."""
        c, engine = self.counters, self.engine
        totals = engine.counter_totals()
        now = (
            c.dropped_queue_full, c.decode_errors, c.bad_keys, c.mismatched_keys, engine.refused_components,
            totals.out_of_order, totals.seq_jumps, engine.refused_future, totals.seq_gaps, c.missed,
            totals.plugin_errors, c.publish_errors,
        )
        grew = now != self._trouble_logged
        self._trouble_logged = now
        (log.warning if grew else log.info)(
            "%d components; received %d, dropped (queue full) %d, undecodable %d, bad keys %d, "
            "key/payload mismatch %d, components refused %d, out of order %d, seq jumps %d, clock ahead %d, "
            "sequence gaps %d, missed (not recoverable) %d, plug-in errors %d, publish errors %d; resyncs %d, "
            "agent restarts %d (components), queries %d, router losses %d",
            len(engine.components), c.received, *now, totals.resyncs, totals.agent_restarts, c.queries,
            c.router_losses,
        )

    async def _tick(self) -> None:
        assert self._stop is not None
        period = self.settings.slice
        next_at = time.monotonic()
        next_report = next_at + 60.0
        # forgetting looks at every component: often enough for its limit, not every slice
        forget_every = max(period, min(10.0, self.settings.forget_after / 10))
        forgot_at = -float("inf")
        while not self._stop.is_set():
            next_at += period
            try:
                await asyncio.wait_for(self._stop.wait(), timeout=max(0.0, next_at - time.monotonic()))
                return
            except asyncio.TimeoutError:
                pass
            now = self.clock()
            # follow steps of the wall clock in the stamps only, never in elapsed time
            self.engine.wall_offset = self.wall() - now
            if now - forgot_at >= forget_every:
                forgot_at = now
                try:
                    self._forget(now)
                except Exception:
                    self._errors("forget", "during the periodic step (forget)")
            elif self._undeclare:
                self._undeclare_some()
            # over every component, in chunks: the intake runs between them
            await self._tick_components(now)
            await asyncio.sleep(0)
            try:
                self._emit_states(now, every=False)
                await asyncio.sleep(0)
                # then the others' heartbeat, in chunks too
                await self._restamp_states(now + self.engine.wall_offset)
            except Exception:
                self._errors("states", "during the periodic step (states)")
            if now >= next_report:
                next_report = now + 60.0
                try:
                    self._log_counters()
                except Exception:
                    self._errors("counters", "while logging the counters")

    async def _tick_components(self, now: float) -> None:
        """The engine's tick and hints over every component, TICK_CHUNK at a time, each chunk on its own;
        the intake runs whenever the tick has had YIELD_SECONDS."""
        components = list(self.engine.components.values())  # one C call: the intake may add some meanwhile
        until = time.monotonic() + YIELD_SECONDS
        for start in range(0, len(components), TICK_CHUNK):
            chunk = components[start:start + TICK_CHUNK]
            try:
                self._tick_estimates(now, chunk)
            except Exception:
                self._errors("tick", "during the periodic step (tick)")
            try:
                self._emit_hints(now, chunk)
            except Exception:
                self._errors("hints", "during the periodic step (hints)")
            if start + TICK_CHUNK < len(components) and time.monotonic() > until:
                await asyncio.sleep(0)
                until = time.monotonic() + YIELD_SECONDS

    def _tick_estimates(self, now: float, components: list[Any] | None = None) -> None:
        for est in self.engine.tick(now, components):
            try:
                self._emit_estimate(est)
            except Exception:
                self.counters.publish_errors += 1
                self._errors("estimate", "estimate of %s/%s not published", est.robot, est.component)

    def _emit_hints(self, now: float, components: list[Any] | None = None) -> None:
        for hint in self.engine.hints(now, components):
            self._publish(keys.hint_key(hint.robot, hint.component), encode(hint),
                          self._established(hint.robot, hint.component))

    def stop(self) -> None:
        if self._stop is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    async def run(self, ready: Callable[[], None] | None = None) -> None:
        """Subscribe, serve and step until :meth:`stop` (or cancellation)."""
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._stop = asyncio.Event()
        self._restore()  # before anything is declared: the first query is answered from it
        s = self.session
        role = self.role
        self._declared = [s.info.declare_transport_events_listener(self._on_transport, history=True)]
        if not role.fleet_only:
            observations = subscribe_observations(s, zenoh.handlers.FifoChannel(INTAKE_CHANNEL), role.observations)
            threading.Thread(target=self._take_observations, args=(observations.handler,),
                             name="qbfd-intake", daemon=True).start()
            self._declared += [
                observations.sample_miss_listener(self._on_miss),
                observations,
                s.liveliness().declare_subscriber(role.agents, self._on_agent, history=True),
            ]
        if role.recombines_published:
            # not this session's own puts: its robots' states are taken as computed
            self._declared.append(
                s.declare_subscriber(keys.ALL_STATES, self._on_robot_state, allowed_origin=zenoh.Locality.REMOTE))
        self._declared += [
            s.declare_queryable(f"{keys.PREFIX}/**", self._on_query),
            # last: whoever sees it (qbfd watch) may ask at once; a key shared by every shard
            # (zenoh reports it gone when the last one leaves)
            s.liveliness().declare_token(keys.DIAGNOSER_KEY),
        ]
        log.info("diagnoser running: %s; diagnosing %s", self.config.source, role.describe())
        if ready:
            ready()
        tasks = [asyncio.create_task(self._drain()), asyncio.create_task(self._tick())]
        if self.state_path is not None:
            tasks.append(asyncio.create_task(self._persist()))
        try:
            await self._stop.wait()
        finally:
            self._wake.set()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if self.state_path is not None:
                # first, while the stop deadline leaves time: what it learned since the last save
                self._save(state_file.capture(self.engine, self.clock(), self._capture_cache), self.wall())
            for d in self._declared:
                try:
                    d.undeclare()
                except Exception:
                    pass
            # the session's close drops what is left: bounded, so that stopping stays quick with many keys
            budget = time.monotonic() + UNDECLARE_SECONDS
            for p in list(self._publishers.values()):
                if time.monotonic() > budget:
                    break
                try:
                    p.undeclare()
                except Exception:
                    pass


class _ShutdownDeadline:
    """A stop request that is kept within :data:`SHUTDOWN_SECONDS`, whatever the load.

    The first SIGINT/SIGTERM asks the service to stop, and starts a timer
    that ends the process when stopping takes longer (a tick over very many
    components, or closing the session, may); a second signal ends it at once.
    The timer is a Python thread and needs the interpreter's lock, which a
    long deallocation (the engine of many thousand components being freed)
    or the interpreter's own finalisation does not give up: faulthandler's
    watchdog, a C thread that needs no lock, ends the process
    :data:`SHUTDOWN_BACKSTOP` later, printing where every thread was.
    """

    def __init__(self, stop: Callable[[], None]) -> None:
        self._stop = stop
        self._timer: threading.Timer | None = None

    def request(self, signum: int, _frame: object = None) -> None:
        if self._timer is not None:
            self._exit(f"a second {signal.Signals(signum).name} while stopping")
            return
        late = f"still stopping {SHUTDOWN_SECONDS:g} s after the stop request"
        self._timer = threading.Timer(SHUTDOWN_SECONDS, self._exit, args=(late,))
        self._timer.daemon = True
        self._timer.start()
        try:
            faulthandler.dump_traceback_later(SHUTDOWN_SECONDS + SHUTDOWN_BACKSTOP, exit=True)
        except (ValueError, RuntimeError, AttributeError):  # no stderr to write to (a detached process)
            pass
        try:
            self._stop()
        except RuntimeError:  # the loop has already closed: the process is on its way out
            pass

    @staticmethod
    def _exit(why: str) -> None:
        log.warning("%s: exiting now", why)
        for handler in logging.getLogger().handlers:
            try:
                handler.flush()
            except Exception:
                pass
        os._exit(0)


#: How often the process's objects are moved out of the collector's sight (see HeapPolicy), s.
FREEZE_EVERY = 1.0
#: How often the collector looks at every object all the same, s: frees cycles among frozen objects.
FULL_COLLECTION_EVERY = 3600.0


class HeapPolicy:
    """When the interpreter's cyclic garbage collector looks at which objects, in the diagnoser process.

    Its full collections traverse every tracked object: with 20,000
    components (about a million objects) one took 0.25 s, and while a
    flood of new components grows the heap they come at every quarter of
    growth, holding the loop, and real estimates, that long each time.
    What lives long here (components, their filters and histories) is
    acyclic and freed by reference counting (the cyclic garbage the engine
    makes is a few closures of each model compile, about 300 objects in
    15,000 observations with adaptations, young and collected within
    milliseconds), so every FREEZE_EVERY the objects alive are frozen
    (``gc.freeze``, a constant-time splice): the collector then sees only
    what is newer. Every FULL_COLLECTION_EVERY they are thawed and collected
    once, so that cycles among them are still freed; that pause is logged.
    """

    def __init__(self, freeze_every: float = FREEZE_EVERY, full_every: float = FULL_COLLECTION_EVERY):
        self.freeze_every, self.full_every = freeze_every, full_every
        self.full_collections = 0

    async def run(self) -> None:
        """Until cancelled; a full collection when the period starts, then at every ``full_every``."""
        full_at = time.monotonic()
        try:
            while True:
                if time.monotonic() >= full_at:
                    full_at = time.monotonic() + self.full_every
                    self.collect()
                gc.freeze()
                await asyncio.sleep(self.freeze_every)
        finally:
            gc.unfreeze()

    def collect(self) -> float:
        """Thaw, collect everything, freeze again; returns the seconds it took."""
        start = time.monotonic()
        gc.unfreeze()
        found = gc.collect()
        gc.freeze()
        took = time.monotonic() - start
        self.full_collections += 1
        (log.info if took < 0.1 else log.warning)(
            "full garbage collection: %d unreachable objects found in %.0f ms", found, took * 1000)
        return took


def run_forever(
    session: zenoh.Session,
    config: LoadedConfig,
    metrics: MetricsServer | None = None,
    state_path: Path | None = None,
    role: Role | None = None,
) -> None:
    """Run until SIGINT/SIGTERM (the ``qbfd diagnoser`` command), exposed on ``metrics`` if given, saving to
    ``state_path``, in ``role`` (default: every robot and the fleet)."""

    async def main() -> None:
        # zenoh's threads hand each sample over under the GIL: at Python's default 5 ms switch interval
        # they wait that long behind a busy loop each time, and a flood backs up real samples behind it
        sys.setswitchinterval(SWITCH_INTERVAL)
        service = DiagnoserService(session, config, state_path=state_path, role=role)
        deadline = _ShutdownDeadline(service.stop)
        for sig in (signal.SIGINT, signal.SIGTERM):
            # signal.signal, not the loop's handler: its Python handler runs between two
            # bytecodes of whatever is running, so the deadline starts even while the
            # loop is busy with a flood
            signal.signal(sig, deadline.request)
        helpers = [asyncio.create_task(HeapPolicy().run())]
        if metrics is not None:
            from qbfd.diagnoser.metrics import register

            helpers.append(asyncio.create_task(register(service, metrics.registry).run()))
        try:
            await service.run()
        finally:
            for h in helpers:
                h.cancel()

    asyncio.run(main())
