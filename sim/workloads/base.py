"""Shared parts of the workload suite: installing a program, its processes, phases and load.

A *program* (one module per program beside this one) is a real third-party
server started on a free loopback port with its data under the run folder.
It knows how to talk to the server through its own protocol: one typical
request, a burst, the requests of a second operating mode, a large one-off
job, and how to provoke each failure it supports and recover from it. The
phases themselves (how long, at which rate, with which clients) are the same
for every program and live here, in :func:`run_phase`.
"""

from __future__ import annotations

import glob
import logging
import os
import random
import shutil
import signal
import subprocess
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, ClassVar

from qbfd.common.errors import QbfdError
from qbfd.common.transport import free_tcp_port

log = logging.getLogger("qbfd.workloads")

#: Healthy phases every program goes through: what a real deployment sees.
HEALTHY_PHASES = ("idle", "slow", "steady", "bursts", "spike", "mode_change", "bulk_job")
#: Failure types (the ground truth of a failure phase).
FAILURES = ("deadlock", "endless_loop", "crash", "resource_leak")
#: The ground truth of a healthy phase.
HEALTHY = "ok"

#: Requests per second of each kind of traffic (per client stream).
SLOW_RATE = 2.0
STEADY_RATE = 20.0
SPIKE_RATE = 120.0
SPIKE_STREAMS = 3
#: A client waits this long for a reply before giving up on the request.
CLIENT_TIMEOUT = 2.0


class WorkloadError(QbfdError):
    """A program could not be installed, started or driven."""


# --------------------------------------------------------------- installing
_apt_lock = threading.Lock()
_apt_updated = False


def ensure_debian(package: str, patterns: tuple[str, ...]) -> str:
    """The path of a binary of a Debian package, installing the package if it is missing.

    ``patterns`` are names on PATH or glob patterns of absolute paths (e.g.
    ``/usr/lib/postgresql/*/bin/postgres``); the first that exists wins.
    ``apt-get update`` runs once per process, before the first install.
    """
    global _apt_updated
    with _apt_lock:
        found = _find_binary(patterns)
        if found:
            return found
        if shutil.which("apt-get") is None:
            raise WorkloadError(f"{patterns[0]} is missing and there is no apt-get to install {package}")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        lock = ["-o", "DPkg::Lock::Timeout=600"]  # another process may be installing at the same time
        if not _apt_updated:
            log.info("apt-get update (to install %s)", package)
            _run_apt(["apt-get", *lock, "update"], env, package)
            _apt_updated = True
        log.info("apt-get install %s", package)
        _run_apt(["apt-get", *lock, "install", "-y", "--no-install-recommends", package], env, package)
        found = _find_binary(patterns)
        if not found:
            raise WorkloadError(f"installed {package}, but found none of {', '.join(patterns)}")
        return found


def _find_binary(patterns: tuple[str, ...]) -> str | None:
    for pattern in patterns:
        if pattern.startswith("/"):
            matches = sorted(glob.glob(pattern))
            if matches:
                return matches[-1]  # the newest version directory sorts last
        else:
            path = shutil.which(pattern)
            if path:
                return path
    return None


def _run_apt(command: list[str], env: dict[str, str], package: str) -> None:
    # a large package (a browser) takes a while on a slow mirror
    result = subprocess.run(command, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=1800)
    if result.returncode != 0:
        tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
        raise WorkloadError(f"{' '.join(command)} failed (exit {result.returncode}) for {package}: {' | '.join(tail)}")


