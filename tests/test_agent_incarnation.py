"""An agent process sends one incarnation with all its observations; another agent process draws another."""

from __future__ import annotations

from qbfd.agent.config import load_config
from qbfd.agent.procfs import Procfs
from qbfd.agent.service import Agent
from tests.test_agent_sampling import FakeProc, Published, fake  # noqa: F401 (the fixture)


def test_every_observation_of_one_agent_carries_its_incarnation_and_another_agent_its_own(fake: FakeProc):
    """Five samples of one agent share one incarnation, drawn at random; a second agent's differs."""
    fake.write(90)
    incarnations = []
    for _ in range(2):
        clock = [100.0]
        agent = Agent(load_config(robot="r1", watch=[("c", "pid:90")]), None,  # type: ignore[arg-type]
                      procfs=Procfs(str(fake.root)), monotonic=lambda: clock[0], wall=lambda: 1.7e9 + clock[0])
        component = agent.components[0]
        published = Published()
        component.publisher = published  # type: ignore[assignment]  (no zenoh: a stand-in)
        try:
            agent.prime()
            for _ in range(5):
                clock[0] += 1.0
                agent.sample(component, clock[0])
        finally:
            agent.close()
        assert len(published.items) == 5
        assert {o.incarnation for o in published.items} == {agent.incarnation}
        incarnations.append(agent.incarnation)
    assert incarnations[0] != incarnations[1] and all(0 <= i < 2**63 for i in incarnations)
