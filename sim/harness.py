"""Run a :mod:`qbfd.sim.component` as a real subprocess and watch it from outside.

Used by :mod:`qbfd.sim.measure` and by the tests. Everything here observes the
component only the way a monitor could: its stdout pipe (console lines), its
zenoh output topic (messages), and the operating system (psutil).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from bisect import bisect_left
from collections.abc import Sequence
from pathlib import Path

import zenoh

from qbfd.common.transport import free_tcp_port, make_config
from qbfd.sim.component import control_key, out_key

__all__ = ["ComponentProcess", "TopicWatch", "free_tcp_port", "loopback_endpoint", "observer_session"]



def loopback_endpoint(port: int | None = None) -> str:
    """A zenoh TCP endpoint on loopback, on a free port unless one is given."""
    return f"tcp/127.0.0.1:{free_tcp_port() if port is None else port}"


def observer_session(*, connect: str | None = None, listen: str | None = None) -> zenoh.Session:
    """A peer session for observing: connects to ``connect`` and/or listens on ``listen``."""
    # A peer, not a client: it must not give up if the component is not listening yet.
    config = make_config("peer", connect=[connect] if connect else [], listen=[listen] if listen else [])
    return zenoh.open(config)


class TopicWatch:
    """Arrival times (``time.monotonic``) of the messages on one key expression."""

    def __init__(self, session: zenoh.Session, key_expr: str):
        self._lock = threading.Lock()
        self.arrivals: list[float] = []
        self.payloads: list[bytes] = []
        self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        payload = sample.payload.to_bytes()
        with self._lock:
            self.arrivals.append(now)
            self.payloads.append(payload)

    def count(self, since: float = float("-inf"), until: float = float("inf")) -> int:
        """Messages that arrived in ``[since, until)``."""
        with self._lock:
            return bisect_left(self.arrivals, until) - bisect_left(self.arrivals, since)

    def last_arrival(self) -> float | None:
        """Arrival time of the newest message, or None."""
        with self._lock:
            return self.arrivals[-1] if self.arrivals else None

    def undeclare(self) -> None:
        """Stop receiving."""
        self._subscriber.undeclare()


class ComponentProcess:
    """A ``python -m qbfd.sim.component`` subprocess whose console lines are timestamped.

    Parameters
    ----------
    args:
        Command-line arguments of :mod:`qbfd.sim.component` (without the program).
    robot, name:
        The same names as in ``args``, to build the component's keys.
    """

    def __init__(self, args: Sequence[str], *, robot: str, name: str):
        self.robot = robot
        self.name = name
        self.command = [sys.executable, "-m", "qbfd.sim.component", *args]
        self._lock = threading.Lock()
        self.line_times: list[float] = []
        self.lines: list[str] = []
        # Time stdout reached end of file: the process (and its pipe) is gone.
        self.eof_time: float | None = None
        self._first_line = threading.Event()
        self._eof = threading.Event()
        self.proc = subprocess.Popen(
            self.command,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self._reader = threading.Thread(target=self._read_stdout, name=f"stdout-{name}", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        """Process id."""
        return self.proc.pid

    @property
    def out_key(self) -> str:
        """Key expression the component publishes on."""
        return out_key(self.robot, self.name)

    @property
    def control_key(self) -> str:
        """Key expression the component takes failure injections from."""
        return control_key(self.robot, self.name)

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            now = time.monotonic()
            with self._lock:
                self.line_times.append(now)
                self.lines.append(line.rstrip("\n"))
            self._first_line.set()
        self.eof_time = time.monotonic()
        self._eof.set()

    def wait_first_line(self, timeout: float) -> bool:
        """Wait until the component printed its first console line (it is cycling)."""
        return self._first_line.wait(timeout)

    def wait_exit(self, timeout: float) -> int | None:
        """Wait for the process to end; its return code, or None on timeout."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def line_count(self, since: float = float("-inf"), until: float = float("inf")) -> int:
        """Console lines read in ``[since, until)``."""
        with self._lock:
            return bisect_left(self.line_times, until) - bisect_left(self.line_times, since)

    def last_line_time(self) -> float | None:
        """Time the newest console line was read, or None."""
        with self._lock:
            return self.line_times[-1] if self.line_times else None

    def alive(self) -> bool:
        """Whether the process has not ended."""
        return self.proc.poll() is None

    def kill(self) -> int:
        """SIGKILL (a failed component ignores SIGTERM for its grace period); the return code."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        return self._close_stdout(5.0)

    def terminate(self, timeout: float = 5.0) -> int:
        """SIGTERM, then SIGKILL if it does not end within ``timeout``; the return code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self._close_stdout(timeout)

    def _close_stdout(self, timeout: float) -> int:
        # The reader thread sees end of file once the process is gone; then the pipe can go.
        if self._eof.wait(timeout) and self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode

    def __enter__(self) -> ComponentProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.terminate()
