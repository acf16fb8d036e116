"""The host agent: samples every component when due and publishes observations.

Scheduling is one loop on the main thread around a ``selectors`` selector.
It waits for whichever comes first: the next component due, the next fast
check of one (:mod:`.fastcheck`: a quick reading between samples, and a
sample at once when it shows a change), output from a supervised child
(relayed at once, so the child never blocks on a full pipe), a hint, or a
signal. Why not a thread per component: sampling costs
tens of µs, so threads would only add switching and locking. Why not
asyncio: nothing here awaits anything (``/proc`` reads and DROP puts never
block), and handing zenoh callbacks to an event loop one
``call_soon_threadsafe`` at a time is the slowest receive pattern measured
on this machine; zenoh callbacks here only count, or queue a hint and wake
the selector through a socket.

Each component is isolated: whatever goes wrong while sampling it is
logged, counted, and the component is sampled again at its next turn.
"""

from __future__ import annotations

import collections
import logging
import math
import secrets
import selectors
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh
from zenoh.ext import AdvancedPublisher, CacheConfig, MissDetectionConfig, declare_advanced_publisher

from qbfd.agent.config import AgentConfig, ComponentConfig
from qbfd.agent.console import LogFollower, PipeRelay
from qbfd.agent.counters import EventCounter, RateReader
from qbfd.agent.fastcheck import FastCheck, FastPolicy
from qbfd.agent.procfs import ProcessGone, Procfs
from qbfd.agent.rate import RatePolicy, SamplingRate
from qbfd.agent.sampler import ProcessWatch, Unreadable
from qbfd.agent.sockets import TcpTables
from qbfd.agent.selector import Resolution, Selector, own_lineage, resolve
from qbfd.agent.supervisor import Child
from qbfd.common.errors import DecodeError
from qbfd.common.keys import agent_key, hint_key, obs_key
from qbfd.common.logs import worth_logging
from qbfd.common.schema import Hint, Observation, decode_hint, encode

__all__ = ["Agent", "MonitoredComponent", "StopSignal", "stop_children"]

log = logging.getLogger("qbfd.agent")

# Errors of one component are logged in full the first few times, then
# only every so often (worth_logging), so that a persistent fault cannot
# flood the log.

#: Seconds of observations each publisher keeps for the diagnoser to fetch
#: again after an outage of the router (or of this agent's link to it): a
#: 10 s outage plus the reconnection delay, with room to spare.
CACHE_SECONDS = 30.0
#: ... but never more samples than this per component, whatever the rate.
CACHE_MAX_SAMPLES = 1000
#: Period of the publishers' heartbeats (their last sequence number), by which
#: the diagnoser learns of samples it missed when no later one came yet.
HEARTBEAT = 1.0


#: Checks due within this fraction of their period are taken in the same
#: pass of the loop: the components' checks fall into step, so the loop
#: wakes once per period for all of them rather than once for each.
CHECK_SLACK = 0.1
#: After a sample taken at once, this many more follow one fast period apart,
#: over intervals wholly after the change, before the adaptive interval
#: takes over again: a filter whose prior of a failure grows with the
#: interval takes a short reading as weak evidence, and wants a few.
FOLLOW_UPS = 2


def cache_samples(min_interval: float) -> int:
    """How many observations a component's publisher caches: ``CACHE_SECONDS`` at the fastest rate."""
    return max(1, min(CACHE_MAX_SAMPLES, math.ceil(CACHE_SECONDS / min_interval)))


def observation_publisher(session: zenoh.Session, key: str, min_interval: float) -> AdvancedPublisher:
    """The publisher of one component's observations, sampled at most every ``min_interval`` s.

    Zenoh's advanced publisher numbers its samples and keeps the last ones,
    so that a diagnoser that missed some (the router was restarted, a put
    was dropped, this process was stopped) fetches them again; its liveliness
    token tells a diagnoser when it appears again after an outage, and its
    heartbeat when the last samples were missed.
    """
    return declare_advanced_publisher(
        session,
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        cache=CacheConfig(cache_samples(min_interval)),
        sample_miss_detection=MissDetectionConfig(heartbeat=HEARTBEAT),
        publisher_detection=True,
    )


