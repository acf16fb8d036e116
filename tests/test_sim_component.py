"""Real-process tests of sim.component: normal operation and each injected failure.

Every test starts real ``python -m qbfd.sim.component`` processes on free loopback
ports and observes them only from outside (zenoh topic, stdout pipe, psutil).
Waiting is polling with a deadline; the only fixed waits are the intervals
over which CPU use is measured.
"""

from __future__ import annotations

import signal
import struct
import time
from collections.abc import Callable, Iterator

import psutil
import pytest

from qbfd.sim.component import MESSAGE_FORMAT, ComponentConfig, parse_args
from qbfd.sim.harness import ComponentProcess, TopicWatch, loopback_endpoint, observer_session

START_TIMEOUT_S = 15.0
ROBOT = "t1"


def wait_until(predicate: Callable[[], bool], timeout: float) -> bool:
    """Poll ``predicate`` every 10 ms until it holds or ``timeout`` seconds have passed."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def cpu_seconds(proc: psutil.Process) -> float:
    """User plus system CPU time the process has used so far."""
    times = proc.cpu_times()
    return times.user + times.system


def python_thread_ids(proc: psutil.Process) -> set[int]:
    """Ids of the process's threads that Python created (zenoh names its own threads)."""
    ids = set()
    for thread in proc.threads():
        with open(f"/proc/{proc.pid}/task/{thread.id}/comm") as comm:
            if comm.read().strip() == "python":
                ids.add(thread.id)
    return ids


def thread_state(pid: int, tid: int) -> str:
    """Scheduler state of one thread (R running or runnable, S sleeping, ...)."""
    with open(f"/proc/{pid}/task/{tid}/stat") as stat:
        return stat.read().rpartition(")")[2].split()[0]


def machine_idle_seconds() -> float:
    """Idle CPU time of the whole machine, summed over its CPUs."""
    times = psutil.cpu_times()
    return times.idle + getattr(times, "iowait", 0.0)


class Observed:
    """A component process together with an observing zenoh session."""

    def __init__(self, name: str, *options: str):
        self.endpoint = loopback_endpoint()
        self.component = ComponentProcess(
            ["--robot", ROBOT, "--name", name, "--listen", self.endpoint, *options], robot=ROBOT, name=name
        )
        assert self.component.wait_first_line(START_TIMEOUT_S), "component printed nothing"
        self.session = observer_session(connect=self.endpoint)
        self.watch = TopicWatch(self.session, self.component.out_key)
        assert wait_until(lambda: self.watch.count() > 0, START_TIMEOUT_S), "no message arrived"
        self.proc = psutil.Process(self.component.pid)

    def silent_for(self, seconds: float) -> bool:
        """Whether neither a message nor a console line arrived in the last ``seconds``."""
        horizon = time.monotonic() - seconds
        return self.watch.count(since=horizon) == 0 and self.component.line_count(since=horizon) == 0

    def close(self) -> None:
        self.session.close()
        self.component.kill()


@pytest.fixture
def observe() -> Iterator[Callable[..., Observed]]:
    """Start observed components; kill them and close the sessions afterwards."""
    started: list[Observed] = []

    def start(name: str, *options: str) -> Observed:
        started.append(Observed(name, *options))
        return started[-1]

    yield start
    for observed in started:
        observed.close()


def test_component_publishes_at_its_rate_and_prints_console_lines(observe):
    """A healthy component publishes about --rate messages/s and prints every --print-every cycles."""
    c = observe("sensor", "--rate", "20", "--threads", "1", "--work-ms", "2", "--print-every", "2")
    start = time.monotonic()
    wait_until(lambda: time.monotonic() >= start + 2.0, 3.0)  # the counting interval
    end = time.monotonic()
    messages = c.watch.count(start, end)
    lines = c.component.line_count(start, end)
    assert 0.75 * 40 <= messages <= 40 + 2
    assert 0.75 * 20 <= lines <= 20 + 2
    cycles = [struct.unpack(MESSAGE_FORMAT, p)[0] for p in c.watch.payloads]
    assert cycles == sorted(cycles) and len(set(cycles)) == len(cycles)
    assert "cycle=" in c.component.lines[-1]


