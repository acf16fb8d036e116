"""The pipeline: the highest observation rate one diagnoser process sustains, against a subscriber that only counts.

::

    python -m qbfd.bench.pipeline [--seconds 60] [--budget 300] [--generators 2] [--quick] [--results PATH]

Everything runs on this machine, each part a process of its own: a router
(``qbfd router`` on a free loopback port), a load generator of
``--generators`` processes (each puts every n-th name: declared publishers,
session puts beyond a process's first 2,000 names, congestion control DROP,
its own timestamps) and the process measured. The generator puts valid
observations (the readings of a healthy server, :func:`qbfd.sim.fleet.readings`,
16 variants per process), every component in turn, each with its own
increasing ``seq``, an incarnation per process and ``t`` = ``time.time()``
at the put, paced every 5 ms. Every diagnoser is a fresh ``qbfd diagnoser``
with the default settings but for a warm-up of one sample (its filter steps
from the first observation on: what is measured is diagnosing, not learning
baselines) and no state file; before each trial every name is put once,
slowly, until it tracks them all. In this order:

``sustained``  offered rates over ``--components`` names (40 robots x 25):
               doubling from ``--start``, then bisecting until the highest
               passing and the lowest failing rate are within 10 %, each
               trial of ``min(10, --seconds)`` s with a diagnoser of its own;
               then the best for ``--seconds`` (if it fails, 15 % less or
               95 % of what it applied, whichever is lower, and so on while
               ``--budget`` s last, three times at least). A trial passes
               when the diagnoser's own metrics show zero sequence gaps
               (``qbfd_observation_seq_gaps_total``) and zero drops
               (``qbfd_queue_dropped_total``), every observation put was
               applied (``qbfd_observations_applied_total``, within 30 s of
               the end), its backlog (put, not applied yet) at the end was at
               most 1 s of the offered load and grew by at most 2 % of it
               over the last two thirds, and the generator delivered the
               rate. A rate that fails a short trial is tried once more
               (see :func:`attempt`);
``generator``  its own ceiling: every process putting flat out for a few
               seconds into the counting subscriber below, which counts what
               it takes of that meanwhile (its throughput, losses aside);
``counting``   the ceiling of a subscriber process whose callback only counts
               (a plain ``declare_subscriber`` of ``qbfd/*/*/obs``), searched
               the same way from twice the sustained rate, trials of
               ``min(10, --seconds)`` s: the highest rate at which it received
               every observation put. A rate the generator does not deliver
               ends the search, which then says the generator is the limit;
``half load``  half the sustained rate for ``--seconds`` through a diagnoser
               with ``publish_change = 0`` (every step published) while this
               process subscribes to every estimate: from the ``t`` stamped
               in an observation to the arrival of the first estimate of its
               robot, component and ``obs_seq``, p50 and p99; the event-loop
               lag p99 (the diagnoser's ``qbfd_event_loop_lag_seconds`` over
               the run: the upper bound of the bucket); CPU and RSS;
``memory``     one diagnoser, idle, then with each of ``--memory-sizes``
               components: every name put once at ``--memory-rate``, RSS
               once every component is tracked and has published its first
               estimate (or, should zenoh drop a few on the way, once every
               observation that arrived is handled); RSS per component =
               (RSS with N - RSS idle) / N tracked. Its
               ``republish_every`` is 600 s (see :data:`HEARTBEAT_S`) and
               ``forget_after`` 0 (a name put once is not forgotten 600 s
               later, before the last are created); ``max_components``
               (default 100,000) is raised only for a size above it.

CPU is utime + stime of the process (``/proc/PID/stat``: every thread,
zenoh's included) over the window, RSS ``VmRSS``. The figures go into the
``pipeline`` section of ``bench/results.json``, every trial with them, and
are printed as a table, the sustained rate as a ratio to the counting
subscriber's ceiling.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import msgpack

from qbfd.bench.agent import Processes, cpu_seconds, memory_mib, start_router
from qbfd.bench.results import RESULTS, record, table
from qbfd.bench.soak import histogram_p99, scrape, total
from qbfd.common.metrics import read_metric
from qbfd.common.transport import free_tcp_port
from qbfd.sim.workloads.base import WorkloadError, wait_until

#: components per robot in the names the generator puts (r0/c0 .. r0/c24, r1/c0, ...)
PER_ROBOT = 25
#: the generator's pace: it puts what is due, then sleeps this long (s)
TICK = 0.005
#: readings per generator process, taken in turn: metrics jitter from sample to sample as real ones do
VARIANTS = 16
#: names a generator process puts through declared publishers; beyond, session puts (declaring
#: publishers costs the more the more there are, and a memory run puts 100,000 names)
DECLARED = 2000
#: the rate (observations/s) at which a fresh diagnoser's components are created before a trial
CREATE_RATE = 1000.0
#: bisection stops once the highest passing and the lowest failing rate are this close (ratio)
WITHIN = 1.10
#: a failed full-length trial is run again at this share of its rate at most ...
STEP_DOWN = 0.85
#: ... at least this many times in all, whatever the budget
CONFIRMATIONS = 3
#: a trial the generator did not deliver this share of its rate for says nothing of the process measured
DELIVERED = 0.98
#: a trial passes if the backlog at the end is at most this many seconds of the offered load ...
BACKLOG_S = 1.0
#: ... and grew over the last two thirds of the trial by at most this share of the offered load (the slope
#: of a straight line fitted to it: the backlog read once a second goes up and down by a tenth of a second)
FALLING_BEHIND = 0.02
#: at most this long for what was put to be applied once the load stops (less for a short backlog)
DRAIN_S = 30.0
#: the measurement windows are read this often (s)
SAMPLE_EVERY = 1.0
#: trials while searching last at most this long (s); the confirmation and the half load last --seconds
PROBE_SECONDS = 10.0
#: the memory runs' ``republish_every`` (default 10 s): with 100,000 components the default heartbeat alone is
#: 10,000 publications/s, more than one process handles here (at 58,000 it took the whole core and creation
#: of the others stopped), so that they would never all be tracked
HEARTBEAT_S = 600.0
#: a memory run's sweep is over when nothing has arrived for this long (s)
SETTLE_S = 5.0


# ------------------------------------------------------------------ the processes of the load
def observation_prefix(robot: str, component: str, incarnation: int) -> bytes:
    """An observation's msgpack up to its metrics' value: a map of 9 entries, the last three per put."""
    return b"\x89" + b"".join(msgpack.packb(x) for x in (
        "v", 1, "robot", robot, "component", component, "alive", True, "incarnation", incarnation, "metrics"))


def interval_field(seconds: float) -> bytes:
    return msgpack.packb("interval") + msgpack.packb(seconds)


_SEQ, _T = msgpack.packb("seq"), msgpack.packb("t")


def observation_payload(prefix: bytes, metrics: bytes, interval: bytes, seq: int, t: float) -> bytes:
    """A whole observation from its prefix, packed metrics and interval (:func:`interval_field`), seq and t."""
    return prefix + metrics + interval + _SEQ + msgpack.packb(seq) + _T + msgpack.packb(t)


class _Load:
    """What one generator process puts: its share of the names, each with its own seq, at a pace set by commands.

    A thread puts; commands come from the main thread and take :attr:`busy`, which the thread holds while
    putting a batch, so that the count a command replies is exact and a pause takes effect at once.
    """

    def __init__(self, session: Any, share: int, shares: int, seed: int) -> None:
        import random

        from qbfd.sim.fleet import readings

        self.session, self.share, self.shares = session, share, shares
        rng = random.Random(seed)
        self.incarnation = rng.getrandbits(63)
        self.variants = [msgpack.packb(readings("ok", rng)[1]) for _ in range(VARIANTS)]
        self.indices: list[int] = []  # the fleet index of each name of this process
        self.prefixes: list[bytes] = []  # its payload up to the metrics' value
        self.puts: list[Callable[[bytes], Any]] = []
        self.seqs: list[int] = []
        self.declared: list[Any] = []
        self.kept: tuple[list[int], list[int], list[float]] = ([], [], [])  # index, seq, t of every put recorded
        self.recording = False
        self.sent = 0
        self.cursor = 0
        self.interval = interval_field(1.0)
        #: (since, sent then, rate, pause at): replaced whole, so that the putting thread reads one consistent pace
        self.pace: tuple[float, int, float, int | None] = (time.monotonic(), 0, 0.0, None)
        self.busy = threading.Lock()
        self.stopped = threading.Event()

    def extend(self, names: int) -> None:
        """The names become the first ``names`` of the fleet (this process's share of them)."""
        import zenoh

        drop = zenoh.CongestionControl.DROP
        for i in range(self.share + self.shares * len(self.indices), names, self.shares):
            robot, component = f"r{i // PER_ROBOT}", f"c{i % PER_ROBOT}"
            key = f"qbfd/{robot}/{component}/obs"
            if len(self.declared) < DECLARED:
                publisher = self.session.declare_publisher(key, congestion_control=drop)
                self.declared.append(publisher)
                self.puts.append(publisher.put)
            else:
                self.puts.append(lambda payload, key=key: self.session.put(key, payload, congestion_control=drop))
            self.prefixes.append(observation_prefix(robot, component, self.incarnation))
            self.seqs.append(0)
            self.indices.append(i)

    def set_rate(self, rate: float, count: int | None = None) -> None:
        """``rate`` puts/s from now on (0: paused, inf: flat out); paused again after ``count`` more."""
        if 0 < rate < math.inf:
            # each name's sampling interval at this rate, as its agent would say it
            self.interval = interval_field(min(3600.0, len(self.prefixes) / rate))
        self.pace = (time.monotonic(), self.sent, rate, None if count is None else self.sent + count)

    def run(self) -> None:
        """The putting thread, until :attr:`stopped`."""
        while not self.stopped.is_set():
            since, base, rate, pause_at = self.pace
            if rate <= 0 or not self.prefixes:
                time.sleep(TICK)  # paused: the pace of looking again
                continue
            flat_out = math.isinf(rate)
            due = self.sent + 1000 if flat_out else base + int((time.monotonic() - since) * rate)
            if pause_at is not None:
                due = min(due, pause_at)
            if due > self.sent:
                with self.busy:
                    if self.pace[0] == since:  # not changed while waiting for the lock
                        self._put_until(due)
            if not flat_out or self.sent == pause_at:
                time.sleep(TICK)  # the generator's pace

    def _put_until(self, due: int) -> None:
        prefixes, puts, seqs, indices, variants, kept = (
            self.prefixes, self.puts, self.seqs, self.indices, self.variants, self.kept)
        n, c, sent, interval, recording, now = (
            len(prefixes), self.cursor, self.sent, self.interval, self.recording, time.time)
        while sent < due:
            seq = seqs[c] + 1
            seqs[c] = seq
            t = now()
            puts[c](observation_payload(prefixes[c], variants[seq % VARIANTS], interval, seq, t))
            if recording:
                kept[0].append(indices[c])
                kept[1].append(seq)
                kept[2].append(t)
            c = c + 1 if c + 1 < n else 0
            sent += 1
        self.cursor, self.sent = c, sent

    def matched(self, timeout: float = 30.0) -> bool:
        """Whether a subscriber of the names is known here, waiting at most ``timeout`` s for one."""
        deadline = time.monotonic() + timeout
        while not self.declared[0].matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)  # polling zenoh's matching status, with a deadline
        return bool(self.declared[0].matching_status.matching)

    def save_kept(self, path: str) -> None:
        import numpy as np

        index, seq, t = self.kept
        np.savez(path, index=np.array(index, dtype=np.int64), seq=np.array(seq, dtype=np.int64),
                 t=np.array(t, dtype=np.float64))
        for column in self.kept:
            column.clear()


