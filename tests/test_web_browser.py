"""The live page in a real browser: headless Chromium, a real stack, a real deadlock, the DOM read over DevTools."""

from __future__ import annotations

import urllib.request

import pytest

from qbfd.common.transport import free_tcp_port
from tests.chromium import Browser, chromium_binary
from tests.live import qbfd_process, router, stop_group, wait_for
from tests.test_e2e import COMPONENTS, DIAGNOSIS_BOUND, RECOVERY_BOUND, agent_args, inject

#: what the page shows of each component row, read from the rendered DOM
ROWS = """[...document.querySelectorAll("tr.component")].map((tr) => ({
  key: tr.dataset.key,
  level: tr.querySelector(".level .badge").innerText,
  colour: getComputedStyle(tr.querySelector(".level .badge")).backgroundColor,
  diagnosis: tr.querySelector(".diagnosis").innerText,
  text: tr.innerText,
  points: tr.querySelector("polyline").getAttribute("points").split(" ").filter(Boolean)
    .map((xy) => xy.split(",").map(Number)),
}))"""
HEADER = """({
  diagnoser: document.getElementById("diagnoser").innerText,
  connection: document.getElementById("connection").dataset.state,
  fleet: document.getElementById("fleet-level").innerText,
  robot: document.querySelector('section.robot[data-robot="r1"] .robot-level')?.innerText,
  marker: window.loadedOnce === true,
})"""
ERROR_RED = "rgb(198, 40, 40)"  # --error in style.css
OK_GREEN = "rgb(46, 125, 50)"  # --ok
PUSH_SLACK = 3.0  # the page's push period and the browser's rendering, on top of the diagnosis bounds


@pytest.fixture(scope="module")
def chromium() -> str:
    return chromium_binary()


def _rows(page: Browser) -> dict[str, dict]:
    return {r["key"]: r for r in page.evaluate(ROWS) or []}


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


@pytest.mark.slow
def test_page_shows_a_deadlock_then_recovery_then_the_diagnoser_gone(chromium, tmp_path):
    """The page, pushed from zenoh without a reload: all OK, the deadlocked planner ERROR "deadlock" in red, OK after
    recovery, and "diagnoser gone" once the diagnoser stops."""
    run_dir = tmp_path / "run"
    with router() as endpoint, qbfd_process(
        "diagnoser", "--connect", endpoint, "--warmup", "6", "--stale-after", "4", "--log-level", "WARNING"
    ) as diagnoser, qbfd_process(
        "sim", "robot", "--robot", "r1", "--connect", endpoint, "--run-dir", str(run_dir)
    ), qbfd_process(*agent_args("r1", endpoint, run_dir)):
        port = free_tcp_port()
        url = f"http://127.0.0.1:{port}/"
        with qbfd_process("web", "--listen", f"127.0.0.1:{port}", "--connect", endpoint, "--silent-after", "3"), \
                Browser(chromium, tmp_path / "chromium") as page:
            wait_for(lambda: _answers(url), 20, f"qbfd web answering at {url}")
            page.navigate(url)
            wait_for(lambda: page.evaluate("document.readyState") == "complete", 20, "the page loaded")
            page.evaluate("window.loadedOnce = true")  # gone if the page were reloaded
            wait_for(lambda: (rows := _rows(page)) and all(
                rows.get(f"r1/{c}", {}).get("level") == "OK" for c in COMPONENTS) and rows, 60,
                "every component warmed up and OK on the page", interval=0.5)

            inject(endpoint, "r1", "planner", "deadlock")
            failed = wait_for(lambda: (r := _rows(page)["r1/planner"])["level"] == "ERROR" and r["diagnosis"] == "deadlock"
                              and r, DIAGNOSIS_BOUND + PUSH_SLACK, "the planner ERROR deadlock on the page", interval=0.2)
            assert failed["colour"] == ERROR_RED and "deadlock" in failed["text"]
            # the line of p_failure rose to the top of its box (y near 0 is p near 1)
            assert len(failed["points"]) > 5 and failed["points"][-1][1] < 10, failed["points"][-5:]
            header = wait_for(lambda: (h := page.evaluate(HEADER))["robot"] == "ERROR" and h, 5, "robot r1 ERROR")
            assert header["fleet"] == "ERROR" and header["diagnoser"].startswith("diagnoser up")
            others = _rows(page)
            assert all(others[f"r1/{c}"]["level"] == "OK" for c in COMPONENTS if c != "planner")
            page.screenshot(tmp_path / "deadlock.png")

            inject(endpoint, "r1", "planner", "recover")
            ok = wait_for(lambda: (r := _rows(page)["r1/planner"])["level"] == "OK" and r["diagnosis"] == "ok" and r,
                          RECOVERY_BOUND + PUSH_SLACK, "the planner OK again on the page", interval=0.2)
            assert ok["colour"] == OK_GREEN

            stop_group(diagnoser)
            gone = wait_for(lambda: (h := page.evaluate(HEADER))["diagnoser"].startswith("diagnoser gone") and h, 15,
                            "the page saying the diagnoser is gone", interval=0.2)
            assert "it left" in gone["diagnoser"] and gone["connection"] == "open"
            assert gone["marker"], "the page was reloaded: updates must come by push"