class StopSignal:
    """SIGINT/SIGTERM turned into a flag and a readable socket for the selector."""

    def __init__(self) -> None:
        self.count = 0
        self.reader, self._writer = socket.socketpair()
        self.reader.setblocking(False)
        self._writer.setblocking(False)
        self._previous: dict[int, object] = {}
        self._previous_wakeup: int | None = None

    @property
    def requested(self) -> bool:
        return self.count > 0

    def request(self, *_args: object) -> None:
        self.count += 1
        try:
            self._writer.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already readable, or closing: the flag is what counts

    def install(self) -> None:
        """Handle SIGINT and SIGTERM (main thread only)."""
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self.request)

    def drain(self) -> None:
        try:
            while self.reader.recv(512):
                pass
        except (BlockingIOError, OSError):
            pass

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)  # type: ignore[arg-type]
        self._previous.clear()

    def close(self) -> None:
        self.restore()
        self.reader.close()
        self._writer.close()


@dataclass
class MonitoredComponent:
    """What the agent holds for one component between its samples."""

    name: str
    watch: ProcessWatch
    rate: SamplingRate
    child: Child | None = None
    log_file: LogFollower | None = None
    messages: EventCounter | None = None
    message_rate: RateReader = field(default_factory=RateReader)
    #: samples on the keys the component subscribes to (its demand)
    inputs: EventCounter | None = None
    input_rate: RateReader = field(default_factory=RateReader)
    console_rate: RateReader = field(default_factory=RateReader)
    bad_hints: EventCounter = field(default_factory=EventCounter)
    seq: int = 0
    errors: int = 0
    #: samples not taken because the process was there but could not be read
    skipped: int = 0
    #: observations taken but not handed to zenoh (the put raised); their seq is skipped
    publish_failures: int = 0
    last_sample: float = 0.0
    next_due: float = 0.0
    #: decides from quick readings between samples whether to sample at once; None: fast checks off
    fast: FastCheck | None = None
    #: when the next quick reading is due (inf while there is no process to read), and the last one was taken
    next_check: float = math.inf
    last_check: float = 0.0
    #: samples taken at once because a quick reading showed a change
    early_samples: int = 0
    #: samples still to take one fast period apart after such a sample
    follow_ups: int = 0
    publisher: AdvancedPublisher | None = None
    subscribers: list[zenoh.Subscriber] = field(default_factory=list)

    @property
    def has_console(self) -> bool:
        return self.child is not None or (self.log_file is not None and self.log_file.present)

    def console_lines(self) -> int:
        lines = self.child.lines if self.child is not None else 0
        if self.log_file is not None:
            lines += self.log_file.lines
        return lines


def _finder(selector: Selector, procfs: Procfs, exclude: frozenset[int]) -> Callable[[], Resolution]:
    return lambda: resolve(selector, procfs, exclude)


def _child_finder(child: Child, procfs: Procfs) -> Callable[[], Resolution]:
    def find() -> Resolution:
        # a supervised child is known by its pid, but only until it exits:
        # its zombie is kept until shutdown (so the pid is not reused), yet
        # it is no longer the component running
        if child.poll() is not None:
            return Resolution(())
        try:
            stat = procfs.stat(child.pid)
        except (ProcessGone, OSError, ValueError):
            return Resolution(())
        return Resolution(() if stat.dead else (stat,))

    return find