def _generator_main() -> None:
    """A load generator process (argv: endpoint, share, shares, names, seed); commands on stdin, one reply line each.

    ``rate R [N]``  put R observations/s from now on (0: pause, inf: flat out), pausing after N more
    ``names N``     the names are the first N of the fleet (of which this process puts its share)
    ``matched``     wait (at most 30 s) until the diagnoser's or counter's subscription reaches this process
    ``record 1|0``  keep (index, seq, t) of every put, or stop keeping them
    ``times PATH``  write what was kept to PATH (numpy .npz) and forget it
    ``count``       nothing but the reply
    ``stop``        exit

    Every reply is ``PUTS MONOTONIC [MATCHED]``: the observations put so far and when.
    """
    import zenoh

    from qbfd.common.process import die_with_parent_from_env
    from qbfd.common.transport import make_config

    die_with_parent_from_env()
    endpoint, share, shares, names, seed = sys.argv[1], *map(int, sys.argv[2:6])
    config = make_config("client", connect=[endpoint])
    # Stamped here, not by the router: the diagnoser's advanced subscriber delivers a sample without source
    # information only if its timestamp is later than the last one it delivered from the same clock, and the
    # router stamps every process's samples with one clock on several threads, so that two processes'
    # samples can leave it out of the order of their stamps and be dropped, silently (about 1 in 1,000 here).
    # With a clock of its own, each process's samples arrive in the order of their stamps, over one link.
    config.insert_json5("timestamping/enabled", "true")
    session = zenoh.open(config)
    load = _Load(session, share, shares, seed)
    load.extend(names)
    thread = threading.Thread(target=load.run, name="put", daemon=True)
    thread.start()
    print(load.sent, f"{time.monotonic():.6f}", flush=True)
    for line in sys.stdin:
        command, *values = line.split()
        if command == "stop":
            break
        extra: list[object] = []
        with load.busy:
            if command == "rate":
                load.set_rate(float(values[0]), int(values[1]) if len(values) > 1 else None)
            elif command == "names":
                load.extend(int(values[0]))
            elif command == "matched":
                extra.append(int(load.matched()))
            elif command == "record":
                load.recording = values[0] == "1"
            elif command == "times":
                load.save_kept(values[0])
            print(load.sent, f"{time.monotonic():.6f}", *extra, flush=True)
    load.stopped.set()
    thread.join()
    session.close()


