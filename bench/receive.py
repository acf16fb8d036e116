"""What an observation costs on the wire: zenoh's plain publisher and subscriber next to the advanced ones.

::

    python -m qbfd.bench.receive [--messages 20000] [--components 10] [--rate 20000] [--rounds 5]

A router (``qbfd router``) and a publisher run in processes of their own;
this process subscribes to every observation, with a callback that does what
the diagnoser's does (the key as a string, the payload's bytes, a deque
append). Each round runs both pairs, one after the other, so that they
share the same machine noise:

``plain``     ``declare_publisher`` with DROP, ``declare_subscriber``: what
              agents and the diagnoser used before
``advanced``  the agent's :func:`~qbfd.agent.service.observation_publisher`
              (sequence numbers, a cache, heartbeats) and the diagnoser's
              :func:`~qbfd.diagnoser.service.subscribe_observations`
              (in-order delivery, miss detection and recovery)

CPU time is each process's own (``time.process_time``: every thread,
zenoh's included): the subscriber's per message received, the publisher's
per put, medians over rounds, and the ratio advanced / plain.

::

    python -m qbfd.bench.receive --handover [--messages 20000] [--moderate 1000] [--seconds 2] [--rounds 3]

compares instead the ways samples of the advanced subscriber reach an
asyncio loop that drains them as the diagnoser's does (a bounded deque, one
wake-up per burst, a hand-over every ``YIELD_SECONDS`` of a backlog), each
round every one of them in turn, against the same publisher:

``callback``     a Python callable: zenoh runs it on a thread of its own that
                 takes each sample from a channel
``direct``       ``handlers.Callback(..., indirect=False)``: the callable on
                 zenoh's network thread
``fifo-thread``  ``handlers.FifoChannel``: a thread blocks on ``recv`` and hands
                 the loop what ``try_recv`` then finds, in one batch (what the
                 diagnoser does)
``fifo-loop``    ``handlers.FifoChannel``: a thread blocks on ``recv`` for the first
                 sample only; the loop takes the others with ``try_recv`` until
                 the channel is empty, then the thread waits again

Each run has two phases: ``--moderate`` messages a second for ``--seconds``,
paced one by one, for the latency from the put to the loop (p50, p99: both
processes read the same monotonic clock, stamped in the payload) and the
CPU a message at that rate; then ``--messages`` put as fast as the
publisher can, for the CPU a message in a burst and the ceiling (messages
received per second from the first put to the last one taken by the loop).
Figures are medians over rounds (latency: percentiles of every round's
together), with the ratio of each to ``callback``. ``--work-us`` makes the
loop spin on each message as the engine's step would, so that the threads
handing samples over wait for the GIL as they do in the diagnoser.

On this 2-core machine, shared, ``fifo-thread`` against ``callback`` came
out at x0.88 to x1.07 the CPU a message in a burst (about 5 µs) and x0.96
to x1.13 the ceiling, round by round ceilings overlapping, with or without
100 µs of work a message; latency the same (p50 about 0.3 ms at 1,000/s).
``direct`` cost x5 the CPU and a fifth of the ceiling with an idle loop,
and holds zenoh's network thread while it waits for the GIL; ``fifo-loop``
saved nothing, and would turn a loop that falls behind into network
back-pressure instead of counted drops. Here, where the loop's work comes
from the messages themselves, the two are alike; but while the loop is busy
with work of its own (taking in a flood of new names) a callback waits for
the GIL at every sample, and ``fifo-thread`` once a batch: in the flood test
(``tests/reliability/test_floods.py``, three runs each) real estimates came
p99 0.04, 0.33 and 2.2 s late with the callback, 0.03, 0.04 and 1.04 s with
``fifo-thread``, all else the same. So the diagnoser takes its observations
as ``fifo-thread`` does.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import statistics
import struct
import subprocess
import sys
import threading
import time
from typing import Any, Iterator

import zenoh

from qbfd.common.transport import free_tcp_port, open_session
from qbfd.diagnoser.service import SWITCH_INTERVAL, YIELD_SECONDS, subscribe_observations

#: the publishing process: reads its settings from argv, says "ready", waits for a line, puts, prints its CPU time
_PUBLISHER = """
import sys, time
import zenoh
from qbfd.agent.service import observation_publisher
from qbfd.common.schema import Observation, encode
from qbfd.common.transport import open_session

endpoint, mode, messages, components, rate = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
session = open_session("client", connect=[endpoint])
keys = [f"qbfd/bench/c{i}/obs" for i in range(components)]
if mode == "advanced":
    publishers = [observation_publisher(session, key, 1.0) for key in keys]
