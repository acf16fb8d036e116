"""``qbfd record`` of a live simulated robot, replayed through ``qbfd replay``: real processes, a real router."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import pytest

from qbfd.sim.robot import DEFAULT_COMPONENTS
from tests.live import ROOT, qbfd_process, router, stop_group, wait_for
from tests.test_e2e import agent_args, inject

ROBOT = "rec1"
COMPONENTS = [c.name for c in DEFAULT_COMPONENTS]
FAILED = "planner"
#: seconds of each component's lines the replay learns its baseline from
WARMUP = 10


def read_trace(path: Path) -> list[dict]:
    """The complete lines written so far (the recorder may be in the middle of one)."""
    text = path.read_text() if path.exists() else ""
    return [json.loads(line) for line in text.splitlines(keepends=True) if line.endswith("\n")]


def seconds_of(lines: list[dict], component: str, truth: str) -> float:
    """Seconds spanned by the lines of ``component`` labelled ``truth``."""
    ts = [d["t"] for d in lines if d["component"] == component and d.get("truth") == truth]
    return max(ts) - min(ts) if ts else 0.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A trace of robot rec1: ok, a real deadlock of the planner, recovery, recorded until SIGTERM."""
    run_dir = tmp_path_factory.mktemp("record")
    trace = run_dir / "trace.jsonl"
    with router() as endpoint, \
            qbfd_process("sim", "robot", "--robot", ROBOT, "--connect", endpoint, "--run-dir", str(run_dir)), \
            qbfd_process(*agent_args(ROBOT, endpoint, run_dir)):
        record = subprocess.Popen(
            [sys.executable, "-m", "qbfd", "record", f"qbfd/{ROBOT}/**", "--out", str(trace), "--connect", endpoint],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        try:
            wait_for(lambda: all(seconds_of(read_trace(trace), c, "ok") >= WARMUP + 8 for c in COMPONENTS), 60,
                     "every component ok for the warm-up and some more", interval=0.5)
            inject(endpoint, ROBOT, FAILED, "deadlock")
            wait_for(lambda: seconds_of(read_trace(trace), FAILED, "deadlock") >= 10, 30,
                     "10 s of the planner deadlocked", interval=0.5)
            inject(endpoint, ROBOT, FAILED, "recover")
            recovered = len(read_trace(trace))
            wait_for(lambda: seconds_of(read_trace(trace)[recovered:], FAILED, "ok") >= 8, 30,
                     "8 s of the planner recovered", interval=0.5)
            os.killpg(record.pid, signal.SIGTERM)
            code = record.wait(15)
            stderr = record.stderr.read()
        finally:
            stop_group(record)
            record.stderr.close()
    return trace, code, stderr


def test_record_writes_every_observation_with_its_truth_and_exits_0_on_sigterm(recorded):
    """SIGTERM flushes and exits 0; every line names robot and component, keeps seq order and carries the sim's truth."""
    trace, code, stderr = recorded
    assert code == 0, stderr
    lines = read_trace(trace)
    assert trace.read_text().endswith("\n")  # flushed whole
    match = re.search(r"record: (\d+) observations of 4 components \((.+)\) to (.+), (\d+) with ground truth", stderr)
    assert match, stderr
    assert int(match[1]) == len(lines) and match[3] == str(trace)
    assert match[2] == ", ".join(sorted(f"{ROBOT}/{c}" for c in COMPONENTS))
    per_component = defaultdict(list)
    for d in lines:
        assert {"t", "robot", "component", "seq", "interval", "obs"} <= d.keys()
        assert d["robot"] == ROBOT and d["obs"]["alive"] in (0, 1)
        per_component[d["component"]].append(d)
    assert sorted(per_component) == sorted(COMPONENTS)
    for component, rows in per_component.items():
        seqs = [d["seq"] for d in rows]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), component
        truths = {d.get("truth") for d in rows} - {None}
        assert truths == ({"ok", "deadlock"} if component == FAILED else {"ok"}), (component, truths)
    # only lines sampled before the robot's first truth arrived are unlabelled
    assert int(match[4]) == sum("truth" in d for d in lines) >= len(lines) - 4 * len(COMPONENTS)
    # the truth follows the observation's own time: every deadlock line lies within the deadlock
    deadlock = [d["t"] for d in per_component[FAILED] if d.get("truth") == "deadlock"]
    ok_after = [d["t"] for d in per_component[FAILED] if d.get("truth") == "ok" and d["t"] > deadlock[0]]
    assert ok_after and max(deadlock) < min(ok_after)