def _counter_main() -> None:
    """The counting subscriber (argv: endpoint): ``count`` on stdin replies the observations received so far."""
    import itertools

    from qbfd.common.process import die_with_parent_from_env
    from qbfd.common.transport import open_session

    die_with_parent_from_env()
    session = open_session("client", connect=[sys.argv[1]])
    # next() of itertools.count is one call under the GIL, where += on a shared int could lose a count
    # between zenoh's threads; each read takes one of its own, subtracted
    ticks = itertools.count()
    subscriber = session.declare_subscriber("qbfd/*/*/obs", lambda _sample: next(ticks))
    print("ready", flush=True)
    reads = 0
    for line in sys.stdin:
        if line.strip() == "stop":
            break
        print(next(ticks) - reads, flush=True)
        reads += 1
    subscriber.undeclare()
    session.close()


def _python(entry: str, *args: object) -> list[str]:
    return [sys.executable, "-c", f"from qbfd.bench.pipeline import {entry}; {entry}()", *map(str, args)]


def _reply(proc: subprocess.Popen, what: str, timeout: float = 60.0) -> str:
    """The next line ``proc`` writes, within ``timeout`` (one reply per command: nothing is left buffered)."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    line = proc.stdout.readline() if ready else ""
    if not line:
        raise RuntimeError(f"{what} did not answer within {timeout:g} s (exit code {proc.poll()})")
    return line


class LoadGenerator:
    """The generator's processes, asked together: each puts every ``shares``-th name, at its share of the rate."""

    def __init__(self, procs: Processes, endpoint: str, shares: int, names: int, logs: Path) -> None:
        self.shares = shares
        self.names = names
        self.procs = []
        for k in range(shares):
            command = _python("_generator_main", endpoint, k, shares, names, k)
            with open(logs / f"generator-{k}.log", "ab") as log:
                self.procs.append(procs.start(f"generator-{k}", command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                              stderr=log, text=True))
        for k, proc in enumerate(self.procs):
            _reply(proc, f"generator {k}")

    def ask(self, *commands: str) -> list[list[str]]:
        """Each process its command (one for all, or one each); their replies' fields."""
        for proc, command in zip(self.procs, commands * self.shares if len(commands) == 1 else commands):
            assert proc.stdin is not None
            proc.stdin.write(command + "\n")
            proc.stdin.flush()
        return [_reply(proc, f"generator {k}").split() for k, proc in enumerate(self.procs)]

    def puts(self) -> int:
        return sum(int(r[0]) for r in self.ask("count"))

    def rate(self, rate: float, each_name_once: bool = False) -> int:
        """Put ``rate`` observations/s in all from now on (once over every name, then pause); the puts so far."""
        each = rate / self.shares
        if each_name_once:
            replies = self.ask(*(f"rate {each} {len(range(k, self.names, self.shares))}" for k in range(self.shares)))
        else:
            replies = self.ask(f"rate {each}")
        return sum(int(r[0]) for r in replies)

    def resize(self, names: int) -> None:
        self.ask(f"names {names}")
        self.names = names

    def matched(self) -> bool:
        """Whether every process sees a subscriber of its names (within 30 s)."""
        return all(r[2] == "1" for r in self.ask("matched"))

    def record(self, on: bool) -> None:
        self.ask(f"record {int(on)}")

    def times(self, folder: Path) -> dict[tuple[int, int], float]:
        """What was recorded: the time stamped in each (fleet index, seq) put."""
        import numpy as np

        paths = [folder / f"times-{k}.npz" for k in range(self.shares)]
        self.ask(*(f"times {p}" for p in paths))
        sent: dict[tuple[int, int], float] = {}
        for p in paths:
            with np.load(p) as kept:
                sent.update(zip(zip(kept["index"].tolist(), kept["seq"].tolist()), kept["t"].tolist()))
            p.unlink()
        return sent


