"""The MMAE reference method (a bank of Kalman filters) on hand-made traces whose right answer is obvious."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qbfd.common.compiled import CompiledModel, CompiledObservation
from qbfd.common.errors import ConfigError
from qbfd.common.model import compile_model, parse_model
from qbfd.diagnoser.plugins import create
from qbfd.diagnoser.plugins.mmae import MmaePlugin, bin_centres_widths, floor_probabilities

NORMAL = {"cpu": 20.0, "rate": 3.0, "alive": 1.0}
DEADLOCK = {"cpu": 0.1, "rate": 0.0, "alive": 1.0}
LOOP = {"cpu": 99.0, "rate": 0.0, "alive": 1.0}
CRASH = {"rate": 0.0, "alive": 0.0}  # a dead process sends no cpu


def small_model(mtbf: float = 3600.0, memory: bool = False) -> CompiledModel:
    """cpu {zero, normal, high}, rate {zero, normal}, alive {dead, alive}; deadlock, loop, crash."""
    observations = {
        "cpu": {"levels": ["zero", "normal", "high"], "edges": [1.0, 50.0]},
        "rate": {"levels": ["zero", "normal"], "edges": [0.5]},
        "alive": {"levels": ["dead", "alive"], "edges": [0.5], "noise": 0.01},
    }
    if memory:
        observations["memory"] = {"levels": ["low", "normal", "high"], "edges": [1e7, 1e9]}
    spec = parse_model(
        {
            "model": {"name": "small", "slice": 1.0, "prior_ok": 0.97},
            "observations": observations,
            "normal": {"alive": "alive"},
            "root_causes": {
                "deadlock": {"mtbf": mtbf, "mttr": 60.0, "effects": {"cpu": "zero", "rate": "zero"}},
                "loop": {"mtbf": mtbf, "mttr": 60.0, "effects": {"cpu": "high", "rate": "zero"}},
                "crash": {
                    "mtbf": mtbf,
                    "mttr": 60.0,
                    "effects": {"alive": "dead", "rate": "zero", "cpu": "any", "memory": "any"}
                    if memory
                    else {"alive": "dead", "rate": "zero", "cpu": "any"},
                },
            },
        }
    )
    return compile_model(spec).model


@pytest.fixture()
def model() -> CompiledModel:
    return small_model()


def run(plugin, trace, dt=1.0):
    return [plugin.step(ev, dt) for ev in trace]


def test_created_through_registry(model):
    """The registry builds the plug-in by name with its default settings."""
    plugin = create("mmae", model)
    assert isinstance(plugin, MmaePlugin)
    assert (plugin.phi, plugin.process_share, plugin.floor) == (0.9, 0.5, 1e-6)


def test_bin_centres_and_widths():
    """Outer bins take the inner neighbour's width, centred half of it beyond the edge; one edge uses width 1."""
    three = CompiledObservation("cpu", np.array([1.0, 50.0]), np.full((1, 3), 1 / 3))
    c, w = bin_centres_widths(three)
    np.testing.assert_allclose(c, [-23.5, 25.5, 74.5])
    np.testing.assert_allclose(w, [49.0, 49.0, 49.0])
    four = CompiledObservation("x", np.array([0.0, 1.0, 3.0]), np.full((1, 4), 0.25))
    c, w = bin_centres_widths(four)
    np.testing.assert_allclose(c, [-0.5, 0.5, 2.0, 4.0])
    np.testing.assert_allclose(w, [1.0, 1.0, 2.0, 2.0])
    one = CompiledObservation("alive", np.array([0.5]), np.full((1, 2), 0.5))
    c, w = bin_centres_widths(one)
    np.testing.assert_allclose(c, [0.0, 1.0])
    np.testing.assert_allclose(w, [1.0, 1.0])


def test_hypothesis_moments_follow_the_cpt(model):
    """mu and var of each hypothesis are the mean and variance of values spread uniformly in the CPT's bins."""
    plugin = create("mmae", model)
    j = model.observation_index("rate")
    for h in range(model.n_states):
        p0, p1 = model.observation("rate").cpt[h]
        mu = p0 * 0.0 + p1 * 1.0
        var = p0 * (mu**2 + 1 / 12) + p1 * ((1 - mu) ** 2 + 1 / 12)
        assert plugin.mu[h, j] == pytest.approx(mu)
        assert plugin.var[h, j] == pytest.approx(var)


