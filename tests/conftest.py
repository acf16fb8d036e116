"""Every diagnoser a test starts keeps its state file in a directory of its own; and how the suite runs in two workers.

The diagnoser saves what it learned under ``$XDG_STATE_HOME/qbfd`` by
default and restores it at start, so a diagnoser of one test would start
with the components of another's, and the user's own directory would fill
up. Each test module, and each test, gets its own ``XDG_STATE_HOME``: a
module-scoped fixture (started before the test's) sees the module's, a test
its own; a test that wants two diagnosers to share a state passes
``--state-dir``.

``make test`` runs the suite in two pytest-xdist workers
(``pytest -n 2 --dist loadgroup -m "not alone"``): most of its time is
spent waiting on live processes (warm-ups, outages, quiet periods), not
computing. Each file runs whole in one worker, so that its module fixtures
(a recording, a built wheel) are made once; the files that load the machine
(:data:`HEAVY`: soaks, floods, benchmarks, the workload suite) run one after
the other in the same worker, never beside each other. Then it runs the
tests marked ``alone`` in one process, with nothing beside them: each
measures a latency against the issue's bound on this 2-core machine, and a
neighbouring test's load would be measured with it: the real estimates of a
flooded diagnoser, those of a robot given 3,000 invented components, and
the agent's publication within two fast periods each went over their
bounds beside another test, never alone.
"""

from __future__ import annotations

from typing import Iterator

import pytest

#: Files that keep a core or more busy for long, and those that need a core to themselves (a
#: spinning process measured, a publication counted within a fast period, this process's own
#: descriptors counted): one at a time, in one worker.
HEAVY = frozenset({
    "tests/test_agent_fast_check.py",
    "tests/test_agent_sampling.py",
    "tests/reliability/test_soak.py",
    "tests/reliability/test_floods.py",
    "tests/reliability/test_forgery.py",
    "tests/test_bench_agent.py",
    "tests/test_bench_decode.py",
    "tests/test_bench_detection.py",
    "tests/test_bench_filter.py",
    "tests/test_bench_pipeline.py",
    "tests/test_bench_shards.py",
    "tests/test_packaging.py",
    "tests/test_workloads.py",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Groups for ``--dist loadgroup``: the heavy files together, every other file on its own."""
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        item.add_marker(pytest.mark.xdist_group("heavy" if path in HEAVY else path))


@pytest.fixture(scope="module", autouse=True)
def _module_state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state-home")))
        mp.delenv("STATE_DIRECTORY", raising=False)
        yield


@pytest.fixture(autouse=True)
def _state_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state-home")))