# ------------------------------------------------------------------ the processes measured
@dataclass
class Context:
    """What every phase shares: the router, the generator, the folder of logs and configurations."""

    endpoint: str
    load: LoadGenerator
    folder: Path
    components: int
    runs: int = 0

    def config(self, name: str, **settings: float) -> Path:
        """A diagnoser configuration: the defaults but a warm-up of one sample, and ``settings``."""
        path = self.folder / f"{name}.toml"
        lines = [f"{k} = {v!r}" for k, v in {"warmup": 0.0, "warmup_min_samples": 1, **settings}.items()]
        path.write_text("[diagnoser]\n" + "\n".join(lines) + "\n")
        return path


@dataclass
class Snapshot:
    """One reading during a trial: puts so far (every process), the diagnoser's metrics and its CPU and RSS."""

    t: float
    puts: int
    metrics: dict[tuple[str, tuple], float]
    cpu: float
    rss_mib: float

    def total(self, name: str) -> float:
        return total(self.metrics, name)


@dataclass
class Diagnoser:
    proc: subprocess.Popen
    address: str
    log: Path

    def snapshot(self, load: LoadGenerator) -> Snapshot:
        puts = load.puts()  # first: what was put is then at least what the metrics can show applied
        return Snapshot(time.monotonic(), puts, scrape(self.address), cpu_seconds(self.proc.pid),
                        memory_mib(self.proc.pid)[0])

    def metric(self, name: str) -> float:
        return read_metric(self.address, name)

    def log_tail(self) -> str:
        try:
            return " | ".join(self.log.read_text(errors="replace").strip().splitlines()[-3:])
        except OSError:
            return "(no log)"


@contextmanager
def diagnoser(ctx: Context, config: Path) -> Iterator[Diagnoser]:
    """A fresh ``qbfd diagnoser`` whose observations reach it (the generator's publishers see its subscription)."""
    ctx.runs += 1
    name = f"diagnoser-{ctx.runs}"
    procs = Processes(ctx.folder)
    try:
        address = f"127.0.0.1:{free_tcp_port()}"
        proc = procs.qbfd(name, "diagnoser", "--connect", ctx.endpoint, "--config", str(config), "--no-state",
                          "--metrics", address, "--log-level", "WARNING")
        found = Diagnoser(proc, address, ctx.folder / f"{name}.log")
        wait_until(lambda: proc.poll() is not None or read_metric(address, "qbfd_components") >= 0, 60,
                   f"the metrics of {name}")
        if proc.poll() is not None:
            raise RuntimeError(f"{name} exited with {proc.returncode}: {found.log_tail()}")
        if not ctx.load.matched():
            raise RuntimeError(f"the generator's publishers did not see {name}'s subscription within 30 s")
        yield found
    finally:
        procs.stop()


def _create(ctx: Context, d: Diagnoser, names: int) -> None:
    """Every name put once, slowly, until the diagnoser tracks them all and has handled what it was sent."""
    for _ in range(3):  # an observation put before the subscription was complete is put again in the next round
        ctx.load.rate(CREATE_RATE, each_name_once=True)
        try:
            wait_until(lambda: d.metric("qbfd_components") >= names and d.metric("qbfd_queue_depth") == 0,
                       10 + 3 * names / CREATE_RATE, f"{names} components")
            return
        except WorkloadError:
            continue
    raise RuntimeError(f"the diagnoser tracks {d.metric('qbfd_components'):.0f} of {names} components: {d.log_tail()}")


