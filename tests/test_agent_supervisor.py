"""Tests of agent.supervisor and stop_children: a supervised child is signalled only while its pid is still ours."""

from __future__ import annotations

import io
import os
import signal
import sys
import time

import psutil
import pytest

from qbfd.agent.procfs import Procfs
from qbfd.agent.service import stop_children
from qbfd.agent.supervisor import Child
from tests.live import wait_for

def unreaped_child(pid: int) -> bool:
    """Whether ``pid`` is a child of this process not reaped yet (running or a zombie); never reaps it."""
    try:
        os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:
        return False
    return True


def running(pid: int) -> bool:
    """True while ``pid`` is a process that is not a zombie."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.fixture
def signals(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int, int, bool]]:
    """Every os.killpg and os.kill call: (call, pid, signal, whether pid was still an unreaped child of ours).

    A call on a pid that is no longer ours is recorded and not made: that
    pid may name an unrelated process by now.
    """
    calls: list[tuple[str, int, int, bool]] = []
    real = {"killpg": os.killpg, "kill": os.kill}

    def spy(name: str):
        def call(pid: int, signum: int) -> None:
            ours = unreaped_child(pid)
            calls.append((name, pid, signum, ours))
            if not ours:
                raise ProcessLookupError(3, "No such process (not sent by the test's spy)")
            real[name](pid, signum)

        return call

    monkeypatch.setattr(os, "killpg", spy("killpg"))
    monkeypatch.setattr(os, "kill", spy("kill"))
    return calls


def start(code: str, stdout: io.BytesIO | None = None) -> Child:
    return Child("early", [sys.executable, "-c", code], stdout, None)


def test_child_that_exited_early_is_kept_unreaped_and_only_signalled_while_ours(signals):
    """A child that exits early stays a zombie (its pid held) until stop_children, which signals it only while unreaped and then reaps it."""
    child = start("pass")
    assert wait_for(lambda: child.poll() is not None, 10, "the child to exit") is True
    # found exited, yet not reaped: the pid cannot name anyone else
    assert unreaped_child(child.pid) and Procfs().stat(child.pid).dead
    stop_children([child], grace=1.0)
    assert all(ours for _name, _pid, _signum, ours in signals), signals
    assert not unreaped_child(child.pid)  # reaped at the end of the stop
    assert child.reaped and child.returncode == 0


def test_child_reaped_elsewhere_is_never_signalled(signals):
    """A child reaped behind the supervisor's back is known as reaped, and stop_children sends nothing to its pid."""
    child = start("pass")
    child.process.wait(timeout=10)  # reaped by someone else: the pid is free for reuse
    assert child.poll() is not None
    stop_children([child], grace=1.0)
    assert [call for call in signals if call[1] == child.pid] == []
    assert child.reaped


def test_group_of_an_exited_leader_is_still_stopped(signals):
    """What an early-exiting child spawned is still stopped at shutdown (SIGTERM to its held group), promptly and only while the leader is unreaped."""
    out = io.BytesIO()
    child = start(
        "import subprocess, sys\n"
        "grandchild = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print(grandchild.pid, flush=True)\n",
        stdout=out,
    )
    grandchild = 0
    try:
        wait_for(lambda: child.relays[0].read_available() or out.getvalue().endswith(b"\n"), 10, "the grandchild's pid")
        grandchild = int(out.getvalue())
        wait_for(lambda: child.poll() is not None, 10, "the leader to exit")
        assert running(grandchild)
        started = time.monotonic()
        stop_children([child], grace=10.0)
        assert all(ours for _name, _pid, _signum, ours in signals), signals
        assert ("killpg", child.pid, signal.SIGTERM, True) in signals
        assert time.monotonic() - started < 5.0  # SIGTERM did it: no wait for the grace period
        wait_for(lambda: not running(grandchild), 10, "the grandchild to die")
    finally:
        if grandchild and running(grandchild):
            try:
                psutil.Process(grandchild).kill()
            except psutil.NoSuchProcess:
                pass