def test_unknown_control_word_is_ignored(observe):
    """A control message that names no failure leaves the component running normally."""
    c = observe("sensor", "--rate", "20", "--threads", "1", "--work-ms", "2")
    c.session.put(c.component.control_key, "reboot")
    seen = c.watch.count()
    assert wait_until(lambda: c.watch.count() >= seen + 10, 5.0)
    assert c.component.alive()


def test_client_mode_component_receives_its_upstream(observe):
    """With --connect and --listen-from, a component receives its upstream's messages."""
    hub_endpoint = loopback_endpoint()
    hub = observer_session(listen=hub_endpoint)
    try:
        watch = TopicWatch(hub, f"sim/{ROBOT}/planner/out")
        upstream = ComponentProcess(
            f"--robot {ROBOT} --name lidar --connect {hub_endpoint} --rate 20 --threads 1 --work-ms 1".split(),
            robot=ROBOT,
            name="lidar",
        )
        downstream = ComponentProcess(
            f"--robot {ROBOT} --name planner --listen-from lidar --connect {hub_endpoint}"
            " --rate 10 --threads 2 --work-ms 4".split(),
            robot=ROBOT,
            name="planner",
        )
        with upstream, downstream:

            def upstream_received() -> int:
                return max((struct.unpack(MESSAGE_FORMAT, p)[2] for p in watch.payloads), default=0)

            assert wait_until(lambda: upstream_received() >= 5, START_TIMEOUT_S)
            assert "upstream=" in downstream.lines[-1]
    finally:
        hub.close()


def test_deadlock_stops_output_but_keeps_process_and_threads_at_zero_cpu(observe):
    """An injected deadlock stops messages and console lines; the process and its threads stay, CPU ~0."""
    c = observe("perception", "--rate", "20", "--threads", "3", "--work-ms", "10")
    threads_before = python_thread_ids(c.proc)
    c.session.put(c.component.control_key, "deadlock")
    assert wait_until(lambda: c.silent_for(0.5), 5.0), "output did not stop"
    cpu_before = cpu_seconds(c.proc)
    lines_before = c.component.line_count()
    time.sleep(1.0)  # the CPU measurement interval
    assert cpu_seconds(c.proc) - cpu_before < 0.05
    assert c.silent_for(1.5) and c.component.line_count() == lines_before
    assert c.component.alive() and c.proc.status() != psutil.STATUS_ZOMBIE
    assert threads_before <= python_thread_ids(c.proc)
    assert len(threads_before) >= 3 + 2  # workers, cycle thread and main thread at least


def test_deadlocked_component_dies_of_sigterm(observe):
    """SIGTERM to a deadlocked component ends it by the signal once the grace period is over."""
    c = observe("sensor", "--rate", "20", "--threads", "1", "--work-ms", "2")
    c.component.proc.send_signal(signal.SIGUSR1)
    assert wait_until(lambda: c.silent_for(0.5), 5.0), "output did not stop"
    c.component.proc.send_signal(signal.SIGTERM)
    assert c.component.wait_exit(10.0) == -signal.SIGTERM


def test_endless_loop_stops_output_and_uses_one_core(observe):
    """An endless loop (SIGUSR2) stops output; one thread always wants the CPU and gets about a core."""
    c = observe("sensor", "--rate", "20", "--threads", "2", "--work-ms", "4")
    c.component.proc.send_signal(signal.SIGUSR2)
    assert wait_until(lambda: c.silent_for(0.5), 5.0), "output did not stop"
    busiest = max(c.proc.threads(), key=lambda t: t.user_time + t.system_time).id
    cpu_before, idle_before, t_before = cpu_seconds(c.proc), machine_idle_seconds(), time.monotonic()
    states = []
    while time.monotonic() < t_before + 1.0:  # the measurement interval
        states.append(thread_state(c.proc.pid, busiest))
        time.sleep(0.01)
    elapsed = time.monotonic() - t_before
    share = (cpu_seconds(c.proc) - cpu_before) / elapsed
    idle_cores = (machine_idle_seconds() - idle_before) / elapsed
    # The looping thread is running or waiting for a CPU (R) all the time,
    # whatever the load; a thread of a healthy component sleeps most of it.
    assert states.count("R") >= 0.9 * len(states)
    # It gets about one core (100 % in sim/fixtures/process_states.json)
    # unless the shared machine had no idle CPU left to give it; the GIL
    # caps a pure-Python loop at one core.
    assert share >= 0.85 or idle_cores < 0.15, (share, idle_cores)
    assert share <= 1.3
    assert c.silent_for(1.5)
    assert c.component.alive()


