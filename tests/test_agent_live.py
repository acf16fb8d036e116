"""The agent as a real subprocess, against a real zenoh router opened in this process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import psutil
import pytest

from qbfd.common.keys import agent_key, hint_key, obs_key
from qbfd.common.schema import Hint, Observation, decode_observation, encode
from qbfd.common.transport import free_tcp_port, open_session
from tests.live import wait_for

ROOT = Path(__file__).resolve().parents[1]
SLEEPER = "import time; time.sleep(120)"


class Router:
    """The in-process zenoh router the agents connect to."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.session = open_session("router", connect=[], listen=[self.endpoint])

    def observations(self, robot: str, component: str) -> Observations:
        return Observations(self.session, obs_key(robot, component))


class Observations:
    """Every observation published on one key, decoded, in arrival order, with its arrival time."""

    def __init__(self, session, key: str) -> None:
        self._lock = threading.Lock()
        self.items: list[Observation] = []
        #: monotonic time each of ``items`` arrived
        self.arrived: list[float] = []
        self.keys: set[str] = set()
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        observation = decode_observation(sample.payload.to_bytes())
        with self._lock:
            self.items.append(observation)
            self.arrived.append(time.monotonic())
            self.keys.add(str(sample.key_expr))

    def snapshot(self) -> list[Observation]:
        with self._lock:
            return list(self.items)

    def since(self, t: float) -> list[tuple[float, Observation]]:
        """(arrival, observation) of those that arrived at or after ``t`` (monotonic s)."""
        with self._lock:
            return [(at, o) for at, o in zip(self.arrived, self.items) if at >= t]

    def wait(self, predicate: Callable[[list[Observation]], Any], what: str, timeout: float = 15.0) -> Any:
        return wait_for(lambda: predicate(self.snapshot()), timeout, what)

    def close(self) -> None:
        self._subscriber.undeclare()


class AgentProcess:
    """``python -m qbfd.agent`` as a subprocess, its stdout and stderr collected line by line.

    With ``read_stdout`` False its stdout is a pipe that nobody reads.
    """

    def __init__(self, router: Router, *args: str, read_stdout: bool = True) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "qbfd.agent", "--connect", router.endpoint, *args],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._readers = [
            threading.Thread(target=self._collect, args=(self.process.stderr, self.stderr), daemon=True),
        ]
        if read_stdout:
            self._readers.append(
                threading.Thread(target=self._collect, args=(self.process.stdout, self.stdout), daemon=True)
            )
        for reader in self._readers:
            reader.start()

    @staticmethod
    def _collect(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line.decode("utf-8", "replace").rstrip("\n"))

    def wait_exit(self, timeout: float = 15.0) -> int:
        code = self.process.wait(timeout=timeout)
        for reader in self._readers:
            reader.join(timeout=5)
        return code

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.wait_exit()
        for stream in (self.process.stdout, self.process.stderr):
            stream.close()

    def log(self) -> str:
        return "\n".join(self.stderr)


def running(pid: int) -> bool:
    """True while ``pid`` is a process that is not a zombie."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.fixture(scope="module")
def router():
    router = Router()
    yield router
    router.session.close()


@pytest.fixture
def cleanup():
    """Processes and subscribers to get rid of at the end of a test, whatever happens."""
    agents: list[AgentProcess] = []
    others: list[subprocess.Popen] = []
    closers: list[Callable[[], None]] = []
    yield agents, others, closers
    for agent in agents:
        agent.stop()
    for process in others:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)
    for close in closers:
        close()


def python_command(code: str) -> str:
    """A shell-quoted command running ``code`` with this interpreter, unbuffered."""
    import shlex

    return shlex.join([sys.executable, "-u", "-c", textwrap.dedent(code)])


def test_observations_liveliness_and_death(router: Router, cleanup):
    """Observations arrive on the component's key with seq 0, 1, 2...; dead means no process metrics; the token lives with the agent."""
    agents, others, closers = cleanup
    robot = "live1"
    tokens: list[tuple[str, str]] = []
    liveliness = router.session.liveliness().declare_subscriber(
        agent_key(robot), lambda s: tokens.append((str(s.kind), str(s.key_expr))), history=True
    )
    closers.append(liveliness.undeclare)
    sleeper = subprocess.Popen([sys.executable, "-c", SLEEPER])
    others.append(sleeper)
    observations = router.observations(robot, "sleeper")
    closers.append(observations.close)
    agent = AgentProcess(
        router, "--robot", robot, "--watch", f"sleeper=pid:{sleeper.pid}", "--topic", "sleeper=live1/topics/**",
        "--exec", f"child={python_command(SLEEPER)}", "--min-interval", "0.2", "--max-interval", "0.4",
    )
    agents.append(agent)

    items = observations.wait(lambda items: items if len(items) >= 4 else None, "four observations")
    assert observations.keys == {"qbfd/live1/sleeper/obs"}
    assert [o.seq for o in items[:4]] == [0, 1, 2, 3]
    for observation in items[:4]:
        assert (observation.robot, observation.component, observation.alive) == (robot, "sleeper", True)
        assert {"cpu", "memory", "threads", "fds", "msg_rate"} <= set(observation.metrics)
        assert observation.metrics["msg_rate"] == 0.0
        assert 0.15 < observation.interval < 0.8
        assert abs(observation.t - time.time()) < 30
    assert observation.metrics["memory"] == pytest.approx(psutil.Process(sleeper.pid).memory_info().rss, rel=0.2)
    wait_for(lambda: any("PUT" in kind for kind, _ in tokens), what="the liveliness token")

    sleeper.kill()
    sleeper.wait()
    dead = observations.wait(lambda items: next((o for o in items if not o.alive), None), "an observation of the death")
    # missing evidence, not zero: no process metrics, but the message rate is still known
    assert set(dead.metrics) == {"msg_rate"}
    seqs = [o.seq for o in observations.snapshot()]
    assert seqs == list(range(len(seqs)))

    child_pid = wait_for(lambda: _child_pid(agent.process.pid), what="the supervised child")
    agent.process.kill()  # SIGKILL: no clean-up code runs in the agent
    agent.wait_exit()
    wait_for(lambda: any("DELETE" in kind for kind, _ in tokens), what="the liveliness token to go")
    wait_for(lambda: not running(child_pid), what="the child to die with the agent")