def test_replay_of_the_recording_prints_its_summary_and_diagnoses_the_deadlock(recorded):
    """`qbfd replay` reads the recorded file as it is; its summary counts lines, slices, shares and correctness
    exactly as the per-slice results it printed, and the planner's deadlock is diagnosed."""
    trace, _, _ = recorded
    lines = read_trace(trace)
    proc = subprocess.run(
        [sys.executable, "-m", "qbfd", "replay", "--model", "generic", "--trace", str(trace), "--slice", "1",
         "--warmup", str(WARMUP)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    summary = dict(re.findall(r"^  (\S+): (.*)$", proc.stderr, re.M))
    assert sorted(summary) == sorted([f"{ROBOT}/{c}" for c in COMPONENTS] + ["all"]), proc.stderr
    for component in COMPONENTS:
        mine = [r for r in results if r["component"] == component]
        diagnosed = [r for r in mine if not r.get("warmup")]
        n_lines = sum(d["component"] == component for d in lines)
        # one slice per second from the component's first line to its last
        span = [d["t"] for d in lines if d["component"] == component]
        assert len(mine) == int((span[-1] - span[0]) // 1) + 1
        text = summary[f"{ROBOT}/{component}"]
        assert text.startswith(
            f"{n_lines} lines, {len(mine)} slices ({len(mine) - len(diagnosed)} warm-up, {len(diagnosed)} diagnosed)"
        ), text
        shares = Counter(r["diagnosis"] for r in diagnosed)
        for diagnosis, n in shares.items():
            assert f"{diagnosis} {n / len(diagnosed):.1%}" in text.split(";")[1], (diagnosis, text)
        scored = [r for r in diagnosed if "truth" in r]
        correct = sum(r["diagnosis"] == r["truth"] for r in scored)
        assert f"correct {correct / len(scored):.1%} of {len(scored)} slices with truth" in text, text
    failed = [r for r in results if r["component"] == FAILED and r.get("truth") == "deadlock" and not r.get("warmup")]
    assert len(failed) >= 9
    # diagnosed within a few slices of the onset, then held for the rest of it
    assert sum(r["diagnosis"] == "deadlock" for r in failed) >= len(failed) - 5, [r["diagnosis"] for r in failed]
    total = re.search(r"correct (\d+\.\d)% of (\d+)", summary["all"])
    assert total and float(total[1]) >= 85.0, summary["all"]


def test_record_without_observations_is_no_data(tmp_path):
    """Nothing published for --duration: exit 1 and a message that says what was listened to, and where."""
    out = tmp_path / "none.jsonl"
    with router() as endpoint:
        proc = subprocess.run(
            [sys.executable, "-m", "qbfd", "record", "qbfd/nobody/**", "--out", str(out), "--duration", "1",
             "--connect", endpoint],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )
    assert proc.returncode == 1
    assert f"record: no observations on 'qbfd/nobody/**': is an agent publishing, through a router at {endpoint}?" in proc.stderr
    assert out.read_text() == ""


@pytest.mark.parametrize("key_expr, message", [
    ("qbfd//x", "'qbfd//x' is not a key expression: "),
    ("qbfd/r1/state", "'qbfd/r1/state' matches no observation key (qbfd/<robot>/<component>/obs)"),
])
def test_record_refuses_a_key_expression_without_observations(key_expr, message):
    """A malformed key expression, or one no observation key can match, is a usage error naming it."""
    proc = subprocess.run([sys.executable, "-m", "qbfd", "record", key_expr], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    assert f"argument KEYEXPR: {message}" in proc.stderr
    assert "Traceback" not in proc.stderr and ".rs:" not in proc.stderr
