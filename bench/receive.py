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
"""

from __future__ import annotations

import argparse
import collections
import statistics
import subprocess
import sys
import time

import zenoh

from qbfd.common.transport import free_tcp_port, open_session
from qbfd.diagnoser.service import subscribe_observations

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
        publisher = subprocess.Popen(
            [sys.executable, "-c", _PUBLISHER, endpoint, mode, str(args.messages), str(args.components), str(args.rate)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        try:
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
        finally:
            if publisher.poll() is None:
                publisher.kill()
                publisher.wait()
        subscriber.undeclare()
    finally:
        session.close()
    count = len(received)
    return receive_cpu / max(1, count), put_cpu / args.messages, count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.receive", description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=20000)
    parser.add_argument("--components", type=int, default=10)
    parser.add_argument("--rate", type=float, default=20000.0, help="puts per second")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = subprocess.Popen([sys.executable, "-m", "qbfd", "router", "--listen", endpoint],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout is not None and "listening" in router.stdout.readline()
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
