"""Tests of agent.fastcheck: a change published at once between samples, steady traffic unchanged.

The decision is tested pure, on synthetic counters an agent-like loop
publishes from (seeded noise, bursts, onsets of each failure); then a real
agent on a real router watches real processes that stay steady, start to
spin, block in a futex, and are killed.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from qbfd.agent.fastcheck import FastCheck, FastPolicy, QuickReading, SlidingExtreme
from tests.live import wait_for
from tests.test_agent_live import AgentProcess, Router, cleanup, router  # noqa: F401 (fixtures)
from tests.test_agent_wait_evidence import tree  # noqa: F401 (a fixture)

CLOCK = 100  # clock ticks per second in the synthetic counters
PERIOD = 0.25


# ------------------------------------------------------------------ pure
@dataclass
class Counters:
    """Cumulative counts of a synthetic component, advanced window by window."""

    cpu: float = 0.0  # clock ticks
    switches: float = 0.0
    messages: float = 0.0
    threads: int = 4
    alive: bool = True

    def counts(self) -> dict[str, int]:
        return {"cpu": int(self.cpu), "switches": int(self.switches), "msg_rate": int(self.messages)}


@dataclass
class Simulation:
    """An agent's loop, pure: a sample every ``interval`` s, a quick reading every period, a sample at once on a change.

    ``step(t, counters)`` advances the counters over the window ending at ``t``.
    """

    step: Callable[[float, Counters], None]
    interval: float = 2.0
    policy: FastPolicy = field(default_factory=FastPolicy)
    counters: Counters = field(default_factory=Counters)
    #: (time, change) of every sample taken at once
    early: list[tuple[float, str]] = field(default_factory=list)
    published: list[tuple[float, dict[str, float]]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.check = FastCheck(self.policy, clock_ticks=CLOCK)
        self._last = (0.0, Counters(**vars(self.counters)))
        self.now = 0.0
        self._publish(0.0)

    def _publish(self, t: float) -> None:
        start, before = self._last
        elapsed = t - start
        c = self.counters
        metrics: dict[str, float] = {"threads": float(c.threads)}
        if elapsed > 0:
            metrics.update(
                cpu=(c.cpu - before.cpu) / CLOCK / elapsed * 100.0,
                ctx_voluntary_rate=(c.switches - before.switches) / elapsed,
                ctx_involuntary_rate=0.0,
                msg_rate=(c.messages - before.messages) / elapsed,
            )
        self.check.published(c.alive, metrics if c.alive else {})
        self.published.append((t, metrics))
        self._last = (t, Counters(**vars(c)))
        self._due = t + self.interval

    def run(self, until: float) -> None:
        while self.now + self.policy.period <= until + 1e-9:
            self.now += self.policy.period
            self.step(self.now, self.counters)
            if self.now >= self._due - 1e-9:
                self._publish(self.now)
                continue
            c = self.counters
            reading = QuickReading(self.now, 42, c.threads, c.counts()) if c.alive else None
            change = self.check.check(reading)
            if change is not None:
                self.early.append((self.now, change))
                self._publish(self.now)


def steady_noise(seed: int) -> Callable[[float, Counters], None]:
    """A healthy component: ~10 % cpu wandering 4..25 % per window, ~40 switches/s, a 10 Hz publisher with jitter."""
    rng = random.Random(seed)

    def step(_t: float, c: Counters) -> None:
        c.cpu += max(0.0, rng.gauss(2.5, 1.5))  # ticks per 0.25 s window: 10 % of a core on average
        c.switches += rng.randint(6, 14)
        c.messages += rng.choice((2, 2, 3, 3, 3))

    return step


def test_sliding_extreme_agrees_with_brute_force():
    """The deque's max and min over a sliding span are those of a brute-force scan, on seeded random values."""
    rng = random.Random(7)
    span = 3.0
    largest, smallest = SlidingExtreme(span), SlidingExtreme(span, largest=False)
    pushed: list[tuple[float, float]] = []
    t = 0.0
    for _ in range(2000):
        t += rng.choice((0.1, 0.25, 0.5, 1.0))
        value = rng.choice((rng.uniform(0, 100), float(rng.randint(0, 5))))  # ties too
        largest.push(t, value)
        smallest.push(t, value)
        pushed.append((t, value))
        inside = [v for at, v in pushed if at > t - span]
        assert largest.value(t) == max(inside) and smallest.value(t) == min(inside)
    assert SlidingExtreme(1.0).value(5.0) is None


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_steady_noise_never_publishes_early(seed: int):
    """Ten minutes of a noisy healthy component: cpu wandering 4..25 %, switches and messages jittering, no early sample."""
    simulation = Simulation(steady_noise(seed))
    simulation.run(600.0)
    assert simulation.early == []
    assert len(simulation.published) == 301  # one every 2 s, as without fast checks


