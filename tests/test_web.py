"""``qbfd web``: the board it keeps, its HTTP routes and event stream, its flags, and its data from a live diagnoser."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

from qbfd.common import keys
from qbfd.common.client import query
from qbfd.common.schema import Estimate, FleetState, encode
from qbfd.common.transport import free_tcp_port
from qbfd.web import server as web_server
from qbfd.web.board import Board, component_view
from qbfd.web.server import WebServer
from tests.live import ROOT, client, qbfd_process, router, stop_group, wait_for
from tests.test_diagnoser_live import FakeAgent, pump


def estimate(t: float, p: float = 0.1, component: str = "a", **fields) -> Estimate:
    values = dict(robot="r1", component=component, t=t, plugin="qbfd", posterior={"ok": 1 - p, "deadlock": p},
                  p_failure=p, detection="failure" if p >= 0.5 else "ok", diagnosis="deadlock" if p >= 0.5 else "ok",
                  level="ERROR" if p >= 0.5 else "OK", stale=False, obs_seq=1)
    return Estimate(**{**values, **fields})


def fleet(t: float) -> FleetState:
    return FleetState(t=t, p_failure=0.0, expected_failed=0.0, level="OK", robots={"r1": "OK"})


# ------------------------------------------------------------------ board
def test_history_and_live_estimates_make_one_series_in_time_order_within_the_window():
    """Past estimates from ?history and live ones overlap; the series has each once, sorted, no older than the window."""
    board = Board(window=10.0)
    board.apply(estimate(105.0, 0.2), arrived=0.0)
    board.apply(estimate(106.0, 0.3), arrived=0.0)
    board.merge_history(estimate(float(t), t / 1000) for t in range(100, 107))
    assert [t for t, _ in board.series[("r1", "a")]] == [100.0, 101.0, 102.0, 103.0, 104.0, 105.0, 106.0]
    assert board.series[("r1", "a")][-1] == (106.0, 0.3)  # the live value, not history's copy of it
    assert board.estimates[("r1", "a")].t == 106.0
    board.take_changes()
    board.apply(estimate(112.5, 0.9), arrived=1.0)
    assert [t for t, _ in board.series[("r1", "a")]] == [103.0, 104.0, 105.0, 106.0, 112.5]
    changes = board.take_changes()
    assert changes["components"]["r1/a"]["points"] == [[112.5, 0.9]]  # only what is new travels
    assert changes["components"]["r1/a"]["diagnosis"] == "deadlock"
    assert board.take_changes() is None


def test_warming_up_means_no_belief_yet_and_nothing_found_wrong():
    """An estimate with an empty posterior is warming up unless it reports a failure (a crash, a broken model)."""
    warming = estimate(1.0, 0.0, posterior={}, level="WARN", message="warming up: 3 samples, 20 s left")
    crashed = estimate(1.0, 1.0, posterior={}, diagnosis="crash", message="the process has not been running for 9 s")
    assert component_view(warming)["warming_up"] is True
    assert component_view(crashed)["warming_up"] is False
    assert component_view(estimate(1.0, 0.1))["warming_up"] is False


def test_diagnoser_presence_is_its_token_and_the_arrival_of_fleet_states_as_watch_says_it():
    """Waiting, then gone when nothing came; alive on arrival (whatever the stamp); silent after the limit, raised by
    long gaps; gone when its token leaves. The words are those of qbfd watch."""
    board = Board(silent_after=5.0, started=0.0)
    assert board.diagnoser_status(1.0)["state"] == "waiting"
    never = board.diagnoser_status(6.0)
    assert never["state"] == "gone" and never["message"].startswith("diagnoser gone or not started")
    board.diagnoser_token(True, 9.0)
    board.apply(fleet(t=0.0), arrived=10.0)  # a stamp from long ago: arrival decides
    alive = board.diagnoser_status(12.0)
    assert alive["state"] == "alive" and alive["message"].startswith("diagnoser up") and alive["age"] == 2.0
    silent = board.diagnoser_status(15.5)
    assert silent["state"] == "silent" and silent["message"].startswith("no update for 6 s")
    for arrived in (20.0, 24.0, 28.0):  # a diagnoser publishing every 4 s
        board.apply(fleet(t=arrived), arrived=arrived)
    assert board.diagnoser_status(38.0)["state"] == "alive"  # the gap of 10 s before them: the limit is 3 x 10 s
    assert board.diagnoser_status(58.5)["state"] == "silent"
    board.diagnoser_token(False, 60.0)
    gone = board.diagnoser_status(62.0)
    assert gone["state"] == "gone" and gone["message"].startswith("diagnoser gone: it left 2 s ago")


def test_a_page_that_falls_behind_is_dropped_not_buffered():
    """Past EVENTS_PER_PAGE queued events a page is marked dropped and queues nothing more."""
    page = web_server._Page()
    for _ in range(web_server.EVENTS_PER_PAGE + 5):
        page.push(b"data: x\n\n")
    assert page.dropped and len(page.events) == web_server.EVENTS_PER_PAGE


# ------------------------------------------------------------ HTTP, in-process
async def _request(port: int, raw: bytes) -> tuple[int, dict[str, str], bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(raw)
    await writer.drain()
    data = await asyncio.wait_for(reader.read(), 10)
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split(" ")[1]), headers, body


async def _next_event(reader: asyncio.StreamReader, name: str) -> dict:
    """The data of the next event called ``name`` on a server-sent event stream (others skipped)."""
    while True:
        block = (await asyncio.wait_for(reader.readuntil(b"\n\n"), 10)).decode()
        fields = dict(line.split(": ", 1) for line in block.strip().split("\n") if ": " in line)
        if fields.get("event") == name:
            return json.loads(fields["data"])


async def test_routes_serve_the_packaged_page_and_refuse_the_rest():
    """/, /app.js and /style.css come from the package with their types; unknown paths 404, POST 405, garbage 400."""
    server = WebServer(Board())
    _, port = await server.listen("127.0.0.1", 0)
    status, headers, body = await _request(port, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    html = body.decode()
    assert '<script src="/app.js"' in html and 'href="/style.css"' in html
    # no build step and nothing from elsewhere: every asset the page names is one of ours
    assert sorted(set(re.findall(r'(?:src|href)="([^"]+)"', html))) == ["/app.js", "/style.css"]
    status, headers, body = await _request(port, b"GET /app.js HTTP/1.1\r\n\r\n")
    assert status == 200 and headers["Content-Type"].startswith("text/javascript") and b"EventSource" in body
    status, headers, _ = await _request(port, b"GET /style.css?v=1 HTTP/1.1\r\n\r\n")
    assert status == 200 and headers["Content-Type"].startswith("text/css")
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    assert (await _request(port, b"GET /etc/passwd HTTP/1.1\r\n\r\n"))[0] == 404
    assert (await _request(port, b"POST / HTTP/1.1\r\nContent-Length: 0\r\n\r\n"))[0] == 405
    assert (await _request(port, b"NONSENSE\r\n\r\n"))[0] == 400
    server._server.close()


async def test_event_stream_gives_a_snapshot_then_pushes_what_arrives():
    """A page gets a snapshot first; an estimate and a fleet state arriving later are pushed as an update and a status."""
    server = WebServer(Board(silent_after=5.0, started=time.monotonic()), push_period=0.05)
    _, port = await server.listen("127.0.0.1", 0)
    stop = asyncio.Event()
    running = asyncio.create_task(server.run(stop))
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(b"GET /events HTTP/1.1\r\nAccept: text/event-stream\r\n\r\n")
    head = (await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10)).decode()
    assert head.startswith("HTTP/1.1 200") and "Content-Type: text/event-stream" in head
    snapshot = await _next_event(reader, "snapshot")
    assert snapshot["components"] == {} and snapshot["diagnoser"]["state"] == "waiting"
    now = time.time()
    server.intake(keys.estimate_key("r1", "planner"), encode(estimate(now, 0.97, component="planner")))
    server.intake(keys.FLEET_KEY, encode(fleet(now)))
    update = await _next_event(reader, "update")
    planner = update["components"]["r1/planner"]
    assert (planner["level"], planner["diagnosis"], planner["points"]) == ("ERROR", "deadlock", [[now, 0.97]])
    assert update["fleet"]["robots"] == {"r1": "OK"}
    status = await _next_event(reader, "status")
    assert status["state"] == "alive" and status["message"].startswith("diagnoser up")
    server.intake(keys.estimate_key("r1", "planner"), b"\xc1 not msgpack")  # refused, the stream goes on
    server.intake(keys.estimate_key("r1", "planner"), encode(estimate(now + 1, 0.1, component="planner")))
    update = await _next_event(reader, "update")
    assert update["components"]["r1/planner"]["level"] == "OK"
    writer.close()
    stop.set()
    await asyncio.wait_for(running, 10)


# -------------------------------------------------------------------- flags
@pytest.mark.parametrize("value", ["8080", "localhost", "127.0.0.1:http", "127.0.0.1:70000", "::1:8080", "[nohost]:80"])
def test_bad_listen_values_are_refused_naming_the_flag_and_value(value):
    """Each malformed --listen exits 2 with a message naming --listen and the value; no traceback."""
    proc = subprocess.run([sys.executable, "-m", "qbfd", "web", "--listen", value], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2
    assert "argument --listen" in proc.stderr and repr(value) in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_taken_port_is_refused_naming_the_flag_and_value():
    """--listen on a port another server holds: exit 2, the flag, the value and 'in use'; no traceback, no zenoh wait."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "qbfd", "web", "--listen", f"127.0.0.1:{port}", "--connect", "tcp/127.0.0.1:1"],
            cwd=ROOT, capture_output=True, text=True, timeout=30,
        )
    assert proc.returncode == 2
    assert f"--listen 127.0.0.1:{port}" in proc.stderr and "in use" in proc.stderr
    assert "Traceback" not in proc.stderr