def _window(ctx: Context, d: Diagnoser, rate: float, seconds: float) -> tuple[list[Snapshot], int, float]:
    """The offered rate for ``seconds``, read every SAMPLE_EVERY s; (snapshots, puts when paused, drain s)."""
    samples = [d.snapshot(ctx.load)]
    ctx.load.rate(rate)
    end = samples[0].t + seconds
    while (now := time.monotonic()) < end:
        time.sleep(min(SAMPLE_EVERY, end - now))  # the reading pace of the measurement window
        samples.append(d.snapshot(ctx.load))
    paused = ctx.load.rate(0)
    stopped = time.monotonic()
    target = samples[0].total("qbfd_observations_applied_total") + paused - samples[0].puts
    # twice as long as the backlog takes at the offered rate: an observation lost on the way never comes
    left = target - samples[-1].total("qbfd_observations_applied_total")
    try:
        wait_until(lambda: d.metric("qbfd_observations_applied_total") >= target,
                   min(DRAIN_S, 2.0 + 2.0 * left / rate), "the backlog")
        drain = time.monotonic() - stopped
    except WorkloadError:
        drain = math.inf
    return samples, paused, drain


def sustain(ctx: Context, rate: float, seconds: float, config: Path) -> dict[str, Any]:
    """One trial of a fresh diagnoser at ``rate``: the figures, and whether it sustained the rate."""
    with diagnoser(ctx, config) as d:
        _create(ctx, d, ctx.components)
        samples, paused, drain = _window(ctx, d, rate, seconds)
        applied_end = d.metric("qbfd_observations_applied_total")
    first, last = samples[0], samples[-1]
    span = last.t - first.t
    put = paused - first.puts

    def applied_by(s: Snapshot) -> float:
        return s.total("qbfd_observations_applied_total") - first.total("qbfd_observations_applied_total")

    def backlog(s: Snapshot) -> float:
        return (s.puts - first.puts) - applied_by(s)

    third = next(s for s in samples if s.t >= first.t + span / 3)
    two_thirds = next(s for s in samples if s.t >= first.t + 2 * span / 3)
    later = [s for s in samples if s.t >= third.t]
    applied = applied_end - first.total("qbfd_observations_applied_total")
    figures = {
        "rate": rate,
        "seconds": span,
        "offered_per_s": (last.puts - first.puts) / span,
        "applied_per_s": applied_by(last) / span,
        "put": put,
        "applied": applied,
        "seq_gaps": last.total("qbfd_observation_seq_gaps_total"),
        "dropped": last.total("qbfd_queue_dropped_total"),
        # applied against put over the last third: below 1 while the backlog grows
        "keep_up_last_third": (applied_by(last) - applied_by(two_thirds)) / max(1, last.puts - two_thirds.puts),
        "backlog_end_s": backlog(last) / rate,
        "backlog_growth_s": (backlog(last) - backlog(third)) / rate,
        "backlog_slope": _slope([s.t for s in later], [backlog(s) / rate for s in later]),
        "drain_s": drain,
        "cpu_cores": (last.cpu - first.cpu) / span,
        "rss_mib": last.rss_mib,
        "loop_lag_p99_s": histogram_p99(first.metrics, last.metrics, "qbfd_event_loop_lag_seconds"),
    }
    figures["cpu_us_per_observation"] = 1e6 * (last.cpu - first.cpu) / max(1.0, applied)
    why = []
    if figures["offered_per_s"] < DELIVERED * rate:
        why.append("generator")  # not a verdict on the diagnoser: the rate was not offered
    if figures["seq_gaps"] or figures["dropped"]:
        why.append("lost")
    if applied < put:
        why.append("not applied")
    if figures["backlog_end_s"] > BACKLOG_S or figures["backlog_slope"] > FALLING_BEHIND:
        why.append("backlog")
    figures["passed"] = not why
    figures["why"] = why
    return figures


def _slope(x: list[float], y: list[float]) -> float:
    """The least-squares slope of y over x (0 for fewer than two points)."""
    n = len(x)
    if n < 2:
        return 0.0
    mx, my = sum(x) / n, sum(y) / n
    spread = sum((a - mx) ** 2 for a in x)
    return sum((a - mx) * (b - my) for a, b in zip(x, y)) / spread if spread else 0.0


@contextmanager
def counter(ctx: Context) -> Iterator[subprocess.Popen]:
    procs = Processes(ctx.folder)
    try:
        with open(ctx.folder / "counter.log", "ab") as log:
            proc = procs.start("counter", _python("_counter_main", ctx.endpoint),
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True)
        _reply(proc, "the counting subscriber")
        if not ctx.load.matched():
            raise RuntimeError("the generator's publishers did not see the counting subscriber within 30 s")
        yield proc
    finally:
        procs.stop()


def _counted(proc: subprocess.Popen) -> int:
    assert proc.stdin is not None
    proc.stdin.write("count\n")
    proc.stdin.flush()
    return int(_reply(proc, "the counting subscriber"))


def count(ctx: Context, proc: subprocess.Popen, rate: float, seconds: float) -> dict[str, Any]:
    """One trial of the counting subscriber at ``rate`` (inf: the generator flat out)."""
    received0, start = _counted(proc), time.monotonic()
    put0 = ctx.load.rate(rate)
    end = start + seconds
    while (now := time.monotonic()) < end:
        time.sleep(min(SAMPLE_EVERY, end - now))  # the length of the trial
    paused = ctx.load.rate(0)
    span = time.monotonic() - start
    put = paused - put0
    try:
        wait_until(lambda: _counted(proc) - received0 >= put, 2.0, "the counting subscriber")
    except WorkloadError:
        pass
    received = _counted(proc) - received0
    figures = {"rate": rate, "seconds": span, "offered_per_s": put / span, "received_per_s": received / span,
               "put": put, "lost": put - received}
    why = []
    if not math.isinf(rate) and figures["offered_per_s"] < DELIVERED * rate:
        why.append("generator")
    if received < put:
        why.append("lost")
    figures["passed"] = not why
    figures["why"] = why
    return figures


