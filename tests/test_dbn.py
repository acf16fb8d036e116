"""The QBFD forward filter against independent references: brute force, pgmpy, a plain filter."""

from __future__ import annotations

import random
import warnings

import numpy as np
import pytest

from qbfd.bench.filter import batched_posterior, draw_bins, failure_trace, generic_model, pgmpy_dbn, pgmpy_posterior
from qbfd.common.compiled import CompiledModel
from qbfd.diagnoser.dbn import BatchedQbfdFilter, QbfdFilter, TransitionPower, decide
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
        inference = DBNInference(pgmpy_dbn(model))  # FT -> every O within a slice, FT_t-1 -> FT_t across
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


def _evidence(model: CompiledModel, bins) -> dict[str, float]:
    """Readings that fall into ``bins`` (-1: left out): an edge belongs to the bin above it."""
    out = {}
    for o, b in zip(model.observations, bins):
        if b >= 0:
            out[o.name] = float(o.edges[b - 1]) if b > 0 else float(o.edges[0]) - 1.0
    return out


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("table_bytes", [1, 2000, 32 << 20])
def test_batched_filter_with_rows_and_elapsed_times_matches_single_filters(seed, table_bytes):
    """Random rows, per-row elapsed times and missing observations: each row equals its own QbfdFilter.

    ``table_bytes`` makes one lookup table per observation, a few, or one for all.
    """
    rng = random.Random(seed)
    if seed == 0:
        model = generic_model()
    else:
        model = CompiledModel.from_dict(random_compiled(rng, n_states=rng.randint(2, 6), n_obs=rng.randint(1, 6)))
    assert TransitionPower(model.transition).fractional  # else the batch rounds where a single filter carries
    n = 60
    batch = BatchedQbfdFilter(model, n, max_table_bytes=table_bytes)
    singles = [QbfdFilter(model) for _ in range(n)]
    nprng = np.random.default_rng(seed)
    for step in range(25):
        rows = None if step % 5 == 0 else np.sort(nprng.choice(n, size=nprng.integers(1, n), replace=False))
        picked = np.arange(n) if rows is None else rows
        slices = None if step % 3 == 0 else nprng.uniform(0.0, 6.0, len(picked))
        bins = draw_bins(model, nprng.integers(0, model.n_states, len(picked)), nprng, p_missing=0.3)
        batch.step(bins, rows, slices)
        for j, r in enumerate(picked):
            singles[r].step(_evidence(model, bins[j]), 1.0 if slices is None else float(slices[j]))
    np.testing.assert_allclose(batch.belief, np.array([f.belief for f in singles]), rtol=0, atol=1e-12)
    assert np.allclose(batch.belief.sum(axis=1), 1.0, atol=1e-12)


