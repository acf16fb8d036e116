"""Helpers for tests with real zenoh and real processes: a router on a free port, polling, subprocesses, received estimates."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from qbfd.common.schema import Estimate, decode
from qbfd.common.transport import free_tcp_port, open_session

ROOT = Path(__file__).resolve().parents[1]


def wait_for(predicate: Callable[[], Any], timeout: float = 15.0, what: str = "condition", interval: float = 0.05) -> Any:
    """Poll ``predicate`` until it returns something truthy or the deadline passes."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)  # polling period, not synchronisation: the deadline decides
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


@contextmanager
def router() -> Iterator[str]:
    """A zenoh router opened in-process on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session("router", connect=[], listen=[endpoint])
    try:
        yield endpoint
    finally:
        session.close()


@contextmanager
def client(endpoint: str) -> Iterator[Any]:
    session = open_session("client", connect=[endpoint])
    try:
        yield session
    finally:
        session.close()


@dataclass
class Received:
    """Every estimate a client receives, with its arrival time (monotonic s): a subscriber's callback."""

    estimates: list[tuple[float, Estimate]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: Any) -> None:
        est = decode(sample.payload.to_bytes(), "estimate")
        with self.lock:
            self.estimates.append((time.monotonic(), est))

    def after(self, t: float, component: str | None = None) -> list[Estimate]:
        """Those that arrived at or after ``t``, of one component or all, in order of arrival."""
        with self.lock:
            return [e for at, e in self.estimates if at >= t and component in (None, e.component)]

    def arrivals(self, t: float) -> list[tuple[float, Estimate]]:
        with self.lock:
            return [(at, e) for at, e in self.estimates if at >= t]


@contextmanager
def qbfd_process(*args: str, env: dict[str, str] | None = None, capture: bool = False) -> Iterator[subprocess.Popen]:
    """``python -m qbfd ARGS`` as a subprocess in its own process group; stopped and reaped on exit.

    Output is discarded unless ``capture`` (then read it: a full pipe blocks the child).
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "qbfd", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE if capture else subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        env={**os.environ, **(env or {})},
    )
    try:
        yield proc
    finally:
        stop_group(proc)


def stop_group(proc: subprocess.Popen, grace: float = 5.0) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def debian_tool(binary: str, package: str) -> str:
    """The path of ``binary``; Debian's ``package`` is installed first when it is not on PATH.

    The set-up installs what a test of a real third-party program needs, so
    that it runs from a clean clone, through the installer the workload suite
    uses (:func:`qbfd.sim.workloads.base.ensure_debian`). Raises
    AssertionError (a failure, not a skip) when it cannot be had: a missing
    program must not let its test pass unseen.
    """
    from qbfd.sim.workloads.base import WorkloadError, ensure_debian

    if shutil.which(binary) is None:
        assert shutil.which("apt-get") and os.geteuid() == 0, (
            f"this test needs Debian's {package}: run as root on Debian (apt-get install {package})"
        )
    try:
        return ensure_debian(package, (binary,))
    except WorkloadError as exc:
        raise AssertionError(str(exc)) from None