def test_cpu_wandering_from_10_to_14_percent_is_no_change():
    """A cpu that moves from 10 % to 14 % for good (one tick per window) is inside the margins."""

    def step(t: float, c: Counters) -> None:
        c.cpu += 2.5 if t < 60 else 3.5
        c.switches += 10
        c.messages += 2.5

    simulation = Simulation(step)
    simulation.run(120.0)
    assert simulation.early == []


def test_periodic_bursts_learned_in_the_history_are_no_change():
    """A job of 0.5 s at 100 % every 3 s reads as 8 % published, 100 % in its windows: once learned, never a change."""

    def step(t: float, c: Counters) -> None:
        busy = t % 3.0 < 0.5 - 1e-9 or t % 3.0 > 3.0 - 1e-9
        c.cpu += 25.0 if busy else 0.0
        c.switches += 1 if busy else 10  # the job does not wait; the rest of the time it does
        c.messages += 2.5

    simulation = Simulation(step)
    simulation.run(300.0)
    assert simulation.early == []


def onset(at: float, before: Callable[[float, Counters], None], after: Callable[[float, Counters], None]):
    def step(t: float, c: Counters) -> None:
        (before if t <= at else after)(t, c)

    return step


def spinning(_t: float, c: Counters) -> None:
    c.cpu += 25.0  # a whole core
    c.switches += 1  # preempted now and then
    # no message any more


def deadlocked(_t: float, c: Counters) -> None:
    pass  # nothing moves


@pytest.mark.parametrize(
    ("after", "expected", "within"),
    [(spinning, "cpu jumped", 2), (deadlocked, "switches stopped", 3)],
    ids=["endless loop", "deadlock"],
)
def test_failure_onsets_are_published_within_a_few_periods(after, expected: str, within: int):
    """A loop is seen in 2 periods (two windows at a whole core), a deadlock in 3 (switches quiet for two periods and more)."""
    start = 40.1  # just after a sample (at 40.0): the next one is 2 s away
    simulation = Simulation(onset(start, steady_noise(5), after))
    simulation.run(60.0)
    assert simulation.early, "no early sample"
    first_at, change = simulation.early[0]
    # a stop may be seen through the messages as well as the switches: both are the failure
    assert change == expected or (expected.endswith("stopped") and change.endswith("stopped")), change
    assert first_at - start <= within * PERIOD + 1e-9, first_at - start
    # a burst of samples at the onset, then the adaptive rate again: at most the budget
    assert len(simulation.early) <= simulation.policy.burst


def test_an_idle_process_that_starts_to_spin_is_published_early():
    """A process that did nothing at all (no cpu, no switch, a history of zeros) and starts to spin: 2 periods."""
    simulation = Simulation(onset(40.1, lambda _t, _c: None, spinning))
    simulation.run(45.0)
    assert simulation.early[:1] == [(40.5, "cpu jumped")]


def test_messages_that_stop_are_published_early():
    """A publisher at 10 Hz that falls silent, cpu and switches going on, is a change within 3 periods."""

    def silent(t: float, c: Counters) -> None:
        c.cpu += 2.5
        c.switches += 10

    simulation = Simulation(onset(40.1, steady_noise(6), silent))
    simulation.run(50.0)
    assert simulation.early and simulation.early[0][1] == "msg_rate stopped"
    assert simulation.early[0][0] - 40.1 <= 3 * PERIOD + 1e-9


def test_gone_is_published_at_the_first_reading_even_while_learning_or_out_of_budget():
    """A process gone is a change at once: in the first second and with no budget left."""
    policy = FastPolicy(burst=1, refill=1000.0)
    check = FastCheck(policy, clock_ticks=CLOCK)
    check.published(True, {"cpu": 1.0, "threads": 1.0})
    assert check.check(QuickReading(0.25, 7, 1, {"cpu": 0})) is None
    assert check.check(None) == "gone"
    check._tokens = 0.0  # spent
    assert check.check(None) == "gone"
    check.published(False, {})
    assert check.check(None) is None  # nothing to compare with: no process was published
    assert not check.watching


