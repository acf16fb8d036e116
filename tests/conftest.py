"""Every diagnoser a test starts keeps its state file in a directory of its own.

The diagnoser saves what it learned under ``$XDG_STATE_HOME/qbfd`` by
default and restores it at start, so a diagnoser of one test would start
with the components of another's, and the user's own directory would fill
up. Each test module, and each test, gets its own ``XDG_STATE_HOME``: a
module-scoped fixture (started before the test's) sees the module's, a test
its own; a test that wants two diagnosers to share a state passes
``--state-dir``.
"""

from __future__ import annotations

from typing import Iterator

import pytest


@pytest.fixture(scope="module", autouse=True)
def _module_state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state-home")))
        mp.delenv("STATE_DIRECTORY", raising=False)
        yield


@pytest.fixture(autouse=True)
def _state_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state-home")))