class Agent:
    """Samples the components of ``config`` and publishes their observations on ``session``.

    Parameters
    ----------
    config:
        The validated configuration.
    session:
        An open zenoh session; the agent declares on it and undeclares in
        :meth:`close`, the caller closes it.
    children:
        The supervised children of the ``exec`` components, by name.
    stop:
        Where the request to stop comes from.
    procfs, monotonic, wall:
        The procfs root and the clocks (scheduling, and source time ``t``).
    """

    def __init__(
        self,
        config: AgentConfig,
        session: zenoh.Session,
        children: dict[str, Child] | None = None,
        *,
        stop: StopSignal | None = None,
        procfs: Procfs | None = None,
        monotonic: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.robot = config.robot
        self._session = session
        self._children = dict(children or {})
        self._stop = stop or StopSignal()
        self._owns_stop = stop is None
        self._procfs = procfs or Procfs()
        self._monotonic = monotonic
        self._wall = wall
        #: sent with every observation: the diagnoser tells this process's seq and t from a previous one's by it
        self.incarnation = secrets.randbits(63)
        self._selector = selectors.DefaultSelector()
        self._wake_reader, self._wake_writer = socket.socketpair()
        self._wake_reader.setblocking(False)
        self._wake_writer.setblocking(False)
        # hints arrive on zenoh threads and are applied on the loop's
        # (deque append/popleft are atomic)
        self._hints: collections.deque[tuple[MonitoredComponent, Hint]] = collections.deque()
        self._token: zenoh.LivelinessToken | None = None
        self._transport_events: zenoh.TransportEventsListener | None = None
        # the routers the session is connected to, when it lost the last one
        # and when one came back (monotonic s), kept by a zenoh callback
        self._routers: set[str] = set()
        self._router_lost_at: float | None = None
        self._router_back_at = -math.inf
        # one reading of a network namespace's TCP tables serves every
        # component in it due in the same pass of the loop
        self._tcp_tables = TcpTables()
        exclude = own_lineage(self._procfs)
        policy = config.rate_policy()
        fast = config.fast_policy()
        self.components: list[MonitoredComponent] = []
        for name, spec in config.components.items():
            self.components.append(self._component(name, spec, policy, fast, exclude))

    def _component(
        self, name: str, spec: ComponentConfig, policy: RatePolicy, fast: FastPolicy | None, exclude: frozenset[int]
    ) -> MonitoredComponent:
        child = self._children.get(name)
        if child is not None:
            find = _child_finder(child, self._procfs)
        else:
            assert spec.selector is not None
            find = _finder(spec.selector, self._procfs, exclude)
        return MonitoredComponent(
            name=name,
            watch=ProcessWatch(name, find, self._procfs, tcp_tables=self._tcp_tables,
                               selector=None if child is not None else spec.watch),
            rate=SamplingRate(policy),
            fast=FastCheck(fast) if fast is not None else None,
            child=child,
            log_file=LogFollower(spec.log, f"component {name}") if spec.log else None,
            messages=EventCounter() if spec.topics else None,
            inputs=EventCounter() if spec.inputs else None,
        )

    # ------------------------------------------------------------ zenoh
    def start(self) -> None:
        """Declare publishers, subscribers and the liveliness token."""
        session = self._session
        self._transport_events = session.info.declare_transport_events_listener(self._on_transport, history=True)
        for component in self.components:
            spec = self.config.components[component.name]
            component.publisher = observation_publisher(
                session, obs_key(self.robot, component.name), self.config.min_interval
            )
            component.subscribers.append(
                session.declare_subscriber(
                    hint_key(self.robot, component.name), lambda sample, c=component: self._on_hint(c, sample)
                )
            )
            for keys, counter in ((spec.topics, component.messages), (spec.inputs, component.inputs)):
                for key in keys:
                    # the counter itself is the callback: it counts and never decodes
                    component.subscribers.append(session.declare_subscriber(key, counter))
        self._token = session.liveliness().declare_token(agent_key(self.robot))
        log.info(
            "robot %s: watching %d component(s): %s",
            self.robot, len(self.components), ", ".join(c.name for c in self.components),
        )

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        """Zenoh callback: a connection to a router opened or closed."""
        if event.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        zid = str(event.transport.zid)
        if event.kind == zenoh.SampleKind.PUT:
            self._routers.add(zid)
            if self._router_lost_at is not None:
                self._router_back_at = self._monotonic()
                self._router_lost_at = None
                log.info("router %s connected: observations flow again", zid)
        else:
            self._routers.discard(zid)
            if not self._routers:
                self._router_lost_at = self._monotonic()
                log.warning("no router: disconnected from router %s; observations are cached until it is back", zid)

    def _blind_to_messages(self, component: MonitoredComponent) -> bool:
        """Did this agent lack a router at any time since the component's last sample?

        The messages on a component's topics reach the agent through the
        router: counted over an interval without one, they say nothing of
        the component (zero is not a hang).
        """
        return self._router_lost_at is not None or self._router_back_at > component.last_sample

    def _on_hint(self, component: MonitoredComponent, sample: zenoh.Sample) -> None:
        """Zenoh callback: queue a valid hint for the loop; count and log a bad one."""
        try:
            hint = decode_hint(sample.payload.to_bytes())
            if hint.robot != self.robot or hint.component != component.name:
                raise DecodeError(
                    f"hint for {hint.robot}/{hint.component} arrived on the key of {self.robot}/{component.name}"
                )
        except Exception as exc:  # DecodeError for anything wrong with the payload; never let a callback raise
            component.bad_hints.add()
            count = component.bad_hints.count
            if worth_logging(count):
                log.warning("component %s: bad hint ignored (%d so far): %s", component.name, count, exc)
            return
        self._hints.append((component, hint))
        try:
            self._wake_writer.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # the loop is already due to wake

    def _apply_hints(self) -> None:
        while self._hints:
            component, hint = self._hints.popleft()
            now, wall = self._monotonic(), self._wall()
            # the hint holds until t + ttl on the agent's clock, and never
            # longer than ttl after it arrived, whatever the sender's clock says
            until = now + min(hint.t + hint.ttl - wall, hint.ttl)
            if until <= now:
                log.debug("component %s: expired hint ignored", component.name)
                continue
            component.rate.request(hint.interval, until, now)
            due = component.last_sample + component.rate.next_interval(now)
            component.next_due = min(component.next_due, max(now, due))
            log.debug(
                "component %s: hint: every %.3g s for %.3g s (%s)",
                component.name, hint.interval, until - now, hint.reason or "no reason given",
            )

    # ------------------------------------------------------------- loop
    def _register_relays(self) -> None:
        for child in self._children.values():
            for relay in child.relays:
                if not relay.closed:
                    self._selector.register(relay.fd, selectors.EVENT_READ, self._relay_reader(relay))

    def _relay_reader(self, relay: PipeRelay) -> Callable[[], None]:
        def on_readable() -> None:
            relay.read_available()
            if relay.closed:
                self._selector.unregister(relay.fd)

        return on_readable

    def _drain_wake(self) -> None:
        try:
            while self._wake_reader.recv(512):
                pass
        except (BlockingIOError, OSError):
            pass

    def _observe(self, component: MonitoredComponent, now: float) -> tuple[bool, dict[str, float]]:
        """Take one sample of ``component``: its liveness and metrics."""
        alive, metrics = component.watch.sample(now)
        elapsed = now - component.last_sample
        if component.child is not None:
            for relay in component.child.relays:
                relay.read_available()  # lines up to now count in this interval
        if component.log_file is not None:
            component.log_file.poll()
        if component.has_console:
            metrics["console_rate"] = component.console_rate.rate(component.console_lines(), elapsed)
        blind = self._blind_to_messages(component)
        for name, counter, reader in (("msg_rate", component.messages, component.message_rate),
                                      ("input_rate", component.inputs, component.input_rate)):
            if counter is not None:
                rate = reader.rate(counter.count, elapsed)  # read even when blind: the next interval starts now
                if not blind:
                    metrics[name] = rate
        return alive, metrics

    def prime(self) -> None:
        """A first, unpublished sample of each component: the start of the first interval."""
        now = self._monotonic()
        for component in self.components:
            try:
                component.last_sample = now
                self._observe(component, now)
            except Unreadable as exc:
                component.skipped += 1
                log.warning("component %s: first sample skipped: %s", component.name, exc)
            except Exception:  # isolation: one component must not stop the others
                component.errors += 1
                log.exception("component %s: first sample failed", component.name)
            component.last_sample = now
            component.next_due = now + component.rate.next_interval(now)

    def sample(self, component: MonitoredComponent, now: float) -> None:
        """Sample ``component`` at ``now``, publish its observation, schedule the next."""
        try:
            alive, metrics = self._observe(component, now)
            component.rate.update(metrics, alive)
            observation = Observation(
                robot=self.robot,
                component=component.name,
                seq=component.seq,
                t=self._wall(),
                interval=now - component.last_sample,
                alive=alive,
                metrics=metrics,
                incarnation=self.incarnation,
            )
            assert component.publisher is not None
            payload = encode(observation)
            component.seq += 1  # also when the put fails: the diagnoser sees the loss as a seq gap
            if component.fast is not None:
                component.fast.published(alive, metrics)
            try:
                component.publisher.put(payload)
            except zenoh.ZError as exc:
                component.publish_failures += 1
                if worth_logging(component.publish_failures):
                    log.warning(
                        "component %s: observation not published (%d so far): %s",
                        component.name, component.publish_failures, exc,
                    )
        except Unreadable as exc:
            # nothing is published: alive=False would read as a crash of a
            # process that is still running. last_sample stays, so that the
            # next observation's interval and rates cover this one too.
            component.skipped += 1
            if worth_logging(component.skipped):
                log.warning(
                    "component %s: sample skipped (%d so far): %s", component.name, component.skipped, exc
                )
            component.next_due = now + component.rate.next_interval(now)
            self._schedule_check(component, now)
            return
        except Exception:  # isolation: one component must not stop the others
            component.errors += 1
            if worth_logging(component.errors):
                log.exception("component %s: sample failed (%d so far)", component.name, component.errors)
        component.last_sample = now
        component.next_due = now + component.rate.next_interval(now)
        if component.follow_ups > 0 and component.fast is not None:
            component.follow_ups -= 1
            component.next_due = min(component.next_due, now + component.fast.policy.period)
        self._schedule_check(component, now)

    @staticmethod
    def _schedule_check(component: MonitoredComponent, now: float) -> None:
        """The next quick reading, one fast period after ``now``; none while there is no process to read.

        Counted from the last sample too, so that a sample taken at once
        after a quick reading covers one period at least: its rates are
        never those of a tiny interval.
        """
        fast = component.fast
        if fast is not None:
            component.next_check = now + fast.policy.period if fast.watching else math.inf

    def _event_counts(self, component: MonitoredComponent, now: float) -> dict[str, int]:
        """The cumulative message and console counts of ``component`` a quick reading holds."""
        counts: dict[str, int] = {}
        if component.log_file is not None:
            component.log_file.poll()
        if component.has_console:
            counts["console_rate"] = component.console_lines()
        # without a router since the last reading, messages were not counted: unknown, not stopped
        blind = self._router_lost_at is not None or self._router_back_at > component.last_check
        if component.messages is not None and not blind:
            counts["msg_rate"] = component.messages.count
        return counts

    def fast_check(self, component: MonitoredComponent, now: float) -> None:
        """A quick reading of ``component`` at ``now``; a sample at once if it shows a significant change."""
        fast = component.fast
        assert fast is not None
        try:
            reading = component.watch.quick_reading(now, self._event_counts(component, now))
            change = fast.check(reading)
        except Unreadable:
            change = None  # the next sample says more (and counts it)
        except Exception:  # isolation, as for a sample
            component.errors += 1
            change = None
            if worth_logging(component.errors):
                log.exception("component %s: fast check failed (%d so far)", component.name, component.errors)
        component.last_check = now
        if change is None:
            self._schedule_check(component, now)
            return
        component.early_samples += 1
        log.debug("component %s: %s: sampled at once", component.name, change)
        component.follow_ups = FOLLOW_UPS
        self.sample(component, now)

    def run(self) -> None:
        """Sample components as they fall due, until a stop is requested."""
        self._selector.register(self._wake_reader, selectors.EVENT_READ, self._drain_wake)
        self._selector.register(self._stop.reader, selectors.EVENT_READ, self._stop.drain)
        self._register_relays()
        self.prime()
        while not self._stop.requested:
            now = self._monotonic()
            # a scan rather than a heap: a host has tens of components, and
            # hints move due times around
            due = min(min(c.next_due, c.next_check) for c in self.components)
            for key, _events in self._selector.select(max(0.0, due - now)):
                key.data()
            if self._stop.requested:
                break
            self._apply_hints()
            now = self._monotonic()
            for component in self.components:
                if component.next_due <= now:
                    self.sample(component, now)
                elif component.fast is not None and (
                    component.next_check <= now + component.fast.policy.period * CHECK_SLACK
                ):
                    self.fast_check(component, now)

    def close(self) -> None:
        """Undeclare everything declared on the session (the caller closes it)."""
        for component in self.components:
            for entity in (*component.subscribers, component.publisher):
                if entity is not None:
                    try:
                        entity.undeclare()
                    except Exception as exc:  # zenoh's ZError when the session is already closed
                        log.debug("undeclare failed: %s", exc)
            component.subscribers.clear()
            component.publisher = None
            component.watch.close()
            if component.log_file is not None:
                component.log_file.close()
            if component.bad_hints.count or component.errors or component.skipped or component.publish_failures:
                log.info(
                    "component %s: %d observations (%d at once after a fast check), %d sampling errors, "
                    "%d samples skipped (unreadable), %d not published, %d bad hints",
                    component.name, component.seq, component.early_samples, component.errors, component.skipped,
                    component.publish_failures, component.bad_hints.count,
                )
        for what, entity in (("liveliness token", self._token), ("transport events listener", self._transport_events)):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception as exc:
                    log.debug("undeclare of the %s failed: %s", what, exc)
        self._token = self._transport_events = None
        self._selector.close()
        self._wake_reader.close()
        self._wake_writer.close()
        if self._owns_stop:
            self._stop.close()


def stop_children(
    children: dict[str, Child] | list[Child],
    grace: float,
    stop: StopSignal | None = None,
    poll: float = 0.05,
    procfs: Procfs | None = None,
) -> None:
    """Stop supervised children: SIGTERM to each group, SIGKILL after ``grace`` s, then reap them.

    Their output is relayed until they are gone. A further stop request
    (a second Ctrl-C) cuts the grace period short. A child that exited
    earlier is still unreaped (see :mod:`qbfd.agent.supervisor`), so its group
    number cannot have been reused: what it spawned is stopped too. A child
    already reaped is never signalled.
    """
    children = list(children.values()) if isinstance(children, dict) else list(children)
    if not children:
        return
    procfs = procfs or Procfs()
    signals_before = stop.count if stop is not None else 0
    with selectors.DefaultSelector() as selector:
        for child in children:
            for relay in child.relays:
                if not relay.closed:
                    selector.register(relay.fd, selectors.EVENT_READ, relay)
        for child in children:
            child.stopping = True
            if child.poll() is None:
                log.info("component %s: stopping pid %d (SIGTERM)", child.component, child.pid)
            if child.group_alive(procfs):  # a group outlives its leader if the child spawned processes of its own
                child.signal_group(signal.SIGTERM)
        deadline = time.monotonic() + grace
        while True:
            pending = [c for c in children if c.group_alive(procfs)]
            remaining = deadline - time.monotonic()
            if not pending or remaining <= 0:
                break
            if stop is not None and stop.count > signals_before:
                log.warning("stop requested again: killing supervised children now")
                break
            # child exit is not selectable without pidfds, so poll it, relaying meanwhile
            for key, _events in selector.select(min(poll, remaining)):
                relay = key.data
                relay.read_available()
                if relay.closed:
                    selector.unregister(relay.fd)
        for child in pending:
            log.warning("component %s: pid %d still running after %.3g s: SIGKILL", child.component, child.pid, grace)
            child.signal_group(signal.SIGKILL)
        for child in children:
            # reaped only now, after the last signal to its group
            if not child.reap(timeout=max(grace, 1.0)):
                log.error("component %s: pid %d did not exit after SIGKILL", child.component, child.pid)
            for relay in child.relays:
                relay.read_available()
            child.close()
