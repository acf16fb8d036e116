"""The evaluation protocol: synthetic traces, the disturbance model, scoring and `qbfd eval`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qbfd.common.compiled import CompiledModel
from qbfd.sim.disturbance import MEAN_FACTORS, VARIANCE_FACTORS, bin_widths, disturb
from qbfd.sim.evaluation import Run, evaluate_run, score
from qbfd.sim.traces import OK, Level, Trace, TraceSettings, generate_run

ROOT = Path(__file__).resolve().parents[1]

LEVELS = {
    "ok": {
        "cpu": Level(12.0, 2.0),
        "memory": Level(3e7, 1e5),
        "threads": Level(4.0, 0.0),
        "msg_rate": Level(10.0, 0.5),
        "console_rate": Level(10.0, 0.5),
        "alive": Level(1.0, 0.0),
    },
    "deadlock": {
        "cpu": Level(0.05, 0.05),
        "memory": Level(3e7, 1e5),
        "threads": Level(4.0, 0.0),
        "msg_rate": Level(0.0, 0.0),
        "console_rate": Level(0.0, 0.0),
        "alive": Level(1.0, 0.0),
    },
    "endless_loop": {
        "cpu": Level(99.0, 1.0),
        "memory": Level(3e7, 1e5),
        "threads": Level(4.0, 0.0),
        "msg_rate": Level(0.0, 0.0),
        "console_rate": Level(0.0, 0.0),
        "alive": Level(1.0, 0.0),
    },
    "crash": {"msg_rate": Level(0.0, 0.0), "console_rate": Level(0.0, 0.0), "alive": Level(0.0, 0.0)},
}

SMALL = {
    "format": "qbfd-compiled/1",
    "states": ["ok", "f"],
    "prior": [0.9, 0.1],
    "transition": [[0.99, 0.01], [0.1, 0.9]],
    "observations": [
        {"name": "a", "edges": [0.0, 10.0, 30.0], "cpt": [[0.25] * 4, [0.25] * 4]},
        {"name": "b", "edges": [1.0], "cpt": [[0.5, 0.5], [0.5, 0.5]]},
    ],
}


def test_grid_is_the_papers():
    """The mean factors run -1..1 and the variance factors 0..2, both in steps of 0.125 (17 values each)."""
    assert len(MEAN_FACTORS) == len(VARIANCE_FACTORS) == 17
    assert MEAN_FACTORS[0] == -1.0 and MEAN_FACTORS[8] == 0.0 and MEAN_FACTORS[-1] == 1.0
    assert VARIANCE_FACTORS[0] == 0.0 and VARIANCE_FACTORS[-1] == 2.0
    assert np.allclose(np.diff(MEAN_FACTORS), 0.125) and np.allclose(np.diff(VARIANCE_FACTORS), 0.125)


def test_mean_disturbance_moves_by_half_the_interval_width():
    """With v = 0, x' = x + mu·w/2 where w is the width of x's own interval (outer ones take the inner neighbour's)."""
    model = CompiledModel.from_dict(SMALL)
    # a: bins (-inf,0) [0,10) [10,30) [30,inf) -> widths 10, 10, 20, 20; b: one edge -> width 1
    assert [w.tolist() for w in bin_widths(model, ("a", "b"))] == [[10.0, 10.0, 20.0, 20.0], [1.0, 1.0]]
    values = np.array([[-5.0, 0.0], [5.0, np.nan], [15.0, 2.0], [100.0, 1.0]])
    out = disturb(values, model, ("a", "b"), 1.0, 0.0, np.random.default_rng(0))
    expected = np.array([[0.0, 0.5], [10.0, np.nan], [25.0, 2.5], [110.0, 1.5]])
    np.testing.assert_array_equal(np.isnan(out), np.isnan(expected))
    np.testing.assert_allclose(out[~np.isnan(out)], expected[~np.isnan(expected)])
    back = disturb(values, model, ("a", "b"), -0.5, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(back[2], [10.0, 1.75])


def test_variance_disturbance_has_the_stated_spread():
    """With mu = 0, eps has variance v·(w/2)²: checked on 200,000 seeded samples."""
    model = CompiledModel.from_dict(SMALL)
    values = np.column_stack([np.full(200_000, 20.0), np.full(200_000, 5.0)])  # a in [10,30): w = 20
    out = disturb(values, model, ("a", "b"), 0.0, 1.5, np.random.default_rng(1))
    assert abs(out[:, 0].mean() - 20.0) < 0.05
    assert out[:, 0].var() == pytest.approx(1.5 * 10.0**2, rel=0.02)
    assert out[:, 1].var() == pytest.approx(1.5 * 0.5**2, rel=0.02)


def test_score_counts_matching_slices():
    """Diagnosis counts exact root causes, detection only ok versus failure."""
    truth = ["ok", "ok", "deadlock", "deadlock", "crash"]
    diagnosis = ["ok", "crash", "deadlock", "ok", "deadlock"]
    detection = ["ok", "failure", "failure", "ok", "failure"]
    s = score(truth, diagnosis, detection)
    assert s.diagnosis == pytest.approx(2 / 5)  # slices 0 and 2
    assert s.detection == pytest.approx(3 / 5)  # slices 0, 2 and 4
    assert s.slices == 5
    with pytest.raises(ValueError):
        score([], [], [])


def test_evaluate_run_scores_a_hand_made_trace():
    """On a trace whose answer is obvious, the scored slices and the correctness come out as counted by hand."""
    model = CompiledModel.from_dict(
        {
            "format": "qbfd-compiled/1",
            "states": ["ok", "stuck"],
            "prior": [0.99, 0.01],
            "transition": [[0.99, 0.01], [0.1, 0.9]],
            "observations": [{"name": "rate", "edges": [1.0], "cpt": [[0.01, 0.99], [0.99, 0.01]]}],
        }
    )
    truth = np.array(["ok"] * 2 + ["ok"] * 5 + ["stuck"] * 5)
    rate = [10.0] * 7 + [0.0] * 5
    trace = Trace(("rate",), truth, np.array(rate)[:, None], warmup=2)
    scores = evaluate_run(["qbfd", "fault_signature"], Run(trace, model), trace.values)
    for s in scores.values():
        assert s.slices == 10  # the warm-up is not scored
        assert s.diagnosis == 1.0 and s.detection == 1.0
    # a trace that lies (rate stays high while stuck) is wrong exactly on the 5 stuck slices
    lying = np.array([10.0] * 12)[:, None]
    s = evaluate_run(["qbfd"], Run(trace, model), lying)["qbfd"]
    assert s.diagnosis == pytest.approx(0.5) and s.detection == pytest.approx(0.5)


def test_run_alternates_ok_and_every_failure_once_deterministically():
    """A run is warm-up, then ok and each failure type in turn, each for the state duration; same seed, same run."""
    settings = TraceSettings(state_seconds=60, warmup_seconds=20)
    a = generate_run(LEVELS, settings, seed=3)
    b = generate_run(LEVELS, settings, seed=3)
    c = generate_run(LEVELS, settings, seed=4)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.array_equal(np.nan_to_num(a.values), np.nan_to_num(c.values))
    assert sorted(a.schedule) == ["crash", "deadlock", "endless_loop"]
    assert len(a.truth) == 20 + 6 * 60 and a.warmup == 20
    blocks = [a.truth[20 + 60 * k] for k in range(6)]
    assert blocks[0::2] == [OK] * 3 and tuple(blocks[1::2]) == a.schedule
    for k in range(6):
        assert len(set(a.truth[20 + 60 * k : 20 + 60 * (k + 1)])) == 1


def test_adaptive_sampling_gives_incomplete_vectors_between_min_and_max_interval():
    """Each observation is sampled every 1 to 5 s, so most slices lack some observations."""
    trace = generate_run(LEVELS, TraceSettings(), seed=1)
    present = ~np.isnan(trace.values)
    for j, name in enumerate(trace.names):
        rows = np.flatnonzero(present[:, j])
        if name in ("cpu", "memory", "threads"):
            continue  # gaps while crashed are longer: nothing to read
        gaps = np.diff(rows)
        assert gaps.min() >= 1 and gaps.max() <= 5, name
    complete = present.all(axis=1).mean()
    assert complete < 0.5  # most vectors are incomplete, as in the paper
    assert present.any(axis=1).mean() > 0.3


def test_rates_lag_at_a_transition_and_crash_hides_process_metrics():
    """A rate sampled over a window straddling a deadlock onset lies between the two levels; crashed slices have no cpu."""
    settings = TraceSettings(state_seconds=120, warmup_seconds=0, change_threshold=10.0)  # long steady windows
    trace = generate_run(LEVELS, settings, seed=2)
    j = trace.names.index("msg_rate")
    lagged = [
        v
        for i, v in enumerate(trace.values[:, j])
        if not np.isnan(v) and trace.truth[i] != OK and i > 0 and 0.5 < v < 9.0
    ]
    assert lagged, "no window-averaged rate between the ok and failure levels"
    crashed = trace.truth == "crash"
    cpu = trace.values[crashed, trace.names.index("cpu")]
    alive = trace.values[crashed, trace.names.index("alive")]
    assert np.isnan(cpu).all()
    assert set(alive[~np.isnan(alive)]) == {0.0}


def test_quick_eval_writes_results_and_figures(tmp_path):
    """`qbfd eval --quick` writes results.json with every method's grid and the PNG figures."""
    out = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "-m", "qbfd", "eval", "--quick", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "eval:" in proc.stderr  # progress
    results = json.loads((out / "results.json").read_text())
    methods = results["config"]["methods"]
    assert set(methods) == {"qbfd", "qbfd_soft", "fault_signature", "mmae"}
    n_mu, n_v = len(results["config"]["mean_factors"]), len(results["config"]["variance_factors"])
    for m in methods:
        grid = np.array(results["grid"][m]["diagnosis"])
        assert grid.shape == (n_mu, n_v)
        assert ((grid >= 0) & (grid <= 1)).all()
        assert (out / f"fig3_{m}.png").stat().st_size > 10_000
    assert (out / "fig5_border_lines.png").exists() and (out / "fig6_state_duration.png").exists()
    summary = results["summary"]
    # the paper's figures as floors (issue "reproduce the paper's evaluation"): disturbance-free
    # QBFD diagnosis at least 96 %, at 15 minute states at least 99 %
    assert summary["qbfd"]["disturbance_free_diagnosis"] >= 0.96
    assert results["durations"]["900"]["qbfd"]["diagnosis"] >= 0.99
    for m in methods:
        assert summary[m]["disturbance_free_diagnosis"] > 0.9
    # the improved variant keeps 90 % on at least 1.25 times as many cells, and more than both references
    share = {m: summary[m]["share_cells_diagnosis_ge_90"] for m in methods}
    assert share["qbfd_soft"] >= 1.25 * share["qbfd"]
    assert share["qbfd_soft"] > max(share["fault_signature"], share["mmae"])
    qbfd = np.array(results["grid"]["qbfd"]["diagnosis"])
    assert qbfd[:, 0].mean() >= qbfd[:, -1].mean()  # more variance never helps on average
