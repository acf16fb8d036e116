"""The rough edges a new user found, each as that user meets it: the real command, its exit status and its words.

Every bad flag, key expression or endpoint is refused with a message that
names the value and says what would work, never a traceback; what used to be
accepted silently is refused or warned about; no data is exit status 1 for
``qbfd get`` and ``qbfd watch --once`` alike. The frame of ``qbfd watch`` is
tested on its pure core (:class:`WatchView`, :func:`render`) at given
widths, and once live with a diagnoser that stops.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from qbfd.common import keys
from qbfd.common.client import RESET, WatchView, _clock, _plain, query, render
from qbfd.common.schema import Estimate, FleetState, RobotState
from qbfd.common.transport import free_tcp_port
from tests.live import ROOT, client, qbfd_process, router, stop_group, wait_for
from tests.test_diagnoser_live import FakeAgent, pump


def qbfd(*args: str, timeout: float = 60.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m qbfd ARGS`` to its end, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "qbfd", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def refused(proc: subprocess.CompletedProcess, status: int, *words: str) -> str:
    """Assert the exit status, no traceback and every word in stderr; stderr."""
    assert proc.returncode == status, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    for word in words:
        assert word in proc.stderr, (word, proc.stderr)
    return proc.stderr


def no_rust(text: str) -> None:
    """Zenoh's Rust source paths and debug dumps stay out of what a user reads."""
    assert ".rs:" not in text and ".cargo" not in text and "Json5Err" not in text, text


class Output:
    """The lines a running process writes, collected by a thread so a test can poll them with a deadline."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.lines.append(line)

    def text(self, since: int = 0) -> str:
        return "".join(self.lines[since:])


def est(robot: str, component: str, level: str, p: float, t: float = 1000.0, message: str = "") -> Estimate:
    return Estimate(
        robot=robot, component=component, t=t, plugin="qbfd", posterior={"ok": 1 - p, "deadlock": p},
        p_failure=p, detection="failure" if p >= 0.5 else "ok", diagnosis="deadlock" if p >= 0.5 else "ok",
        level=level, stale=level == "STALE", obs_seq=1, message=message, evidence_t=t,
    )


def robot_state(robot: str, level: str = "OK", p: float = 0.0) -> RobotState:
    return RobotState(robot=robot, t=1000.0, p_failure=p, level=level, detection="ok", components={"a": level},
                      failed=[], stale=[])


def fleet_of(*robots: str) -> FleetState:
    return FleetState(t=1000.0, p_failure=0.0, expected_failed=0.0, level="OK", robots={r: "OK" for r in robots})


# ------------------------------------------------------- bad flags and key expressions
@pytest.mark.parametrize("selector, named", [("qbfd//x", "'qbfd//x'"), ("", "empty key expression")])
def test_get_refuses_a_bad_key_expression_naming_it_and_an_example(selector, named):
    """`qbfd get 'qbfd//x'` and `qbfd get ''` are usage errors (2) naming the value and a key that would work."""
    err = refused(qbfd("get", selector), 2, named, "e.g. 'qbfd/r1/*/estimate'")
    no_rust(err)


@pytest.mark.parametrize("command, flag, value", [
    ("get", "--timeout", "-1"), ("get", "--timeout", "nan"), ("watch", "--period", "-1"), ("watch", "--period", "0"),
])
def test_get_and_watch_refuse_durations_that_are_not_positive(command, flag, value):
    """`--timeout -1` and `--period -1` are usage errors naming the flag, the value and what is accepted."""
    args = [command, flag, value] + (["qbfd/fleet"] if command == "get" else [])
    refused(qbfd(*args), 2, f"argument {flag}", "> 0", f"got {value}")


@pytest.mark.parametrize("args, named, works", [
    (("get", "qbfd/fleet", "--connect", "localhost:7447"), "'localhost:7447'", "tcp/localhost:7447"),
    (("get", "qbfd/fleet", "--connect", "tcp/localhost"), "'tcp/localhost'", "tcp/localhost:7447"),
    (("get", "qbfd/fleet", "--connect", "tcp/127.0.0.1:99999"), "'99999'", "tcp/127.0.0.1:7447"),
    (("watch", "--connect", ""), "empty endpoint", "tcp/127.0.0.1:7447"),
    (("router", "--listen", "localhost:7447"), "'localhost:7447'", "tcp/localhost:7447"),
    (("router", "--connect", "localhost:7447"), "'localhost:7447'", "tcp/localhost:7447"),
    (("diagnoser", "--connect", "localhost:7447"), "'localhost:7447'", "tcp/localhost:7447"),
])
def test_a_malformed_endpoint_is_a_usage_error_with_one_that_would_work(args, named, works):
    """An endpoint without protocol or port is refused in one line naming it and suggesting a well-formed one."""
    err = refused(qbfd(*args), 2, named, works)
    no_rust(err)


def test_no_router_at_the_endpoint_says_so_and_how_to_start_one():
    """A client with nothing listening at its endpoint names it, says the connection was refused and how to start a router."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    err = refused(qbfd("get", "qbfd/fleet", "--connect", endpoint), 2,
                  f"no router at {endpoint}", "connection refused", f"qbfd router --listen {endpoint}")
    no_rust(err)
    assert len(err.strip().splitlines()) == 1, err