def _child_pid(pid: int) -> int | None:
    children = psutil.Process(pid).children()
    return children[0].pid if children else None


def test_exec_passes_output_through_and_counts_console_rate(router: Router, cleanup):
    """A supervised child's stdout and stderr lines reach the agent's own, named by the component, and console_rate counts them."""
    agents, _others, closers = cleanup
    robot = "live2"
    observations = router.observations(robot, "talker")
    closers.append(observations.close)
    talker = python_command(
        """
        import sys, time
        print("to stderr, once", file=sys.stderr)
        next_line = time.monotonic()
        for n in range(100000):
            print(f"talker line {n}")
            next_line += 0.05
            time.sleep(max(0.0, next_line - time.monotonic()))
        """
    )
    agent = AgentProcess(router, "--robot", robot, "--exec", f"talker={talker}", "--min-interval", "0.5", "--max-interval", "1")
    agents.append(agent)
    items = observations.wait(lambda items: items if len(items) >= 3 else None, "three observations")
    rates = [o.metrics["console_rate"] for o in items[1:3]]
    assert all(14.0 <= rate <= 24.0 for rate in rates), rates  # 20 lines/s
    wait_for(lambda: "[talker] talker line 10" in agent.stdout, what="the child's stdout on the agent's")
    assert "[talker] to stderr, once" in agent.stderr
    out = list(agent.stdout)
    numbers = [int(line.split()[-1]) for line in out if line.startswith("[talker] talker line")]
    assert len(numbers) == len(out)  # every line is the child's, named once
    assert numbers == list(range(len(numbers)))  # whole lines, in order, none lost


def test_unread_stdout_does_not_stall_the_agent(router: Router, cleanup, tmp_path: Path):
    """With nobody reading the agent's stdout, a child writing 4 MB is still sampled, every line counted, and SIGTERM still exits 0."""
    agents, _others, closers = cleanup
    robot = "live6"
    go = tmp_path / "go"
    lines = 64 * 1024
    writer = python_command(
        f"""
        import os, sys, time
        while not os.path.exists({str(go)!r}):
            time.sleep(0.02)
        for _ in range(64):
            sys.stdout.buffer.write((b"y" * 63 + b"\\n") * 1024)
        sys.stdout.buffer.flush()
        time.sleep(120)
        """
    )
    observations = router.observations(robot, "writer")
    closers.append(observations.close)
    agent = AgentProcess(
        router, "--robot", robot, "--exec", f"writer={writer}", "--min-interval", "0.2", "--max-interval", "0.4",
        read_stdout=False,
    )
    agents.append(agent)
    observations.wait(lambda items: items, "a first observation")
    go.touch()

    def counted(items: list[Observation]) -> float:
        return sum(o.metrics.get("console_rate", 0.0) * o.interval for o in items)

    # an agent blocked on its stdout stops sampling: the count would stay near 64 KiB of lines
    observations.wait(lambda items: abs(counted(items) - lines) < 0.5, f"{lines} lines counted")
    seen = len(observations.snapshot())
    observations.wait(lambda items: len(items) >= seen + 2 and items[-1].alive, "sampling to go on")
    wait_for(lambda: "is not being read" in agent.log(), what="the drop to be said")
    agent.process.send_signal(signal.SIGTERM)
    assert agent.wait_exit() == 0


