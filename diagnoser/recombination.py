"""Recombination: from component estimates to the state of a robot and of the fleet.

A robot's structure is a tree of gates over its components (paper, section
III: "the atomic estimates can be recombined in accordance to the system
structure", after Boudali and Dugan's reliability networks):

``any``
    series: fails when any child fails (the default over all components seen).
``all``
    redundant: fails only when every child fails.
``k_of_n``
    voting: fails when at least ``k`` of its ``n`` children fail (``any`` is
    k = 1, ``all`` is k = n).

Component failures are taken as independent, so P(gate fails) is exact: the
probability that at least k of n independent events happen (a Poisson
binomial tail, in one pass over the children for ``any`` and ``all`` and by
dynamic programming up to the threshold for ``k_of_n``). The fleet
is an ``any`` gate over robots by default, and also reports the expected
number of failed robots (the sum of their probabilities).

Levels roll up as the worst child's, in the order OK < WARN < STALE < ERROR:
an unknown child (STALE) makes its parent at least STALE, because nothing
may read as OK that is not known to be OK, but a known failure (ERROR)
outranks it. One exception: a redundant gate (``all``, ``k_of_n`` with k > 1)
that still works, P(fail) < 0.5, turns a failed or stale child into WARN on
itself: it is degraded, its redundancy is spent, but it has not failed. A
stale child's probability is its last estimate's; its level says that this
number is old.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Literal, Mapping, Sequence, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

Level = Literal["OK", "WARN", "ERROR", "STALE"]
LEVEL_RANK: dict[str, int] = {"OK": 0, "WARN": 1, "STALE": 2, "ERROR": 3}
FAILED = 0.5  # P(fail) at or above which a gate counts as failed (MAP over {ok, failure})


def worst(levels: Iterable[str]) -> str:
    """The worst level in OK < WARN < STALE < ERROR; no levels at all is STALE (nothing known)."""
    found = list(levels)
    if not found:
        return "STALE"
    return max(found, key=LEVEL_RANK.__getitem__)


class Gate(BaseModel):
    """One node of a structure tree (validated at load)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gate: Literal["any", "all", "k_of_n"]
    k: int | None = Field(default=None, ge=1)
    children: list[Union[str, "Gate"]] = Field(min_length=1)
    name: str = ""

    @model_validator(mode="after")
    def _k(self) -> "Gate":
        if self.gate == "k_of_n":
            if self.k is None:
                raise ValueError("k_of_n needs k (fails when at least k of its children fail)")
            if self.k > len(self.children):
                raise ValueError(f"k = {self.k} is more than the {len(self.children)} children")
        elif self.k is not None:
            raise ValueError(f"k is only meaningful for k_of_n, not {self.gate!r}")
        return self

    @property
    def threshold(self) -> int:
        """Number of failed children at which this gate fails."""
        if self.gate == "any":
            return 1
        if self.gate == "all":
            return len(self.children)
        assert self.k is not None
        return self.k

    def leaves(self) -> list[str]:
        out: list[str] = []
        for c in self.children:
            out.extend([c] if isinstance(c, str) else c.leaves())
        return out


def any_of(names: Iterable[str]) -> Gate:
    """The default structure: a series gate over every child seen."""
    return Gate(gate="any", children=sorted(set(names)))


def poisson_binomial(probabilities: Sequence[float]) -> list[float]:
    """The whole distribution of the number of independent events that happen.

    Element j is P(exactly j of them), by dynamic programming over the
    events: O(n²) for n events. :func:`p_at_least` needs only a tail.
    """
    dist = [1.0] + [0.0] * len(probabilities)
    for p in probabilities:
        for j in range(len(dist) - 1, 0, -1):
            dist[j] = dist[j] * (1.0 - p) + dist[j - 1] * p
        dist[0] *= 1.0 - p
    return dist


def _clip(p: float) -> float:
    return min(1.0, max(0.0, p))


def p_at_least(k: int, probabilities: Sequence[float]) -> float:
    """P(at least k of n independent events happen), exactly.

    O(n) for k = 1 (``any``) and k = n (``all``), O(n·min(k, n-k+1)) in
    between, since only counts below the threshold need telling apart.
    Every path adds up products of probabilities and never subtracts two
    close numbers, so a tiny result keeps its relative precision (1 - P(none)
    would round P(any of a few 1e-20 events) to 0).
    """
    n = len(probabilities)
    if k <= 0:
        return 1.0
    if k > n:
        return 0.0
    if k == n:
        return _clip(math.prod(probabilities))
    if k == 1:
        # P(any) = 1 - prod(1 - p), with -expm1(sum log1p(-p)) for the precision
        if any(p >= 1.0 for p in probabilities):
            return 1.0
        return _clip(-math.expm1(math.fsum(math.log1p(-p) for p in probabilities)))
    if k <= n - k + 1:
        # below[j]: P(exactly j events so far) for j < k; at_least: P(k or more)
        below = [1.0] + [0.0] * (k - 1)
        at_least = 0.0
        for p in probabilities:
            q = 1.0 - p
            at_least += below[k - 1] * p
            for j in range(k - 1, 0, -1):
                below[j] = below[j] * q + below[j - 1] * p
            below[0] *= q
        return _clip(at_least)
    # at least k events is at most m = n - k non-events: count those instead
    m = n - k
    fewer = [1.0] + [0.0] * m  # P(exactly j non-events so far), j <= m
    for p in probabilities:
        q = 1.0 - p
        for j in range(m, 0, -1):
            fewer[j] = fewer[j] * p + fewer[j - 1] * q
        fewer[0] *= p
    return _clip(math.fsum(fewer))


@dataclass(frozen=True)
class ChildState:
    """What recombination needs from a component (or a sub-tree, or a robot)."""

    p_failure: float
    level: str


@dataclass(frozen=True)
class GateResult:
    p_failure: float
    level: str
    missing: tuple[str, ...] = field(default=())  # leaves with no estimate at all


def evaluate(gate: Gate, children: Mapping[str, ChildState]) -> GateResult:
    """P(failure) and level of ``gate`` given the state of its leaves.

    A leaf with no state at all (configured but never seen) is STALE and
    adds no failure probability: nothing is known about it, which its level
    says; inventing a probability would let a typo in a structure fail a
    robot. It is listed in ``missing``.
    """
    probs: list[float] = []
    levels: list[str] = []
    missing: list[str] = []
    for child in gate.children:
        if isinstance(child, str):
            state = children.get(child)
            if state is None:
                missing.append(child)
                state = ChildState(0.0, "STALE")
        else:
            sub = evaluate(child, children)
            missing.extend(sub.missing)
            state = ChildState(sub.p_failure, sub.level)
        probs.append(state.p_failure)
        levels.append(state.level)
    p = p_at_least(gate.threshold, probs)
    level = worst(levels)
    if gate.threshold > 1 and p < FAILED and LEVEL_RANK[level] >= LEVEL_RANK["STALE"]:
        level = "WARN"  # degraded: redundancy spent or unknown, but the gate still works
    elif p >= FAILED:
        level = "ERROR"
    return GateResult(p, level, tuple(missing))


def expected_failed(p_failures: Iterable[float]) -> float:
    """Expected number of failed robots: linearity of expectation, no independence needed."""
    return float(sum(p_failures))


Gate.model_rebuild()
