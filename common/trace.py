"""The trace format: one JSON line per observation, as ``qbfd record`` writes and ``qbfd replay`` reads.

docs/traces.md describes it for users; this module writes it, and
:mod:`qbfd.diagnoser.replay` reads it. A line is an :class:`Observation` as
its agent published it, with the ground truth where one is known::

    {"t": 1765790000.12, "robot": "r1", "component": "planner", "seq": 17, "interval": 1.0,
     "obs": {"cpu": 0.4, ..., "alive": 1}, "truth": "ok"}

Ground truth comes from whoever knows it: the simulated robots
(``qbfd sim robot``) put the state of each of their components, as JSON
``{"state", "since", "t"}``, on :func:`truth_key` at every change and once a
second; the workload suite labels lines with its phases (``"phase"`` too).
"""

from __future__ import annotations

import json
import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Any

from qbfd.common.keys import validate_name
from qbfd.common.schema import Observation

__all__ = ["TRUTH_KEYS", "Truth", "TruthHistory", "dumps", "observation_line", "parse_truth", "truth_key"]

#: Every ground-truth key the simulated robots put (``sim/<robot>/<component>/truth``).
TRUTH_KEYS = "sim/*/*/truth"


def truth_key(robot: str, component: str) -> str:
    """Key the ground truth of one simulated component is put on."""
    return f"sim/{validate_name(robot, 'robot')}/{validate_name(component, 'component')}/truth"


def observation_line(obs: Observation, truth: str | None = None, phase: str | None = None) -> dict[str, Any]:
    """The trace line of ``obs``: its names, sequence number, times and metrics, ``alive`` as 0/1 among them."""
    line: dict[str, Any] = {
        "t": obs.t,
        "robot": obs.robot,
        "component": obs.component,
        "seq": obs.seq,
        "interval": obs.interval,
        "obs": {**obs.metrics, "alive": 1 if obs.alive else 0},
    }
    if truth is not None:
        line["truth"] = truth
    if phase is not None:
        line["phase"] = phase
    return line


def dumps(line: dict[str, Any]) -> str:
    """One line of the file, newline included (compact: a trace holds one line per observation)."""
    return json.dumps(line, separators=(",", ":")) + "\n"


@dataclass(frozen=True)
class Truth:
    """The ground-truth state of one component since a wall-clock time."""

    robot: str
    component: str
    state: str
    since: float


def parse_truth(key: str, payload: bytes | str) -> Truth | None:
    """The truth put on ``key`` (:func:`truth_key`), or None when it is not one."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "sim" or parts[3] != "truth":
        return None
    try:
        data = json.loads(payload)
        state, since = data["state"], float(data["since"])
        robot, component = validate_name(parts[1], "robot"), validate_name(parts[2], "component")
    except (ValueError, KeyError, TypeError):  # InvalidNameError is a ValueError
        return None
    if not isinstance(state, str) or not state or not math.isfinite(since):
        return None
    return Truth(robot, component, state, since)


class TruthHistory:
    """The changes of one component's truth, to label an observation by its source time.

    An observation is labelled by its own time, not by when it arrived: one
    sampled just before a change, and delivered after it, keeps the state it
    was sampled in. At most ``keep`` changes are kept.
    """

    def __init__(self, keep: int = 64) -> None:
        self.keep = keep
        self.since: list[float] = []
        self.states: list[str] = []

    def add(self, truth: Truth) -> None:
        if self.since and truth.since <= self.since[-1]:
            if truth.since == self.since[-1]:
                self.states[-1] = truth.state  # the same change again (put once a second)
            return  # older than what is known: a late duplicate
        if self.states and self.states[-1] == truth.state:
            return
        self.since.append(truth.since)
        self.states.append(truth.state)
        if len(self.since) > self.keep:
            del self.since[0], self.states[0]

    def at(self, t: float) -> str | None:
        """The state at wall time ``t``; None before the first change known."""
        i = bisect_right(self.since, t) - 1
        return self.states[i] if i >= 0 else None