# --------------------------------------------------------------------- live
def _state(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=5) as r:
            return json.load(r)
    except (urllib.error.URLError, ConnectionError):
        return None


def test_a_live_web_server_takes_the_past_from_history_and_tells_when_the_diagnoser_is_silent_or_gone():
    """Started after the diagnoser, the series reach back before its start (?history); a frozen diagnoser reads silent
    and, thawed, alive again with its history asked again; a stopped one reads gone, and one started anew alive."""
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--warmup", "2", "--stale-after", "2", "--log-level", "WARNING"
    ) as diagnoser, client(endpoint) as session:
        agent = FakeAgent(session, "r1", ["a"])
        pump([agent], lambda: len([m for m in _history(session) if m.posterior]) >= 5, 30, "5 estimates with a belief")
        started = time.time()
        port = free_tcp_port()
        with qbfd_process("web", "--listen", f"127.0.0.1:{port}", "--connect", endpoint, "--silent-after", "2"):
            state = wait_for(lambda: (s := _state(port)) and "r1/a" in s["components"] and s, 20, "r1/a on the page")
            before = [t for t, _ in state["components"]["r1/a"]["points"] if t < started]
            assert len(before) >= 5, state["components"]["r1/a"]["points"]
            assert state["diagnoser"]["state"] == "alive" and state["fleet"]["robots"] == {"r1": "OK"}
            # live estimates keep extending the same series
            pump([agent], lambda: max(t for t, _ in _state(port)["components"]["r1/a"]["points"]) > time.time() - 1,
                 10, "a live point")
            assert state["server"]["history_loads"] == 1
            # frozen: its liveliness token stays (until its lease ends), its fleet states stop
            os.kill(diagnoser.pid, signal.SIGSTOP)
            try:
                # until the pages were told, not only until /api/state would say it
                silent = wait_for(lambda: (s := _state(port))["server"]["pushed_state"] == "silent" and s["diagnoser"],
                                  10, "silent pushed to the pages")
            finally:
                os.kill(diagnoser.pid, signal.SIGCONT)
            assert silent["message"].startswith("no update for ") and "token is still there" in silent["message"]
            # thawed: alive, and the history is asked once more to fill what was missed
            wait_for(lambda: (s := _state(port))["diagnoser"]["state"] == "alive" and s["server"]["history_loads"] == 2,
                     15, "alive again, history asked again")
            stop_group(diagnoser)
            gone = wait_for(lambda: (s := _state(port)["diagnoser"])["state"] == "gone" and s, 10, "diagnoser gone")
            assert gone["message"].startswith("diagnoser gone: it left ")  # its token, at once
            with qbfd_process("diagnoser", "--connect", endpoint, "--warmup", "2", "--log-level", "WARNING"):
                pump([agent], lambda: (s := _state(port))["diagnoser"]["state"] == "alive"
                     and s["server"]["history_loads"] == 3, 20, "a new diagnoser alive, its history asked")