def test_nothing_but_gone_while_the_history_is_learned():
    """A loop from the first second is learned as the component's normal: no early sample, the samples due show it."""
    simulation = Simulation(onset(1.0, steady_noise(8), spinning))
    simulation.run(20.0)
    assert simulation.early == []
    assert all(metrics["cpu"] == pytest.approx(100.0) for t, metrics in simulation.published if t >= 4.0)


def test_thread_count_out_of_its_range_is_a_change_a_pool_within_it_is_not():
    """A pool breathing between 4 and 8 threads is steady; a thread lost below that range, for two readings, is a change."""
    rng = random.Random(11)
    noise = steady_noise(12)

    def step(t: float, c: Counters) -> None:
        noise(t, c)
        c.threads = rng.randint(4, 8) if t < 60.1 else 3

    simulation = Simulation(step)
    simulation.run(60.0)
    assert simulation.early == []
    simulation.run(61.0)
    assert simulation.early == [(60.5, "threads changed")]  # the second reading of 3 threads


def test_the_budget_bounds_early_samples_of_a_pathological_component():
    """A component changing beyond every margin all the time costs at most ``burst`` plus one per ``refill`` s."""
    rng = random.Random(13)

    def step(t: float, c: Counters) -> None:
        # alternates for seconds at a time between silence and a whole core, growing each time
        phase = int(t // 1.5)
        c.cpu += 0.0 if phase % 2 else 25.0 * (1 + phase / 10)
        c.switches += 0 if phase % 2 else rng.randint(50, 100) * (1 + phase)
        c.messages += 0 if phase % 2 else 3 * (1 + phase)

    policy = FastPolicy()
    simulation = Simulation(step, policy=policy)
    simulation.run(120.0)
    assert len(simulation.early) <= policy.burst + (120.0 - policy.learn) / policy.refill + 1
    assert simulation.check.held_back > 0  # it did want more


def test_an_unknown_count_is_not_a_stopped_one():
    """Messages not counted for a while (no router) are left out of the reading: that is no silence."""
    check = FastCheck(FastPolicy(), clock_ticks=CLOCK)
    check.published(True, {"cpu": 10.0, "threads": 1.0, "msg_rate": 10.0, "ctx_voluntary_rate": 40.0})
    changes = []
    for n in range(1, 200):
        t = n * PERIOD
        counts = {"cpu": int(2.5 * n), "switches": 10 * n}
        if n < 40:
            counts["msg_rate"] = int(2.5 * n)
        changes.append(check.check(QuickReading(t, 3, 1, counts)))
    assert set(changes) == {None}


def test_policy_is_checked_at_construction():
    """Bad settings are refused with the name of the field."""
    with pytest.raises(ValueError, match="period"):
        FastPolicy(period=0.0)
    with pytest.raises(ValueError, match="confirm"):
        FastPolicy(confirm=0)
    with pytest.raises(ValueError, match="margin of 'cpu'"):
        FastPolicy(margins={"cpu": float("nan")})


# ------------------------------------------------------------------ reading
def test_quick_reading_counts_schedstat_else_the_voluntary_switches(tree):
    """On a recorded tree: schedstat's count of times run where the kernel keeps it, else status's voluntary switches."""
    from tests.test_agent_wait_evidence import FIXTURE_PID, fixture_watch, set_switches

    tasks = tree / str(FIXTURE_PID) / "task"
    # no schedstat recorded (as with CONFIG_SCHED_INFO off): the voluntary switches, 4 + 1 + 1
    watch = fixture_watch(tree)
    watch.sample(1.0)  # attaches, lists the threads
    first = watch.quick_reading(1.25)
    assert first is not None and (first.pid, first.threads) == (FIXTURE_PID, 3)
    set_switches(tree, 7403, voluntary=11, involuntary=5)
    assert watch.quick_reading(1.5).counts["switches"] - first.counts["switches"] == 10  # involuntary left out
    watch.close()
    # schedstat there: its third field, voluntary and involuntary together
    for tid, runs in ((7402, 40), (7403, 8), (7404, 2)):
        (tasks / str(tid) / "schedstat").write_text(f"1000 2000 {runs}\n")
    watch = fixture_watch(tree)
    watch.sample(2.0)
    start = watch.quick_reading(2.25).counts["switches"]
    (tasks / "7404" / "schedstat").write_text("1500 2500 9\n")
    assert watch.quick_reading(2.5).counts["switches"] - start == 7
    watch.close()
    # kept as zeros (schedstat compiled in, not collected): back to status
    for tid in (7402, 7403, 7404):
        (tasks / str(tid) / "schedstat").write_text("0 0 0\n")
    watch = fixture_watch(tree)
    watch.sample(3.0)
    start = watch.quick_reading(3.25).counts["switches"]
    set_switches(tree, 7402, voluntary=9, involuntary=0)
    assert watch.quick_reading(3.5).counts["switches"] - start == 5
    watch.close()


# ------------------------------------------------------------------ live
# A component of two threads, each waking at 20 Hz to do a little work of a
# seeded random size, and writing a log line at 10 Hz: steady for the
# adaptive rate too (more work, and a sample would catch a thread running
# now and then, which it takes for a change, with or without fast checks). SIGUSR1 makes it
# fail as argv[1] says: "spin" (an endless loop in the main thread) or
# "block" (both threads wait for a lock that is never released: futex).
COMPONENT = r"""
import random, signal, sys, threading, time
mode, log_path = sys.argv[1], sys.argv[2]
held = threading.Lock()
held.acquire()
failing = threading.Event()
log = open(log_path, "a", buffering=1)
def work(seed, logs):
    rng = random.Random(seed)
    n = 0
    while True:
        if failing.is_set():
            held.acquire()  # never released
        sum(range(rng.randint(100, 3000)))  # 5 to 100 µs of cpu, at random
        n += 1
        if logs and n % 2 == 0:
            log.write(f"tick {n}\n")
        time.sleep(0.05)
def fail(*_):
    if mode == "spin":
        while True:
            pass
    failing.set()
    held.acquire()
signal.signal(signal.SIGUSR1, fail)
threading.Thread(target=work, args=(2, False), daemon=True).start()
work(1, True)
"""
FAST = 0.25


def component(mode: str, log_path, processes: list[subprocess.Popen]) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", COMPONENT, mode, str(log_path)])
    processes.append(process)
    return process


def test_agent_samples_at_once_after_a_check_and_never_within_a_period_of_a_sample(router: Router, cleanup, tmp_path):
    """In the agent's own loop (its clock given): checks a period after each sample, a kill sampled at the next, two follow-ups."""
    from qbfd.agent.config import load_config
    from qbfd.agent.service import Agent

    _agents, processes, closers = cleanup
    process = component("steady", tmp_path / "c.log", processes)
    observations = router.observations("fast_loop", "c")
    closers.append(observations.close)
    clock = [100.0]
    agent = Agent(load_config(robot="fast_loop", watch=[("c", f"pid:{process.pid}")]), router.session,
                  monotonic=lambda: clock[0])
    closers.insert(0, agent.close)
    agent.start()
    agent.prime()
    (c,) = agent.components
    clock[0] = c.next_due
    agent.sample(c, clock[0])
    assert c.next_check == pytest.approx(clock[0] + FAST)  # counted from the sample
    for _ in range(3):  # steady: the checks change nothing
        clock[0] = c.next_check
        agent.fast_check(c, clock[0])
    assert (c.seq, c.early_samples) == (1, 0)
    process.kill()
    wait_for(lambda: c.watch.quick_reading(clock[0]) is None, what="the process to be gone")
    clock[0] = c.next_check
    agent.fast_check(c, clock[0])
    assert (c.seq, c.early_samples) == (2, 1)
    last = observations.wait(lambda items: items[-1] if len(items) == 2 else None, "the early observation")
    assert not last.alive and last.interval == pytest.approx(4 * FAST)  # since the sample, three checks before
    assert c.next_check == float("inf")  # no process to read: only the samples due look for one
    # two follow-ups one period apart, then the adaptive interval again
    for seq in (3, 4):
        assert c.next_due == pytest.approx(clock[0] + FAST)
        clock[0] = c.next_due
        agent.sample(c, clock[0])
        assert c.seq == seq
    assert c.next_due - clock[0] >= 1.0  # min_interval: the change (death) brought it down to it
    intervals = [o.interval for o in observations.wait(lambda items: items if len(items) == 4 else None, "4")]
    assert intervals[2:] == pytest.approx([FAST, FAST])


# alone: beside another test in two workers a fast check once fired on the steady process (a full suite run:
# one sample at once and its two follow-ups), whose threads the loaded host held off the CPU; that is the load
@pytest.mark.alone
def test_steady_component_is_published_no_more_often_with_fast_checks(router: Router, cleanup, tmp_path):
    """Two agents watch one steady real process, fast checks on and off: over the same 20 s they publish as often.

    Both sample at a fixed 2 s (min = max interval): the adaptive rate alone shortens an interval whenever the
    process's noise crosses a floor (on a loaded host its involuntary switches do), each agent at its own times,
    so with it the two counts differed by that noise; fixed, a publication more can only be a fast check's."""
    agents, processes, closers = cleanup
    log_path = tmp_path / "steady.log"
    steady = component("steady", log_path, processes)
    arrivals = {}
    for robot, fast in (("fast_on", str(FAST)), ("fast_off", "0")):
        arrivals[robot] = router.observations(robot, "steady")
        closers.append(arrivals[robot].close)
        agents.append(AgentProcess(
            router, "--robot", robot, "--watch", f"steady=pid:{steady.pid}", "--log", f"steady={log_path}",
            "--fast-check", fast, "--min-interval", "2", "--max-interval", "2", "-v",
        ))
    # both sampling (at their one interval, 2 s), then 20 s counted
    for robot, observations in arrivals.items():
        observations.wait(lambda items: items and items[-1].interval > 1.9, f"{robot} at its slowest interval", 30)
    start = time.monotonic()
    wait_for(lambda: time.monotonic() - start >= 20.0, 30, "20 s", interval=0.2)
    end = time.monotonic()
    counted = {robot: [o for at, o in a.since(start) if at < end] for robot, a in arrivals.items()}
    intervals = {r: [round(o.interval, 2) for o in c] for r, c in counted.items()}
    print(f"steady, observations in 20 s: {intervals}")
    early = [line for line in agents[0].stderr if "sampled at once" in line]  # each says what changed
    assert len(counted["fast_on"]) <= len(counted["fast_off"]) + 1, (intervals, early)
    # a sample at once comes at a check (0.25 to 1.75 s after a sample), its follow-ups 0.25 s after it; a late
    # loop only lengthens intervals
    assert min(intervals["fast_on"]) > 1.5, (intervals, early)
    assert not early, early
    # and the fast checks did run: the console lines were counted between samples too
    assert all(o.metrics.get("console_rate", 0) > 5 for o in counted["fast_on"])


# alone: a bound of two fast periods (0.5 s) also measures a neighbour's load; beside another test in two
# workers the agent once published 1.5 and 2.25 s apart
@pytest.mark.alone
@pytest.mark.parametrize("failure", ["spin", "block", "kill"])
def test_failure_is_published_within_two_fast_periods(router: Router, cleanup, tmp_path, failure: str):
    """A real process that starts to spin, blocks in a futex, or is killed is published about two fast periods later, not max_interval."""
    agents, processes, closers = cleanup
    robot = f"fast_{failure}"
    process = component(failure, tmp_path / "c.log", processes)
    arrivals = router.observations(robot, "c")
    closers.append(arrivals.close)
    agents.append(AgentProcess(
        router, "--robot", robot, "--watch", f"c=pid:{process.pid}", "--min-interval", "1", "--max-interval", "4",
        "--fast-check", str(FAST), "-v",
    ))
    # steady at the slowest interval: without a fast check the failure would wait up to 4 s
    arrivals.wait(lambda items: items and items[-1].interval > 3.9, "the slowest interval", 40)
    seen = len(arrivals.snapshot())
    wait_for(lambda: len(arrivals.snapshot()) > seen, 10, "a sample due", interval=0.01)
    changed = time.monotonic()  # just after a sample: the next one is 4 s away
    if failure == "kill":
        process.kill()
    else:
        process.send_signal(signal.SIGUSR1)
    at, first = wait_for(lambda: next(iter(arrivals.since(changed)), None), 10, "an observation after the change")
    latency = at - changed
    print(f"{failure}: first observation {latency:.3f} s after the change ({latency / FAST:.1f} fast periods)")
    assert latency < 4 * FAST, latency  # about 2 periods; 4 leaves room for a loaded machine, far below 4 s
    assert first.interval >= FAST * 0.9  # never the rates of a tiny interval
    if failure == "kill":
        assert not first.alive
    elif failure == "spin":
        assert first.alive and first.metrics["cpu"] > 40.0, first.metrics
    else:
        assert first.alive and first.metrics["threads_lock_wait"] == 1.0, first.metrics
        assert first.metrics["cpu"] < 5.0
    assert any("sampled at once" in line for line in agents[0].stderr)
    # two follow-ups a period apart, wholly after the change, then the adaptive rate (min_interval 1 s)
    later = wait_for(lambda: arrivals.since(changed)[:4] if len(arrivals.since(changed)) >= 4 else None, 10, "follow-ups")
    assert [round(o.interval / FAST) for _at, o in later[1:3]] == [1, 1], [o.interval for _at, o in later]
    assert later[3][1].interval > 0.9
