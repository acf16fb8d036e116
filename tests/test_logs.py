"""One logging set-up for every command: flags, formats, journald, and the agent's relayed child output."""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from qbfd.cli import COMMANDS, _leaves, build_parser
from qbfd.common.logs import TextFormatter
from tests.live import ROOT, router, wait_for

#: ``TIME LEVEL LOGGER: MESSAGE``, the time ISO 8601 with milliseconds and offset
TEXT_LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}[+-]\d\d:\d\d (DEBUG|INFO|WARNING|ERROR) (qbfd[\w.]*): (.*)$")


def every_command_line() -> list[list[str]]:
    """Each command and action as typed, up to its options (``model check``, ``sim robot``, ``agent``)."""
    out = []
    for name, _, _ in COMMANDS:
        top = build_parser(name)
        parser = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
        for leaf in _leaves(parser):
            out.append(leaf.prog.split()[1:])
    return out


@pytest.mark.parametrize("words", every_command_line(), ids=" ".join)
def test_every_command_takes_log_level_and_log_format(words):
    """Every command and action has --log-level (any case) and --log-format text|json."""
    parser = build_parser(words[0])
    leaf = next(p for p in _leaves(parser) if p.prog.split()[1:] == words)
    options = {s for a in leaf._actions for s in a.option_strings}
    assert {"--log-level", "--log-format"} <= options
    action = next(a for a in leaf._actions if "--log-level" in a.option_strings)
    assert action.type("debug") == "DEBUG" and action.default == "INFO"
    assert next(a for a in leaf._actions if "--log-format" in a.option_strings).choices == ("text", "json")


@pytest.mark.parametrize("words", [["diagnoser"], ["agent"], ["model", "check", "generic"], ["sim", "robot", "--robot", "r"]])
def test_a_bad_log_level_is_a_usage_error_naming_the_value_and_the_choices(words):
    """`--log-level LOUD` exits 2 with argparse's message, no traceback."""
    proc = subprocess.run([sys.executable, "-m", "qbfd", *words, "--log-level", "LOUD"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "argument --log-level: invalid level 'LOUD': choose from DEBUG, INFO, WARNING, ERROR" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_agent_v_and_q_are_short_for_log_levels():
    """-v and -q stay as the agent's short forms of --log-level DEBUG and WARNING."""
    parser = build_parser("agent")
    assert parser.parse_args(["agent", "-v"]).log_level == "DEBUG"
    assert parser.parse_args(["agent", "-q"]).log_level == "WARNING"
    assert parser.parse_args(["agent"]).log_level == "INFO"


CHILD = (
    'import sys, time; print("hello from the child", flush=True); '
    'print("<3>not a priority", file=sys.stderr, flush=True); time.sleep(120)'
)


def run_agent(endpoint: str, tmp_path: Path, *flags: str, journal: bool = False) -> tuple[list[str], list[str]]:
    """A real agent supervising one child until its output is through; SIGTERM; (stdout lines, stderr lines).

    stderr goes to a file; with ``journal`` JOURNAL_STREAM names that file, as systemd names the journal's socket.
    """
    stdout_path, stderr_path = tmp_path / "stdout", tmp_path / "stderr"
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    with open(stdout_path, "w") as out, open(stderr_path, "w") as err:
        if journal:
            info = os.fstat(err.fileno())
            env["JOURNAL_STREAM"] = f"{info.st_dev}:{info.st_ino}"
        else:
            env["JOURNAL_STREAM"] = "1:1"  # set, but for some other stream: ignored
        proc = subprocess.Popen(
            [sys.executable, "-m", "qbfd", "agent", "--robot", "logs", "--connect", endpoint,
             "--exec", f"cam={sys.executable} -c '{CHILD}'", *flags],
            cwd=ROOT, stdout=out, stderr=err, env=env, start_new_session=True,
        )
        try:
            wait_for(lambda: "not a priority" in stderr_path.read_text() and "hello" in stdout_path.read_text()
                     and "watching pid" in stderr_path.read_text(), 30, "the child's output and the agent's log")
            os.killpg(proc.pid, signal.SIGTERM)
            assert proc.wait(15) == 0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    return stdout_path.read_text().splitlines(), stderr_path.read_text().splitlines()


def test_agent_logs_time_level_logger_and_names_its_childs_lines(tmp_path):
    """Text format: every log line is TIME LEVEL LOGGER: MESSAGE; the child's lines come through as `[cam] ...`."""
    with router() as endpoint:
        stdout, stderr = run_agent(endpoint, tmp_path)
    assert stdout == ["[cam] hello from the child"]
    child = [line for line in stderr if line.startswith("[cam] ")]
    assert child == ["[cam] <3>not a priority"]
    records = [TEXT_LINE.match(line) for line in stderr if line not in child]
    assert records and all(records), stderr
    messages = [m[3] for m in records]
    assert any(re.fullmatch(r"component cam: started pid \d+: .*", m) for m in messages), messages
    assert "stopped" in messages
    assert {m[2] for m in records} == {"qbfd.agent"}


def test_under_journald_no_time_stamp_and_the_priority_first(tmp_path):
    """With JOURNAL_STREAM naming stderr, a line is `<6>INFO qbfd.agent: ...`: the journal stamps the time."""
    with router() as endpoint:
        stdout, stderr = run_agent(endpoint, tmp_path, journal=True)
    assert stdout == ["[cam] hello from the child"]
    records = [line for line in stderr if not line.startswith("[cam] ")]
    assert records and all(re.fullmatch(r"<6>INFO qbfd\.agent: .+", line) for line in records), stderr
    assert not any(re.search(r"\d\d:\d\d:\d\d", line) for line in records)


def test_json_format_is_one_object_per_line(tmp_path):
    """--log-format json: each log line is an object with time, level, logger and message."""
    with router() as endpoint:
        _, stderr = run_agent(endpoint, tmp_path, "--log-format", "json", "--log-level", "debug")
    records = [json.loads(line) for line in stderr if not line.startswith("[cam] ")]
    assert records and all(set(r) == {"time", "level", "logger", "message"} for r in records), records
    assert all(re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}[+-]\d\d:\d\d", r["time"]) for r in records)
    assert {r["level"] for r in records} <= {"DEBUG", "INFO", "WARNING", "ERROR"}
    assert any(r["message"].startswith("component cam: started pid") for r in records)


def test_under_journald_every_line_of_a_traceback_has_the_priority():
    """A record of several lines (a traceback) is several journal entries: each starts with its priority."""
    try:
        raise ValueError("boom")
    except ValueError:
        record = logging.LogRecord("qbfd.x", logging.ERROR, __file__, 1, "failed", None, sys.exc_info())
    lines = TextFormatter(journal=True).format(record).split("\n")
    assert lines[0] == "<3>ERROR qbfd.x: failed" and len(lines) > 2
    assert all(line.startswith("<3>") for line in lines) and lines[-1] == "<3>ValueError: boom"