# ------------------------------------------------------------------ the search
@dataclass
class Search:
    """Doubling from a start rate until a trial fails, then bisecting, while a deadline allows."""

    trial: Callable[[float], dict[str, Any]]
    deadline: float
    trials: list[dict[str, Any]] = field(default_factory=list)
    passed: float | None = None  # the highest rate that passed
    failed: float | None = None  # the lowest rate that failed
    generator_limited: bool = False

    def run(self, start: float, ceiling: float = math.inf, log: Callable[[str], None] = print) -> "Search":
        rate = start
        while time.monotonic() < self.deadline:
            figures = attempt(self.trial, rate, self.trials, log)
            if figures["passed"]:
                self.passed = rate
            else:
                self.failed = rate if self.failed is None else min(self.failed, rate)
                if "generator" in figures["why"]:
                    self.generator_limited = True
            if self.failed is None:
                if rate >= ceiling:
                    self.generator_limited = True
                    break
                rate = min(2 * rate, ceiling)
            elif self.passed is None:
                rate = _nice(rate / 2)
                if rate < 10:
                    break
            elif self.failed / self.passed <= WITHIN:
                break
            else:
                rate = _nice(math.sqrt(self.passed * self.failed))
        return self


def _verdict(figures: dict[str, Any]) -> str:
    return "passed" if figures["passed"] else f"failed ({', '.join(figures['why'])})"


def attempt(trial: Callable[[float], dict[str, Any]], rate: float, trials: list[dict[str, Any]],
            log: Callable[[str], None]) -> dict[str, Any]:
    """A trial at ``rate``, and a second one if the first lost or fell behind: the rate passes if either does.

    On this shared machine another process can hold both cores for a tenth of a second, long enough for
    zenoh to drop (congestion control DROP) what a process would otherwise have taken; a rate the
    process cannot sustain fails twice. A rate the generator did not deliver is not tried again.
    """
    for k in (1, 2):
        figures = trial(rate)
        figures["attempt"] = k
        trials.append(figures)
        log(f"  {rate:>9,.0f}/s: {_verdict(figures)}")
        if figures["passed"] or "generator" in figures["why"]:
            break
    return figures


def _nice(rate: float) -> float:
    """``rate`` to two significant digits: the rates tried read as round numbers."""
    if rate <= 0 or math.isinf(rate):
        return rate
    step = 10 ** (math.floor(math.log10(rate)) - 1)
    return round(rate / step) * step


# ------------------------------------------------------------------ the half load and memory
def half_load(ctx: Context, rate: float, seconds: float) -> dict[str, Any]:
    """Obs→estimate latency, loop lag, CPU and RSS at ``rate``, every step published."""
    import numpy as np

    from qbfd.common import keys
    from qbfd.common.transport import open_session

    heard: list[tuple[bytes, float]] = []
    session = open_session("client", connect=[ctx.endpoint])
    try:
        subscriber = session.declare_subscriber(
            keys.ALL_ESTIMATES, lambda sample: heard.append((sample.payload.to_bytes(), time.time())))
        with diagnoser(ctx, ctx.config("every-step", publish_change=0.0)) as d:
            _create(ctx, d, ctx.components)
            ctx.load.record(True)
            samples, paused, drain = _window(ctx, d, rate, seconds)
            ctx.load.record(False)
            sent = ctx.load.times(ctx.folder)
            # every observation was applied, so its estimate was put: until each has arrived, or 5 s
            try:
                wait_until(lambda: len(_matched(heard, sent)) >= len(sent), 5.0, "the last estimates", interval=0.5)
            except WorkloadError:
                pass
        subscriber.undeclare()
    finally:
        session.close()
    first, last = samples[0], samples[-1]
    span = last.t - first.t
    latencies = np.array(sorted(_matched(heard, sent).values()))
    figures = {
        "rate": rate,
        "seconds": span,
        "offered_per_s": (last.puts - first.puts) / span,
        "observations": len(sent),
        "matched": len(latencies),
        "latency_p50_s": float(np.percentile(latencies, 50)) if len(latencies) else None,
        "latency_p99_s": float(np.percentile(latencies, 99)) if len(latencies) else None,
        "latency_max_s": float(latencies[-1]) if len(latencies) else None,
        "loop_lag_p99_s": histogram_p99(first.metrics, last.metrics, "qbfd_event_loop_lag_seconds"),
        "seq_gaps": last.total("qbfd_observation_seq_gaps_total"),
        "dropped": last.total("qbfd_queue_dropped_total"),
        "drain_s": drain,
        "cpu_cores": (last.cpu - first.cpu) / span,
        "rss_mib": last.rss_mib,
    }
    return figures


def _matched(heard: list[tuple[bytes, float]], sent: dict[tuple[int, int], float]) -> dict[tuple[int, int], float]:
    """Seconds from each recorded put to the first estimate of its robot, component and obs_seq."""
    first: dict[tuple[int, int], float] = {}
    for payload, at in list(heard):  # a copy: zenoh's thread may append meanwhile
        est = msgpack.unpackb(payload)
        seq = est.get("obs_seq")
        robot, component = est.get("robot", ""), est.get("component", "")
        if seq is None or not robot.startswith("r") or not component.startswith("c"):
            continue
        key = (int(robot[1:]) * PER_ROBOT + int(component[1:]), seq)
        if key in sent and key not in first:
            first[key] = at - sent[key]
    return first


