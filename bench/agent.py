"""CPU per monitored process per sample and RSS of a real ``qbfd agent``, next to Debian's process-exporter and a bare /proc floor.

::

    python -m qbfd.bench.agent [--counts 1 10 100] [--seconds 60] [--threads 4] [--profile-seconds 30] [--quick]

For each count N, N real processes are started (each a small server:
``--threads`` threads, one of them waking at 10 Hz to do a little work, the
others asleep, and a loopback TCP listener), and these monitors watch exactly
those N processes at 1 Hz, all at the same time, over the same window of
``--seconds``:

``qbfd agent``             ``python -m qbfd agent --min-interval 1 --max-interval 1``,
                           fast checks at their default period (0.25 s),
                           publishing through a real router (``qbfd router``,
                           another process) to a subscriber that counts
``qbfd agent, no fast``    the same with ``--fast-check 0``
``process-exporter``       Debian's ``prometheus-process-exporter`` with its
                           package's defaults (per-thread metrics and smaps on),
                           one group per process (a ``cmdline`` matcher on a
                           marker argument of each), scraped at 1 Hz by a
                           small scraper of ours (a kept-alive HTTP connection,
                           the page read whole)
``process-exporter, lean`` the same with ``-threads=false -gather-smaps=false``:
                           the least it can be asked to read
``floor``                  a Python process that ``os.pread`` s ``/proc/<pid>/stat``
                           and ``status`` of each process once a second,
                           through descriptors kept open, and parses nothing

The CPU of each monitor is utime + stime of its ``/proc/<pid>/stat`` (every
thread, zenoh's and Go's included) over the window, divided by the samples it
took in it: observations received for an agent (one per process and sample),
scrapes x N for an exporter, rounds x N for the floor. ``cpu_clock_us`` is the
same from the process's CPU clock (``clock_gettime`` of the process, ns
resolution), which tells where 10 ms clock ticks are too coarse (the floor
moves a few ticks a minute). RSS is ``VmRSS`` (and its peak ``VmHWM``) at the
end of the window. Ratios are of the per-sample CPU: agent / exporter (the
target is at most 1), agent / floor, exporter / floor; ``ratios`` from the
ticks, ``ratios_clock`` from the clocks (the table's "vs floor"). ``marginal``
is what one more process costs, from the difference between the two largest
counts; ``threads_cpu_s`` splits the agent's CPU by thread (the Python loop
on the main thread against zenoh's runtime).

At the smallest and the largest count, after the window, ``py-spy record``
(the venv's, when installed) samples the agent with fast checks for
``--profile-seconds`` (not pausing it): where its Python time goes, the
functions most often on top of the stack and the share of samples in which
each of the agent's own functions was anywhere on it (raw output in
``--profile-out``).

Everything is written into the ``agent`` section of ``bench/results.json``
(:mod:`qbfd.bench.results`), and printed as a table.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import http.client
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from qbfd.bench.results import RESULTS, record, table
from qbfd.sim.workloads.base import wait_until
from qbfd.common.process import child_env
from qbfd.common.transport import free_tcp_port, open_session

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
TARGETS = {"agent_vs_exporter": 1.0, "rss_mib": 60.0}
EXPORTER_PACKAGE = "prometheus-process-exporter"
#: the marker argument of every watched process: ``qbfd-bench-watched=<tag>-<i>``
MARKER = "qbfd-bench-watched"

# A small server: a listener, threads asleep, one thread doing a little work
# at 10 Hz (so that cpu, switches and schedstat move as a live component's
# do). It exits when its parent does.
_WATCHED = """
import os, socket, sys, threading, time
parent = os.getppid()
listener = socket.socket()
listener.bind(("127.0.0.1", 0))
listener.listen()
def work():
    while os.getppid() == parent:
        time.sleep(0.1)
        sum(i * i for i in range(300))
    os._exit(0)
for _ in range(int(sys.argv[1]) - 2):
    threading.Thread(target=time.sleep, args=(3600,), daemon=True).start()
threading.Thread(target=work, daemon=True).start()
time.sleep(3600)
"""

# The floor: pread of stat and status of every pid once a second, on a grid,
# through descriptors opened once. One line on stdout per round; a line on
# stdin stops it.
_FLOOR = """
import os, select, sys, time
fds = [os.open(f"/proc/{pid}/{name}", os.O_RDONLY | os.O_CLOEXEC)
       for pid in sys.argv[1].split(",") for name in ("stat", "status")]