else:
    publishers = [session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP) for key in keys]
metrics = {"cpu": 12.0, "memory": 3.0e7, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}
payloads = [encode(Observation(robot="bench", component=f"c{i}", seq=0, t=time.time(), interval=1.0, alive=True,
                               metrics=metrics)) for i in range(components)]
print("ready", flush=True)
sys.stdin.readline()
start, cpu = time.monotonic(), time.process_time()
for k in range(messages):
    publishers[k % components].put(payloads[k % components])
    if k % 100 == 99:  # paced, so that nothing is dropped on the way
        time.sleep(max(0.0, start + (k + 1) / rate - time.monotonic()))
print(time.process_time() - cpu, flush=True)
sys.stdin.readline()
session.close()
"""


@contextlib.contextmanager
def _publisher(script: str, *argv: str) -> Iterator[subprocess.Popen[str]]:
    """The publishing process, killed if it is still there when the run ends."""
    publisher = subprocess.Popen([sys.executable, "-c", script, *argv], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 text=True)
    try:
        yield publisher
    finally:
        if publisher.poll() is None:
            publisher.kill()
            publisher.wait()


def _one(endpoint: str, mode: str, args: argparse.Namespace) -> tuple[float, float, int]:
    """One run: (subscriber CPU s per message, publisher CPU s per put, messages received)."""
    received: collections.deque[tuple[str, str, bytes]] = collections.deque()

    def on_sample(sample: zenoh.Sample) -> None:
        received.append(("obs", str(sample.key_expr), sample.payload.to_bytes()))

    session = open_session("client", connect=[endpoint])
    try:
        if mode == "advanced":
            subscriber = subscribe_observations(session, on_sample)
        else:
            subscriber = session.declare_subscriber("qbfd/*/*/obs", on_sample)
        argv = (endpoint, mode, str(args.messages), str(args.components), str(args.rate))
        with _publisher(_PUBLISHER, *argv) as publisher:
            assert publisher.stdout is not None and publisher.stdin is not None
            assert publisher.stdout.readline().strip() == "ready"
            time.sleep(0.5)  # the subscriber's declaration reaches the publisher's session (a benchmark, not a test)
            cpu = time.process_time()
            publisher.stdin.write("go\n")
            publisher.stdin.flush()
            put_cpu = float(publisher.stdout.readline())
            deadline = time.monotonic() + 10.0
            while len(received) < args.messages and time.monotonic() < deadline:
                time.sleep(0.01)
            receive_cpu = time.process_time() - cpu
            publisher.stdin.write("done\n")
            publisher.stdin.flush()
            publisher.wait(10)
        subscriber.undeclare()
    finally:
        session.close()
    count = len(received)
    return receive_cpu / max(1, count), put_cpu / args.messages, count


#: the publisher of the hand-over comparison: a line "N RATE" puts N observations stamped with the monotonic clock
#: (RATE 0: as fast as it can, else paced one by one) and prints its CPU time and the seconds the puts took. The
#: agent's advanced publisher but for congestion control BLOCK: a burst then goes at the pace of the slowest of
#: router and subscriber and none of it is lost, so what the subscriber takes a second is its ceiling
_STAMPED_PUBLISHER = """
import struct, sys, time
import zenoh
from zenoh.ext import CacheConfig, MissDetectionConfig, declare_advanced_publisher
from qbfd.agent.service import HEARTBEAT, cache_samples
from qbfd.common.schema import Observation, encode
from qbfd.common.transport import open_session

endpoint, components = sys.argv[1], int(sys.argv[2])
session = open_session("client", connect=[endpoint])
publishers = [declare_advanced_publisher(session, f"qbfd/bench/c{i}/obs",
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         cache=CacheConfig(cache_samples(1.0)),
                                         sample_miss_detection=MissDetectionConfig(heartbeat=HEARTBEAT),
                                         publisher_detection=True)
              for i in range(components)]
metrics = {"cpu": 12.0, "memory": 3.0e7, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}
payloads = [encode(Observation(robot="bench", component=f"c{i}", seq=0, t=time.time(), interval=1.0, alive=True,
                               metrics=metrics)) for i in range(components)]
