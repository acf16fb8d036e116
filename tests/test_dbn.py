"""The QBFD forward filter against independent references: brute force, pgmpy, a plain filter."""

from __future__ import annotations

import random
import warnings

import numpy as np
import pytest

from qbfd.common.compiled import CompiledModel
from qbfd.diagnoser.dbn import BatchedQbfdFilter, QbfdFilter, decide
from tests.oracles import brute_force_posterior, forward_filter, random_compiled, random_evidence


def _run(model: CompiledModel, evidence_seq):
    filt = QbfdFilter(model)
    beliefs = []
    for ev in evidence_seq:
        filt.step(ev)
        beliefs.append(filt.belief.copy())
    return beliefs


@pytest.mark.parametrize("seed", range(12))
def test_filter_matches_brute_force_enumeration(seed):
    """The filtered belief equals the marginal of the unrolled network summed over every state sequence."""
    rng = random.Random(seed)
    raw = random_compiled(rng, n_states=rng.randint(2, 4), n_obs=rng.randint(1, 3), eq14=seed % 2 == 0)
    model = CompiledModel.from_dict(raw)
    steps = rng.randint(1, 5)
    evidence = random_evidence(rng, raw, steps)
    beliefs = _run(model, evidence)
    for t in range(1, steps + 1):
        expected = brute_force_posterior(raw, evidence[:t])
        np.testing.assert_allclose(beliefs[t - 1], expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_filter_matches_plain_forward_filter_on_long_traces(seed):
    """Over 300 steps the numpy filter and the pure-Python reference agree to 1e-9."""
    rng = random.Random(1000 + seed)
    raw = random_compiled(rng, n_states=rng.randint(2, 6), n_obs=rng.randint(1, 6), eq14=seed % 3 != 0)
    model = CompiledModel.from_dict(raw)
    evidence = random_evidence(rng, raw, 300, p_missing=0.4)
    beliefs = _run(model, evidence)
    expected = forward_filter(raw, evidence)
    np.testing.assert_allclose(np.array(beliefs), np.array(expected), rtol=0, atol=1e-9)
    assert np.allclose(np.array(beliefs).sum(axis=1), 1.0, atol=1e-12)


@pytest.fixture(scope="module")
def pgmpy_modules():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from pgmpy.factors.discrete import TabularCPD
        from pgmpy.inference import DBNInference
        from pgmpy.models import DynamicBayesianNetwork

    return DynamicBayesianNetwork, DBNInference, TabularCPD


def _pgmpy_dbn(raw: dict, modules):
    """The same DBN in pgmpy: FT -> every O within a slice, FT_t-1 -> FT_t across slices.

    Our first step predicts from the prior before using evidence, so pgmpy's
    slice 0 carries the already predicted belief Tᵀ·prior as its CPD.
    """
    DynamicBayesianNetwork, _, TabularCPD = modules
    n = len(raw["states"])
    trans = np.array(raw["transition"])
    first = np.array(raw["prior"]) @ trans
    dbn = DynamicBayesianNetwork()
    edges = [(("FT", 0), ("FT", 1))]
    for o in raw["observations"]:
        edges += [(("FT", 0), (o["name"], 0)), (("FT", 1), (o["name"], 1))]
    dbn.add_edges_from(edges)
    cpds = [
        TabularCPD(("FT", 0), n, first.reshape(n, 1)),
        TabularCPD(("FT", 1), n, trans.T, evidence=[("FT", 0)], evidence_card=[n]),
    ]
    for o in raw["observations"]:
        cpt = np.array(o["cpt"])
        k = cpt.shape[1]
        for t in (0, 1):
            cpds.append(TabularCPD((o["name"], t), k, cpt.T, evidence=[("FT", t)], evidence_card=[n]))
    dbn.add_cpds(*cpds)
    dbn.initialize_initial_state()
    return dbn


@pytest.mark.parametrize("seed", range(4))
def test_filter_matches_pgmpy_dbn_inference(seed, pgmpy_modules):
    """Each slice's belief equals pgmpy's forward inference, queried one time slice per call."""
    from tests.oracles import bin_of

    _, DBNInference, _ = pgmpy_modules
    rng = random.Random(500 + seed)
    raw = random_compiled(rng, n_states=rng.randint(2, 4), n_obs=rng.randint(1, 3), eq14=True)
    model = CompiledModel.from_dict(raw)
    steps = 4
    evidence = random_evidence(rng, raw, steps, p_missing=0.25)
    beliefs = _run(model, evidence)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        inference = DBNInference(_pgmpy_dbn(raw, pgmpy_modules))
        edges = {o["name"]: o["edges"] for o in raw["observations"]}
        pg_evidence = {}
        for t in range(steps):
            for name, value in evidence[t].items():
                pg_evidence[(name, t)] = bin_of(edges[name], value)
            # one slice per call: several slices in one call are wrong in pgmpy 1.1.2
            shown = {k: v for k, v in pg_evidence.items() if k[1] <= t}
            result = inference.forward_inference([("FT", t)], evidence=shown or None)
            expected = np.asarray(result[("FT", t)].values, dtype=float)
            np.testing.assert_allclose(beliefs[t], expected, rtol=0, atol=1e-9)


def test_missing_evidence_is_a_pure_predict_step():
    """An update with no present observation leaves the predicted belief untouched."""
    raw = random_compiled(random.Random(7), 4, 3)
    model = CompiledModel.from_dict(raw)
    filt = QbfdFilter(model)
    filt.step({})
    np.testing.assert_allclose(filt.belief, np.array(raw["prior"]) @ np.array(raw["transition"]), atol=1e-15)


def test_impossible_evidence_is_discarded_and_counted():
    """Evidence with zero likelihood under every state keeps the predicted belief instead of 0/0."""
    raw = random_compiled(random.Random(3), 3, 1)
    raw["observations"][0]["cpt"] = [[1.0] + [0.0] * (len(raw["observations"][0]["edges"]))] * 3
    model = CompiledModel.from_dict(raw)
    filt = QbfdFilter(model)
    filt.step({"o0": 1e9})  # top bin: probability zero everywhere
    assert filt.rejected_updates == 1
    np.testing.assert_allclose(filt.belief, np.array(raw["prior"]) @ np.array(raw["transition"]), atol=1e-15)
    assert np.isfinite(filt.belief).all()


def test_belief_stays_normalised_under_extreme_evidence():
    """A thousand steps of evidence strongly against the current state never underflow or drift."""
    raw = random_compiled(random.Random(11), 4, 5)
    for o in raw["observations"]:
        k = len(o["edges"]) + 1
        o["cpt"] = [[1e-6 if j != i % k else 1 - 1e-6 * (k - 1) for j in range(k)] for i in range(4)]
    model = CompiledModel.from_dict(raw)
    filt = QbfdFilter(model)
    rng = random.Random(0)
    for _ in range(1000):
        filt.step({o["name"]: rng.uniform(-10, 110) for o in raw["observations"]})
        assert abs(filt.belief.sum() - 1.0) < 1e-12
        assert (filt.belief >= 0).all()


def test_map_decisions_follow_eq10():
    """p_failure is the sum over failure states; detection and diagnosis are the MAP choices."""
    model = CompiledModel.from_dict(random_compiled(random.Random(1), 4, 1))
    d = decide(model, np.array([0.4, 0.35, 0.15, 0.10]))
    assert d.p_failure == pytest.approx(0.6)
    assert d.detection == "failure"  # failure states together outweigh ok...
    assert d.diagnosis == "ok"  # ...though ok is the single most probable root cause
    d = decide(model, np.array([0.7, 0.1, 0.1, 0.1]))
    assert (d.detection, d.diagnosis) == ("ok", "ok")
    d = decide(model, np.array([0.5, 0.5, 0.0, 0.0]))
    assert d.detection == "failure"  # a tie raises the alarm


@pytest.mark.parametrize("seed", range(5))
def test_batched_filter_agrees_with_single_filters(seed):
    """Stepping 200 components in one numpy batch gives each one's own filter's belief."""
    rng = random.Random(seed)
    raw = random_compiled(rng, n_states=4, n_obs=5)
    model = CompiledModel.from_dict(raw)
    n = 200
    batch = BatchedQbfdFilter(model, n)
    singles = [QbfdFilter(model) for _ in range(n)]
    names = model.observation_names
    nprng = np.random.default_rng(seed)
    for _ in range(30):
        rows = np.sort(nprng.choice(n, size=nprng.integers(1, n), replace=False))
        values = nprng.uniform(-10, 110, size=(len(rows), len(names)))
        values[nprng.random(values.shape) < 0.3] = np.nan
        batch.step(batch.bins(values), rows)
        for r, vals in zip(rows, values):
            singles[r].step({nm: v for nm, v in zip(names, vals) if not np.isnan(v)})
        untouched = np.setdiff1d(np.arange(n), rows)
        batch.predict(untouched)
        for r in untouched:
            singles[r].predict()
    np.testing.assert_allclose(batch.belief, np.array([s.belief for s in singles]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch.p_failure(), 1 - np.array([s.belief[0] for s in singles]), atol=1e-12)