next_t = time.monotonic()
while not select.select([sys.stdin], [], [], max(0.0, next_t - time.monotonic()))[0]:
    for fd in fds:
        os.pread(fd, 4096, 0)
    print(".", flush=True)
    next_t += 1.0
"""


# ------------------------------------------------------------------ /proc of a monitor
def cpu_seconds(pid: int) -> float:
    """utime + stime of ``/proc/<pid>/stat``, every thread of the process, in seconds (clock ticks)."""
    with open(f"/proc/{pid}/stat", "rb") as f:
        fields = f.read().rsplit(b")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # fields 14 and 15 of stat(5)


def cpu_clock(pid: int) -> float:
    """The process's CPU clock (all its threads, ns resolution), in seconds: utime + stime without the ticks."""
    return time.clock_gettime(((~pid) << 3) | 2)  # CPUCLOCK_SCHED of the process, as clock_getcpuclockid(3) makes it


def memory_mib(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of the process in MiB."""
    found = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                found[line.split(":")[0]] = int(line.split()[1]) / 1024
    return found["VmRSS"], found["VmHWM"]


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of each thread of the process so far, summed by kind: its main thread, zenoh's, the others."""
    kinds: dict[str, float] = collections.defaultdict(float)
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat", "rb") as f:
                head, tail = f.read().rsplit(b")", 1)
        except OSError:
            continue  # exited meanwhile
        fields = tail.split()
        comm = head.split(b"(", 1)[1].decode(errors="replace")
        if tid == str(pid):
            kind = "main thread"
        elif comm.startswith(("rx-", "tx-", "net-", "acc-", "app-")):
            kind = "zenoh runtime"  # the names of zenoh's tokio worker pools
        else:
            kind = f"other ({comm})"
        kinds[kind] += (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    return dict(kinds)


# ------------------------------------------------------------------ helpers shared with bench.detection
def debian_binary(package: str, binary: str) -> str:
    """The path of ``binary``, Debian's ``package`` installed first when missing (as the workload suite does)."""
    from qbfd.sim.workloads.base import WorkloadError, ensure_debian

    try:
        return ensure_debian(package, (binary,))
    except WorkloadError as exc:
        raise SystemExit(f"this benchmark needs Debian's {package}: {exc}") from None


def port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


class Processes:
    """Child processes, each in its own process group; all terminated, then killed, by :meth:`stop`."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, command: Sequence[str], **popen: Any) -> subprocess.Popen:
        if "stdout" not in popen:
            popen["stdout"] = open(self.logs / f"{name}.log", "ab")
            popen.setdefault("stderr", subprocess.STDOUT)
        proc = subprocess.Popen(list(command), stdin=popen.pop("stdin", subprocess.DEVNULL), start_new_session=True,
                                env=popen.pop("env", child_env(signal.SIGKILL)), **popen)
        if hasattr(popen["stdout"], "close"):
            popen["stdout"].close()  # the child holds its own
        self.procs.append(proc)
        return proc

    def qbfd(self, name: str, *args: str) -> subprocess.Popen:
        """``python -m qbfd ARGS``, dying with this process (the kernel's parent-death signal)."""
        return self.start(name, [sys.executable, "-m", "qbfd", *args])

    def stop(self, grace: float = 5.0) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for proc in reversed(self.procs):
            try:
                proc.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # the group, so nothing it started survives
            proc.wait()
        self.procs.clear()


def start_router(procs: Processes) -> str:
    """``qbfd router`` on a free loopback port, in a process of its own; its endpoint once it accepts connections."""
    port = free_tcp_port()
    router = procs.qbfd("router", "router", "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING")
    wait_until(lambda: router.poll() is not None or port_open(port), 30, "the router")
    if router.poll() is not None:
        raise RuntimeError(f"qbfd router exited with {router.returncode}; see {procs.logs / 'router.log'}")
    return f"tcp/127.0.0.1:{port}"


@dataclass
class Exporter:
    """Debian's process-exporter on a free loopback port with one group per process (a context of ``procs``).

    ``regex`` is matched on each process's command line; its named group
    ``name`` names the process's group.
    """

    binary: str
    regex: str
    workdir: Path
    flags: tuple[str, ...] = ()
    port: int = field(default_factory=free_tcp_port)
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/metrics"

    def start(self, procs: Processes, name: str) -> "Exporter":
        config = self.workdir / f"{name}.yml"
        # YAML is a superset of JSON
        config.write_text(json.dumps({"process_names": [{"name": "{{.Matches.name}}", "cmdline": [self.regex]}]}))
        self.proc = procs.start(name, [self.binary, f"-config.path={config}",
                                       f"-web.listen-address=127.0.0.1:{self.port}", *self.flags])
        return self

    def groups(self) -> dict[str, float]:
        """num_procs of every group on the page now (empty while it does not answer)."""
        try:
            page = _get(self.url)
        except OSError:
            return {}
        found = {}
        for line in page.splitlines():
            if line.startswith("namedprocess_namegroup_num_procs{"):
                labels, value = line.rsplit(" ", 1)
                found[labels.split('groupname="', 1)[1].split('"', 1)[0]] = float(value)
        return found


def _get(url: str) -> str:
    with urllib.request.urlopen(url, timeout=5) as response:
        return response.read().decode()


class Scraper(threading.Thread):
    """Scrapes each URL once a second on a fixed grid, as Prometheus would, over a kept-alive connection."""

    def __init__(self, urls: Sequence[str], period: float = 1.0):
        super().__init__(name="scraper", daemon=True)
        self.urls = list(urls)
        self.period = period
        self.scrapes = {url: 0 for url in self.urls}
        self.failures = {url: 0 for url in self.urls}
        self._halt = threading.Event()

    def run(self) -> None:
        connections: dict[str, http.client.HTTPConnection] = {}
        next_t = time.monotonic()
        while not self._halt.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period
            for url in self.urls:
                host, path = url.split("://", 1)[1].split("/", 1)
                try:
                    conn = connections.get(url) or http.client.HTTPConnection(host, timeout=5)
                    connections[url] = conn
                    conn.request("GET", "/" + path)
                    response = conn.getresponse()
                    response.read()
                    ok = response.status == 200
                except (OSError, http.client.HTTPException):
                    connections.pop(url, None)
                    ok = False
                if ok:
                    self.scrapes[url] += 1
                else:
                    self.failures[url] += 1
        for conn in connections.values():
            conn.close()

    def stop(self) -> None:
        self._halt.set()
        self.join(10)


class ObservationCounter:
    """Observations received per robot (every component of it), from a subscriber to ``qbfd/<robot>/*/obs``."""

    def __init__(self, session: Any, robots: Sequence[str]):
        self.counts = {robot: collections.Counter() for robot in robots}
        self.lock = threading.Lock()
        self.subscribers = [session.declare_subscriber(f"qbfd/{robot}/*/obs", self._on_sample) for robot in robots]

    def _on_sample(self, sample: Any) -> None:
        _, robot, component, _ = str(sample.key_expr).split("/")
        with self.lock:
            self.counts[robot][component] += 1

    def total(self, robot: str) -> int:
        with self.lock:
            return sum(self.counts[robot].values())

    def least(self, robot: str, components: int) -> int:
        """Observations of the component of ``robot`` seen least often (0 while one has none)."""
        with self.lock:
            c = self.counts[robot]
            return min(c.values()) if len(c) >= components else 0

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()


class LineCounter(threading.Thread):
    """Lines a child writes on its stdout, counted as they come."""

    def __init__(self, stream: Any):
        super().__init__(name="lines", daemon=True)
        self.stream = stream
        self.lines = 0

    def run(self) -> None:
        for _ in self.stream:
            self.lines += 1


# ------------------------------------------------------------------ one count
MONITORS = ("qbfd agent", "qbfd agent, no fast", "process-exporter", "process-exporter, lean", "floor")
KEYS = {"qbfd agent": "agent", "qbfd agent, no fast": "agent_no_fast_check",
        "process-exporter": "process_exporter", "process-exporter, lean": "process_exporter_lean", "floor": "floor"}


def measure(n: int, args: argparse.Namespace, endpoint: str, session: Any, exporter_binary: str,
            workdir: Path, profile: bool) -> dict[str, Any]:
    """Start N watched processes and the five monitors, measure them side by side over one window."""
    tag = f"n{n}"
    procs = Processes(workdir)
    monitors = Processes(workdir)
    try:
        watched = [procs.start(f"watched-{tag}-{i}", [sys.executable, "-c", _WATCHED, str(args.threads),
                                                      f"{MARKER}={tag}-{i}"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, env=os.environ.copy()) for i in range(n)]
        wait_until(lambda: all(_threads(p.pid) >= args.threads for p in watched), 60, f"{n} watched processes")

        robots = {"qbfd agent": f"bench_fast_{tag}", "qbfd agent, no fast": f"bench_nofast_{tag}"}
        counter = ObservationCounter(session, list(robots.values()))
        watches = [a for i in range(n) for a in ("--watch", f"c{i}=cmd:{MARKER}={tag}-{i}$")]
        pids: dict[str, int] = {}
        for name, robot in robots.items():
            fast = ("--fast-check", "0") if "no fast" in name else ()
            agent = monitors.qbfd(f"agent-{robot}", "agent", "--robot", robot, "--connect", endpoint,
                                  "--min-interval", "1", "--max-interval", "1", *fast, *watches,
                                  "--log-level", "WARNING")
            pids[name] = agent.pid
        regex = rf"{MARKER}=(?P<name>{tag}-\d+)$"
        exporters = {
            "process-exporter": Exporter(exporter_binary, regex, workdir).start(monitors, f"exporter-{tag}"),
            "process-exporter, lean": Exporter(exporter_binary, regex, workdir,
                                               ("-threads=false", "-gather-smaps=false")).start(
                monitors, f"exporter-lean-{tag}"),
        }
        for name, exporter in exporters.items():
            assert exporter.proc is not None
            pids[name] = exporter.proc.pid
        floor = monitors.start(f"floor-{tag}", [sys.executable, "-c", _FLOOR, ",".join(str(p.pid) for p in watched)],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        pids["floor"] = floor.pid
        rounds = LineCounter(floor.stdout)
        rounds.start()

        # start-up is not the steady cost: every monitor has every process before the window opens
        for name, exporter in exporters.items():
            wait_until(lambda e=exporter: len([v for v in e.groups().values() if v == 1]) == n, 60,
                       f"{name} to see the {n} processes", interval=0.2)
        scraper = Scraper([e.url for e in exporters.values()])
        scraper.start()
        for robot in robots.values():
            wait_until(lambda r=robot: counter.least(r, n) >= 2, 60, f"two observations of every component of {robot}",
                       interval=0.1)
        wait_until(lambda: rounds.lines >= 2 and all(s >= 2 for s in scraper.scrapes.values()), 30, "two scrapes")
        for name, pid in pids.items():
            if not _running(pid):
                raise RuntimeError(f"{name} (pid {pid}) exited; see {workdir}")

        def counts() -> dict[str, int]:
            return {**{name: counter.total(robot) for name, robot in robots.items()},
                    **{name: scraper.scrapes[e.url] * n for name, e in exporters.items()},
                    "floor": rounds.lines * n}

        samples0, cpu0 = counts(), {k: cpu_seconds(p) for k, p in pids.items()}
        clock0 = {k: cpu_clock(p) for k, p in pids.items()}
        threads0 = thread_cpu(pids["qbfd agent"])
        started = time.monotonic()
        # the window: what is measured is the monitors' own CPU over it, not this process's
        wait_until(lambda: time.monotonic() - started >= args.seconds, args.seconds + 5, "the window", interval=0.2)
        elapsed = time.monotonic() - started
        samples1, cpu1 = counts(), {k: cpu_seconds(p) for k, p in pids.items()}
        clock1 = {k: cpu_clock(p) for k, p in pids.items()}
        threads1 = thread_cpu(pids["qbfd agent"])
        memory = {k: memory_mib(p) for k, p in pids.items()}
        scraper.stop()
        failures = sum(scraper.failures.values())
        page_groups = {name: len(e.groups()) for name, e in exporters.items()}

        figures: dict[str, Any] = {}
        for name in MONITORS:
            taken = samples1[name] - samples0[name]
            cpu, clock = cpu1[name] - cpu0[name], clock1[name] - clock0[name]
            figures[KEYS[name]] = {
                "samples": taken,
                "cpu_s": cpu,
                "cpu_us_per_sample": cpu / taken * 1e6 if taken else None,
                "cpu_clock_us_per_sample": clock / taken * 1e6 if taken else None,
                "cpu_ms_per_s": cpu / elapsed * 1e3,
                "rss_mib": memory[name][0],
                "rss_peak_mib": memory[name][1],
            }
        figures["agent"]["threads_cpu_s"] = {k: threads1.get(k, 0.0) - threads0.get(k, 0.0) for k in threads1}
        ratios = _ratios({k: v["cpu_us_per_sample"] for k, v in figures.items()})
        # the same from the CPU clocks: where 10 ms ticks are too coarse (the floor moves a few ticks a minute)
        ratios_clock = _ratios({k: v["cpu_clock_us_per_sample"] for k, v in figures.items()})
        result: dict[str, Any] = {
            "processes": n, "window_s": elapsed, "monitors": figures, "ratios": ratios, "ratios_clock": ratios_clock,
            "scrape_failures": failures, "exporter_groups": page_groups,
            # process-exporter walks every process of the host at each scrape to find its groups' members
            "host_processes": sum(1 for entry in os.listdir("/proc") if entry.isdigit()),
            "load_1m": os.getloadavg()[0],
            "targets_met": bool(ratios["agent_vs_exporter"] is not None
                                and ratios["agent_vs_exporter"] <= TARGETS["agent_vs_exporter"]
                                and figures["agent"]["rss_mib"] < TARGETS["rss_mib"]),
        }
        if profile:
            result["profile"] = profile_agent(pids["qbfd agent"], args.profile_seconds,
                                              args.profile_out / f"agent-{n}.txt")
        counter.close()
        assert floor.stdin is not None
        floor.stdin.write(b"\n")
        floor.stdin.flush()
        return result
    finally:
        monitors.stop()
        procs.stop()


def _threads(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return int(f.read().rsplit(b")", 1)[1].split()[17])  # num_threads, field 20
    except (OSError, IndexError, ValueError):
        return 0


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] not in (b"Z", b"X")
    except OSError:
        return False


def _ratio(top: float | None, bottom: float | None) -> float | None:
    return top / bottom if top is not None and bottom else None


def _ratios(per: dict[str, float | None]) -> dict[str, float | None]:
    """The ratios of the monitors' CPU per sample that the table and the targets read."""
    return {
        "agent_vs_exporter": _ratio(per["agent"], per["process_exporter"]),
        "agent_no_fast_check_vs_exporter": _ratio(per["agent_no_fast_check"], per["process_exporter"]),
        "agent_vs_exporter_lean": _ratio(per["agent"], per["process_exporter_lean"]),
        "agent_vs_floor": _ratio(per["agent"], per["floor"]),
        "agent_no_fast_check_vs_floor": _ratio(per["agent_no_fast_check"], per["floor"]),
        "exporter_vs_floor": _ratio(per["process_exporter"], per["floor"]),
        "fast_check_on_vs_off": _ratio(per["agent"], per["agent_no_fast_check"]),
    }


# ------------------------------------------------------------------ profile
def py_spy() -> str | None:
    """The venv's py-spy, else one on PATH; None when there is none."""
    beside = Path(sys.executable).with_name("py-spy")
    return str(beside) if beside.exists() else shutil.which("py-spy")


def profile_agent(pid: int, seconds: float, out: Path) -> dict[str, Any] | None:
    """Where the agent's Python time goes: ``py-spy record -f raw`` for ``seconds`` into ``out``, summarised.

    None without py-spy; ``{"error": ...}`` when it failed.
    """
    spy = py_spy()
    if spy is None or seconds <= 0:
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        done = subprocess.run([spy, "record", "--pid", str(pid), "--duration", str(max(1, round(seconds))),
                               "--rate", "500", "--format", "raw", "--nonblocking", "--output", str(out)],
                              capture_output=True, text=True, timeout=seconds + 60)
    except subprocess.TimeoutExpired:
        # py-spy hung on the busy agent (seen at 100 processes): the profile is lost, never the measurements
        return {"error": f"py-spy did not finish within {seconds + 60:.0f} s"}
    if done.returncode != 0 or not out.exists():
        return {"error": (done.stderr or done.stdout).strip()[-500:]}
    return {**summarise_profile(out.read_text()), "raw": str(out)}


#: a function on the stack of this share of the samples or more is the entry point or the loop: left out of
#: the inclusive shares (the others are the threads of zenoh's callbacks, of the console)
EVERYWHERE = 0.95
#: an innermost frame here is the loop waiting for its next due time: py-spy
#: does not always tell a thread blocked in epoll_wait from a running one
WAITING = ("select (selectors.py)", "EpollSelector.select (selectors.py)")


def summarise_profile(raw: str, top: int = 12) -> dict[str, Any]:
    """From py-spy's raw output (``frame;frame;... count`` per line, outermost first): self and inclusive shares.

    A frame reads ``function (file:line)``; functions are told apart by
    function and file, lines merged. Samples whose innermost frame is the
    selector's wait are counted as ``waiting`` and left out of the shares.
    Inclusive shares are those of the agent's own code (``qbfd/``,
    ``agent/``, ``common/``) and of zenoh, but for the functions under
    (nearly) every sample.
    """
    own: collections.Counter[str] = collections.Counter()
    inclusive: collections.Counter[str] = collections.Counter()
    total = waiting = 0
    for line in raw.splitlines():
        stack, _, count_text = line.rpartition(" ")
        if not stack or not count_text.isdigit():
            continue
        count = int(count_text)
        frames = [_function(frame) for frame in stack.split(";")]
        if frames[-1] in WAITING:
            waiting += count
            continue
        total += count
        own[frames[-1]] += count
        for name in set(frames):
            if any(part in name for part in ("agent/", "common/", "qbfd/", "zenoh")):
                inclusive[name] += count
    if not total:
        return {"samples": 0, "waiting": waiting}
    return {
        "samples": total,
        "waiting": waiting,
        "self": [[name, count / total] for name, count in own.most_common(top)],
        # a function under (nearly) every sample, the entry point or the loop, says nothing of where the time goes
        "inclusive": [[name, count / total] for name, count in inclusive.most_common()
                      if count < EVERYWHERE * total][:top],
    }


def _function(frame: str) -> str:
    """``function (file:line)`` -> ``function (file)``."""
    name, _, where = frame.partition(" (")
    return f"{name} ({where.rsplit(':', 1)[0]})" if where else name


# ------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qbfd.bench.agent", description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=None, help="processes watched (default 1 10 100)")
    parser.add_argument("--seconds", type=float, default=None, help="the window (default 60 s, 30 with --quick)")
    parser.add_argument("--threads", type=int, default=4, help="threads of each watched process (at least 2)")
    parser.add_argument("--profile-seconds", type=float, default=None,
                        help="py-spy of the agent at the smallest and largest count "
                             "(default 30 s, 5 with --quick; 0: none)")
    parser.add_argument("--profile-out", type=Path, default=Path("out/bench"),
                        help="folder of py-spy's raw output, agent-N.txt (default out/bench)")
    parser.add_argument("--quick", action="store_true", help="a smoke test: 1 and 10 processes, a 30 s window")
    parser.add_argument("--results", type=Path, default=RESULTS,
                        help="results file (merged; default bench/results.json)")
    args = parser.parse_args(argv)
    args.counts = args.counts or ([1, 10] if args.quick else [1, 10, 100])
    args.seconds = args.seconds if args.seconds is not None else (30.0 if args.quick else 60.0)
    if args.profile_seconds is None:
        args.profile_seconds = 5.0 if args.quick else 30.0
    if min(args.counts) < 1 or args.threads < 2 or not args.seconds > 0:
        parser.error("--counts must be >= 1, --threads >= 2 and --seconds > 0")
    command = " ".join(["python -m qbfd.bench.agent", *(sys.argv[1:] if argv is None else argv)])

    exporter_binary = debian_binary(EXPORTER_PACKAGE, EXPORTER_PACKAGE)
    counts = sorted(set(args.counts))
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="qbfd-bench-agent-") as tmp:
        workdir = Path(tmp)
        procs = Processes(workdir)
        try:
            endpoint = start_router(procs)
            with open_session("client", connect=[endpoint]) as session:
                for n in counts:
                    print(f"measuring {n} processes for {args.seconds:g} s ...", file=sys.stderr, flush=True)
                    results[str(n)] = measure(n, args, endpoint, session, exporter_binary, workdir,
                                              profile=args.profile_seconds > 0 and n in (counts[0], counts[-1]))
        finally:
            procs.stop()
    profiles = {n: r.pop("profile") for n, r in results.items() if "profile" in r}

    marginal = None
    if len(counts) >= 2:
        small, large = results[str(counts[-2])], results[str(counts[-1])]
        # CPU per second at 1 Hz is CPU per round of samples: the difference per added process is one sample's cost
        marginal = {key: (large["monitors"][key]["cpu_ms_per_s"] - small["monitors"][key]["cpu_ms_per_s"])
                    / (counts[-1] - counts[-2]) * 1e3 for key in KEYS.values()}
    data = {
        "command": command,
        "seconds": args.seconds,
        "threads_per_process": args.threads,
        "rate_hz": 1.0,
        "unit": "µs of CPU (utime + stime of the monitor's /proc/<pid>/stat over the window) per monitored process "
                "per sample; RSS in MiB; ratios of the per-sample CPU",
        "exporter": f"Debian {EXPORTER_PACKAGE} {_exporter_version(exporter_binary)}",
        # the machine is shared: how busy it was when the run ended (1, 5, 15 minutes)
        "load_average": list(os.getloadavg()),
        "counts": results,
        "marginal_us_per_process_sample": marginal,
        "profiles": profiles,
        "targets": TARGETS,
        "targets_met": all(r["targets_met"] for r in results.values()),
    }
    path = record("agent", data, args.results)
    print_report(data, path)
    return 0


def _exporter_version(binary: str) -> str:
    done = subprocess.run([binary, "-version"], capture_output=True, text=True, timeout=30)
    text = done.stdout + done.stderr
    return text.split("revision:", 1)[1].split(")", 1)[0].strip() if "revision:" in text else "?"


def print_report(data: dict[str, Any], path: Path) -> None:
    rows: list[list[Any]] = [["processes", "monitor", "µs/sample", "(clock)", "ms CPU/s", "RSS MiB", "vs exporter",
                              "vs floor (clock)"]]
    for n, result in data["counts"].items():
        monitors = result["monitors"]
        exporter = monitors["process_exporter"]["cpu_us_per_sample"]
        floor = monitors["floor"]["cpu_clock_us_per_sample"]
        for name in MONITORS:
            m = monitors[KEYS[name]]
            rows.append([int(n), name, _num(m["cpu_us_per_sample"]), _num(m["cpu_clock_us_per_sample"]),
                         m["cpu_ms_per_s"], m["rss_mib"], _num(_ratio(m["cpu_us_per_sample"], exporter)),
                         _num(_ratio(m["cpu_clock_us_per_sample"], floor))])
    hosts = ", ".join(str(r["host_processes"]) for r in data["counts"].values())
    print(f"monitors of N processes at 1 Hz, side by side over {data['seconds']:g} s each "
          f"({data['threads_per_process']} threads per process; {data['exporter']}; processes on the host: {hosts}; "
          f"load average at the end {data['load_average'][1]:.1f})")
    print(table(rows))
    if data["marginal_us_per_process_sample"]:
        print("one more process costs (µs per sample, from the two largest counts): " + ", ".join(
            f"{k} {v:.1f}" for k, v in data["marginal_us_per_process_sample"].items()))
    largest = list(data["counts"].values())[-1]
    split = largest["monitors"]["agent"]["threads_cpu_s"]
    whole = sum(split.values()) or 1.0
    print(f"the agent's CPU at {largest['processes']} processes by thread: " + ", ".join(
        f"{k} {v / whole:.0%}" for k, v in sorted(split.items(), key=lambda kv: -kv[1])))
    for n, profile in data["profiles"].items():
        if profile is None:
            print("no profile: py-spy is not installed (pip install py-spy)")
        elif not profile.get("samples"):
            print(f"no profile at {n} processes: {profile}")
        else:
            print(f"py-spy of the agent at {n} processes: {profile['samples']} samples of its Python threads at work "
                  f"({profile['waiting']} more waiting in the selector, left out); on top of the stack:")
            print(table([["function", "share"], *profile["self"]]))
            print("anywhere on the stack (the agent's own functions and zenoh):")
            print(table([["function", "share"], *profile["inclusive"]]))
    met = "met" if data["targets_met"] else "NOT met"
    print(f"targets ({met}): the agent's CPU per sample at most {TARGETS['agent_vs_exporter']:g} x process-exporter's, "
          f"RSS under {TARGETS['rss_mib']:g} MiB; written to {path}")


def _num(value: float | None) -> Any:
    return "-" if value is None else value


if __name__ == "__main__":
    sys.exit(main())