stamp = struct.Struct("<d").pack
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "quit":
        break
    n, rate = int(line.split()[0]), float(line.split()[1])
    start, cpu = time.monotonic(), time.process_time()
    for k in range(n):
        if rate > 0:
            time.sleep(max(0.0, start + k / rate - time.monotonic()))
        publishers[k % components].put(stamp(time.monotonic()) + payloads[k % components])
    print(time.process_time() - cpu, time.monotonic() - start, flush=True)
session.close()
"""

HANDOVERS = ("callback", "direct", "fifo-thread", "fifo-loop")
#: what a FifoChannel holds between zenoh's network thread and whoever takes from it
CHANNEL_CAPACITY = 1024
#: samples a batch hands the loop at most
BATCH = 256
_STAMP = struct.Struct("<d")


class _Intake:
    """One way of handing the advanced subscriber's samples to an asyncio loop, and the loop's drain.

    The loop side is the diagnoser's: a bounded deque of (kind, key, payload),
    a wake-up per burst, a hand-over every YIELD_SECONDS of a backlog.
    """

    def __init__(self, session: zenoh.Session, how: str, work: float = 0.0, limit: int = 100_000) -> None:
        self.how = how
        self.work = work  # s of the loop's time each message takes, as the engine's step would
        self.queue: collections.deque[tuple[str, str, bytes]] = collections.deque()
        self.limit = limit
        self.dropped = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.wake: asyncio.Event | None = None
        self.wake_pending = False
        self.taken = 0
        self.latencies: list[float] | None = None  # while a latency phase runs
        self.target = 0
        self.last_at = 0.0
        self.reached: asyncio.Future[None] | None = None
        self.handler: Any = None
        self.idle = threading.Event()  # fifo-loop: the loop found the channel empty
        self.thread: threading.Thread | None = None
        if how == "callback":
            self.subscriber = subscribe_observations(session, self.on_sample)
        elif how == "direct":
            self.subscriber = subscribe_observations(session, zenoh.handlers.Callback(self.on_sample, indirect=False))
        else:
            self.subscriber = subscribe_observations(session, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
            self.handler = self.subscriber.handler
            target = self.pump_batches if how == "fifo-thread" else self.pump_first
            self.thread = threading.Thread(target=target, daemon=True)
            self.thread.start()

    # ------------------------------------------------- zenoh's side
    def on_sample(self, sample: zenoh.Sample) -> None:
        if len(self.queue) >= self.limit:
            self.dropped += 1
            return
        self.queue.append(("obs", str(sample.key_expr), sample.payload.to_bytes()))
        self.wake_soon()

    def wake_soon(self) -> None:
        if not self.wake_pending and self.loop is not None:
            self.wake_pending = True
            try:
                self.loop.call_soon_threadsafe(self.wake_set)
            except RuntimeError:
                pass

    def wake_set(self) -> None:
        if self.wake is not None:
            self.wake.set()

    def pump_batches(self) -> None:
        recv, try_recv = self.handler.recv, self.handler.try_recv
        queue = self.queue
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared
                return
            batch = [("obs", str(sample.key_expr), sample.payload.to_bytes())]
            try:
                while len(batch) < BATCH:
                    sample = try_recv()
                    if sample is None:
                        break
                    batch.append(("obs", str(sample.key_expr), sample.payload.to_bytes()))
            except zenoh.ZError:
                pass
            room = self.limit - len(queue)
            if room < len(batch):
                self.dropped += len(batch) - max(0, room)
                batch = batch[:max(0, room)]
            queue.extend(batch)
            self.wake_soon()

    def pump_first(self) -> None:
        recv = self.handler.recv
        while True:
            try:
                sample = recv()
            except zenoh.ZError:
                return
            self.idle.clear()
            self.queue.append(("obs", str(sample.key_expr), sample.payload.to_bytes()))
            self.wake_soon()
            self.idle.wait()

    # ---------------------------------------------------- loop side
    def take(self, payload: bytes) -> None:
        self.taken += 1
        if self.latencies is not None:
            self.latencies.append(time.monotonic() - _STAMP.unpack_from(payload)[0])
        if self.work:
            until = time.perf_counter() + self.work
            while time.perf_counter() < until:
                pass
        self.last_at = time.monotonic()
        if self.taken >= self.target and self.reached is not None and not self.reached.done():
            self.reached.set_result(None)

    async def drain(self) -> None:
        assert self.wake is not None
        queue = self.queue
        while True:
            await self.wake.wait()
            self.wake.clear()
            self.wake_pending = False
            handled = 0
            since = time.monotonic()
            while queue:
                self.take(queue.popleft()[2])
                handled += 1
                if handled % 32 == 0 and time.monotonic() - since > YIELD_SECONDS:
                    await asyncio.sleep(0)
                    since = time.monotonic()
            if self.how == "fifo-loop":
                try_recv = self.handler.try_recv
                try:
                    while (sample := try_recv()) is not None:
                        str(sample.key_expr)  # what the diagnoser's intake would take of it
                        self.take(sample.payload.to_bytes())
                        handled += 1
                        if handled % 32 == 0 and time.monotonic() - since > YIELD_SECONDS:
                            await asyncio.sleep(0)
                            since = time.monotonic()
                except zenoh.ZError:
                    pass
                self.idle.set()

    def close(self) -> None:
        self.subscriber.undeclare()
        self.idle.set()
        if self.thread is not None:
            self.thread.join(5)


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float("nan")


def _handover_run(endpoint: str, how: str, args: argparse.Namespace, latencies: list[float]) -> dict[str, float]:
    """One run of one hand-over: both phases, against a publisher process of its own; its latencies (s) added to
    ``latencies``."""
    session = open_session("client", connect=[endpoint])
    intake = _Intake(session, how, args.work_us * 1e-6)
    out: dict[str, float] = {}
    try:
        with _publisher(_STAMPED_PUBLISHER, endpoint, str(args.components)) as publisher:
            assert publisher.stdout is not None and publisher.stdin is not None
            assert publisher.stdout.readline().strip() == "ready"
            time.sleep(0.5)  # the subscriber's declaration reaches the publisher's session (a benchmark, not a test)
            stdin, stdout = publisher.stdin, publisher.stdout

            async def phase(n: int, rate: float, latency: bool) -> tuple[float, float, float, int, float, float]:
                loop = asyncio.get_running_loop()
                intake.taken, intake.target, intake.last_at = 0, n, time.monotonic()
                intake.latencies = [] if latency else None
                intake.reached = loop.create_future()
                cpu, start = time.process_time(), time.monotonic()
                stdin.write(f"{n} {rate}\n")
                stdin.flush()
                try:
                    await asyncio.wait_for(asyncio.shield(intake.reached), timeout=n / max(rate, 5000.0) + 10.0)
                except asyncio.TimeoutError:
                    pass  # counted as lost; the ceiling stays the pace until the last one taken
                end = intake.last_at
                receive_cpu = time.process_time() - cpu
                put_cpu, put_seconds = (float(v) for v in (await asyncio.to_thread(stdout.readline)).split())
                return receive_cpu, end - start, put_cpu, intake.taken, put_seconds, n

            async def both() -> None:
                intake.loop = asyncio.get_running_loop()
                intake.wake = asyncio.Event()
                drain = asyncio.create_task(intake.drain())
                try:
                    cpu, _, _, taken, _, _ = await phase(int(args.moderate * args.seconds), args.moderate, True)
                    assert intake.latencies is not None
                    latencies.extend(intake.latencies)
                    out.update(moderate_cpu=cpu / max(1, taken), p99=_percentile(intake.latencies, 0.99),
                               moderate_lost=args.moderate * args.seconds - taken)
                    intake.latencies = None
                    cpu, seconds, put_cpu, taken, put_seconds, n = await phase(args.messages, 0.0, False)
                    out.update(burst_cpu=cpu / max(1, taken), ceiling=taken / seconds, put_rate=n / put_seconds,
                               burst_lost=n - taken)
                finally:
                    drain.cancel()

            asyncio.run(both())
            stdin.write("quit\n")
            stdin.flush()
            publisher.wait(10)
    finally:
        intake.close()
        session.close()
    out["dropped"] = intake.dropped
    return out


def handover(args: argparse.Namespace, endpoint: str) -> int:
    """Every hand-over in each round, in a rotating order; the medians and their ratios to ``callback``."""
    # as in the diagnoser process: how long a thread waiting for the GIL lets the loop keep it
    sys.setswitchinterval(SWITCH_INTERVAL)
    hows = tuple(args.only.split(",")) if args.only else HANDOVERS
    unknown = set(hows) - set(HANDOVERS)
    if unknown or "callback" not in hows:
        raise SystemExit(f"--only takes callback and some of {', '.join(HANDOVERS[1:])}, not {', '.join(unknown)}")
    runs: dict[str, list[dict[str, float]]] = {how: [] for how in hows}
    latencies: dict[str, list[float]] = {how: [] for how in hows}
    for r in range(args.rounds):
        order = hows[r % len(hows):] + hows[:r % len(hows)]
        for how in order:
            runs[how].append(_handover_run(endpoint, how, args, latencies[how]))
    med = {how: {k: statistics.median(run[k] for run in runs[how]) for k in runs[how][0]} for how in hows}
    for how in hows:  # percentiles of every round's latencies together: a p99 of one round is a handful
        med[how].update(p50=_percentile(latencies[how], 0.5), p99=_percentile(latencies[how], 0.99))
    base = med["callback"]
    print(f"hand-over of the advanced subscriber's samples to the loop, {args.rounds} rounds (medians; x: against "
          f"callback)\n  latency phase: {args.moderate:,.0f}/s for {args.seconds:g} s; burst: {args.messages} "
          f"messages unpaced over {args.components} keys; the loop's work {args.work_us:g} µs a message")
    print(f"  {'':<12} {'CPU/msg moderate':>18} {'CPU/msg burst':>17} {'ceiling msg/s':>19} "
          f"{'latency p50':>18} {'p99':>18}  lost per round")
    for how in hows:
        m = med[how]
        print(f"  {how:<12} {m['moderate_cpu'] * 1e6:7.2f} µs x{m['moderate_cpu'] / base['moderate_cpu']:4.2f}"
              f"  {m['burst_cpu'] * 1e6:7.2f} µs x{m['burst_cpu'] / base['burst_cpu']:4.2f}"
              f"  {m['ceiling']:10,.0f} x{m['ceiling'] / base['ceiling']:4.2f}"
              f"  {m['p50'] * 1e6:7.0f} µs x{m['p50'] / base['p50']:4.2f}"
              f"  {m['p99'] * 1e6:7.0f} µs x{m['p99'] / base['p99']:4.2f}"
              f"  {[int(run['moderate_lost'] + run['burst_lost']) for run in runs[how]]}")
    print("  round by round: ceiling msg/s; latency p99 µs")
    for how in hows:
        ceilings = ", ".join(f"{run['ceiling']:,.0f}" for run in runs[how])
        p99s = ", ".join(f"{run['p99'] * 1e6:,.0f}" for run in runs[how])
        print(f"  {how:<12} {ceilings};  {p99s}")
    put_rate = statistics.median(run["put_rate"] for v in runs.values() for run in v)
    print(f"  the publisher put the burst at {put_rate:,.0f} messages/s (median)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.receive", description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=20000)
    parser.add_argument("--components", type=int, default=10)
    parser.add_argument("--rate", type=float, default=20000.0, help="puts per second")
    parser.add_argument("--rounds", type=int, default=None, help="default 5, 3 with --handover")
    parser.add_argument("--handover", action="store_true", help="compare the hand-overs to the loop instead")
    parser.add_argument("--moderate", type=float, default=1000.0, help="--handover: the latency phase's rate, /s")
    parser.add_argument("--seconds", type=float, default=2.0, help="--handover: the latency phase's length, s")
    parser.add_argument("--only", help="--handover: callback and the others named, comma-separated")
    parser.add_argument("--work-us", type=float, default=0.0,
                        help="--handover: µs the loop spins on each message (the engine's step takes ~130)")
    args = parser.parse_args(argv)
    if args.rounds is None:
        args.rounds = 3 if args.handover else 5
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = subprocess.Popen([sys.executable, "-m", "qbfd", "router", "--listen", endpoint],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout is not None and "listening" in router.stdout.readline()
        if args.handover:
            return handover(args, endpoint)
        results: dict[str, dict[str, list[float]]] = {m: {"receive": [], "put": [], "lost": []} for m in ("plain", "advanced")}
        for _ in range(args.rounds):
            for mode in ("plain", "advanced"):
                receive, put, count = _one(endpoint, mode, args)
                results[mode]["receive"].append(receive)
                results[mode]["put"].append(put)
                results[mode]["lost"].append(args.messages - count)
    finally:
        router.terminate()
        router.wait(10)
    print(f"observations on the wire: {args.messages} per run over {args.components} keys at {args.rate:,.0f}/s, "
          f"{args.rounds} rounds (µs CPU, median)")
    for what in ("receive", "put"):
        plain, advanced = (statistics.median(results[m][what]) for m in ("plain", "advanced"))
        print(f"  {what:<8} plain {plain * 1e6:7.2f} µs   advanced {advanced * 1e6:7.2f} µs   "
              f"ratio advanced / plain x{advanced / plain:5.2f}")
    for mode in ("plain", "advanced"):
        print(f"  {mode:<8} messages not received per run: {results[mode]['lost']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
