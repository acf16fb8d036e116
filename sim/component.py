"""A simulated robot software component whose failures are real.

The component is an ordinary process that behaves like a node of a modular
robot system, so that qbfd can observe it from outside exactly as it would
observe a real one (paper, section IV-A: CPU, memory, threads, message rate,
console output rate; no help from the component)::

    python -m qbfd.sim.component --robot R --name NAME [--listen-from UPSTREAM]
        --rate HZ --threads N --work-ms MS [--print-every K]
        (--connect ENDPOINT | --listen ENDPOINT) [--fail-at SECONDS:KIND]

Normal operation
----------------
One *cycle* thread runs at ``--rate`` Hz. Each cycle it releases ``--threads``
worker threads, each of which burns ``--work-ms / --threads`` milliseconds of
its own CPU time in a pure-Python loop (measured with ``time.thread_time``,
so the CPU a cycle costs does not depend on how loaded the machine is), waits
for them, then publishes one message on ``sim/<robot>/<name>/out`` (zenoh,
congestion control DROP) and, every ``--print-every`` cycles, prints one line
to stdout (flushed). A cycle that overruns its period is not made up for: the
rate drops instead of bursting.

The message is 24 bytes, ``struct`` format ``<QdQ``: cycle number, wall-clock
time (s), number of upstream messages received so far. With ``--listen-from
UPSTREAM`` the component subscribes to ``sim/<robot>/<UPSTREAM>/out``.

stdout carries only the console lines, so that counting stdout lines counts
console output. Lifecycle notes (ready, injection, shutdown) go to stderr.

Threads: the main thread (it only handles signals), the cycle thread, the
``--threads`` workers, and zenoh's own runtime threads.

Zenoh: with ``--connect ENDPOINT`` (e.g. ``tcp/127.0.0.1:7447``) the session
is a client of that router or peer; otherwise it is a peer listening on
``--listen ENDPOINT``. Multicast scouting is always off.

Failures
--------
A failure is injected by a put on ``sim/<robot>/<name>/control`` whose payload
is one of the words below (UTF-8, surrounding white space ignored), by a
signal, or after a delay with ``--fail-at SECONDS:KIND`` (seconds after the
first cycle). The cycle thread acts on it at the start of its next cycle, so
the failure starts within one period of the injection, in the code that does
the processing, as a real one would.

``deadlock`` (signal SIGUSR1)
    A real lock-order deadlock. The cycle thread takes the state lock, worker
    0 takes the output lock, then each asks for the other's lock; the
    remaining workers finish their share of the cycle and block on the state
    lock. The interleaving that makes a lock-order inversion deadlock is
    forced with a rendezvous of all these threads between the first and the
    second acquisitions, so that the deadlock is certain instead of
    probable. CPU drops to about zero, no message is published and nothing
    is printed again; the process and all its threads stay.
``endless_loop`` (signal SIGUSR2)
    The cycle thread enters a tight pure-Python loop and never publishes or
    prints again; the process uses about 100 % of one core (the GIL caps a
    pure-Python loop at one core).
``crash`` (signal SIGQUIT)
    The cycle thread calls ``os.abort()``: the process dies of SIGABRT
    (``Popen.returncode == -6``). The core-file limit is set to 0 at start so
    that a crash writes no core file. SIGQUIT was chosen because its usual
    meaning is already "quit abnormally".

A failure is permanent: recovery is a restart of the process by whoever
supervises it. A failure injected into a component that has already failed
has no effect: a deadlocked or looping cycle thread never reads it again.

Shutdown
--------
SIGTERM or SIGINT in normal operation stops the threads, closes the zenoh
session and exits with status 0. If the cycle thread does not stop within
``SHUTDOWN_GRACE_S`` (it is deadlocked or looping), the process dies of the
signal it received (default action), as an unresponsive process would.

What these states look like from outside on the development machine is
measured by :mod:`qbfd.sim.measure` and recorded in ``sim/fixtures/process_states.json``.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import signal
import struct
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from qbfd.common.process import die_with_parent_from_env
from qbfd.common.transport import make_config

__all__ = [
    "FAILURE_KINDS",
    "FAILURE_SIGNALS",
    "MESSAGE_FORMAT",
    "SHUTDOWN_GRACE_S",
    "Component",
    "ComponentConfig",
    "burn_cpu",
    "control_key",
    "main",
    "out_key",
    "parse_args",
    "session_config",
]

FAILURE_KINDS = ("deadlock", "endless_loop", "crash")

#: Signals that inject a failure without zenoh.
FAILURE_SIGNALS = {
    signal.SIGUSR1: "deadlock",
    signal.SIGUSR2: "endless_loop",
    signal.SIGQUIT: "crash",
}

#: Wire format of one published message: cycle, wall time (s), upstream messages received.
MESSAGE_FORMAT = "<QdQ"

#: How long a stop request waits for the cycle thread before the process dies of the signal.
SHUTDOWN_GRACE_S = 2.0

_NAME_RE = re.compile(r"[A-Za-z0-9_.-]+")


def out_key(robot: str, name: str) -> str:
    """Key expression a component publishes its output on."""
    return f"sim/{robot}/{name}/out"


def control_key(robot: str, name: str) -> str:
    """Key expression a component takes failure injections from."""
    return f"sim/{robot}/{name}/control"


def session_config(
    *, connect: str | None = None, listen: str | None = None
) -> zenoh.Config:
    """Zenoh configuration: client of ``connect`` if given, else peer on ``listen``.

    Built by :func:`common.transport.make_config`, so multicast scouting is
    off as for every qbfd session: a session only talks to the endpoints it
    is given.
    """
    if connect:
        return make_config("client", connect=[connect], listen=[])
    return make_config("peer", connect=[], listen=[listen] if listen else [])


def burn_cpu(seconds: float) -> int:
    """Spin a pure-Python loop until the calling thread has used ``seconds`` of CPU."""
    end = time.thread_time() + seconds
    acc = 0
    while time.thread_time() < end:
        # Enough arithmetic between clock reads that the clock is not the work.
        for i in range(200):
            acc += i * i
    return acc


def _spin_forever() -> None:
    """The endless loop: pure Python, no I/O, no sleep, no exit."""
    n = 0
    while True:
        n += 1


@dataclass(frozen=True)
class ComponentConfig:
    """Everything a component needs, validated at construction."""

    robot: str
    name: str
    rate_hz: float
    threads: int
    work_ms: float
    print_every: int = 1
    listen_from: str | None = None
    connect: str | None = None
    listen: str | None = None
    fail_at: tuple[float, str] | None = None

    def __post_init__(self) -> None:
        for field, value in (("robot", self.robot), ("name", self.name), ("listen_from", self.listen_from)):
            if value is not None and not _NAME_RE.fullmatch(value):
                raise ValueError(f"{field}={value!r}: must match {_NAME_RE.pattern}")
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz={self.rate_hz!r}: must be > 0")
        if self.threads < 1:
            raise ValueError(f"threads={self.threads!r}: must be >= 1")
        if not self.work_ms >= 0:
            raise ValueError(f"work_ms={self.work_ms!r}: must be >= 0")
        if self.print_every < 1:
            raise ValueError(f"print_every={self.print_every!r}: must be >= 1")
        if (self.connect is None) == (self.listen is None):
            raise ValueError("exactly one of connect and listen must be given")
        if self.fail_at is not None:
            delay, kind = self.fail_at
            if not delay >= 0 or kind not in FAILURE_KINDS:
                raise ValueError(f"fail_at={self.fail_at!r}: must be (seconds >= 0, one of {FAILURE_KINDS})")


class Component:
    """One running component: its zenoh session, cycle thread and workers.

    Construction opens nothing; :meth:`start` opens the session and starts
    the threads, :meth:`stop` undoes it when the component is healthy.
    """

    def __init__(self, config: ComponentConfig):
        self.config = config
        self.period_s = 1.0 / config.rate_hz
        # CPU time each worker burns per cycle.
        self.share_s = config.work_ms / 1000.0 / config.threads
        # Failure the cycle thread acts on at its next cycle (None: healthy).
        self.requested_failure: str | None = None
        # Failure of the cycle in progress, read by the workers after the start barrier.
        self._cycle_failure: str | None = None
        self._stop = threading.Event()
        # Cycle thread plus workers meet here to start and to finish a cycle.
        self._start_barrier = threading.Barrier(config.threads + 1)
        self._done_barrier = threading.Barrier(config.threads + 1)
        # The two locks whose acquisition order the deadlock inverts.
        self._state_lock = threading.Lock()
        self._output_lock = threading.Lock()
        # Forces the deadlocking interleaving: every processing thread meets
        # here once the cycle thread and worker 0 each hold their first lock.
        self._deadlock_rendezvous = threading.Barrier(config.threads + 1)
        # Never taken by the processing threads, so a deadlock cannot block zenoh's callback.
        self._upstream_lock = threading.Lock()
        self.upstream_received = 0
        self.cycles = 0
        self.failed_unexpectedly = False
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._subscribers: list[zenoh.Subscriber] = []
        self._cycle_thread: threading.Thread | None = None
        self._workers: list[threading.Thread] = []
        self._fail_timer: threading.Timer | None = None

    # -- failure injection ---------------------------------------------------

    def inject(self, kind: str) -> None:
        """Ask the cycle thread to fail with ``kind`` at its next cycle."""
        if kind not in FAILURE_KINDS:
            raise ValueError(f"failure kind {kind!r}: must be one of {FAILURE_KINDS}")
        _note(f"injecting {kind}")
        self.requested_failure = kind

    def _on_control(self, sample: zenoh.Sample) -> None:
        word = sample.payload.to_bytes().decode("utf-8", "replace").strip()
        try:
            self.inject(word)
        except ValueError as exc:
            _note(f"ignored control message: {exc}")

    def _on_upstream(self, sample: zenoh.Sample) -> None:
        with self._upstream_lock:
            self.upstream_received += 1

    # -- lifecycle -------------------------------------------------------------

    def start(self) -> None:
        """Open the session, declare publisher and subscribers, start the threads."""
        cfg = self.config
        self._session = zenoh.open(session_config(connect=cfg.connect, listen=cfg.listen))
        self._publisher = self._session.declare_publisher(
            out_key(cfg.robot, cfg.name), congestion_control=zenoh.CongestionControl.DROP
        )
        self._subscribers.append(
            self._session.declare_subscriber(control_key(cfg.robot, cfg.name), self._on_control)
        )
        if cfg.listen_from is not None:
            self._subscribers.append(
                self._session.declare_subscriber(out_key(cfg.robot, cfg.listen_from), self._on_upstream)
            )
        self._workers = [
            threading.Thread(target=self._worker, args=(i,), name=f"worker-{i}", daemon=True)
            for i in range(cfg.threads)
        ]
        for worker in self._workers:
            worker.start()
        self._cycle_thread = threading.Thread(target=self._cycle_loop, name="cycle", daemon=True)
        self._cycle_thread.start()
        if cfg.fail_at is not None:
            delay, kind = cfg.fail_at
            self._fail_timer = threading.Timer(delay, self.inject, args=(kind,))
            self._fail_timer.daemon = True
            self._fail_timer.start()
        _note(f"ready: {out_key(cfg.robot, cfg.name)} at {cfg.rate_hz:g} Hz, {cfg.threads} worker(s)")

    def request_stop(self) -> None:
        """Tell the cycle thread to stop after its current cycle (signal-safe)."""
        self._stop.set()

    def wait_stop_requested(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for a stop request."""
        return self._stop.wait(timeout)

    def stop(self, grace_s: float = SHUTDOWN_GRACE_S) -> bool:
        """Stop threads and close the session; False if the cycle thread did not stop."""
        self._stop.set()
        if self._fail_timer is not None:
            self._fail_timer.cancel()
        if self._cycle_thread is not None:
            self._cycle_thread.join(grace_s)
            if self._cycle_thread.is_alive():
                return False
        # Workers wait at a barrier; breaking it releases them.
        self._start_barrier.abort()
        self._done_barrier.abort()
        for worker in self._workers:
            worker.join(grace_s)
        if self._session is not None:
            self._session.close()
        return True

    # -- threads ---------------------------------------------------------------

    def _cycle_loop(self) -> None:
        try:
            next_t = time.monotonic()
            while not self._stop.is_set():
                self._cycle()
                next_t += self.period_s
                now = time.monotonic()
                if next_t < now:
                    # Overrun: drop the missed cycles instead of bursting.
                    next_t = now
                if self._stop.wait(next_t - now):
                    break
        except threading.BrokenBarrierError:
            pass  # stop() broke the barriers while a cycle was in progress
        except Exception:
            traceback.print_exc()
            self.failed_unexpectedly = True
            self._stop.set()

    def _cycle(self) -> None:
        failure = self.requested_failure
        if failure == "crash":
            os.abort()
        if failure == "endless_loop":
            _spin_forever()
        self._cycle_failure = failure
        self._start_barrier.wait()
        if failure == "deadlock":
            self._deadlock_cycle_side()
        self._done_barrier.wait()
        with self._state_lock, self._output_lock:
            self.cycles += 1
            seq = self.cycles
            with self._upstream_lock:
                upstream = self.upstream_received
        self._publisher.put(struct.pack(MESSAGE_FORMAT, seq, time.time(), upstream))
        if seq % self.config.print_every == 0:
            print(
                f"{time.time():.3f} {self.config.robot}/{self.config.name} cycle={seq} upstream={upstream}",
                flush=True,
            )

    def _worker(self, index: int) -> None:
        while True:
            try:
                self._start_barrier.wait()
            except threading.BrokenBarrierError:
                return
            if self._cycle_failure == "deadlock":
                if index == 0:
                    self._deadlock_worker_side()
                burn_cpu(self.share_s)
                self._deadlock_rendezvous.wait()
                self._state_lock.acquire()  # held forever by the deadlocked cycle thread
            burn_cpu(self.share_s)
            try:
                self._done_barrier.wait()
            except threading.BrokenBarrierError:
                return

    def _deadlock_cycle_side(self) -> None:
        self._state_lock.acquire()
        self._deadlock_rendezvous.wait()
        self._output_lock.acquire()  # held by worker 0, which waits for the state lock

    def _deadlock_worker_side(self) -> None:
        self._output_lock.acquire()
        self._deadlock_rendezvous.wait()
        self._state_lock.acquire()  # held by the cycle thread, which waits for the output lock


