"""Measure what one component-sample costs the agent, next to a psutil baseline.

::

    python -m qbfd.agent.bench [--processes 20] [--threads 4] [--rounds 300] [--agent-seconds 20]

Starts ``--processes`` sleeping processes (each with ``--threads`` threads
asleep and a loopback TCP listener, like a small server) and, round after
round, samples
every one of them with each method in turn, so that all methods share the
same machine noise. CPU time is the process's own (``time.process_time``:
user + system of every thread, zenoh's included), reported per
component-sample as the median over rounds, with the 10th and 90th
percentiles:

``psutil oneshot``   the baseline of the project's measurements: cpu_percent,
                     memory_info, num_threads, num_fds, num_ctx_switches,
                     io_counters, in one ``oneshot()``
``agent /proc, before`` :meth:`ProcessWatch.sample` without the wait evidence
                     (``wait_evidence=False``): what a sample cost before it
``agent /proc``      :meth:`ProcessWatch.sample`: the agent's reads and rates,
                     with the threads' states, context switches and sockets
``pread floor``      ``os.pread`` of ``stat`` and of each thread's
                     ``schedstat``, kept open, nothing parsed: the floor of
                     what a fast check reads
``fast check``       :meth:`ProcessWatch.quick_reading` and
                     :meth:`FastCheck.check`: what a fast check between
                     samples costs (:mod:`qbfd.agent.fastcheck`)
``agent, no put``    :meth:`Agent.sample` with a put that does nothing
``agent sample``     :meth:`Agent.sample`: the above, the rate policy, a
                     validated Observation, msgpack, and a DROP put through
                     a client session to a router (in another process) with
                     a subscriber: the real path

followed by the ratios of the medians of per-round ratios: the wait
evidence's share (with / without), each against psutil, and the fast check
against a full reading and against its floor.

Rounds back to back find the caches warm; in an agent a check comes a
period after the last, and costs about twice as much. So, last, two real
agents (``python -m qbfd.agent``, defaults) watch the same processes for
``--agent-seconds``, side by side, fast checks on and off: their whole
CPU per second (zenoh's threads included), the difference per process
and check, and the ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import psutil

from qbfd.agent.config import AgentConfig
from qbfd.agent.fastcheck import FastCheck, FastPolicy
from qbfd.agent.procfs import Procfs
from qbfd.agent.sampler import ProcessWatch
from qbfd.agent.selector import Selector, resolve
from qbfd.agent.service import Agent
from qbfd.agent.sockets import TcpTables
from qbfd.common.transport import free_tcp_port, open_session


_ROUTER = """
import sys, threading, time
from qbfd.common.transport import open_session
count = [0]
lock = threading.Lock()
def on_sample(_sample):
    with lock:
        count[0] += 1
with open_session("router", connect=[], listen=[sys.argv[1]]) as router:
    subscriber = router.declare_subscriber("qbfd/bench/**", on_sample)
    print("ready", flush=True)
    sys.stdin.read()
    time.sleep(0.5)  # let the last observations in flight arrive
    print(count[0], flush=True)
    subscriber.undeclare()
"""


_SLEEPER = """
import socket, sys, threading, time
listener = socket.socket()
listener.bind(("127.0.0.1", 0))
listener.listen()
for _ in range(int(sys.argv[1]) - 1):
    threading.Thread(target=time.sleep, args=(600,), daemon=True).start()
