"""Independent references for the filter tests: random models and a plain forward filter.

Nothing here imports qbfd's filter; the reference filter is written from the
compiled-format contract alone, in pure Python lists.
"""

from __future__ import annotations

import itertools
import random
from typing import Sequence


def random_stochastic(rng: random.Random, n: int) -> list[float]:
    row = [rng.random() + 0.01 for _ in range(n)]
    total = sum(row)
    return [x / total for x in row]


def random_compiled(rng: random.Random, n_states: int, n_obs: int, eq14: bool = True) -> dict:
    """A random model in the compiled JSON format (a plain dict)."""
    states = ["ok"] + [f"f{i}" for i in range(1, n_states)]
    if eq14:
        e = [rng.uniform(0.001, 0.2 / n_states) for _ in range(n_states - 1)]
        trans = [[1 - sum(e)] + e]
        for m in range(1, n_states):
            r = rng.uniform(0.01, 0.5)
            row = [0.0] * n_states
            row[0], row[m] = r, 1 - r
            trans.append(row)
    else:
        trans = [random_stochastic(rng, n_states) for _ in range(n_states)]
    observations = []
    for o in range(n_obs):
        k = rng.randint(2, 4)
        edges = sorted(rng.sample(range(0, 100), k - 1))
        observations.append(
            {
                "name": f"o{o}",
                "edges": [float(x) for x in edges],
                "cpt": [random_stochastic(rng, k) for _ in range(n_states)],
            }
        )
    return {
        "format": "qbfd-compiled/1",
        "states": states,
        "prior": random_stochastic(rng, n_states),
        "transition": trans,
        "observations": observations,
    }


def bin_of(edges: Sequence[float], value: float) -> int:
    """Bin index by the contract: the number of edges at or below the value."""
    return sum(1 for e in edges if e <= value)


def forward_filter(model: dict, evidence_seq: Sequence[dict[str, float]]) -> list[list[float]]:
    """Beliefs after each step: predicted = Tᵀ·belief, times present CPT columns, normalised."""
    n = len(model["states"])
    trans = model["transition"]
    belief = list(model["prior"])
    obs = {o["name"]: o for o in model["observations"]}
    out = []
    for evidence in evidence_seq:
        predicted = [sum(belief[i] * trans[i][j] for i in range(n)) for j in range(n)]
        for name, value in evidence.items():
            o = obs[name]
            k = bin_of(o["edges"], value)
            predicted = [predicted[j] * o["cpt"][j][k] for j in range(n)]
        total = sum(predicted)
        belief = [p / total for p in predicted]
        out.append(belief)
    return out


def brute_force_posterior(model: dict, evidence_seq: Sequence[dict[str, float]]) -> list[float]:
    """P(FT_T | evidence 1..T) by summing the joint over every state sequence of the unrolled DBN."""
    n = len(model["states"])
    trans = model["transition"]
    prior = model["prior"]
    obs = {o["name"]: o for o in model["observations"]}
    steps = len(evidence_seq)
    marginal = [0.0] * n
    for seq in itertools.product(range(n), repeat=steps + 1):
        p = prior[seq[0]]
        for t in range(1, steps + 1):
            p *= trans[seq[t - 1]][seq[t]]
            for name, value in evidence_seq[t - 1].items():
                o = obs[name]
                p *= o["cpt"][seq[t]][bin_of(o["edges"], value)]
        marginal[seq[-1]] += p
    total = sum(marginal)
    return [m / total for m in marginal]


def random_evidence(rng: random.Random, model: dict, steps: int, p_missing: float = 0.3) -> list[dict[str, float]]:
    """Random readings, some exactly on an edge, some observations missing."""
    seq = []
    for _ in range(steps):
        ev = {}
        for o in model["observations"]:
            if rng.random() < p_missing:
                continue
            if o["edges"] and rng.random() < 0.2:
                ev[o["name"]] = float(rng.choice(o["edges"]))
            else:
                ev[o["name"]] = rng.uniform(-10, 110)
        seq.append(ev)
    return seq


def trend_growth(
    points: Sequence[tuple[float, float, float]], window: float, floor: float, parts: int = 4
) -> tuple[float | None, float | None]:
    """Growth of a level over the window ending at the last point, recomputed from the points alone.

    ``points`` are ``(t, value, scale)`` in time order; the window is the
    points within ``window`` s of the last. Written from the definition in
    :class:`qbfd.common.evidence._Trend`'s docstring: None without two thirds
    of the window, six points and two points in each of ``parts`` parts by
    time; 0 unless 3/4 of the steps did not go down and the smallest part's
    least-squares slope per minute is positive and at least ``floor``; else
    that slope over the mean scale. Also returns that smallest slope (None
    when not computed), so that a test can tell a threshold tie.
    """
    t_end = points[-1][0]
    kept = [p for p in points if t_end - p[0] <= window]
    start = kept[0][0]
    span = t_end - start
    if len(kept) < 6 or span < window * 2 / 3:
        return None, None
    steps = [b[1] - a[1] for a, b in zip(kept, kept[1:])]
    if sum(1 for s in steps if s >= 0) < 0.75 * len(steps):
        return 0.0, None
    groups: list[list[tuple[float, float, float]]] = [[] for _ in range(parts)]
    for p in kept:
        groups[min(parts - 1, int(parts * (p[0] - start) / span))].append(p)
    if any(len(g) < 2 for g in groups):
        return None, None

    def slope(g: list[tuple[float, float, float]]) -> float:
        mt = sum(p[0] for p in g) / len(g)
        mv = sum(p[1] for p in g) / len(g)
        var = sum((p[0] - mt) ** 2 for p in g)
        return sum((p[0] - mt) * (p[1] - mv) for p in g) / var * 60.0 if var > 0 else 0.0

    least = min(slope(g) for g in groups)
    mean_scale = sum(p[2] for p in kept) / len(kept)
    if least < floor or least <= 0 or mean_scale <= 0:
        return 0.0, least
    return least / mean_scale, least
