"""The plug-in interface: the QBFD plug-ins on hand-made traces, elapsed-time transitions, and third-party discovery."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import ConfigError
from qbfd.diagnoser.dbn import TransitionPower
from qbfd.diagnoser.plugins import BUILTIN, PluginEstimate, available, check_plugin_estimate, create, plugin_class

MODEL = CompiledModel.from_dict(
    {
        "format": "qbfd-compiled/1",
        "states": ["ok", "stuck", "runaway"],
        "prior": [0.98, 0.01, 0.01],
        "transition": [[0.98, 0.01, 0.01], [0.1, 0.9, 0.0], [0.1, 0.0, 0.9]],
        "observations": [
            # rate: zero (<0.5), low [0.5, 2), normal [2, 20), high (>=20), as the generic model's rates
            {
                "name": "rate",
                "edges": [0.5, 2.0, 20.0],
                "cpt": [[0.02, 0.02, 0.94, 0.02], [0.94, 0.02, 0.02, 0.02], [0.02, 0.02, 0.02, 0.94]],
            },
        ],
    }
)


@pytest.mark.parametrize("name", ["qbfd", "qbfd_soft"])
def test_qbfd_plugins_follow_an_obvious_trace(name):
    """Normal rates read ok, zero rates 'stuck', high rates 'runaway', and back to ok."""
    plugin = create(name, MODEL)
    trace = [10.0] * 5 + [0.0] * 5 + [10.0] * 8 + [50.0] * 5 + [10.0] * 8
    expected = ["ok"] * 5 + ["stuck"] * 5 + ["ok"] * 8 + ["runaway"] * 5 + ["ok"] * 8
    got = [plugin.step({"rate": v}, 1.0).diagnosis for v in trace]
    # one slice of lag at each change is allowed: the prior belief must be overcome first
    wrong = [i for i, (g, e) in enumerate(zip(got, expected)) if g != e]
    changes = {5, 10, 18, 23}
    assert all(i in changes for i in wrong), (wrong, got)


def test_soft_evidence_shares_a_reading_on_an_edge_between_two_levels():
    """On the zero/low edge the hard bin says 'low' (no information); soft evidence half-counts 'zero'."""
    hard, soft = create("qbfd", MODEL), create("qbfd_soft", MODEL, {"noise_scale": 0.5})
    h = hard.step({"rate": 0.5}, 1.0)  # on the edge: the hard bin is the upper one, 'low'
    s = soft.step({"rate": 0.5}, 1.0)
    # hard: every state gives 'low' 0.02, so the belief is just the prediction
    np.testing.assert_allclose(h.posterior["stuck"], (MODEL.prior @ MODEL.transition)[1], atol=1e-12)
    # soft: P(0.5 | zero) = P(0.5 | low) = 0.5/1.5 (σ = 0.375) and P(0.5 | normal) ≈ 0.37/18 (σ = 4.5),
    # so the likelihood ratio stuck:ok is about (0.96 · 0.333) / (0.04 · 0.333 + 0.94 · 0.0205) ≈ 10
    assert s.posterior["stuck"] > 5 * h.posterior["stuck"]
    # deep inside a bin the two agree closely
    hard2, soft2 = create("qbfd", MODEL), create("qbfd_soft", MODEL)
    for _ in range(3):
        a, b = hard2.step({"rate": 0.0}, 1.0), soft2.step({"rate": 0.0}, 1.0)
    assert a.diagnosis == b.diagnosis == "stuck"


def test_elapsed_time_uses_the_transition_power():
    """T^0.5 is stochastic and squares to T up to the clipped zero pattern; whole slices are exact powers."""
    power = TransitionPower(MODEL.transition)
    half = power.matrix(0.5)
    assert np.allclose(half.sum(axis=1), 1.0) and (half >= 0).all()
    # the exact square root has small negative entries where eq. (14) has zeros
    # (failure -> other failure); clipping them costs about 3e-4 here
    np.testing.assert_allclose(half @ half, MODEL.transition, atol=5e-4)
    np.testing.assert_allclose(power.matrix(3.0), np.linalg.matrix_power(MODEL.transition, 3), atol=1e-15)
    a, b = create("qbfd", MODEL), create("qbfd", MODEL)
    a.step(None, 0.5)
    a.step(None, 0.5)
    b.step(None, 1.0)
    np.testing.assert_allclose(a.filter.belief, b.filter.belief, atol=5e-4)
    rows = power.apply(np.tile(MODEL.prior, (3, 1)), np.array([0.5, 1.0, 2.0]))
    np.testing.assert_allclose(rows[2], MODEL.prior @ np.linalg.matrix_power(MODEL.transition, 2), atol=1e-12)


def test_snapshot_and_restore_continue_exactly():
    """A restored plug-in continues with the same beliefs as the original."""
    a = create("qbfd", MODEL)
    for v in (10.0, 0.0, 0.0):
        a.step({"rate": v}, 1.0)
    b = create("qbfd", MODEL)
    b.restore(a.snapshot())
    assert a.step({"rate": 50.0}, 1.0) == b.step({"rate": 50.0}, 1.0)
    with pytest.raises(ValueError):
        b.restore({"belief": [0.5, 0.5]})


def test_unknown_plugin_and_bad_settings_are_config_errors():
    """An unknown name lists what exists; an unknown setting is refused at construction."""
    with pytest.raises(ConfigError, match="available: qbfd"):
        plugin_class("nosuch")
    with pytest.raises(ConfigError, match="noise_scale"):
        create("qbfd_soft", MODEL, {"noise_scale": -1})
    with pytest.raises(ConfigError, match="extra"):
        create("qbfd", MODEL, {"extra": 1})


def test_third_party_plugin_is_found_through_the_entry_point_group(tmp_path, monkeypatch):
    """A package declaring [qbfd.plugins] in its metadata is listed and created like a built-in."""
    (tmp_path / "qbfd_thirdparty.py").write_text(
        textwrap.dedent(
            '''
            from qbfd.diagnoser.plugins.base import DiagnosisPlugin, estimate_from_posterior

            class AlwaysStuck(DiagnosisPlugin):
                name = "always_stuck"

                def step(self, evidence, dt):
                    return estimate_from_posterior(self.states, {"stuck": 1.0})
            '''
        )
    )
    dist = tmp_path / "qbfd_thirdparty-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: qbfd-thirdparty\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[qbfd.plugins]\nalways_stuck = qbfd_thirdparty:AlwaysStuck\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "always_stuck" in available()
    est = create("always_stuck", MODEL).step({"rate": 10.0}, 1.0)
    assert est.diagnosis == "stuck" and est.detection == "failure"
    sys.modules.pop("qbfd_thirdparty", None)


def test_short_steps_add_up_without_fractional_powers():
    """A transition with a negative eigenvalue cannot take T^0.5: four half-slice steps then equal two whole ones."""
    swap = CompiledModel.from_dict(
        {
            "format": "qbfd-compiled/1",
            "states": ["ok", "f"],
            "prior": [1.0, 0.0],
            "transition": [[0.2, 0.8], [0.7, 0.3]],  # eigenvalues 1 and -0.5
            "observations": [{"name": "x", "edges": [0.0], "cpt": [[0.5, 0.5], [0.5, 0.5]]}],
        }
    )
    assert not TransitionPower(swap.transition).fractional
    a, b = create("qbfd", swap), create("qbfd", swap)
    for _ in range(4):
        a.step(None, 0.5)
    b.step(None, 2.0)
    np.testing.assert_allclose(a.filter.belief, b.filter.belief, atol=1e-12)
    np.testing.assert_allclose(b.filter.belief, [1.0, 0.0] @ np.linalg.matrix_power(swap.transition, 2), atol=1e-12)


def test_batched_filter_with_elapsed_times_matches_single_filters():
    """Rows stepped by different elapsed times in one batch equal single filters stepped by the same times."""
    from qbfd.diagnoser.dbn import BatchedQbfdFilter, QbfdFilter

    batch = BatchedQbfdFilter(MODEL, 3)
    singles = [QbfdFilter(MODEL) for _ in range(3)]
    slices = np.array([0.3, 1.0, 2.5])
    values = np.array([[10.0], [0.0], [np.nan]])
    batch.step(batch.bins(values), None, slices)
    for f, x, v in zip(singles, slices, values[:, 0]):
        f.step(None if np.isnan(v) else {"rate": v}, x)
    np.testing.assert_allclose(batch.belief, np.array([f.belief for f in singles]), atol=1e-12)


# ------------------------------------------------------------------ what a plug-in may return
GOOD = PluginEstimate({"ok": 0.75, "stuck": 0.25}, 0.25, "ok", "ok")


@pytest.mark.parametrize(
    "bad, named",
    [
        (PluginEstimate({"ok": float("nan"), "stuck": 0.25}, 0.25, "ok", "ok"), "posterior['ok']"),
        (PluginEstimate({"ok": 1.5, "stuck": -0.5}, 0.25, "ok", "ok"), "posterior['ok']"),
        (PluginEstimate({"ok": 0.5, "stuck": 0.2}, 0.5, "failure", "stuck"), "sum to 0.7"),
        (PluginEstimate({"ok": "high", "stuck": 0.25}, 0.25, "ok", "ok"), "is not a number"),
        (PluginEstimate({"": 1.0}, 0.0, "ok", "ok"), "state '' is not a name"),
        (PluginEstimate({"ok": 0.75, "stuck": 0.25}, float("nan"), "ok", "ok"), "p_failure: nan"),
        (PluginEstimate({"ok": 0.75, "stuck": 0.25}, 2.0, "ok", "ok"), "p_failure: 2.0"),
        (PluginEstimate({"ok": 0.75, "stuck": 0.25}, None, "ok", "ok"), "p_failure: None"),
        (PluginEstimate({"ok": 0.75, "stuck": 0.25}, 0.25, "maybe", "ok"), "detection: 'maybe'"),
        (PluginEstimate({"ok": 0.75, "stuck": 0.25}, 0.25, "ok", ""), "diagnosis: ''"),
        (PluginEstimate({"ok": True, "stuck": 0.0}, 0.0, "ok", "ok"), "posterior['ok']: True is not a number"),
        (PluginEstimate({"ok": "1", "stuck": 0.0}, 0.0, "ok", "ok"), "posterior['ok']: '1' is not a number"),
        (PluginEstimate({"ok": 1.0, "stuck": 0.0}, 10**400, "ok", "ok"), "p_failure: 1000"),
        (PluginEstimate({"ok": 0.75, "stuck": 0.25}, 1.0 + 1e-3, "failure", "stuck"), "p_failure: 1.001"),
        (PluginEstimate({"ok": 0.75, 3: 0.25}, 0.25, "ok", "ok"), "state 3 is not a name"),
    ],
)
def test_what_a_plugin_returns_is_refused_naming_the_field_a_published_estimate_could_not_carry(bad, named):
    with pytest.raises(ValueError) as refused:
        check_plugin_estimate(bad)
    assert named in str(refused.value)


def test_a_plugin_estimate_that_may_be_published_passes_copied_and_numpy_values_become_floats_and_strs():
    checked = check_plugin_estimate(GOOD)
    assert checked == GOOD and checked.posterior is not GOOD.posterior  # a plug-in may reuse its dict
    assert check_plugin_estimate(PluginEstimate({}, 0.0, "ok", "ok")).posterior == {}  # no belief yet
    within = PluginEstimate({"ok": 0.75 + 5e-7, "stuck": 0.25}, 0.25, "ok", "ok")  # the wire's tolerance
    assert check_plugin_estimate(within) == within
    # a sum of failure probabilities one ulp above 1 is clamped, as the estimate always did
    over = PluginEstimate({"ok": 0.0, "stuck": 1.0}, 1.0 + 2e-16, "failure", "stuck")
    assert check_plugin_estimate(over).p_failure == 1.0
    numpy = check_plugin_estimate(
        PluginEstimate({np.str_("ok"): np.float32(0.75), "stuck": np.float64(0.25)}, np.float64(0.25),
                       np.str_("ok"), np.str_("ok"))
    )
    assert numpy == GOOD
    assert all(type(p) is float for p in (*numpy.posterior.values(), numpy.p_failure))
    assert all(type(n) is str for n in (*numpy.posterior, numpy.detection, numpy.diagnosis))


def test_every_builtin_plugins_estimates_pass_the_check():
    """The check refuses nothing the built-in plug-ins return, on a trace through each state's evidence."""
    for name in BUILTIN:
        plugin = create(name, MODEL)
        for rate in (10.0, 0.0, 0.0, 50.0, 50.0, 10.0, None):
            est = plugin.step(None if rate is None else {"rate": rate}, 1.0)
            assert check_plugin_estimate(est) == est
