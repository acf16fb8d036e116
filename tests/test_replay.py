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


#: A model of one observation and one root cause: a pump whose rate drops to zero is stuck.
PUMP = """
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
    model.write_text(PUMP)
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


def test_components_named_per_line_get_a_filter_each(tmp_path):
    """Interleaved lines of two components replay exactly as each component's lines alone, named and with truth."""
    raw = random_compiled(random.Random(3), 3, 2)
    (tmp_path / "m.json").write_text(json.dumps(raw))
    rng = random.Random(4)
    rows = {
        c: [{"t": 100.0 + i, "robot": "r1", "component": c, "obs": ev, "truth": raw["states"][i % 3]}
            for i, ev in enumerate(random_evidence(rng, raw, 40))]
        for c in ("a", "b")
    }
    mixed = write_trace(tmp_path / "mixed.jsonl", [row for pair in zip(rows["a"], rows["b"]) for row in pair])
    proc = qbfd("replay", "--model", str(tmp_path / "m.json"), "--trace", str(mixed), "--slice", "1")
    assert proc.returncode == 0, proc.stderr
    out = [json.loads(line) for line in proc.stdout.splitlines()]
    for c in ("a", "b"):
        alone = write_trace(tmp_path / f"{c}.jsonl", [{k: v for k, v in r.items() if k not in ("robot", "component")}
                                                       for r in rows[c]])
        single = qbfd("replay", "--model", str(tmp_path / "m.json"), "--trace", str(alone), "--slice", "1")
        expected = [json.loads(line) for line in single.stdout.splitlines()]
        mine = [o for o in out if o["component"] == c]
        assert all(o["robot"] == "r1" for o in mine)
        assert [{k: v for k, v in o.items() if k not in ("robot", "component")} for o in mine] == expected
        assert [o["truth"] for o in mine] == [r["truth"] for r in rows[c]]


def test_summary_counts_lines_slices_shares_and_correctness(tmp_path):
    """The summary's numbers, per component and in all, are those of the results printed (counted here again)."""
    model = tmp_path / "m.toml"
    model.write_text(PUMP)
    rows = []
    for i in range(30):  # pump a: 20 s working, 10 s stuck; pump b works throughout; two lines a second
        for half in (0.0, 0.5):
            stuck = i >= 20
            rows.append({"t": i + half, "component": "a", "obs": {"rate": 0.0 if stuck else 2.0},
                         "truth": "stuck" if stuck else "ok"})
            rows.append({"t": i + half, "component": "b", "obs": {"rate": 2.0}, "truth": "ok"})
    trace = write_trace(tmp_path / "t.jsonl", rows)
    proc = qbfd("replay", "--model", str(model), "--trace", str(trace), "--slice", "1", "--summary")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == f"replay: summary of {trace}, model {model}, plug-in qbfd"
    summary = dict(line.strip().split(": ", 1) for line in lines[1:])
    assert summary["b"] == "60 lines, 30 slices (0 warm-up, 30 diagnosed); diagnosis ok 100.0%; correct 100.0% of 30 slices with truth (ok 100.0% of 30)"
    # pump a: the per-slice results, counted independently of the summary's code
    results = [json.loads(x) for x in qbfd("replay", "--model", str(model), "--trace", str(trace), "--slice", "1").stdout.splitlines()]
    a = [r for r in results if r["component"] == "a"]
    assert len(a) == 30
    stuck = sum(r["diagnosis"] == "stuck" for r in a)
    correct = sum(r["diagnosis"] == r["truth"] for r in a)
    hits = {s: sum(r["diagnosis"] == s for r in a if r["truth"] == s) for s in ("ok", "stuck")}
    assert 8 <= stuck <= 10 and hits["ok"] == 20  # the stuck stretch is found within two slices
    assert summary["a"] == (
        f"60 lines, 30 slices (0 warm-up, 30 diagnosed); diagnosis ok {(30 - stuck) / 30:.1%}, stuck {stuck / 30:.1%}; "
        f"correct {correct / 30:.1%} of 30 slices with truth (ok {hits['ok'] / 20:.1%} of 20, stuck {hits['stuck'] / 10:.1%} of 10)"
    )
    assert summary["all"].startswith("2 components, 120 lines, 60 slices (0 warm-up, 60 diagnosed)")
    assert f"correct {(correct + 30) / 60:.1%} of 60 slices with truth" in summary["all"]


def test_summary_goes_to_stderr_after_the_results(tmp_path):
    """Without --summary, stdout holds only the per-slice JSON lines and the summary is on stderr."""
    raw = random_compiled(random.Random(8), 2, 1)
    (tmp_path / "m.json").write_text(json.dumps(raw))
    trace = write_trace(tmp_path / "t.jsonl", [{"t": float(i), "obs": {"o0": 1.0}} for i in range(5)])
    proc = qbfd("replay", "--model", str(tmp_path / "m.json"), "--trace", str(trace))
    assert proc.returncode == 0, proc.stderr
    assert len([json.loads(line) for line in proc.stdout.splitlines()]) == 5
    assert "replay: summary of" in proc.stderr and "  trace: 5 lines, 5 slices (0 warm-up, 5 diagnosed)" in proc.stderr


@pytest.mark.parametrize("content", ["", "\n\n  \n"])
def test_empty_trace_is_no_data(tmp_path, content):
    """A trace without a line says so and exits 1 (no data), without a traceback."""
    trace = tmp_path / "empty.jsonl"
    trace.write_text(content)
    proc = qbfd("replay", "--model", "generic", "--trace", str(trace))
    assert proc.returncode == 1
    assert f"replay: {trace}: no trace lines, nothing replayed" in proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr


def test_agent_metrics_outside_the_model_are_read_for_derived_observations(tmp_path):
    """A line with every metric the agent sends replays with the generic model; a name nobody sends is still refused."""
    from qbfd.common.evidence import AGENT_METRICS

    rows = [{"t": float(i), "obs": {name: 1.0 for name in sorted(AGENT_METRICS)}} for i in range(40)]
    trace = write_trace(tmp_path / "agent.jsonl", rows)
    proc = qbfd("replay", "--model", "generic", "--trace", str(trace), "--warmup", "10")
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.splitlines()) == 40
    # the derived 'blocked' is learned from the agent's thread states, which the model does not read itself
    assert "blocked=" in next(line for line in proc.stderr.splitlines() if "baseline learned" in line)
    bad = write_trace(tmp_path / "bad.jsonl", [{"t": 0.0, "obs": {"cpu": 1.0, "nosuch": 1.0}}])
    proc = qbfd("replay", "--model", "generic", "--trace", str(bad))
    assert proc.returncode == 2 and "unknown observation 'nosuch'" in proc.stderr