def test_normal_readings_give_ok(model):
    """Failure-free readings keep the diagnosis ok with a small failure probability."""
    plugin = create("mmae", model)
    for est in run(plugin, [NORMAL] * 10):
        assert est.diagnosis == "ok" and est.detection == "ok"
    assert est.p_failure < 0.01


def test_deadlock_within_two_steps_and_recovery(model):
    """After normal operation, deadlock readings are diagnosed within two steps and normal ones recover within two."""
    plugin = create("mmae", model)
    run(plugin, [NORMAL] * 3)
    dl = [e.diagnosis for e in run(plugin, [DEADLOCK] * 6)]
    assert dl[1:] == ["deadlock"] * 5
    back = [e.diagnosis for e in run(plugin, [NORMAL] * 6)]
    assert back[1:] == ["ok"] * 5


def test_loop_readings_give_loop(model):
    """Endless-loop readings (cpu high, no messages, alive) are diagnosed loop within two steps."""
    plugin = create("mmae", model)
    diagnoses = [e.diagnosis for e in run(plugin, [LOOP] * 6)]
    assert diagnoses[1:] == ["loop"] * 5
    assert plugin.prob[model.states.index("loop")] > 0.9


def test_loop_after_long_normal_phase_is_found_late(model):
    """After 20 normal slices the loop is still found, within ten steps (the wrong filters first track the readings)."""
    plugin = create("mmae", model)
    run(plugin, [NORMAL] * 20)
    diagnoses = [e.diagnosis for e in run(plugin, [LOOP] * 12)]
    assert diagnoses[-3:] == ["loop"] * 3
    assert "loop" in diagnoses[:10]


def test_crash_readings_give_crash(model):
    """Crash readings (not alive, no messages, no cpu sent) are diagnosed crash within two steps."""
    plugin = create("mmae", model)
    run(plugin, [NORMAL] * 3)
    diagnoses = [e.diagnosis for e in run(plugin, [CRASH] * 5)]
    assert diagnoses[1:] == ["crash"] * 4


def test_incomplete_vectors_still_move_toward_the_right_hypothesis(model):
    """With alive never observed, cpu zero and rate zero still lead to deadlock, and alive's filters are only predicted."""
    plugin = create("mmae", model)
    a = model.observation_index("alive")
    # start the alive filters away from their stationary values, to see the prediction
    plugin.x[:, a] = plugin.mu[:, a] + 0.3
    plugin.P[:, a] = 3.0 * plugin._q_stat[:, a]
    x0, p0 = plugin.x[:, a].copy(), plugin.P[:, a].copy()
    mu, q = plugin.mu[:, a], plugin._q_stat[:, a]
    p_deadlock = []
    elapsed = 0.0
    for dt in (0.5, 1.0, 1.5, 0.25, 2.0):
        est = plugin.step({"cpu": 0.1, "rate": 0.0}, dt)
        elapsed += dt
        p_deadlock.append(est.posterior["deadlock"])
        decay = 0.9**elapsed
        np.testing.assert_allclose(plugin.x[:, a], mu + decay * (x0 - mu), rtol=1e-12)
        np.testing.assert_allclose(plugin.P[:, a], decay**2 * p0 + (1 - decay**2) * q, rtol=1e-12)
    assert p_deadlock[0] > model.prior[1]
    assert est.diagnosis == "deadlock"


def test_probabilities_sum_to_one_and_stay_above_floor():
    """On a seeded random trace with missing values, odd dt and absurd readings, probabilities sum to 1 and stay >= floor."""
    model = small_model(memory=True)
    plugin = create("mmae", model, {"floor": 1e-4})
    rng = np.random.default_rng(11)
    odd = [1e300, -1e300, float("inf"), float("nan"), 1e-300, 0.0]
    for t in range(300):
        ev = {}
        for name, scale in (("cpu", 100.0), ("rate", 5.0), ("alive", 1.0), ("memory", 1e9)):
            r = rng.random()
            if r < 0.3:
                continue
            ev[name] = float(rng.choice(odd)) if r > 0.95 else float(rng.uniform(0, scale))
        est = plugin.step(ev, float(rng.choice([0.0, 0.3, 1.0, 7.5, 1e9])))
        p = plugin.prob
        assert np.isfinite(p).all() and abs(p.sum() - 1.0) < 1e-12
        assert p.min() >= 1e-4 * (1 - 1e-12)
        assert math.isclose(sum(est.posterior.values()), 1.0, abs_tol=1e-12)
        assert np.isfinite(plugin.x).all() and (plugin.P > 0).all()