def _history(session) -> list[Estimate]:
    return [m for _, m in query(session, "qbfd/r1/a/estimate?history=50") if isinstance(m, Estimate)]


def test_web_is_a_floor_of_its_own_above_common_only():
    """``qbfd.web`` is a client: it imports ``qbfd.common`` and nothing of the diagnoser, agent, sim or command."""
    from tests.test_packaging import _imports

    above = ("qbfd.agent", "qbfd.diagnoser", "qbfd.sim", "qbfd.bench", "qbfd.cli")
    found = [(p.name, name) for p in (ROOT / "web").rglob("*.py") for _, name in _imports(p) if name.startswith("qbfd.")]
    assert any(name.startswith("qbfd.common") for _, name in found)
    assert [(f, name) for f, name in found if name.startswith(above) and f != "__main__.py"] == []


def test_sigterm_with_a_page_connected_ends_the_stream_and_exits_0_quietly():
    """Stopped while a page holds an event stream: the stream ends, exit 0, nothing logged as an error."""
    port = free_tcp_port()
    with router() as endpoint, qbfd_process("web", "--listen", f"127.0.0.1:{port}", "--connect", endpoint,
                                            capture=True) as web:
        wait_for(lambda: _state(port), 20, "qbfd web answering")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/events", timeout=10) as stream:
            assert stream.readline() == b"retry: 2000\n"
            web.terminate()  # SIGTERM to the process, as systemd stops it
            assert web.wait(15) == 0
            rest = stream.read()  # the server closed it: read() returns instead of blocking
        assert b"event: snapshot" in rest
        output = web.stdout.read()
    assert "Traceback" not in output and " ERROR " not in output, output
