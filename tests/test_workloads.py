"""The workload suite, short form: real programs, real agents, real failures, the offline evaluation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from qbfd.common.errors import ConfigError
from qbfd.common.evidence import SPIN_CPU
from qbfd.sim.workloads import PROGRAMS
from qbfd.sim.workloads.base import FAILURES, HEALTHY_PHASES
from qbfd.sim.workloads.evaluate import METHODS
from qbfd.sim.workloads.record import PhaseSpec, record, schedule
from qbfd.sim.workloads.redis_server import RedisServer
from qbfd.sim.workloads.suite import parse_programs
from qbfd.sim.workloads.uvicorn_service import UvicornService
from tests.live import ROOT

SHORT = [
    PhaseSpec("warmup", 35.0),  # the diagnoser's default warm-up is 30 s
    PhaseSpec("steady", 10.0),
    PhaseSpec("crash", 20.0),
    PhaseSpec("idle", 10.0),
    PhaseSpec("endless_loop", 15.0),
    PhaseSpec("bursts", 8.0),
]


def test_schedule_has_the_healthy_time_every_phase_and_every_failure():
    """A full schedule: at least the healthy time asked for, every healthy phase, every failure; seeded."""
    phases = schedule(FAILURES, healthy_seconds=1800.0, seed=7)
    healthy = sum(p.seconds for p in phases[1:] if p.truth == "ok")
    assert phases[0].phase == "warmup"
    assert healthy >= 1800.0
    assert {p.phase for p in phases} >= set(HEALTHY_PHASES) | set(FAILURES)
    assert phases == schedule(FAILURES, healthy_seconds=1800.0, seed=7)
    assert phases != schedule(FAILURES, healthy_seconds=1800.0, seed=8)
    # a leak is given three failure lengths to show as steady growth
    assert {p.seconds for p in phases if p.truth == "resource_leak"} == {90.0}
    assert {p.seconds for p in phases if p.truth not in ("ok", "resource_leak")} == {30.0}


def test_bad_program_names_are_refused_naming_the_flag():
    """--programs with an unknown name says which and what exists."""
    assert parse_programs(None) == list(PROGRAMS)
    assert parse_programs("uvicorn,redis") == ["redis", "uvicorn"]
    with pytest.raises(ConfigError, match=r"--programs 'redis,nginx': unknown program nginx"):
        parse_programs("redis,nginx")


@pytest.mark.slow
def test_short_suite_records_real_failures_and_evaluates_every_method(tmp_path):
    """redis-server and a uvicorn service under load, watched by real agents; crash and loop found by qbfd, no false alarm."""
    programs = [RedisServer, UvicornService]
    summary = record(programs, tmp_path, {p.name: SHORT for p in programs}, seed=3)
    assert summary["errors"] == []
    for program in programs:
        info = summary["programs"][program.name]
        assert info["requests"] > 500  # the load generator really talked to the program
        lines = [json.loads(x) for x in (tmp_path / "traces" / f"{program.name}.jsonl").read_text().splitlines()]
        assert {d["phase"] for d in lines} == {p.phase for p in SHORT}
        assert all(d["component"] == program.name and d["truth"] in ("ok", "crash", "endless_loop") for d in lines)
        times = [d["t"] for d in lines]
        assert times == sorted(times) and all(d["interval"] > 0 for d in lines)
        assert 0 in [d["obs"]["alive"] for d in lines if d["phase"] == "crash"]
        after = next(d for d in lines if d["phase"] == "idle")
        assert after["obs"]["alive"] == 1  # restarted as a supervisor would before the next phase
        running = [d["obs"] for d in lines if d["obs"]["alive"] == 1]
        # levels are in every reading; a rate needs the start of its interval, which the first
        # reading of a process the agent found mid-interval (a restart) lacks
        assert all({"memory", "threads"} <= set(o) for o in running)
        assert sum({"cpu", "console_rate"} <= set(o) for o in running) >= 0.95 * len(running)
        loop_cpu = [d["obs"]["cpu"] for d in lines if d["phase"] == "endless_loop" and "cpu" in d["obs"]]
        # the runaway really ran: busier than what the model reads as spinning (it shares the
        # machine with the suite's other worker, so a whole core is not to be counted on)
        assert max(loop_cpu) > SPIN_CPU
    # the evaluation through the command, from the recorded traces
    out = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "-m", "qbfd", "eval", "--workloads", "--programs", "redis,uvicorn",
         "--traces-from", str(tmp_path / "traces"), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    results = json.loads((out / "results.json").read_text())["results"]
    assert set(results) == {"redis", "uvicorn"}
    for name, by_method in results.items():
        assert set(by_method) == set(METHODS)
        qbfd = by_method["qbfd"]
        # a process that is gone is a crash, a runaway script or regex an endless loop, each while it lasts
        assert all(f["within"] for f in qbfd["failures"]), (name, qbfd["failures"])
        # going idle after its restart and the bursts after the loop are no failure
        assert qbfd["false_error_episodes"] == 0, (name, qbfd["per_phase"])
        assert 0 <= by_method["qbfd"]["correctness"] <= 1
    assert "| redis | qbfd |" in (out / "results.md").read_text()


def test_interrupted_run_leaves_no_program_running(tmp_path):
    """Ctrl-C in the middle of a run: every program and agent it started is stopped and reaped."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "qbfd", "eval", "--workloads", "--programs", "redis", "--quick",
         "--out", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # bounded by the quick run's own length
            if "redis: warmup" in line:
                break
        pid = int((tmp_path / "run" / "redis.pid").read_text())
        os.killpg(proc.pid, signal.SIGINT)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode != 0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # reaped, not a zombie of ours: it was a grandchild, so gone means gone