def test_bytes_and_percent_together_stay_finite():
    """A memory observation in bytes next to cpu in % gives finite, sensible estimates."""
    model = small_model(memory=True)
    plugin = create("mmae", model)
    normal = {**NORMAL, "memory": 2e8}
    assert [e.diagnosis for e in run(plugin, [normal] * 5)] == ["ok"] * 5
    diagnoses = [e.diagnosis for e in run(plugin, [{**DEADLOCK, "memory": 2e8}] * 4)]
    assert diagnoses[-1] == "deadlock"
    est = plugin.step({"memory": 1e308, "cpu": -1e308}, 1.0)
    assert all(math.isfinite(v) for v in est.posterior.values())


def test_hypothesis_at_floor_comes_back():
    """A deadlock hypothesis held at the floor by a long normal phase wins within five steps of deadlock evidence."""
    model = small_model(mtbf=1e12)  # occurrence ~1e-12: only the floor keeps it alive
    plugin = create("mmae", model)
    run(plugin, [NORMAL] * 50)
    assert plugin.prob[1] == pytest.approx(1e-6, rel=1e-9)
    diagnoses = [e.diagnosis for e in run(plugin, [DEADLOCK] * 8)]
    assert diagnoses[4:] == ["deadlock"] * 4


def test_floor_probabilities_is_exact():
    """Flooring keeps the floor exact, the sum at one and the order of the other entries."""
    p = floor_probabilities(np.array([1.0, 0.0, 1e-9, 0.3]), 1e-3)
    assert abs(p.sum() - 1.0) < 1e-15
    assert p[1] == p[2] == 1e-3
    assert p[0] > p[3] > 1e-3
    np.testing.assert_allclose(floor_probabilities(np.array([0.25] * 4), 1e-3), [0.25] * 4)


def test_no_evidence_and_zero_dt(model):
    """A step without evidence only predicts; dt = 0 with no evidence changes nothing."""
    plugin = create("mmae", model)
    run(plugin, [DEADLOCK] * 3)
    before = plugin.snapshot()
    plugin.step(None, 0.0)
    plugin.step({}, 0.0)
    plugin.step({"temperature": 80.0}, 0.0)
    assert plugin.snapshot() == before
    plugin.step(None, 30.0)  # 30 slices: the filters revert to their hypotheses' levels
    np.testing.assert_allclose(plugin.x, plugin.mu + 0.9**30 * (np.array(before["x"]) - plugin.mu))


def test_snapshot_restore_continues_identically(model):
    """A restored bank continues a seeded random trace exactly like the original."""
    rng = np.random.default_rng(3)
    pool = [NORMAL, DEADLOCK, LOOP, CRASH, {"rate": 0.0}, {"cpu": 30.0}, None]
    a = create("mmae", model)
    for _ in range(20):
        a.step(pool[rng.integers(len(pool))], float(rng.uniform(0, 3)))
    b = create("mmae", model)
    b.restore(a.snapshot())
    for _ in range(50):
        ev, dt = pool[rng.integers(len(pool))], float(rng.uniform(0, 3))
        assert a.step(ev, dt) == b.step(ev, dt)


def test_restore_rejects_bad_snapshots(model):
    """Snapshots of the wrong shape, with NaN or non-positive covariances are refused."""
    plugin = create("mmae", model)
    good = plugin.snapshot()
    for bad in (
        {**good, "prob": [1.0, 0.0]},
        {**good, "prob": [0.5, 0.5, 0.5, 0.5]},
        {**good, "x": [[0.0]]},
        {**good, "P": [[0.0] * 3] * 4},
        {**good, "x": [[float("nan")] * 3] * 4},
        {"prob": good["prob"]},
    ):
        with pytest.raises(ValueError):
            plugin.restore(bad)


@pytest.mark.parametrize(
    "settings, key",
    [
        ({"phi": 1.5}, "phi"),
        ({"phi": 0.0}, "phi"),
        ({"process_share": 1.0}, "process_share"),
        ({"floor": 0.0}, "floor"),
        ({"floor": 0.3}, "floor"),  # 4 states x 0.3 >= 1
        ({"kalman": True}, "kalman"),
    ],
)
def test_invalid_settings_raise_config_error(model, settings, key):
    """Out-of-range phi, process_share or floor and unknown keys stop construction with a ConfigError naming them."""
    with pytest.raises(ConfigError, match=key):
        create("mmae", model, settings)
