"""What the diagnoser's ``--metrics`` endpoint serves (names and labels: docs/service.md).

:class:`DiagnoserCollector` reads the service's current state when
Prometheus scrapes, on the HTTP server's thread: the estimate each tracked
component holds, the robot and fleet states last published, and the
counters the service and the engine keep anyway. So nothing is done per
observation for the metrics, and a component the engine forgets has no
series from the next scrape on. It only reads: references and integers
taken under the GIL, dictionaries copied in one C call, the same discipline
as the queryable's.

:class:`LoopLagProbe` measures how late the event loop runs a timer, the
delay any observation waiting in the queue suffers too.
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Iterator

from prometheus_client import Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector, CollectorRegistry

from qbfd.diagnoser.recombination import LEVEL_RANK

if TYPE_CHECKING:
    from qbfd.diagnoser.service import DiagnoserService

__all__ = ["DiagnoserCollector", "LoopLagProbe", "register"]

#: Every level, in the order of LEVEL_RANK (OK < WARN < STALE < ERROR).
LEVELS = tuple(sorted(LEVEL_RANK, key=LEVEL_RANK.__getitem__))

#: Seconds: from "as on time" to "a slice late" and beyond.
LAG_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class DiagnoserCollector(Collector):
    """The diagnosis (per component, robot, fleet) and the diagnoser's own health, read at scrape time.

    ``part`` is one of :data:`PARTS`, each registered as a collector of its
    own with the names it serves (``describe``), so that a scrape asking for
    some names only (``/metrics?name[]=qbfd_components``) collects only the
    parts that serve them: with 100,000 components the page of every
    component's series takes seconds, the health counters a millisecond.
    """

    PARTS = ("components", "states", "health")

    def __init__(self, service: DiagnoserService, part: str | None = None) -> None:
        self.service = service
        self.parts = self.PARTS if part is None else (part,)

    def collect(self) -> Iterator[Metric]:
        if "components" in self.parts:
            yield from self._components()
        if "states" in self.parts:
            yield from self._robots_and_fleet()
        if "health" in self.parts:
            yield from self._health()

    def describe(self) -> Iterator[Metric]:
        """The families this collector serves, without their samples: what the registry routes names by."""
        for family in self.collect():
            yield type(family)(family.name, family.documentation)

    def _components(self) -> Iterator[Metric]:
        labels = ["robot", "component"]
        p_failure = GaugeMetricFamily("qbfd_component_p_failure", "P(failure) of the component's latest estimate", labels=labels)
        posterior = GaugeMetricFamily(
            "qbfd_component_posterior", "P(state) of the latest estimate, per root cause (none while warming up)",
            labels=[*labels, "state"],
        )
        level = GaugeMetricFamily(
            "qbfd_component_level", "1 for the component's current level, 0 for the others", labels=[*labels, "level"]
        )
        stale = GaugeMetricFamily("qbfd_component_stale", "1 while the component has no fresh evidence", labels=labels)
        # one C call: the loop may add or forget components meanwhile
        for comp in list(self.service.engine.components.values()):
            est = comp.estimate
            if est is None:
                continue
            ids = [est.robot, est.component]
            p_failure.add_metric(ids, est.p_failure)
            for state, p in est.posterior.items():
                posterior.add_metric([*ids, state], p)
            for name in LEVELS:
                level.add_metric([*ids, name], 1.0 if est.level == name else 0.0)
            stale.add_metric(ids, 1.0 if est.stale else 0.0)
        yield from (p_failure, posterior, level, stale)

    def _robots_and_fleet(self) -> Iterator[Metric]:
        states = self.service.states
        p_failure = GaugeMetricFamily("qbfd_robot_p_failure", "P(robot failed), recombined over its structure", labels=["robot"])
        level = GaugeMetricFamily("qbfd_robot_level", "1 for the robot's current level, 0 for the others", labels=["robot", "level"])
        fleet_p = GaugeMetricFamily("qbfd_fleet_p_failure", "P(fleet failed), recombined over its robots")
        fleet_n = GaugeMetricFamily("qbfd_fleet_expected_failed", "expected number of failed robots")
        if states is not None:  # nothing published yet: no series rather than made-up ones
            robots, fleet = states
            for rs in robots:
                p_failure.add_metric([rs.robot], rs.p_failure)
                for name in LEVELS:
                    level.add_metric([rs.robot, name], 1.0 if rs.level == name else 0.0)
            if fleet is not None:  # None in a shard: the fleet is recombined by the process started with --fleet
                fleet_p.add_metric([], fleet.p_failure)
                fleet_n.add_metric([], fleet.expected_failed)
        yield from (p_failure, level, fleet_p, fleet_n)

    def _health(self) -> Iterator[Metric]:
        service = self.service
        engine = service.engine
        c = service.counters
        totals = engine.counter_totals()
        yield CounterMetricFamily(
            "qbfd_observations_received", "observations taken off the queue (before any check)", value=c.received
        )
        yield CounterMetricFamily(
            "qbfd_observations_applied", "observations whose evidence went into a plug-in step", value=totals.applied
        )
        refused = CounterMetricFamily("qbfd_observations_refused", "observations not used, by reason", labels=["reason"])
        for reason, count in (
            *c.undecodable.items(),
            ("bad_key", c.bad_keys),
            ("key_mismatch", c.mismatched_keys),
            ("out_of_order", totals.out_of_order),
            ("too_many_components", engine.refused_components),
            ("future_time", engine.refused_future),
            ("seq_jump", totals.seq_jumps),
        ):
            refused.add_metric([reason], count)
        yield refused
        yield CounterMetricFamily(
            "qbfd_observation_seq_gaps", "observations lost between agents and the diagnoser (jumps of seq)",
            value=totals.seq_gaps,
        )
        yield CounterMetricFamily(
            "qbfd_observations_missed",
            "observations zenoh could not fetch again from their agent's cache (lost for good)",
            value=c.missed,
        )
        yield CounterMetricFamily(
            "qbfd_observations_not_owned", "observations of robots another shard owns (--shard, --robots), left to it",
            value=c.not_owned,
        )
        yield CounterMetricFamily(
            "qbfd_states_refused",
            "robot states heard for the fleet and not used: undecodable, not their key's robot, or of a robot this "
            "process owns too",
            value=c.refused_states,
        )
        yield GaugeMetricFamily("qbfd_router_connected", "1 while the diagnoser's session has a router", value=int(bool(service.routers)))
        yield CounterMetricFamily("qbfd_router_losses", "times the diagnoser lost its last router", value=c.router_losses)
        yield CounterMetricFamily(
            "qbfd_observation_resyncs", "streams of observations taken up again after being refused for a while",
            value=totals.resyncs,
        )
        yield CounterMetricFamily(
            "qbfd_agent_restarts", "components whose agent was recognised as restarted (another incarnation, or seq back with a later time)",
            value=totals.agent_restarts,
        )
        yield CounterMetricFamily("qbfd_plugin_errors", "plug-in steps that raised or returned an invalid estimate", value=totals.plugin_errors)
        yield CounterMetricFamily("qbfd_estimates_published", "estimates put on zenoh", value=c.estimates_published)
        yield CounterMetricFamily("qbfd_queries", "zenoh queries answered", value=c.queries)
        yield CounterMetricFamily(
            "qbfd_publish_errors", "publications that failed (each on its own: the others go on)", value=c.publish_errors
        )
        yield GaugeMetricFamily(
            "qbfd_queue_depth", "samples waiting between zenoh's threads and the loop (new components' included)",
            value=len(service._queue) + len(service._newcomers),
        )
        yield CounterMetricFamily("qbfd_queue_dropped", "samples dropped because the queue was full", value=c.dropped_queue_full)
        yield GaugeMetricFamily("qbfd_components", "components tracked", value=len(engine.components))
        yield CounterMetricFamily(
            "qbfd_components_forgotten", "components forgotten after forget_after s without evidence",
            value=engine.forgotten_components,
        )


class LoopLagProbe:
    """A timer on the event loop every ``period`` s; how late it fires goes into ``qbfd_event_loop_lag_seconds``."""

    def __init__(self, registry: CollectorRegistry, period: float = 0.25) -> None:
        self.period = period
        self.histogram = Histogram(
            "qbfd_event_loop_lag_seconds",
            "how late the diagnoser's event loop ran a timer (the wait of everything queued for it)",
            buckets=LAG_BUCKETS,
            registry=registry,
        )

    async def run(self) -> None:
        """Until cancelled."""
        while True:
            due = time.monotonic() + self.period
            await asyncio.sleep(self.period)
            self.histogram.observe(max(0.0, time.monotonic() - due))


def register(service: DiagnoserService, registry: CollectorRegistry) -> LoopLagProbe:
    """Expose ``service`` on ``registry``; the probe returned is to be run on the service's loop."""
    for part in DiagnoserCollector.PARTS:
        registry.register(DiagnoserCollector(service, part))
    return LoopLagProbe(registry)