@pytest.mark.parametrize(
    ("flag", "metric", "robot"), [("--topic", "msg_rate", "live3"), ("--input", "input_rate", "live3in")]
)
def test_topic_and_input_rates_are_counted(router: Router, cleanup, flag: str, metric: str, robot: str):
    """Samples put at 20 Hz on a key the component publishes on (--topic) or subscribes to (--input) read as its rate near 20."""
    agents, others, closers = cleanup
    sleeper = subprocess.Popen([sys.executable, "-c", SLEEPER])
    others.append(sleeper)
    observations = router.observations(robot, "driver")
    closers.append(observations.close)
    agent = AgentProcess(
        router, "--robot", robot, "--watch", f"driver=pid:{sleeper.pid}", flag, f"driver={robot}/scan/**",
        "--min-interval", "0.5", "--max-interval", "0.5",
    )
    agents.append(agent)
    observations.wait(lambda items: items, "a first observation (subscriptions declared)")
    publisher = router.session.declare_publisher(f"{robot}/scan/front")
    closers.append(publisher.undeclare)
    started = time.time()
    deadline = time.monotonic() + 15.0
    next_put = time.monotonic()
    while time.monotonic() < deadline:
        publisher.put(b"\x00" * 200)
        # observations whose whole interval lies in the publishing period
        during = [o for o in observations.snapshot() if o.t - o.interval > started + 0.05]
        if len(during) >= 3:
            break
        next_put += 0.05  # paced on a deadline, so that the rate stays 20 Hz whatever put costs
        time.sleep(max(0.0, next_put - time.monotonic()))
    else:
        raise AssertionError("no observations while publishing")
    rates = [o.metrics[metric] for o in during]
    assert all(14.0 <= rate <= 26.0 for rate in rates), rates


def test_hint_shortens_the_interval_and_bad_hints_are_survived(router: Router, cleanup, tmp_path: Path):
    """A hint brings the interval down to the one requested until it expires; a garbage hint is logged and ignored."""
    agents, others, closers = cleanup
    robot = "live4"
    sleeper = subprocess.Popen([sys.executable, "-c", SLEEPER])
    others.append(sleeper)
    config = tmp_path / "agent.toml"
    config.write_text(
        f'robot = "{robot}"\nmin_interval = 0.2\nmax_interval = 2.0\ngrowth = 3.0\n'
        f'[components.planner]\nwatch = "pid:{sleeper.pid}"\n'
    )
    observations = router.observations(robot, "planner")
    closers.append(observations.close)
    agent = AgentProcess(router, "--config", str(config))
    agents.append(agent)
    observations.wait(lambda items: items and items[-1].interval > 1.8, "the interval to reach its maximum")

    key = hint_key(robot, "planner")
    router.session.put(key, b"\xc1 not msgpack")
    wait_for(lambda: "bad hint ignored" in agent.log(), what="the bad hint to be logged")
    sent = time.time()
    hint = Hint(robot=robot, component="planner", t=sent, interval=0.25, ttl=2.0, reason="test")
    router.session.put(key, encode(hint))
    hinted = observations.wait(
        lambda items: [o for o in items if o.t > sent][:4] if len([o for o in items if o.t > sent]) >= 4 else None,
        "four observations after the hint",
    )
    assert hinted[0].t - sent < 0.5  # the hint is applied at once, not after the 2 s interval
    assert all(o.interval < 0.4 for o in hinted[1:]), [o.interval for o in hinted]
    expired = observations.wait(
        lambda items: next((o for o in items if o.t > sent + 2.5 and o.interval > 1.0), None), "the hint to expire"
    )
    assert expired.alive and agent.process.poll() is None


def test_sigterm_leaves_no_orphans(router: Router, cleanup, tmp_path: Path):
    """On SIGTERM the agent stops its child and the child's own child, with SIGKILL after the grace period."""
    agents, _others, closers = cleanup
    robot = "live5"
    config = tmp_path / "agent.toml"
    config.write_text(f'robot = "{robot}"\ngrace_period = 0.5\n')
    stubborn = python_command(
        f"""
        import signal, subprocess, sys, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        grandchild = subprocess.Popen([sys.executable, "-c", {SLEEPER!r}])
        print("pids", grandchild.pid)
        time.sleep(120)
        """
    )
    observations = router.observations(robot, "stubborn")
    closers.append(observations.close)
    agent = AgentProcess(router, "--config", str(config), "--exec", f"stubborn={stubborn}", "--min-interval", "0.2")
    agents.append(agent)
    line = wait_for(lambda: next((x for x in agent.stdout if x.startswith("[stubborn] pids ")), None), what="the pids")
    grandchild = int(line.split()[2])
    child = _child_pid(agent.process.pid)
    observations.wait(lambda items: items, "a first observation")
    assert running(child) and running(grandchild)
    agent.process.send_signal(signal.SIGTERM)
    assert agent.wait_exit() == 0
    assert not running(child) and not running(grandchild)
    assert "SIGKILL" in agent.log()