def memory(ctx: Context, sizes: list[int], rate: float) -> dict[str, Any]:
    """RSS of one diagnoser idle, then with each of ``sizes`` components, every name put once at ``rate``."""
    from qbfd.diagnoser.config import ServiceSettings

    limit = ServiceSettings.model_fields["max_components"].default
    # every name is put once: nothing must be forgotten for want of evidence (forget_after, 600 s) while the
    # last of 100,000 are created
    settings: dict[str, float] = {"republish_every": HEARTBEAT_S, "forget_after": 0.0}
    if max(sizes) > limit:
        settings["max_components"] = max(sizes)
    rows = []
    with diagnoser(ctx, ctx.config("memory", **settings)) as d:
        # idle once its loop has run for a second: its lag probe has fired four times
        wait_until(lambda: d.metric("qbfd_event_loop_lag_seconds_count") >= 4, 30, "the idle diagnoser's loop")
        idle = memory_mib(d.proc.pid)[0]
        before = ctx.load.puts()
        for n in sizes:
            ctx.load.resize(n)
            start, cpu = time.monotonic(), cpu_seconds(d.proc.pid)
            # once over every name, then nothing: the names not tracked yet wait behind any observation of a
            # known one, so a second round before the first is done would only hold their creation back
            swept = ctx.load.rate(rate, each_name_once=True) + n
            try:
                wait_until(_settled(d, ctx.load, swept, n), 60 + max(3 * n / rate, n / 100), f"{n:,} components",
                           interval=0.5)
                settled = True
            except WorkloadError:
                settled = False  # recorded as far as it got: the figures of the sizes before stay
            took = time.monotonic() - start
            rss = memory_mib(d.proc.pid)[0]
            tracked = int(d.metric("qbfd_components"))
            rows.append({"components": n, "tracked": tracked, "complete": tracked >= n, "rss_mib": rss,
                         "rss_kib_per_component": 1024 * (rss - idle) / max(1, tracked),
                         "observations_per_component": d.metric("qbfd_observations_applied_total") / max(1, tracked),
                         "lost": ctx.load.puts() - before - d.metric("qbfd_observations_received_total"),
                         "seconds_to_all": took, "cpu_cores": (cpu_seconds(d.proc.pid) - cpu) / took})
            if not settled:
                break
    return {"rate": rate, "idle_rss_mib": idle, "settings": settings,
            "max_components": settings.get("max_components", limit), "sizes": rows}


def _settled(d: Diagnoser, load: LoadGenerator, swept: int, names: int) -> Callable[[], bool]:
    """Whether the diagnoser tracks ``names`` components, or has handled all that reached it of a finished sweep.

    The first estimate of a component is published at its first observation, so every component tracked
    has published once its queue is empty. An observation zenoh dropped on the way (DROP: a few in 100,000
    while the loop is busy) leaves its name untracked: once nothing has arrived for SETTLE_S s after the
    sweep, what is tracked is measured.
    """
    last = [-1.0, time.monotonic()]  # observations received, and since when

    def check() -> bool:
        if d.metric("qbfd_queue_depth") or load.puts() < swept:
            return False
        if d.metric("qbfd_components") >= names:
            return True
        received = d.metric("qbfd_observations_received_total")
        if received != last[0]:
            last[:] = [received, time.monotonic()]
        return time.monotonic() - last[1] >= SETTLE_S

    return check


# ------------------------------------------------------------------ the run
def run(args: argparse.Namespace, log: Callable[[str], None] = print) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="qbfd-pipeline-") as tmp:
        folder = Path(tmp)
        procs = Processes(folder)
        try:
            endpoint = start_router(procs)
            load = LoadGenerator(procs, endpoint, args.generators, args.components, folder)
            ctx = Context(endpoint, load, folder, args.components)
            return _phases(ctx, args, log)
        finally:
            procs.stop()