def test_an_unknown_host_name_is_named():
    """A host name that does not resolve is named as such, with an address that would work."""
    err = refused(qbfd("get", "qbfd/fleet", "--connect", "tcp/qbfd-no-such-host.invalid:7447"), 2,
                  "'qbfd-no-such-host.invalid' is not known", "tcp/127.0.0.1:7447")
    no_rust(err)


def test_router_on_a_port_in_use_names_that_endpoint_and_no_other():
    """`qbfd router --listen X` with X taken names X, says the port is in use, and no connect address it was never given."""
    with router() as endpoint:
        err = refused(qbfd("router", "--listen", endpoint), 2, f"cannot listen on {endpoint}", "in use")
    no_rust(err)
    assert "connect" not in err and "7447" not in err, err


def test_diagnoser_with_an_unknown_model_lists_the_built_in_ones():
    """`qbfd diagnoser --model nosuch` names it and the built-in models."""
    err = refused(qbfd("diagnoser", "--model", "nosuch", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}"), 2,
                  "'nosuch'", "generic", "paper")
    no_rust(err)


@pytest.mark.parametrize("args, words", [
    (("--workers", "0"), ("--workers", "0", ">= 1")),
    (("--workers", "-1"), ("--workers", "-1", ">= 1")),
    (("--fixture", "/qbfd-no-such-fixture.json"), ("--fixture", "/qbfd-no-such-fixture.json", "no such file")),
])
def test_eval_refuses_a_bad_worker_count_and_a_missing_fixture(args, words, tmp_path):
    """`qbfd eval --workers 0` used to run with the default, `--fixture` missing ended in tracebacks of its workers."""
    refused(qbfd("eval", "--quick", "--out", str(tmp_path), *args), 2, *words)


# ------------------------------------------------------------- silent acceptance
def test_agent_refuses_two_ways_of_finding_one_component():
    """`--watch cam=pid:1 --watch cam=pid:2` (or a --watch and an --exec) is a duplicate component name, both named."""
    refused(qbfd("agent", "--robot", "r1", "--watch", "cam=pid:1", "--watch", "cam=pid:2"), 2,
            "--watch cam=pid:1", "--watch cam=pid:2", "duplicate component name 'cam'")
    refused(qbfd("agent", "--robot", "r1", "--watch", "cam=pid:1", "--exec", "cam=true"), 2,
            "--watch cam=pid:1", "--exec cam=true", "duplicate component name 'cam'")


