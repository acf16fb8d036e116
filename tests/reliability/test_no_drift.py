"""Nothing drifts to OK without evidence, against real processes on loopback.

A router, a simulated robot of four real component processes, a real agent
watching them and a component that never runs (``pid:99999999``), and a
real diagnoser. A real crash is injected into the controller; then the
agent is killed (SIGKILL). For the next 15 s every estimate of the crashed
and of the never-running component must keep the diagnosis and p_failure
of its last evidence, STALE, and the robot must list both as failed. A new
agent is started: until its first observations nothing may read OK, and
the components read what the new observations say.
"""

from __future__ import annotations

import collections
import os
import signal
import threading
import time

import pytest

from qbfd.common.client import query
from qbfd.common.schema import Estimate, RobotState
from tests.live import Received, client, qbfd_process, router, wait_for
from tests.test_e2e import COMPONENTS, RECOVERY_BOUND, agent_args, inject

pytestmark = pytest.mark.slow

ROBOT = "r2"
CRASHED = "controller"
GHOST = "ghost"  # a process that does not exist
FAILED = (CRASHED, GHOST)
#: how long the estimates are watched without evidence (the issue saw crash 1.0 -> 0.48 within a minute)
WATCHED = 15.0


def test_without_evidence_a_failure_stays_a_failure_and_a_returning_agent_needs_new_observations(tmp_path, record_property):
    """Agent killed: the crash and the never-running component keep diagnosis and p_failure, STALE, failed in the robot; a new agent's observations, not old ones, make components OK."""
    run_dir = tmp_path / "run"
    received = Received()
    # every step published: the STALE estimate is compared with the last one heard before the agent went
    config = tmp_path / "diagnoser.toml"
    config.write_text("[diagnoser]\npublish_change = 0.0\n")

    def latest(since: float) -> dict:
        return {e.component: e for e in received.after(since)}

    def robot_state() -> RobotState:
        return [m for _, m in query(session, f"qbfd/{ROBOT}/state") if isinstance(m, RobotState)][0]

    with router() as endpoint, client(endpoint) as session, qbfd_process(
        "sim", "robot", "--robot", ROBOT, "--connect", endpoint, "--run-dir", str(run_dir)
    ), qbfd_process(
        "diagnoser", "--connect", endpoint, "--config", str(config), "--warmup", "4", "--stale-after", "3", "--no-state",
        "--log-level", "INFO", capture=True,
    ) as diagnoser:
        said: collections.deque[str] = collections.deque(maxlen=40)  # its last lines, for a failure's message
        threading.Thread(target=lambda: said.extend(diagnoser.stdout), daemon=True).start()
        sub = session.declare_subscriber(f"qbfd/{ROBOT}/*/estimate", received)
        agent = agent_args(ROBOT, endpoint, run_dir, extra=("--watch", f"{GHOST}=pid:99999999"))
        try:
            with qbfd_process(*agent) as first:
                t0 = time.monotonic()
                wait_for(lambda: (got := latest(t0)) and set(got) == {*COMPONENTS, GHOST}
                         and all(got[c].level == "OK" and got[c].posterior for c in COMPONENTS)
                         and got[GHOST].level == "ERROR" and got[GHOST].diagnosis == "crash",
                         40, "the components OK and the ghost a crash", interval=0.2)
                inject(endpoint, ROBOT, CRASHED, "crash")
                t1 = time.monotonic()
                wait_for(lambda: (e := latest(t1).get(CRASHED)) and e.level == "ERROR" and e.diagnosis == "crash",
                         10, "the controller's crash diagnosed", interval=0.2)
                # stamped before the kill: the diagnoser hears of it through the router within milliseconds and
                # publishes every component STALE at once; nothing changes after that until the heartbeat
                # (republish_every, 10 s: with the stamp taken 3 s late, all STALE was heard 7.2 s after it). A
                # stamp taken after wait() on a loaded host came after that burst, and the wait below, bounded
                # at 10 s, then raced the heartbeat (it heard nothing)
                killed = time.monotonic()
                os.killpg(first.pid, signal.SIGKILL)
                first.wait()
            try:
                wait_for(lambda: set(got := latest(killed)) == {*COMPONENTS, GHOST} and all(e.stale for e in got.values()),
                         10, "every component STALE", interval=0.1)
            except AssertionError as exc:  # what each component last read, what the diagnoser serves and said
                heard = {c: (e.level, e.message) for c, e in latest(killed).items()}
                try:
                    served = {m.component: (m.level, m.message)
                              for _, m in query(session, f"qbfd/{ROBOT}/*/estimate") if isinstance(m, Estimate)}
                except Exception as failed:  # noqa: BLE001 (a message, not a test)
                    served = f"query failed: {failed}"
                raise AssertionError(f"{exc}; heard since the kill: {heard}; served now: {served}; the diagnoser "
                                     f"(exit {diagnoser.poll()}) said last: {''.join(said)}") from None
            evidenced = {c: [e for e in received.after(0, c) if not e.stale][-1] for c in (*COMPONENTS, GHOST)}
            # the watch window: the robot's state read every half second meanwhile
            watched_from = time.monotonic()
            while time.monotonic() - watched_from < WATCHED:
                state = robot_state()
                assert sorted(state.failed) == sorted(FAILED) and state.level == "ERROR", state
                time.sleep(0.5)  # the reading period within the window, not a synchronisation
            after = [e for e in received.after(killed) if e.stale]
            assert {e.component for e in after} == {*COMPONENTS, GHOST}
            for e in after:
                last = evidenced[e.component]
                assert (e.level, e.diagnosis, e.detection) == ("STALE", last.diagnosis, last.detection), e
                assert e.p_failure == last.p_failure and e.posterior == last.posterior, e
            final = latest(killed)
            assert all(final[c].diagnosis == "crash" and final[c].detection == "failure" for c in FAILED)
            for c in FAILED:
                record_property(f"{c}_p_failure_evidenced", evidenced[c].p_failure)
                record_property(f"{c}_p_failure_after_{WATCHED:g}_s_stale", final[c].p_failure)
            print(f"p_failure at the last evidence, then after {WATCHED:g} s STALE:",
                  {c: (round(evidenced[c].p_failure, 4), round(final[c].p_failure, 4)) for c in FAILED})

            # the agent comes back: nothing reads anything but STALE before its own observations
            back_wall = time.time()
            back = time.monotonic()
            with qbfd_process(*agent):
                wait_for(lambda: (got := latest(back)) and all(got.get(c) and not got[c].stale for c in COMPONENTS),
                         15, "fresh estimates from the new agent", interval=0.1)
                since_back = received.after(back)
                assert all(e.evidence_t > back_wall for e in since_back if not e.stale), since_back
                first_fresh = next(at for at, e in received.arrivals(back) if not e.stale)
                record_property("agent_back_to_first_fresh_estimate_s", round(first_fresh - back, 3))
                now = latest(back)
                assert now[CRASHED].diagnosis == "crash" and now[CRASHED].level == "ERROR"  # its process is still gone
                inject(endpoint, ROBOT, CRASHED, "recover")
                t3 = time.monotonic()
                wait_for(lambda: (e := latest(t3).get(CRASHED)) and e.level == "OK", RECOVERY_BOUND,
                         "the controller OK again", interval=0.2)
        finally:
            sub.undeclare()