def _note(text: str) -> None:
    print(f"sim.component[{os.getpid()}]: {text}", file=sys.stderr, flush=True)


def _parse_fail_at(text: str) -> tuple[float, str]:
    seconds, sep, kind = text.partition(":")
    try:
        delay = float(seconds)
    except ValueError:
        delay = float("nan")
    if not sep or not delay >= 0 or kind not in FAILURE_KINDS:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected SECONDS:KIND with SECONDS >= 0 and KIND one of {', '.join(FAILURE_KINDS)}"
        )
    return delay, kind


def parse_args(argv: Sequence[str] | None = None) -> ComponentConfig:
    """Parse the command line into a validated :class:`ComponentConfig`."""
    parser = argparse.ArgumentParser(
        prog="python -m qbfd.sim.component",
        description="A simulated robot software component with injectable failures.",
    )
    add = parser.add_argument
    add("--robot", required=True, help="robot name (one key chunk)")
    add("--name", required=True, help="component name (one key chunk)")
    add("--listen-from", metavar="UPSTREAM_NAME", help="subscribe to sim/<robot>/<UPSTREAM_NAME>/out")
    add("--rate", type=float, required=True, metavar="HZ", help="cycles (messages) per second")
    add("--threads", type=int, required=True, metavar="N", help="worker threads sharing the work")
    add("--work-ms", type=float, required=True, metavar="MS", help="CPU time of one cycle's work, in total")
    add("--print-every", type=int, default=1, metavar="K", help="print a console line every K cycles (default 1)")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--connect", metavar="ENDPOINT", help="client mode: connect to this router or peer")
    mode.add_argument("--listen", metavar="ENDPOINT", help="peer mode: listen on this endpoint")
    add("--fail-at", type=_parse_fail_at, metavar="SECONDS:KIND",
        help=f"inject a failure ({', '.join(FAILURE_KINDS)}) SECONDS after start")
    args = parser.parse_args(argv)
    try:
        return ComponentConfig(
            robot=args.robot,
            name=args.name,
            rate_hz=args.rate,
            threads=args.threads,
            work_ms=args.work_ms,
            print_every=args.print_every,
            listen_from=args.listen_from,
            connect=args.connect,
            listen=args.listen,
            fail_at=args.fail_at,
        )
    except ValueError as exc:
        parser.error(str(exc))