def test_agent_warns_once_when_nothing_matches_a_selector_and_when_it_stops_matching():
    """A selector that matches nothing is warned about once, naming component and selector; so is one whose process went."""
    sleeper = subprocess.Popen(["sleep", "600"])
    observed: dict[str, int] = {}

    def count(sample) -> None:
        component = keys.parse_key(str(sample.key_expr)).component
        observed[component] = observed.get(component, 0) + 1

    try:
        with router() as endpoint, client(endpoint) as session, qbfd_process(
            "agent", "--robot", "r1", "--connect", endpoint, "--min-interval", "0.2", "--max-interval", "0.2",
            "--watch", "cam=name:qbfd-no-such-proc", "--watch", "big=pid:99999999", "--watch", f"nap=pid:{sleeper.pid}",
            capture=True,
        ) as agent:
            sub = session.declare_subscriber("qbfd/r1/*/obs", count)
            out = Output(agent)
            wait_for(lambda: f"watching pid {sleeper.pid}" in out.text(), 20, "the agent watching the sleeper")
            wait_for(lambda: "no process matches pid:99999999" in out.text(), 10, "the warning for big")
            assert "component cam: no process matches name:qbfd-no-such-proc" in out.text()
            sleeper.kill()
            sleeper.wait()
            wait_for(lambda: f"component nap: no process matches pid:{sleeper.pid} any more" in out.text(), 10,
                     "the warning that nap's process went")
            # five more samples of every component, which must say nothing more
            after = {c: observed.get(c, 0) for c in ("cam", "big", "nap")}
            wait_for(lambda: all(observed.get(c, 0) >= n + 5 for c, n in after.items()), 20, "five more samples each")
            sub.undeclare()
            stop_group(agent)
        text = out.text()
    finally:
        sleeper.kill()
        sleeper.wait()
    assert "Traceback" not in text, text
    assert text.count("no process matches name:qbfd-no-such-proc") == 1, text
    assert text.count("no process matches pid:99999999") == 1, text
    assert text.count(f"no process matches pid:{sleeper.pid}") == 1, text


def test_model_compile_refuses_a_baseline_for_an_observation_the_model_lacks():
    """`model compile generic --baseline foo=1` names foo and lists the model's observations."""
    err = refused(qbfd("model", "compile", "generic", "--baseline", "foo=1"), 2,
                  "--baseline foo=1", "no observation 'foo'", "cpu", "msg_rate")
    no_rust(err)


def test_model_check_warns_about_observations_no_agent_sends(tmp_path):
    """A model reading an observation that no built-in metric or derivation provides is valid, with a warning naming it."""
    model = tmp_path / "cam.toml"
    model.write_text(
        '[model]\nname = "cam"\nslice = 1.0\nprior_ok = 0.9\n\n'
        '[observations.cpu]\nlevels = ["zero", "normal"]\nedges = [1.0]\nnoise = 0.1\n\n'
        '[observations.frame_rate]\nlevels = ["zero", "normal"]\nedges = [1.0]\nnoise = 0.1\n\n'
        '[root_causes.hang]\noccurrence = 0.01\nrecovery = 0.2\n'
        '[root_causes.hang.effects]\ncpu = "zero"\nframe_rate = "zero"\n'
    )
    proc = qbfd("model", "check", str(model))
    err = refused(proc, 0, "warning", "'frame_rate'", "msg_rate")
    assert "ok: model 'cam'" in proc.stdout
    assert "'cpu'" not in err, err  # a metric the agent sends is not warned about
    builtin = qbfd("model", "check", "generic")
    assert builtin.returncode == 0 and "warning" not in builtin.stderr, builtin.stderr


# ------------------------------------------------------------- get and watch with a router
def test_no_data_is_status_1_for_get_and_watch_once_alike():
    """With a router but no diagnoser, `qbfd get` and `qbfd watch --once` both exit 1 and say why."""
    with router() as endpoint:
        got = qbfd("get", "qbfd/fleet", "--connect", endpoint)
        refused(got, 1, "no data for 'qbfd/fleet'", "is `qbfd diagnoser` running")
        elsewhere = qbfd("get", "robots/**", "--connect", endpoint)
        refused(elsewhere, 1, "'robots/**'", "matches no qbfd key")
        watch = qbfd("watch", "--once", "--connect", endpoint)
        refused(watch, 1, "no data", "is `qbfd diagnoser` running")
        assert "diagnoser gone or not started" in watch.stdout, watch.stdout


