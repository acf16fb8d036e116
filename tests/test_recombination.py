"""Recombination of component estimates, against brute-force enumeration of every failure combination."""

from __future__ import annotations

import itertools
import math
import random

import pytest
from pydantic import ValidationError

from qbfd.diagnoser.recombination import (
    ChildState,
    Gate,
    any_of,
    evaluate,
    expected_failed,
    p_at_least,
    poisson_binomial,
    worst,
)


def brute_force(gate: Gate, p: dict[str, float]) -> float:
    """Sum P(combination) over every up/down combination of the leaves in which the gate fails."""
    leaves = sorted(set(gate.leaves()))

    def fails(g: Gate, down: set[str]) -> bool:
        n_failed = sum(fails(c, down) if isinstance(c, Gate) else (c in down) for c in g.children)
        return n_failed >= g.threshold

    total = 0.0
    for states in itertools.product([False, True], repeat=len(leaves)):
        down = {leaf for leaf, d in zip(leaves, states) if d}
        prob = 1.0
        for leaf, d in zip(leaves, states):
            prob *= p[leaf] if d else 1 - p[leaf]
        if fails(gate, down):
            total += prob
    return total


def random_tree(rng: random.Random, names: list[str], depth: int = 0) -> Gate:
    children: list = []
    pool = names[:]
    rng.shuffle(pool)
    while pool:
        if depth < 2 and len(pool) > 2 and rng.random() < 0.4:
            take = rng.randint(2, min(4, len(pool)))
            children.append(random_tree(rng, pool[:take], depth + 1))
            pool = pool[take:]
        else:
            children.append(pool.pop())
    kind = rng.choice(["any", "all", "k_of_n"])
    k = rng.randint(1, len(children)) if kind == "k_of_n" else None
    return Gate(gate=kind, k=k, children=children)


@pytest.mark.parametrize("seed", range(30))
def test_gate_probability_matches_enumeration(seed):
    """P(failure) of random trees of any/all/k_of_n gates equals the sum over all 2^n leaf combinations."""
    rng = random.Random(seed)
    names = [f"c{i}" for i in range(rng.randint(1, 8))]
    gate = random_tree(rng, names)
    p = {n: rng.choice([0.0, 1.0, rng.random(), rng.random()]) for n in names}
    result = evaluate(gate, {n: ChildState(p[n], "OK") for n in names})
    assert result.p_failure == pytest.approx(brute_force(gate, p), abs=1e-12)


def test_p_at_least_simple_cases():
    """Hand-computed tails: any of two, both of two, two of three."""
    assert p_at_least(1, [0.1, 0.2]) == pytest.approx(1 - 0.9 * 0.8)
    assert p_at_least(2, [0.1, 0.2]) == pytest.approx(0.02)
    assert p_at_least(2, [0.5, 0.5, 0.5]) == pytest.approx(0.5)
    assert p_at_least(0, []) == 1.0 and p_at_least(1, []) == 0.0


def enumerate_tail(k: int, p: list[float]) -> float:
    """P(at least k events) as the sum over every event combination with k or more (2^n terms)."""
    total = 0.0
    for states in itertools.product([False, True], repeat=len(p)):
        if sum(states) >= k:
            prob = 1.0
            for pi, happens in zip(p, states):
                prob *= pi if happens else 1 - pi
            total += prob
    return total


def random_probabilities(rng: random.Random, n: int) -> list[float]:
    """Probabilities as estimates give them: certain, impossible, tiny, near one and anything between."""
    return [rng.choice([0.0, 1.0, 1e-9, 1 - 1e-9, rng.random(), rng.random(), rng.random()]) for _ in range(n)]


@pytest.mark.parametrize("seed", range(20))
def test_tail_matches_enumeration_for_every_threshold(seed):
    """The one-pass any/all and the thresholded k_of_n agree with all 2^n combinations, for every k of n <= 10."""
    rng = random.Random(1000 + seed)
    p = random_probabilities(rng, rng.randint(1, 10))
    for k in range(0, len(p) + 2):
        assert p_at_least(k, p) == pytest.approx(enumerate_tail(k, p), abs=1e-12), k