def _phases(ctx: Context, args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    started = time.monotonic()
    probe = min(PROBE_SECONDS, args.seconds)
    config = ctx.config("default")
    log(f"sustained: trials of {probe:g} s over {args.components:,} components, then {args.seconds:g} s")
    search = Search(lambda rate: sustain(ctx, rate, probe, config), started + args.budget).run(args.start, log=log)
    confirmations: list[dict[str, Any]] = []
    rate = search.passed
    # one attempt a rate: a long run that fails steps down at once; past the budget, a few more so that the
    # half load has a rate
    while rate is not None and (time.monotonic() < started + args.budget or len(confirmations) < CONFIRMATIONS):
        figures = sustain(ctx, rate, args.seconds, config)
        confirmations.append(figures)
        log(f"  {rate:>9,.0f}/s for {args.seconds:g} s: {_verdict(figures)}")
        if figures["passed"]:
            break
        # what it applied meanwhile says where it keeps up, when that is lower than a step down
        rate = _nice(min(rate * STEP_DOWN, 0.95 * figures["applied_per_s"]))
    confirmed = next((f for f in confirmations if f["passed"]), None)
    sustained = confirmed["rate"] if confirmed else None

    log("generator flat out, and the counting subscriber")
    with counter(ctx) as proc:
        flat_out = count(ctx, proc, math.inf, probe / 2)
        log(f"  generator ceiling {flat_out['offered_per_s']:,.0f}/s ({flat_out['received_per_s']:,.0f}/s counted)")
        counting = Search(lambda rate: count(ctx, proc, rate, probe), time.monotonic() + args.budget / 2)
        ceiling = _nice(flat_out["offered_per_s"])
        counting.run(min(ceiling, _nice(2 * (sustained or search.passed or args.start))), ceiling=ceiling, log=log)

    half = None
    if sustained:
        log(f"half load: {sustained / 2:,.0f}/s for {args.seconds:g} s, every step published")
        half = half_load(ctx, sustained / 2, args.seconds)
    log(f"memory: {', '.join(f'{n:,}' for n in args.memory_sizes)} components at {args.memory_rate:,.0f}/s")
    mem = memory(ctx, args.memory_sizes, args.memory_rate)
    return {
        "cpus": os.cpu_count(),
        "generators": args.generators,
        "components": args.components,
        "seconds": args.seconds,
        "probe_seconds": probe,
        "sustained_per_s": sustained,
        "sustained": confirmed,
        "search": {"passed": search.passed, "failed": search.failed, "generator_limited": search.generator_limited,
                   "trials": search.trials, "confirmations": confirmations},
        "generator_ceiling_per_s": flat_out["offered_per_s"],
        "generator_flat_out": flat_out,
        "counting_ceiling_per_s": counting.passed,
        "counting_generator_limited": counting.generator_limited,
        "counting": {"passed": counting.passed, "failed": counting.failed, "trials": counting.trials},
        "sustained_vs_counting": sustained / counting.passed if sustained and counting.passed else None,
        "counting_throughput_per_s": flat_out["received_per_s"],
        "sustained_vs_counting_throughput": sustained / flat_out["received_per_s"] if sustained else None,
        "half_load": half,
        "memory": mem,
        "run_seconds": time.monotonic() - started,
    }


def report(data: dict[str, Any], path: Path) -> None:
    s, half, mem = data["sustained"], data["half_load"], data["memory"]

    def ms(value: float | None) -> str:
        return "-" if value is None else f"{1000 * value:.1f} ms"

    limit = " (the generator's limit: at least)" if data["counting_generator_limited"] else ""
    ratio = data["sustained_vs_counting"]
    rows = [["measure", "figure"],
            ["sustained by one diagnoser (obs/s)", data["sustained_per_s"] or "none confirmed"],
            ["counting subscriber ceiling (obs/s)", f"{data['counting_ceiling_per_s'] or 0:,.0f}{limit}"],
            ["ratio diagnoser / counting", f"{ratio:.3f}" if ratio else "-"],
            ["counted while the generator ran flat out (obs/s)", data["counting_throughput_per_s"]],
            ["generator ceiling, flat out (puts/s)", data["generator_ceiling_per_s"]]]
    if s:
        rows += [["  at the sustained rate: CPU (cores)", s["cpu_cores"]],
                 ["  CPU per observation (µs)", s["cpu_us_per_observation"]],
                 ["  RSS (MiB)", s["rss_mib"]],
                 ["  event-loop lag p99", f"<= {ms(s['loop_lag_p99_s'])}"]]
    if half:
        rows += [[f"half load ({half['rate']:,.0f}/s): obs→estimate p50 / p99",
                  f"{ms(half['latency_p50_s'])} / {ms(half['latency_p99_s'])} "
                  f"({half['matched']:,} of {half['observations']:,} matched)"],
                 ["  event-loop lag p99", f"<= {ms(half['loop_lag_p99_s'])}"],
                 ["  CPU (cores) / RSS (MiB)", f"{half['cpu_cores']:.2f} / {half['rss_mib']:.0f}"]]
    rows.append(["idle diagnoser RSS (MiB)", mem["idle_rss_mib"]])
    for row in mem["sizes"]:
        short = "" if row["complete"] else f" ({row['tracked']:,} tracked: {row['lost']:,.0f} lost on the way)"
        rows.append([f"{row['components']:,} components: RSS (MiB) / per component (KiB)",
                     f"{row['rss_mib']:.0f} / {row['rss_kib_per_component']:.1f}{short}"])
    print(f"the pipeline on {data['cpus']} CPUs: {data['generators']} generator processes, "
          f"{data['components']:,} components, trials of {data['probe_seconds']:g} s then {data['seconds']:g} s")
    print(table(rows))
    print(f"figures in {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.pipeline", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="the confirmation and the half load (default 60)")
    parser.add_argument("--budget", type=float, default=300.0,
                        help=f"seconds the search and its confirmations may take (at least {CONFIRMATIONS} "
                             "confirmations run, unless one passes first)")
    parser.add_argument("--components", type=int, default=1000, help="names the rate is spread over (default 1,000)")
    parser.add_argument("--start", type=float, default=1000.0, help="the first rate tried, observations/s")
    parser.add_argument("--generators", type=int, default=max(2, os.cpu_count() or 2), help="load generator processes")
    parser.add_argument("--memory-sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--memory-rate", type=float, default=500.0,
                        help="observations/s of the memory runs (about what a diagnoser creates components at here)")
    parser.add_argument("--quick", action="store_true", help="a smoke test: small counts, trials of a few seconds")
    parser.add_argument("--results", type=Path, default=RESULTS, help="the results file (default bench/results.json)")
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds, args.budget, args.components, args.start = 3.0, 20.0, 100, 500.0
        args.memory_sizes, args.memory_rate = [500, 2000], 1000.0
    data = run(args)
    path = record("pipeline", data, args.results)
    report(data, path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