def test_batched_impossible_evidence_is_counted_per_row():
    """Impossible evidence in some rows of a batch keeps their predicted belief and counts them; the others update."""
    raw = random_compiled(random.Random(3), 3, 2)
    raw["observations"][0]["cpt"] = [[1.0] + [0.0] * len(raw["observations"][0]["edges"])] * 3
    model = CompiledModel.from_dict(raw)
    batch = BatchedQbfdFilter(model, 4)
    singles = [QbfdFilter(model) for _ in range(4)]
    rows, slices = np.array([0, 2, 3]), np.array([0.5, 1.0, 2.5])
    top = len(raw["observations"][0]["edges"])  # zero likelihood under every state
    bins = np.array([[top, 0], [0, 1], [top, -1]])
    batch.step(bins, rows, slices)
    for r, x, b in zip(rows, slices, bins):
        singles[r].step(_evidence(model, b), x)
    assert batch.rejected_updates.tolist() == [1, 0, 0, 1] == [f.rejected_updates for f in singles]
    np.testing.assert_allclose(batch.belief, np.array([f.belief for f in singles]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_batched_filter_on_the_generic_model_matches_pgmpy(seed, pgmpy_modules):
    """On the compiled generic model, a trace that turns from ok to a failure: pgmpy's posterior, to 1e-9."""
    _, DBNInference, _ = pgmpy_modules
    model = generic_model()
    rng = np.random.default_rng(seed)
    trace = failure_trace(model, 6, 1 + seed, rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        inference = DBNInference(pgmpy_dbn(model))
    expected = pgmpy_posterior(inference, model, trace)
    for elapsed in (False, True):
        np.testing.assert_allclose(batched_posterior(model, trace, elapsed), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_rows_advanced_by_fractional_slices_are_rows_of_the_clipped_power(seed):
    """A certain state advanced by x slices is that row of T^x, negative entries clipped: a distribution."""
    rng = random.Random(seed)
    model = generic_model() if seed == 0 else CompiledModel.from_dict(random_compiled(rng, rng.randint(2, 6), 1))
    power = TransitionPower(model.transition)
    s = model.n_states
    for x in (0.3, 0.5, 2.7, 40.0):
        rows = power.apply(np.eye(s), np.full(s, x))
        assert (rows >= 0).all()
        np.testing.assert_allclose(rows.sum(axis=1), 1.0, atol=1e-14)
        np.testing.assert_allclose(rows, power.matrix(x), rtol=0, atol=1e-12)


def _shared_transition_models(rng: random.Random, n_states: int, count: int) -> list[CompiledModel]:
    """``count`` models of one transition and their own observations, bins and CPTs (learned baselines)."""
    first = random_compiled(rng, n_states=n_states, n_obs=rng.randint(1, 5))
    models = []
    for _ in range(count):
        raw = random_compiled(rng, n_states=n_states, n_obs=rng.randint(1, 5))
        raw["transition"] = first["transition"]
        models.append(CompiledModel.from_dict(raw))
    return models


def _reading(rng: random.Random, model: CompiledModel, p_missing: float = 0.3) -> dict[str, float] | None:
    if rng.random() < 0.1:
        return None  # predict only
    out = {o.name: float(rng.uniform(-10.0, 110.0)) for o in model.observations if rng.random() >= p_missing}
    if rng.random() < 0.2:
        out["not_in_the_model"] = 5.0  # carries nothing, as in QbfdFilter.update
    return out


@pytest.mark.parametrize("seed", range(8))
def test_filters_stepped_together_equal_each_stepped_on_its_own(seed):
    """step_filters over a burst (three transitions, one without fractional powers, own bins and CPTs per row,
    per-row elapsed time, missing and unknown observations, predict-only rows) equals QbfdFilter.step per row."""
    from qbfd.diagnoser.dbn import step_filters

    rng = random.Random(seed)
    models = _shared_transition_models(rng, 4, 12) + _shared_transition_models(rng, 3, 6)
    stiff = random_compiled(rng, n_states=3, n_obs=2, eq14=False)
    # a rotation-like chain: complex eigenvalues, so only whole slices can be applied (carried fractions)
    stiff["transition"] = [[0.1, 0.9, 0.0], [0.0, 0.1, 0.9], [0.9, 0.0, 0.1]]
    models += [CompiledModel.from_dict(stiff)] * 3
    assert not TransitionPower(models[-1].transition).fractional
    together = [QbfdFilter(m) for m in models]
    alone = [QbfdFilter(m) for m in models]
    for _ in range(40):
        burst = rng.sample(range(len(models)), rng.randint(1, len(models)))
        evidence = [_reading(rng, models[i]) for i in burst]
        slices = [rng.choice([1.0, 0.0, rng.uniform(0.0, 7.0)]) for _ in burst]
        decisions = step_filters([together[i] for i in burst], evidence, slices)
        for i, ev, x, d in zip(burst, evidence, slices, decisions):
            expected = alone[i].step(ev, x)
            np.testing.assert_allclose(together[i].belief, alone[i].belief, rtol=0, atol=1e-12)
            assert d.diagnosis == expected.diagnosis and d.detection == expected.detection
            assert d.p_failure == pytest.approx(expected.p_failure, abs=1e-12)
            assert list(d.posterior) == list(expected.posterior)
            np.testing.assert_allclose(list(d.posterior.values()), list(expected.posterior.values()), atol=1e-12)
    assert [f.steps for f in together] == [f.steps for f in alone]
    assert all(np.isclose(f.belief.sum(), 1.0, atol=1e-12) for f in together)


def test_filters_stepped_together_follow_the_plain_forward_filter_in_whole_slices():
    """A burst of one slice each, every step: each row follows the pure-Python forward filter of its own model."""
    from qbfd.diagnoser.dbn import step_filters

    rng = random.Random(11)
    raws = []
    for _ in range(5):
        raw = random_compiled(rng, n_states=4, n_obs=3)
        raw["transition"] = raws[0]["transition"] if raws else raw["transition"]
        raws.append(raw)
    models = [CompiledModel.from_dict(r) for r in raws]
    filters = [QbfdFilter(m) for m in models]
    traces = [random_evidence(rng, r, 60, p_missing=0.4) for r in raws]
    beliefs = [[] for _ in raws]
    for t in range(60):
        step_filters(filters, [tr[t] for tr in traces], [1.0] * len(filters))
        for b, f in zip(beliefs, filters):
            b.append(f.belief.copy())
    for raw, trace, got in zip(raws, traces, beliefs):
        np.testing.assert_allclose(np.array(got), np.array(forward_filter(raw, trace)), rtol=0, atol=1e-9)


def test_impossible_evidence_in_a_burst_is_discarded_for_its_row_only():
    """A row whose evidence is impossible keeps its predicted belief and counts it; the rows beside it update."""
    from qbfd.diagnoser.dbn import step_filters

    raw = random_compiled(random.Random(3), 3, 1)
    raw["observations"][0]["cpt"] = [[1.0] + [0.0] * len(raw["observations"][0]["edges"])] * 3
    model = CompiledModel.from_dict(raw)
    together, alone = [QbfdFilter(model) for _ in range(3)], [QbfdFilter(model) for _ in range(3)]
    evidence = [{"o0": 1e9}, {"o0": -5.0}, {"o0": 1e9}]  # the top bin: probability zero under every state
    step_filters(together, evidence, [0.5, 1.0, 2.5])
    for f, ev, x in zip(alone, evidence, [0.5, 1.0, 2.5]):
        f.step(ev, x)
    assert [f.rejected_updates for f in together] == [1, 0, 1] == [f.rejected_updates for f in alone]
    np.testing.assert_allclose([f.belief for f in together], [f.belief for f in alone], rtol=0, atol=1e-12)


def test_a_burst_that_raises_steps_none_of_its_filters():
    """A value that cannot be binned in one row raises, and every filter of the burst is left as it was."""
    from qbfd.diagnoser.dbn import step_filters

    rng = random.Random(5)
    models = _shared_transition_models(rng, 3, 4)
    filters = [QbfdFilter(m) for m in models]
    step_filters(filters, [_reading(rng, m, p_missing=0.0) for m in models], [1.0] * 4)
    before = [(f.belief.copy(), f.steps, f.rejected_updates) for f in filters]
    evidence = [{o.name: 1.0 for o in m.observations} for m in models]
    evidence[2] = {models[2].observations[0].name: "not a number"}  # type: ignore[dict-item]
    with pytest.raises(TypeError):
        step_filters(filters, evidence, [0.5, 1.0, 2.0, 3.0])
    for f, (belief, steps, rejected) in zip(filters, before):
        np.testing.assert_array_equal(f.belief, belief)
        assert (f.steps, f.rejected_updates) == (steps, rejected)
