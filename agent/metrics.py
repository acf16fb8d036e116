"""What the agent's ``--metrics`` endpoint serves (names and labels: docs/service.md).

Read at scrape time, on the HTTP server's thread, from the counters each
:class:`~qbfd.agent.service.MonitoredComponent` keeps anyway: integers and
floats the sampling loop writes, read without locks (a scrape sees each
value as it was at some instant of the scrape). The sampling loop does
nothing for the metrics.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

if TYPE_CHECKING:
    from qbfd.agent.service import Agent, MonitoredComponent

__all__ = ["AgentCollector"]


class AgentCollector(Collector):
    """Samples, losses and the current sampling interval of each component of one agent."""

    def __init__(
        self,
        robot: str,
        components: Sequence[MonitoredComponent],
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot = robot
        self.components = list(components)
        self.monotonic = monotonic  # the agent's scheduling clock

    @classmethod
    def of(cls, agent: Agent) -> "AgentCollector":
        return cls(agent.robot, agent.components, agent._monotonic)

    def collect(self) -> Iterator[Metric]:
        labels = ["robot", "component"]
        now = self.monotonic()
        for name, help_text, value in _PER_COMPONENT:
            family = (CounterMetricFamily if name.endswith("_total") else GaugeMetricFamily)(
                name.removesuffix("_total"), help_text, labels=labels
            )
            for c in self.components:
                family.add_metric([self.robot, c.name], value(c, now))
            yield family
        watched = GaugeMetricFamily("qbfd_agent_components", "components this agent watches", labels=["robot"])
        watched.add_metric([self.robot], len(self.components))
        yield watched


#: (name, help, value of one component at a time): what is served per component.
_PER_COMPONENT: tuple[tuple[str, str, Callable[[MonitoredComponent, float], float]], ...] = (
    ("qbfd_agent_samples_total", "observations taken and handed to zenoh (or tried to)", lambda c, _: c.seq),
    (
        "qbfd_agent_early_samples_total",
        "of those, samples taken at once because a fast check saw a change",
        lambda c, _: c.early_samples,
    ),
    (
        "qbfd_agent_publish_failures_total",
        "observations whose put raised (the diagnoser sees a seq gap)",
        lambda c, _: c.publish_failures,
    ),
    (
        "qbfd_agent_samples_skipped_total",
        "samples not taken: the process was there but unreadable",
        lambda c, _: c.skipped,
    ),
    ("qbfd_agent_sampling_errors_total", "samples that failed for another reason (logged)", lambda c, _: c.errors),
    ("qbfd_agent_bad_hints_total", "hints from the diagnoser that were refused", lambda c, _: c.bad_hints.count),
    ("qbfd_agent_interval_seconds", "the component's current sampling interval", lambda c, now: c.rate.next_interval(now)),
)