time.sleep(600)
"""


class _NoPublisher:
    def put(self, _payload: bytes) -> None:
        pass


def _psutil_baseline(processes: list[psutil.Process]) -> None:
    for process in processes:
        with process.oneshot():
            process.cpu_percent()
            process.memory_info()
            process.num_threads()
            process.num_fds()
            process.num_ctx_switches()
            process.io_counters()


def _percentiles(values: list[float]) -> tuple[float, float, float]:
    ordered = sorted(values)
    low = ordered[len(ordered) // 10]
    high = ordered[(len(ordered) * 9) // 10]
    return low, statistics.median(ordered), high


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.agent.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=20, help="sleeping processes sampled per round")
    parser.add_argument("--threads", type=int, default=4, help="threads per sleeping process")
    parser.add_argument("--rounds", type=int, default=300, help="rounds per method")
    parser.add_argument("--agent-seconds", type=float, default=20.0,
                        help="seconds two real agents are measured, fast checks on and off (0: not)")
    args = parser.parse_args(argv)
    for flag, value in (("--processes", args.processes), ("--threads", args.threads), ("--rounds", args.rounds)):
        if value < 1:
            parser.error(f"{flag} must be at least 1, got {value}")
    if not args.agent_seconds >= 0:
        parser.error(f"--agent-seconds must be >= 0, got {args.agent_seconds}")

    sleepers = [
        subprocess.Popen([sys.executable, "-c", _SLEEPER, str(args.threads)]) for _ in range(args.processes)
    ]
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    # the router (and its subscriber) run in a process of their own, so that
    # only the agent's side of a put is in this process's CPU time
    router = subprocess.Popen(
        [sys.executable, "-c", _ROUTER, endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert router.stdout is not None and router.stdin is not None
        router.stdout.readline()  # "ready"
        with open_session("client", connect=[endpoint]) as session:
            procfs = Procfs()
            # every sleeper runs all its threads before it is sampled
            deadline = time.monotonic() + 30
            while any(procfs.stat(p.pid).threads < args.threads for p in sleepers) and time.monotonic() < deadline:
                time.sleep(0.05)

            def watches_of(wait_evidence: bool) -> list[ProcessWatch]:
                tables = TcpTables()  # shared by one method's watches, as in an agent
                return [
                    ProcessWatch(
                        f"c{i}", (lambda s=Selector.parse(f"pid:{p.pid}"): resolve(s, procfs)), procfs,
                        wait_evidence=wait_evidence, tcp_tables=tables,
                    )
                    for i, p in enumerate(sleepers)
                ]

            watches, watches_before = watches_of(True), watches_of(False)
            config = AgentConfig.model_validate(
                {
                    "robot": "bench",
                    "components": {f"c{i}": {"watch": f"pid:{p.pid}"} for i, p in enumerate(sleepers)},
                }
            )
            agent = Agent(config, session)
            agent.start()
            agent.prime()
            processes = [psutil.Process(p.pid) for p in sleepers]
            # the files a fast check reads, kept open: the floor of its cost
            floor_fds = []
            for p in sleepers:
                floor_fds.append(os.open(f"/proc/{p.pid}/stat", os.O_RDONLY | os.O_CLOEXEC))
                for tid in os.listdir(f"/proc/{p.pid}/task"):
                    floor_fds.append(os.open(f"/proc/{p.pid}/task/{tid}/schedstat", os.O_RDONLY | os.O_CLOEXEC))

            def pread_floor() -> None:
                for fd in floor_fds:
                    os.pread(fd, 4096, 0)

            # each watch's fast check compares with an observation of its own
            checks = [FastCheck() for _ in watches]
            start = time.monotonic()
            for watch, check in zip(watches, checks):
                alive, metrics = watch.sample(start)
                check.published(alive, metrics)

            def fast_check() -> None:
                now = time.monotonic()
                for watch, check in zip(watches, checks):
                    check.check(watch.quick_reading(now))
            _psutil_baseline(processes)  # first cpu_percent() call only primes

            def proc_sampler(group: list[ProcessWatch]):
                def sample_all() -> None:
                    now = time.monotonic()
                    for watch in group:
                        watch.sample(now)

                return sample_all

            # the same agent with a put that does nothing: what zenoh's share is
            quiet = Agent(config, session)
            for component in quiet.components:
                component.publisher = _NoPublisher()  # type: ignore[assignment]
            quiet.prime()

            def agent_sample_unpublished() -> None:
                now = time.monotonic()
                for component in quiet.components:
                    quiet.sample(component, now)

            def agent_sample() -> None:
                now = time.monotonic()
                for component in agent.components:
                    agent.sample(component, now)

            methods = {
                "psutil oneshot": lambda: _psutil_baseline(processes),
                "agent /proc, before": proc_sampler(watches_before),
                "agent /proc": proc_sampler(watches),
                "pread floor": pread_floor,
                "fast check": fast_check,
                "agent, no put": agent_sample_unpublished,
                "agent sample": agent_sample,
            }
            for method in methods.values():
                method()  # opens the files, lists threads and sockets: start-up, not a sample
            costs: dict[str, list[float]] = {name: [] for name in methods}
            for _ in range(args.rounds):
                for name, method in methods.items():
                    start = time.process_time()
                    method()
                    costs[name].append((time.process_time() - start) / args.processes * 1e6)
            agent.close()
            for watch in watches + watches_before:
                watch.close()
            for fd in floor_fds:
                os.close(fd)
            for component in quiet.components:
                component.publisher = None
            quiet.close()
        agent_cpu = _whole_agents(endpoint, sleepers, args.agent_seconds) if args.agent_seconds > 0 else None
        received = router.communicate("", timeout=30)[0].strip()
    finally:
        if router.poll() is None:
            router.kill()
        router.wait()
        for sleeper in sleepers:
            sleeper.kill()
            sleeper.wait()
    print(
        f"CPU per component-sample, µs ({args.processes} processes of {args.threads} threads"
        f" x {args.rounds} rounds, median [p10, p90]):"
    )
    for name, values in costs.items():
        low, median, high = _percentiles(values)
        print(f"  {name:<21} {median:7.1f}  [{low:.1f}, {high:.1f}]")
    print(f"  (observations received through the router: {received})")
    print("Ratios, median of the per-round ratios [p10, p90]:")
    for top, bottom in (
        ("agent /proc", "agent /proc, before"),
        ("agent /proc", "psutil oneshot"),
        ("agent /proc, before", "psutil oneshot"),
        ("agent sample", "psutil oneshot"),
        ("fast check", "agent /proc"),
        ("fast check", "pread floor"),
        ("fast check", "psutil oneshot"),
    ):
        ratios = [a / b for a, b in zip(costs[top], costs[bottom]) if b > 0]
        low, median, high = _percentiles(ratios)
        print(f"  {top + ' / ' + bottom:<40} {median:5.2f}  [{low:.2f}, {high:.2f}]")
    if agent_cpu is not None:
        on, off = agent_cpu
        per_check = (on - off) / (args.processes / FastPolicy().period) * 1e3
        print(f"Whole agents, {args.agent_seconds:g} s side by side, ms of CPU per s for {args.processes} processes:")
        print(f"  fast checks on {on:.2f}, off {off:.2f}: on / off {on / off:.2f};"
              f" {per_check:.1f} µs per process and check")
    return 0


def _whole_agents(endpoint: str, sleepers: list[subprocess.Popen], seconds: float) -> tuple[float, float]:
    """CPU (ms per s) of two real agents watching ``sleepers`` side by side: fast checks on (default), off."""
    watches = [arg for i, p in enumerate(sleepers) for arg in ("--watch", f"c{i}=pid:{p.pid}")]
    agents = [
        subprocess.Popen(
            [sys.executable, "-m", "qbfd.agent", "--connect", endpoint, "--robot", robot, *fast, *watches, "-q"],
        )
        for robot, fast in (("bench_fast_on", ()), ("bench_fast_off", ("--fast-check", "0")))
    ]
    try:
        time.sleep(5.0)  # start-up (imports, zenoh, the first samples) is not the steady cost
        processes = [psutil.Process(a.pid) for a in agents]
        before = [sum(p.cpu_times()[:2]) for p in processes]
        time.sleep(seconds)  # what is measured is the agents' own CPU over this time
        on, off = (
            (sum(p.cpu_times()[:2]) - start) / seconds * 1e3 for p, start in zip(processes, before)
        )
    finally:
        for agent in agents:
            agent.terminate()
            agent.wait(timeout=15)
    return on, off


if __name__ == "__main__":
    sys.exit(main())
