"""Children that cannot outlive their parent, without a fork hook."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import psutil

from qbfd.common.process import DIE_WITH_PARENT_ENV, child_env
from tests.live import ROOT, wait_for


def test_a_child_asked_to_die_with_its_parent_is_killed_when_the_parent_is():
    """A grandchild started with child_env() dies when its parent (the middle process) is SIGKILLed."""
    parent_code = textwrap.dedent(
        f"""
        import subprocess, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from qbfd.common.process import child_env
        code = "import sys; sys.path.insert(0, {str(ROOT)!r}); from common.process import die_with_parent_from_env; die_with_parent_from_env(); print('armed', flush=True); import time; time.sleep(60)"
        child = subprocess.Popen([sys.executable, "-c", code], env=child_env())
        print(child.pid, flush=True)
        time.sleep(60)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(parent.stdout.readline())
        child = psutil.Process(child_pid)
        assert parent.stdout.readline().strip() == "armed"  # the grandchild shares our pipe
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        wait_for(lambda: not child.is_running() or child.status() == psutil.STATUS_ZOMBIE, 10, "the child died too")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_child_env_names_this_process_as_the_parent():
    """The variable carries our pid and the signal, and does not touch the rest of the environment."""
    env = child_env(signal.SIGTERM, {"A": "1"})
    assert env == {"A": "1", DIE_WITH_PARENT_ENV: f"{os.getpid()}:{int(signal.SIGTERM)}"}