@pytest.fixture
def diagnosed():
    """A router, a diagnoser and a fake agent whose components r1/a and r1/b have estimates."""
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--warmup", "1", "--stale-after", "2", "--log-level", "WARNING"
    ) as diagnoser, client(endpoint) as session:
        agent = FakeAgent(session, "r1", ["a", "b"])
        pump([agent], lambda: len(query(session, "qbfd/r1/a/estimate?history=3")) >= 3, 30, "three estimates of r1/a")
        yield endpoint, diagnoser, session, agent


def test_get_prints_error_replies_and_history_rows_with_their_time(diagnosed):
    """Plain `qbfd get` prints an error reply's message (exit 1); `?history=N` rows carry the time of each estimate."""
    endpoint, _, _, _ = diagnosed
    bad = qbfd("get", "qbfd/fleet?history=abc", "--connect", endpoint)
    refused(bad, 1, "no data")
    assert "error reply: bad query" in bad.stdout and "'abc'" in bad.stdout, bad.stdout
    history = qbfd("get", "qbfd/r1/a/estimate?history=3", "--json", "--connect", endpoint)
    stamps = [json.loads(line)["t"] for line in history.stdout.splitlines()]
    assert len(stamps) == 3 and len(set(stamps)) == 3, stamps
    table = qbfd("get", "qbfd/r1/a/estimate?history=3", "--connect", endpoint)
    assert table.returncode == 0, table.stderr
    assert "TIME" in table.stdout.splitlines()[0]
    for t in stamps:
        assert _clock(t) in table.stdout, (t, table.stdout)


def test_watch_says_when_the_diagnoser_is_gone_and_marks_a_robot_that_left(diagnosed):
    """A running `qbfd watch` marks r1 when its agent leaves and says "diagnoser gone" once the diagnoser stops; so does --once."""
    endpoint, diagnoser, session, agent = diagnosed
    with qbfd_process("watch", "--period", "0.2", "--connect", endpoint, env={"COLUMNS": "100"},
                      capture=True) as watch:
        out = Output(watch)
        wait_for(lambda: "diagnoser up" in out.text(), 20, "a frame with the diagnoser up")
        agent.token.undeclare()
        wait_for(lambda: "left: its agent went" in out.text(), 20, "r1 marked as left")
        seen = len(out.lines)
        stop_group(diagnoser)
        wait_for(lambda: "diagnoser gone: it left" in out.text(seen), 20, "a frame saying the diagnoser is gone")
        frames = out.text()
    assert "Traceback" not in frames
    assert all(len(_plain(line.rstrip("\n").replace("\033[H\033[2J", ""))) <= 100 for line in out.lines), frames
    once = qbfd("watch", "--once", "--connect", endpoint)
    refused(once, 1, "no data")
    assert "diagnoser gone or not started" in once.stdout, once.stdout


# ------------------------------------------------------------- the frame of qbfd watch (pure)
LONG = "the process has not been running for 15 s during warm-up, " * 4


@pytest.mark.parametrize("width", [40, 60, 80, 120])
def test_every_line_of_a_frame_fits_the_width(width):
    """Long messages are cut with "…" so that no line of the frame is wider than the terminal, colours included."""
    view = WatchView(started=0.0)
    view.add(keys.FLEET_KEY, fleet_of("r1"), 0.1)
    view.add("qbfd/r1/state", robot_state("r1", "ERROR", 1.0), 0.1)
    view.add("qbfd/r1/cam/estimate", est("r1", "cam", "ERROR", 1.0, message=LONG), 0.2)
    view.add("qbfd/r1/nav/estimate", est("r1", "nav", "OK", 0.0), 0.2)
    for colour in (False, True):
        frame = view.frame(now=0.5, wall=1000.5, width=width, colour=colour)
        for line in frame.splitlines():
            assert len(_plain(line)) <= width, (width, line)
            if colour and "\033[3" in line:
                assert line.rfind(RESET) > line.rfind("\033[3"), line  # no colour leaks past a cut
    assert "…" in view.frame(now=0.5, wall=1000.5, width=80)
    assert LONG.strip() in view.frame(now=0.5, wall=1000.5, width=None)