# ---------------------------------------------------------------- processes
class Server:
    """A server process in its own process group: started, waited for, stopped and reaped."""

    def __init__(self, name: str, command: list[str], log_path: Path, **popen: object):
        self.name = name
        self.command = command
        self.log_path = log_path
        self._log = open(log_path, "ab")
        try:
            self.proc = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=popen.pop("stdout", self._log),
                stderr=popen.pop("stderr", subprocess.STDOUT),
                start_new_session=True,
                **popen,
            )
        except BaseException:
            self._log.close()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def running(self) -> bool:
        return self.proc.poll() is None

    def kill_with(self, sig: int, timeout: float = 60.0) -> None:
        """A crash by signal: send ``sig`` and reap the server once it is gone."""
        self.proc.send_signal(sig)
        self.proc.wait(timeout)

    def log_tail(self, lines: int = 3) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(text[-lines:]) or "(empty log)"

    def stop(self, grace: float = 5.0) -> None:
        """SIGTERM to the group, SIGKILL after ``grace`` s; always reaped."""
        try:
            if self.proc.poll() is None:
                _signal_group(self.proc.pid, signal.SIGTERM)
                try:
                    self.proc.wait(grace)
                except subprocess.TimeoutExpired:
                    pass
            # what is left of the group (helpers, a child the server forked) goes too
            _signal_group(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        finally:
            self._log.close()


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def wait_until(
    predicate: Callable[[], object], timeout: float, what: str, interval: float = 0.1, server: Server | None = None
) -> object:
    """Poll ``predicate`` until it returns something truthy; :class:`WorkloadError` at the deadline.

    With ``server``, a server that exits meanwhile ends the wait at once, with its log's end.
    """
    deadline = time.monotonic() + timeout
    last: object = None
    while time.monotonic() < deadline:
        if server is not None and not server.running():
            raise WorkloadError(f"{server.name} exited ({server.proc.returncode}) while waiting for {what}: "
                                f"{server.log_tail()}")
        try:
            last = predicate()
        except Exception as exc:  # not up yet: connection refused and the like
            last = exc
        if last and not isinstance(last, Exception):
            return last
        time.sleep(interval)  # polling period; the deadline decides
    raise WorkloadError(f"timed out after {timeout:g} s waiting for {what} (last: {last!r})")


def write_pidfile(path: Path, pid: int) -> None:
    """Replace the pidfile in one step, so the agent never reads half a number."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(f"{pid}\n")
    os.replace(tmp, path)


def loopback_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return free_tcp_port("127.0.0.1")


# ----------------------------------------------------------------- programs
class Client(ABC):
    """One client connection of a program's load generator (used by one thread)."""

    @abstractmethod
    def request(self, rng: random.Random) -> None:
        """One typical request of normal operation."""

    @abstractmethod
    def burst(self, rng: random.Random, n: int) -> None:
        """``n`` requests at once (pipelined where the protocol allows)."""

    @abstractmethod
    def other_mode(self, rng: random.Random) -> None:
        """One request of the second operating mode."""

    def close(self) -> None:
        """Release the connection."""


class Program(ABC):
    """A real third-party program under a workload (subclassed once per program)."""

    #: component name, trace file name, ``--programs`` value
    name: ClassVar[str]
    #: one line for the documentation: what the program is
    kind: ClassVar[str]
    #: the failure types this program's interfaces can provoke
    failures: ClassVar[tuple[str, ...]]
    #: how each failure and healthy job is provoked, for the documentation
    how: ClassVar[dict[str, str]]

    #: leaks per second of :meth:`leak_once` during a resource-leak phase
    leak_rate: ClassVar[float] = 2.0

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.pidfile = run_dir / f"{self.name}.pid"
        self.port = 0
        self._leaker: Repeater | None = None

    def leak_once(self) -> None:
        """One step of the program's resource leak (called ``leak_rate`` times a second)."""
        raise NotImplementedError(f"{self.name} has no resource leak")

    def start_leak(self) -> None:
        self.stop_leak()
        self._leaker = Repeater(f"{self.name}-leak", self.leak_rate, self.leak_once)

    def stop_leak(self) -> None:
        if self._leaker is not None:
            self._leaker.stop()
            self._leaker = None

    @classmethod
    @abstractmethod
    def setup(cls) -> None:
        """Install what the program needs (Debian packages) if it is missing."""

    @abstractmethod
    def start(self) -> None:
        """Start the program on a free loopback port and wait until it serves; write the pidfile."""

    @abstractmethod
    def stop(self) -> None:
        """Stop every process of the program (idempotent; called even after errors)."""

    def log_path(self) -> Path | None:
        """The log file the agent follows (``--log``), if the program writes one."""
        return None

    def agent_args(self) -> list[str]:
        """The agent's flags for this program (selector and log)."""
        args = ["--watch", f"{self.name}=pidfile:{self.pidfile}"]
        log_path = self.log_path()
        if log_path is not None:
            args += ["--log", f"{self.name}={log_path}"]
        return args

    @abstractmethod
    def client(self, primary: bool = False) -> Client:
        """A new client; ``primary`` is the workload's own persistent connection, if it has one."""

    @abstractmethod
    def bulk_job(self, rng: random.Random, deadline: float) -> None:
        """A large one-off job that legitimately keeps the program busy (returns when done)."""

    @abstractmethod
    def inject(self, failure: str, rng: random.Random, deadline: float) -> None:
        """Provoke ``failure`` through the program's own interfaces (returns at once).

        ``deadline`` (monotonic) is when the failure phase ends: a failure that
        the program ends by itself (a sleep of a given length) lasts until then.
        """

    @abstractmethod
    def recover(self, failure: str) -> None:
        """End the failure as an operator or supervisor would; returns once the program serves again."""


# -------------------------------------------------------------------- load
@dataclass
class LoadCounters:
    """What the load generator did, for the run's summary."""

    requests: int = 0
    errors: int = 0

    def add(self, ok: bool) -> None:
        self.requests += 1
        if not ok:
            self.errors += 1


class Stream:
    """A client thread sending requests at a steady rate until stopped or its deadline."""

    def __init__(
        self,
        program: Program,
        op: str,
        rate: float,
        deadline: float,
        rng: random.Random,
        counters: LoadCounters,
        primary: bool = False,
        burst: int = 0,
    ):
        self._stop = threading.Event()
        self._args = (program, op, rate, deadline, random.Random(rng.getrandbits(64)), counters, primary, burst)
        self.thread = threading.Thread(target=self._run, name=f"load-{program.name}-{op}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        program, op, rate, deadline, rng, counters, primary, burst = self._args
        client: Client | None = None
        period = 1.0 / rate
        next_t = time.monotonic()
        # bounded by the deadline and by a count, whatever the clock does
        for _ in range(int(rate * max(0.0, deadline - time.monotonic())) + 2):
            now = time.monotonic()
            if self._stop.is_set() or now >= deadline:
                break
            if next_t > now:
                if self._stop.wait(next_t - now):  # pacing the load, not synchronising
                    break
            next_t = max(next_t + period * rng.uniform(0.5, 1.5), time.monotonic() - period)
            try:
                if client is None:
                    client = program.client(primary)
                if op == "burst":
                    client.burst(rng, burst)
                elif op == "other_mode":
                    client.other_mode(rng)
                else:
                    client.request(rng)
                counters.add(True)
            except Exception as exc:  # a failing or restarting server: count it, reconnect next time
                counters.add(False)
                log.debug("%s %s: %s", program.name, op, exc)
                if client is not None:
                    _close_quietly(client)
                    client = None
        if client is not None:
            _close_quietly(client)

    def stop(self, timeout: float = 2 * CLIENT_TIMEOUT + 5.0) -> None:
        self._stop.set()
        self.thread.join(timeout)


class Repeater:
    """Calls ``action`` ``rate`` times a second in a thread of its own until stopped (a paced leak)."""

    def __init__(self, name: str, rate: float, action: Callable[[], None]):
        self._stop = threading.Event()
        self._period = 1.0 / rate
        self._action = action
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        for _ in range(100_000):  # bounded whatever happens to the stop request
            if self._stop.wait(self._period):  # pacing, not synchronisation
                break
            try:
                self._action()
            except Exception as exc:  # a program that does not answer: try again next time
                log.debug("%s: %s", self.thread.name, exc)

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self.thread.join(timeout)


def _close_quietly(client: Client) -> None:
    try:
        client.close()
    except Exception:
        pass


def hold(deadline: float, stop: threading.Event) -> None:
    """Keep the phase going until its deadline (or a stop request)."""
    stop.wait(max(0.0, deadline - time.monotonic()))


def run_phase(
    program: Program,
    phase: str,
    seconds: float,
    rng: random.Random,
    counters: LoadCounters,
    stop: threading.Event,
) -> None:
    """Drive ``program`` through one phase of ``seconds`` (a failure also recovers before returning)."""
    deadline = time.monotonic() + seconds
    streams: list[Stream] = []

    def stream(op: str, rate: float, primary: bool = False, burst: int = 0) -> None:
        streams.append(Stream(program, op, rate, deadline, rng, counters, primary, burst))

    try:
        if phase == "idle":
            pass  # no client sends anything
        elif phase == "slow":
            stream("request", SLOW_RATE, primary=True)
        elif phase in ("steady", "warmup"):
            stream("request", STEADY_RATE, primary=True)
        elif phase == "bursts":
            # quiet, then a burst every 3 to 8 s
            stream("burst", 1.0 / 5.0, primary=True, burst=rng.randint(200, 500))
        elif phase == "spike":
            stream("request", SPIKE_RATE, primary=True)
            for _ in range(SPIKE_STREAMS - 1):
                stream("request", SPIKE_RATE)
        elif phase == "mode_change":
            stream("other_mode", STEADY_RATE, primary=True)
        elif phase == "bulk_job":
            stream("request", SLOW_RATE)
            if not stop.is_set():
                program.bulk_job(rng, deadline)
        elif phase in FAILURES:
            # clients keep sending while the program fails
            stream("request", STEADY_RATE, primary=True)
            stream("request", STEADY_RATE / 2)
            program.inject(phase, rng, deadline)
            try:
                hold(deadline, stop)
            finally:
                program.recover(phase)
        else:
            raise WorkloadError(f"unknown phase {phase!r}")
        hold(deadline, stop)
    finally:
        for s in streams:
            s.stop()
