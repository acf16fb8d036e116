"""``qbfd replay`` end to end, as a user runs it: a real subprocess on files."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.oracles import forward_filter, random_compiled, random_evidence

ROOT = Path(__file__).resolve().parents[1]


def qbfd(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "qbfd", *args],
        cwd=ROOT,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=60,
    )


def write_trace(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.mark.parametrize("seed", range(6))
def test_replay_of_compiled_model_agrees_with_independent_filter(tmp_path, seed):
    """Every printed posterior equals a pure-Python forward filter's to 1e-9 on random models and traces."""
    rng = random.Random(seed)
    raw = random_compiled(rng, n_states=rng.randint(2, 5), n_obs=rng.randint(1, 5), eq14=seed % 2 == 0)
    model_path = tmp_path / "model.json"
    model_path.write_text(json.dumps(raw))
    evidence = random_evidence(rng, raw, 200, p_missing=0.3)
    rows = [{"t": 1000.0 + i * 0.7, "obs": ev, "truth": "ok"} for i, ev in enumerate(evidence)]
    trace = write_trace(tmp_path / "trace.jsonl", rows)
    proc = qbfd("replay", "--model", str(model_path), "--trace", str(trace))
    assert proc.returncode == 0, proc.stderr
    out = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(out) == len(rows)
    expected = forward_filter(raw, evidence)
    for got, want, row in zip(out, expected, rows):
        assert got["t"] == row["t"]
        np.testing.assert_allclose([got["posterior"][s] for s in raw["states"]], want, rtol=0, atol=1e-9)
        assert got["p_failure"] == pytest.approx(1 - want[0], abs=1e-9)
        assert got["diagnosis"] == raw["states"][int(np.argmax(want))]
        assert got["detection"] == ("failure" if 1 - want[0] >= 0.5 else "ok")


def test_slice_mode_uses_latest_value_and_predicts_over_empty_slices(tmp_path):
    """With --slice, the last value of each observation in a slice counts and gaps are predict-only steps."""
    raw = random_compiled(random.Random(42), 3, 2)
    (tmp_path / "m.json").write_text(json.dumps(raw))
    rows = [
        {"t": 10.0, "obs": {"o0": 5.0}},
        {"t": 10.4, "obs": {"o0": 95.0, "o1": 50.0}},  # same slice: o0 = 95 wins
        {"t": 10.9, "obs": {"o1": 1.0}},  # same slice: o1 = 1 wins
        # slices [11, 12) and [12, 13) are empty
        {"t": 13.2, "obs": {"o1": 70.0}},
    ]
    trace = write_trace(tmp_path / "t.jsonl", rows)
    proc = qbfd("replay", "--model", str(tmp_path / "m.json"), "--trace", str(trace), "--slice", "1")
    assert proc.returncode == 0, proc.stderr
    out = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [o["t"] for o in out] == [10.0, 11.0, 12.0, 13.0]
    expected = forward_filter(raw, [{"o0": 95.0, "o1": 1.0}, {}, {}, {"o1": 70.0}])
    for got, want in zip(out, expected):
        np.testing.assert_allclose([got["posterior"][s] for s in raw["states"]], want, atol=1e-9)


@pytest.mark.parametrize(
    "bad_line, message",
    [
        ("{not json", "not JSON"),
        ('{"t": 3, "obs": {"nosuch": 1}}', "unknown observation 'nosuch'"),
        ('{"t": 3, "obs": {"o0": NaN}}', "non-finite"),
        ('{"t": 3, "obs": {"o0": Infinity}}', "non-finite"),
        ('{"t": 3, "obs": {"o0": "high"}}', "expected a number"),
        ('{"obs": {"o0": 1}}', "'t' must be"),
        ('{"t": 0.5, "obs": {"o0": 1}}', "goes backwards"),
        ("[1, 2]", "expected an object"),
    ],
)
def test_bad_trace_line_stops_with_its_line_number(tmp_path, bad_line, message):
    """A malformed line, an unknown name or a non-finite value stops replay with an error naming line 3."""
    raw = random_compiled(random.Random(1), 2, 1)
    (tmp_path / "m.json").write_text(json.dumps(raw))
    trace = tmp_path / "t.jsonl"
    trace.write_text('{"t": 1, "obs": {"o0": 1}}\n{"t": 2, "obs": {}}\n' + bad_line + "\n")
    proc = qbfd("replay", "--model", str(tmp_path / "m.json"), "--trace", str(trace))
    assert proc.returncode == 2
    assert f"{trace}:3:" in proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stdout.splitlines()) == 2  # the valid lines before it were printed