def test_frame_is_sorted_worst_first():
    """Components and robots go ERROR, STALE, WARN, OK; within a level the higher p_failure first."""
    messages = [
        est("r1", "a", "OK", 0.01), est("r1", "b", "ERROR", 0.7), est("r2", "c", "WARN", 0.3),
        est("r2", "d", "STALE", 0.1), est("r3", "e", "ERROR", 0.9),
        robot_state("r1", "ERROR", 0.7), robot_state("r2", "STALE", 0.3), robot_state("r3", "OK", 0.0),
    ]
    lines = render(messages, 1000.0, worst_first=True).splitlines()
    components = [line.split()[1] for line in lines if line.startswith("r") and len(line.split()) > 5]
    assert components == ["e", "b", "d", "c", "a"]
    robots = [line.split()[0] for line in lines if line.startswith("r") and len(line.split()) <= 5]
    assert robots == ["r1", "r2", "r3"]


def test_status_says_up_no_update_and_gone():
    """The header: "diagnoser up" while messages come, "no update for N s" after a silence, "diagnoser gone" when its token left."""
    view = WatchView(started=0.0, silent_after=5.0)
    assert view.status(1.0) == "waiting for the diagnoser"
    assert view.status(6.0).startswith("diagnoser gone or not started: nothing heard for 6 s")
    view.token(keys.DIAGNOSER_KEY, True, 6.0)
    for t in (7.0, 8.0, 9.0):
        view.add(keys.FLEET_KEY, fleet_of(), t)
    assert view.status(9.5) == "diagnoser up, last update 0.5 s ago"
    assert view.status(21.0).startswith("no update for 12 s (its liveliness token is still there")
    view.token(keys.DIAGNOSER_KEY, False, 22.0)
    assert view.status(25.0) == "diagnoser gone: it left 3 s ago; showing what it published 16 s ago"


def test_a_diagnoser_that_publishes_seldom_is_not_called_silent_between_two_publications():
    """The "no update" limit grows to three times the longest recent gap between arrivals."""
    view = WatchView(started=0.0, silent_after=5.0)
    for t in (0.0, 10.0, 20.0):
        view.add(keys.FLEET_KEY, fleet_of(), t)
    assert view.status(45.0).startswith("diagnoser up")
    assert view.status(51.0).startswith("no update for 31 s")


def test_once_without_token_or_reply_says_gone_at_once():
    """`watch --once` asks for the tokens: with none and no reply it need not wait to say the diagnoser is gone."""
    view = WatchView(started=0.0)
    view.asked = True
    assert view.status(0.1) == "diagnoser gone or not started: no token, no replies"


def test_robots_that_left_are_marked():
    """A robot whose agent token left, and one the fleet no longer lists, get a note in their row."""
    view = WatchView(started=0.0)
    view.add(keys.FLEET_KEY, fleet_of("r1", "r2"), 1.0)
    for robot in ("r1", "r2", "r3"):
        view.add(keys.state_key(robot), robot_state(robot, "STALE" if robot != "r3" else "OK"), 1.0)
        view.token(keys.agent_key(robot), True, 1.0)
    view.token(keys.agent_key("r2"), False, 2.0)
    frame = view.frame(now=12.0, wall=1012.0, width=120)
    rows = {line.split()[0]: line for line in frame.splitlines() if line.startswith("r")}
    assert "left: its agent went 10 s ago" in rows["r2"]
    assert "left: no longer in the fleet" in rows["r3"]
    assert "left" not in rows["r1"]
    view.token(keys.agent_key("r2"), True, 13.0)  # back again
    assert "agent went" not in view.frame(now=14.0, wall=1014.0, width=120)


def test_history_rows_carry_their_time():
    """With ``times`` each estimate row shows its own time stamp, in time order per component."""
    rows = [est("r1", "a", "OK", 0.0, t=1000.0 + i) for i in (2, 0, 1)]
    text = render(rows, 1003.0, times=True)
    stamps = [_clock(1000.0 + i) for i in range(3)]
    assert all(s in text for s in stamps)
    assert [text.index(s) for s in stamps] == sorted(text.index(s) for s in stamps)