@pytest.mark.parametrize("how", ["sigquit", "control"])
def test_crash_ends_the_process_with_sigabrt(observe, how):
    """A crash, injected by SIGQUIT or through the control topic, ends the process with SIGABRT."""
    c = observe("sensor", "--rate", "20", "--threads", "1", "--work-ms", "2")
    if how == "sigquit":
        c.component.proc.send_signal(signal.SIGQUIT)
    else:
        c.session.put(c.component.control_key, "crash")
    assert c.component.wait_exit(10.0) == -signal.SIGABRT


def test_fail_at_crashes_the_running_component_on_time():
    """With --fail-at 1:crash the component runs, printing, for about a second, then dies of SIGABRT."""
    endpoint = loopback_endpoint()
    with ComponentProcess(
        f"--robot {ROBOT} --name sensor --listen {endpoint} --rate 20 --threads 1 --work-ms 2 --fail-at 1:crash".split(),
        robot=ROBOT,
        name="sensor",
    ) as component:
        assert component.wait_first_line(START_TIMEOUT_S)
        first_line = component.last_line_time()
        assert component.wait_exit(10.0) == -signal.SIGABRT
        assert component.line_count() >= 5
        assert 0.5 <= component.last_line_time() - first_line <= 5.0


def test_sigterm_in_normal_operation_exits_cleanly(observe):
    """SIGTERM to a healthy component closes it with status 0 well within the grace period."""
    c = observe("sensor", "--rate", "20", "--threads", "2", "--work-ms", "2")
    start = time.monotonic()
    c.component.proc.send_signal(signal.SIGTERM)
    assert c.component.wait_exit(10.0) == 0
    assert time.monotonic() - start < 1.5


GOOD = "--robot r --name n --rate 10 --threads 1 --work-ms 1"
BAD_COMMAND_LINES = {
    "no endpoint": GOOD,
    "two endpoints": GOOD + " --connect tcp/127.0.0.1:1 --listen tcp/127.0.0.1:2",
    "name with a slash": GOOD.replace("--robot r", "--robot r/x") + " --listen tcp/127.0.0.1:2",
    "zero rate": GOOD.replace("--rate 10", "--rate 0") + " --listen tcp/127.0.0.1:2",
    "no worker": GOOD.replace("--threads 1", "--threads 0") + " --listen tcp/127.0.0.1:2",
    "unknown failure": GOOD + " --listen tcp/127.0.0.1:2 --fail-at 3:hang",
}


@pytest.mark.parametrize("argv", list(BAD_COMMAND_LINES.values()), ids=list(BAD_COMMAND_LINES))
def test_bad_command_lines_are_refused(argv, capsys):
    """A missing or doubled endpoint, a bad name, rate, thread count or failure kind stops start-up."""
    with pytest.raises(SystemExit) as exc:
        parse_args(argv.split())
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_good_command_line_gives_the_config():
    """A complete command line becomes the matching ComponentConfig."""
    config = parse_args(
        "--robot r1 --name cam --listen-from lidar --rate 15 --threads 2 --work-ms 3.5"
        " --connect tcp/127.0.0.1:7447 --fail-at 2.5:endless_loop".split()
    )
    assert config == ComponentConfig(
        robot="r1", name="cam", rate_hz=15.0, threads=2, work_ms=3.5, listen_from="lidar",
        connect="tcp/127.0.0.1:7447", fail_at=(2.5, "endless_loop"),
    )