def test_model_file_and_its_compiled_json_replay_identically(tmp_path):
    """A TOML model and the JSON `qbfd model compile` prints from it give the same replay."""
    model = tmp_path / "m.toml"
    model.write_text(
        """
[model]
name = "pump"
[observations.rate]
levels = ["zero", "normal"]
edges = [1.0]
[root_causes.stuck]
occurrence = 0.01
mttr = 20.0
effects = { rate = "zero" }
"""
    )
    compiled = qbfd("model", "compile", str(model))
    assert compiled.returncode == 0, compiled.stderr
    (tmp_path / "m.json").write_text(compiled.stdout)
    rng = random.Random(5)
    trace = write_trace(tmp_path / "t.jsonl", [{"t": float(i), "obs": {"rate": rng.uniform(0, 3)}} for i in range(50)])
    a = qbfd("replay", "--model", str(model), "--trace", str(trace))
    b = qbfd("replay", "--model", str(tmp_path / "m.json"), "--trace", str(trace))
    assert a.returncode == b.returncode == 0
    assert a.stdout == b.stdout
    # a long stretch of zero rate is diagnosed as the root cause 'stuck'
    stuck = write_trace(tmp_path / "s.jsonl", [{"t": float(i), "obs": {"rate": 0.0}} for i in range(10)])
    last = json.loads(qbfd("replay", "--model", str(model), "--trace", str(stuck)).stdout.splitlines()[-1])
    assert last["diagnosis"] == "stuck" and last["detection"] == "failure"


def test_generic_model_learns_baseline_from_warmup_and_diagnoses(tmp_path):
    """The built-in model says on stderr it learns a baseline, then tells deadlock, loop and crash apart."""
    rng = random.Random(9)

    def normal():
        return {
            "cpu": max(0.0, rng.gauss(12, 2)),
            "memory": rng.gauss(40e6, 1e5),
            "threads": 4,
            "msg_rate": max(0.0, rng.gauss(10, 0.5)),
            "console_rate": max(0.0, rng.gauss(2, 0.3)),
            "alive": True,
        }

    phases = [
        ("ok", 40, normal),
        ("deadlock", 15, lambda: {**normal(), "cpu": 0.0, "msg_rate": 0.0, "console_rate": 0.0}),
        ("ok", 15, normal),
        ("endless_loop", 15, lambda: {**normal(), "cpu": rng.gauss(99, 0.5), "msg_rate": 0.0, "console_rate": 0.0}),
        ("ok", 15, normal),
        ("crash", 15, lambda: {"alive": False, "msg_rate": 0.0, "console_rate": 0.0}),
    ]
    rows, t = [], 0.0
    for truth, seconds, make in phases:
        for _ in range(seconds):
            rows.append({"t": t, "obs": make(), "truth": truth})
            t += 1.0
    trace = write_trace(tmp_path / "g.jsonl", rows)
    proc = qbfd("replay", "--model", "generic", "--trace", str(trace), "--warmup", "30")
    assert proc.returncode == 0, proc.stderr
    assert "learning it from the first 30 s" in proc.stderr
    assert "baseline learned at t=30" in proc.stderr
    out = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(out) == len(rows)
    assert all(o.get("warmup") for o in out[:30]) and not any(o.get("warmup") for o in out[30:])
    # after two slices into each phase, the MAP diagnosis is the truth
    start = 0
    for truth, seconds, _ in phases:
        end = start + seconds
        if start >= 30 or end > 30:
            window = out[max(start, 30) + 2 : end]
            wrong = [o["diagnosis"] for o in window if o["diagnosis"] != truth]
            assert not wrong, (truth, wrong)
        start = end