def main(argv: Sequence[str] | None = None) -> int:
    """Run a component until SIGTERM or SIGINT; return the exit status."""
    die_with_parent_from_env()  # a supervising robot may ask its components to die with it
    config = parse_args(argv)
    # A crash is part of the experiment: it must not leave core files behind.
    resource.setrlimit(resource.RLIMIT_CORE, (0, resource.getrlimit(resource.RLIMIT_CORE)[1]))
    component = Component(config)
    stop_signal: list[int] = []

    def on_stop(signum: int, _frame: object) -> None:
        stop_signal.append(signum)
        component.request_stop()

    def on_failure(signum: int, _frame: object) -> None:
        component.inject(FAILURE_SIGNALS[signum])

    handled = {signal.SIGTERM, signal.SIGINT, *FAILURE_SIGNALS}
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    for signum in FAILURE_SIGNALS:
        signal.signal(signum, on_failure)

    # Threads inherit the signal mask. Blocked in every thread but this one
    # (zenoh's included), a signal is delivered here, where it interrupts the
    # wait below at once instead of waiting for its timeout.
    signal.pthread_sigmask(signal.SIG_BLOCK, handled)
    try:
        component.start()
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, handled)
    while not component.wait_stop_requested(0.5):
        pass
    if component.stop():
        _note("stopped")
        return 1 if component.failed_unexpectedly else 0
    signum = stop_signal[0] if stop_signal else signal.SIGTERM
    _note(f"cycle thread did not stop within {SHUTDOWN_GRACE_S:g} s; dying of {signal.Signals(signum).name}")
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)
    return 128 + signum  # not reached: the default action ends the process


if __name__ == "__main__":
    sys.exit(main())