@pytest.mark.parametrize("seed", range(10))
def test_tail_matches_the_whole_distribution_on_large_inputs(seed):
    """For n up to 300 and every k, the tail agrees with the sum over the full O(n^2) distribution."""
    rng = random.Random(2000 + seed)
    p = random_probabilities(rng, rng.randint(11, 300))
    dist = poisson_binomial(p)
    assert math.fsum(dist) == pytest.approx(1.0, abs=1e-9)
    for k in sorted({1, 2, 3, len(p) // 2, len(p) - 2, len(p) - 1, len(p)} | set(rng.sample(range(1, len(p) + 1), 5))):
        assert p_at_least(k, p) == pytest.approx(math.fsum(dist[k:]), abs=1e-12), k


def test_tiny_tails_keep_their_relative_precision():
    """P(any of three 1e-20 events) is 3e-20, not 0; P(all of them) is 1e-60; both relative to 1e-9."""
    p = [1e-20, 1e-20, 1e-20]
    assert p_at_least(1, p) == pytest.approx(3e-20, rel=1e-9)
    assert p_at_least(2, p) == pytest.approx(3e-40, rel=1e-9)
    assert p_at_least(3, p) == pytest.approx(1e-60, rel=1e-9)
    assert p_at_least(1, [1e-300] * 10_000) == pytest.approx(1e-296, rel=1e-9)


def test_redundant_pair_survives_one_failure_and_fails_with_both():
    """A robot with an `all` pair stays ok when one of the pair fails and fails when both do."""
    robot = Gate(gate="any", children=["sensor", Gate(gate="all", children=["planner_a", "planner_b"])])
    ok = ChildState(0.01, "OK")
    failed = ChildState(0.99, "ERROR")
    one = evaluate(robot, {"sensor": ok, "planner_a": failed, "planner_b": ok})
    assert one.p_failure < 0.5 and one.level == "WARN"  # degraded, not failed
    both = evaluate(robot, {"sensor": ok, "planner_a": failed, "planner_b": failed})
    assert both.p_failure > 0.5 and both.level == "ERROR"
    series = evaluate(any_of(["sensor", "planner_a", "planner_b"]), {"sensor": ok, "planner_a": failed, "planner_b": ok})
    assert series.p_failure > 0.5 and series.level == "ERROR"


def test_levels_roll_up_worst_first_and_stale_never_reads_ok():
    """OK < WARN < STALE < ERROR; a never-seen leaf is STALE and reported missing."""
    assert worst(["OK", "WARN"]) == "WARN"
    assert worst(["OK", "STALE", "WARN"]) == "STALE"
    assert worst(["STALE", "ERROR"]) == "ERROR"
    assert worst([]) == "STALE"
    gate = any_of(["a", "b"])
    r = evaluate(gate, {"a": ChildState(0.01, "OK"), "b": ChildState(0.02, "STALE")})
    assert r.level == "STALE" and r.p_failure < 0.5
    r = evaluate(gate, {"a": ChildState(0.01, "OK")})
    assert r.level == "STALE" and r.missing == ("b",) and r.p_failure == pytest.approx(0.01)


def test_invalid_structures_are_refused_at_load():
    """k_of_n without k, k above the number of children, k on another gate and empty children are errors."""
    for bad in (
        {"gate": "k_of_n", "children": ["a", "b"]},
        {"gate": "k_of_n", "k": 3, "children": ["a", "b"]},
        {"gate": "any", "k": 1, "children": ["a"]},
        {"gate": "all", "children": []},
        {"gate": "xor", "children": ["a"]},
    ):
        with pytest.raises(ValidationError):
            Gate.model_validate(bad)


def test_expected_failed_is_the_sum_of_probabilities():
    """Expected number of failed robots is the sum of their failure probabilities."""
    assert expected_failed([0.1, 0.5, 1.0]) == pytest.approx(1.6)
