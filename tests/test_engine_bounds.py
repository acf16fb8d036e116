"""What no publisher can do to the engine: lock a component out with one forged observation, grow a message
past the limit, or keep invented components for ever. Pure engine, fake clock."""

from __future__ import annotations

import random

import pytest

from qbfd.common.errors import ConfigError
from qbfd.common.schema import MAX_MESSAGE_BYTES, Observation, encode
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import RESYNC_SAMPLES, RESYNC_SECONDS, DiagnosisEngine

NORMAL = {"cpu": 20.0, "memory": 30e6, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}
T0 = 1000.0


def obs(seq, t, component="planner", robot="r1", incarnation=None):
    return Observation(robot=robot, component=component, seq=seq, t=t, interval=1.0, alive=True, metrics=NORMAL,
                       incarnation=incarnation)


def engine_for(**overrides) -> DiagnosisEngine:
    """An engine whose clock and wall clock agree (wall_offset 0), warm after 5 samples."""
    return DiagnosisEngine(load_config(overrides={"warmup": 5.0, "stale_after": 5.0, **overrides}))


class Agent:
    """One component's agent: a sample a second, source time equal to the engine's clock."""

    def __init__(self, engine, component="planner", incarnation=None, t=T0, seq=0):
        self.engine, self.component, self.incarnation, self.t, self.seq = engine, component, incarnation, t, seq

    def send(self, n=1):
        used = []
        for _ in range(n):
            used.append(self.engine.observe(obs(self.seq, self.t, self.component, incarnation=self.incarnation), self.t))
            self.seq += 1
            self.t += 1.0
        return used


def counters(engine):
    return engine.counter_totals()


def test_a_forged_huge_seq_is_refused_and_what_follows_is_used():
    """seq 2^63 stamped now is a jump beyond max_seq_jump: refused, counted; every real sample after it is used."""
    engine = engine_for()
    agent = Agent(engine, incarnation=7)
    agent.send(10)
    assert engine.observe(obs(2**63, agent.t, incarnation=7), agent.t) is None
    assert all(est is not None and est.obs_seq == agent.seq - 5 + i for i, est in enumerate(agent.send(5)))
    c = counters(engine)
    assert c.seq_jumps == 1 and c.out_of_order == 0 and c.resyncs == 0 and c.seq_gaps == 0


def test_a_forged_far_future_time_is_refused_before_it_creates_anything():
    """t 10^7 s ahead is refused and counted, for a known component and for a new name alike; nothing locks out."""
    engine = engine_for()
    agent = Agent(engine)
    agent.send(10)
    assert engine.observe(obs(2**63, agent.t + 1e7), agent.t) is None
    assert engine.observe(obs(0, agent.t + 1e7, component="ghost"), agent.t) is None
    assert engine.refused_future == 2 and ("r1", "ghost") not in engine.components
    assert all(est is not None for est in agent.send(5))
    assert counters(engine).out_of_order == 0
    limit = engine.settings.max_clock_ahead
    assert engine.observe(obs(agent.seq, agent.t + limit - 1), agent.t) is not None  # within the bound: used


def test_a_forged_observation_within_the_bounds_locks_out_only_until_the_resync():
    """A jump of 500 stamped 30 s ahead is used; the real samples after it, older, are taken up again after
    RESYNC_SAMPLES over RESYNC_SECONDS, counted as out of order and one resync, and used from then on."""
    engine = engine_for()
    agent = Agent(engine)
    agent.send(10)
    assert engine.observe(obs(agent.seq + 500, agent.t + 30.0), agent.t) is not None
    refused = 0
    while agent.send()[0] is None:
        refused += 1
        assert refused < 10, "the real stream stays locked out"
    assert refused == max(RESYNC_SAMPLES - 1, int(RESYNC_SECONDS))
    assert all(est is not None for est in agent.send(5))
    c = counters(engine)
    assert c.out_of_order == refused and c.resyncs == 1


def test_a_long_outage_beyond_the_jump_bound_is_taken_up_again():
    """After more lost samples than max_seq_jump the real stream resumes after a few refusals, not never."""
    engine = engine_for(max_seq_jump=100)
    agent = Agent(engine)
    agent.send(10)
    agent.seq += 5000
    agent.t += 5000.0
    results = agent.send(10)
    assert results[-1] is not None and sum(r is None for r in results) <= RESYNC_SAMPLES
    assert counters(engine).seq_jumps >= 1 and counters(engine).resyncs == 1


def test_a_burst_of_old_duplicates_does_not_rewind_the_stream():
    """Samples already used, delivered again all at once, are out of order and never taken up as a stream."""
    engine = engine_for()
    agent = Agent(engine)
    agent.send(20)
    for seq in range(5, 15):  # their source times are old; they all arrive at the same moment
        assert engine.observe(obs(seq, T0 + seq), agent.t) is None
    assert counters(engine).resyncs == 0 and counters(engine).out_of_order == 10
    assert agent.send()[0].obs_seq == 20


def test_a_restarted_agent_is_recognised_at_once_by_its_incarnation():
    """After a forged sample stamped 30 s ahead, a restarted agent (seq 0, earlier time) is used at once:
    its incarnation differs. Without incarnations a restart is seq back with a later source time."""
    engine = engine_for()
    agent = Agent(engine, incarnation=1)
    agent.send(10)
    engine.observe(obs(agent.seq + 10, agent.t + 30.0, incarnation=1), agent.t)
    restarted = Agent(engine, incarnation=2, t=agent.t + 1)
    assert restarted.send()[0] is not None
    assert counters(engine).agent_restarts == 1 and counters(engine).out_of_order == 0

    legacy = engine_for()
    old = Agent(legacy, component="cam")
    old.send(10)
    assert Agent(legacy, component="cam", t=old.t + 2).send()[0] is not None  # seq 0, later source time
    assert counters(legacy).agent_restarts == 1
    # the same incarnation going back in seq is no restart, whatever its time says
    assert legacy.observe(obs(0, old.t + 50, component="cam", incarnation=None), old.t + 3) is not None
    same = engine_for()
    one = Agent(same, incarnation=9)
    one.send(10)
    assert same.observe(obs(0, one.t + 1, incarnation=9), one.t + 1) is None
    # nor one without an incarnation, once the component's agent sends them
    assert same.observe(obs(0, one.t + 2, incarnation=None), one.t + 2) is None
    assert counters(same).out_of_order == 2 and counters(same).agent_restarts == 0
    # an agent that starts sending incarnations is a restart
    assert Agent(legacy, component="cam", incarnation=5, t=old.t + 60).send()[0] is not None


def test_random_forgeries_never_keep_a_real_component_from_its_estimates():
    """Seeded: among random forged observations (any seq, times up to 10^7 s ahead, other incarnations), the real
    agent's samples are used again within RESYNC_SAMPLES + 2 of each forgery."""
    rng = random.Random(9)
    engine = engine_for()
    agent = Agent(engine, incarnation=42)
    agent.send(10)
    for _ in range(50):
        seq = rng.choice([0, agent.seq + rng.randint(1, 2000), 2**63, 2**64 - 1, max(0, agent.seq - 3)])
        ahead = rng.choice([0.0, 10.0, 59.0, 61.0, 1e7])
        incarnation = rng.choice([42, 43, None])
        engine.observe(obs(seq, agent.t + ahead, incarnation=incarnation), agent.t)
        results = agent.send(RESYNC_SAMPLES + 2)
        assert results[-1] is not None, (seq, ahead, incarnation)


def test_forgotten_after_ten_minutes_unless_named_in_a_structure(tmp_path):
    """By default a silent component is forgotten after 600 s (counted); one named in its robot's structure stays."""
    config = tmp_path / "diagnoser.toml"
    config.write_text('[diagnoser]\nwarmup = 5.0\nstale_after = 5.0\n'
                      '[robots.r1]\nstructure = { gate = "any", children = ["planner", "lidar"] }\n')
    engine = DiagnosisEngine(load_config(config))
    assert engine.settings.forget_after == 600.0
    for component in ("planner", "lidar", "ghost"):
        Agent(engine, component=component).send(3)
    engine.observe(obs(0, T0 + 2, robot="r2", component="x"), T0 + 2)
    assert engine.forget(T0 + 2 + 600.0) == []
    gone = engine.forget(T0 + 3 + 600.0)
    assert sorted((c.robot, c.name) for c in gone) == [("r1", "ghost"), ("r2", "x")]
    assert engine.forgotten_components == 2
    assert set(engine.components) == {("r1", "planner"), ("r1", "lidar")}
    assert engine.robots() == ["r1"]


def test_a_robot_with_its_agent_up_is_in_the_fleet_without_components():
    """A robot whose agent is up but has sent nothing is listed STALE, claiming no failure; it leaves with its agent."""
    engine = engine_for()
    engine.agent_alive("r9", True, T0)
    assert engine.robots() == ["r9"]
    state = engine.robot_state("r9", T0)
    assert state.level == "STALE" and state.p_failure == 0.0 and state.detection == "ok" and state.components == {}
    engine.agent_alive("r9", False, T0 + 1)
    assert engine.robots() == []


def long_name(i: int, width: int = 64) -> str:
    return f"c{i}".ljust(width, "x")


def test_a_robot_state_fits_the_message_limit_listing_the_worst_first():
    """5,000 components of 64-character names: the state fits MAX_MESSAGE_BYTES, lists every failed and stale one,
    counts the rest in omitted, and still recombines all of them."""
    engine = engine_for(warmup=0.0, warmup_min_samples=1)
    names = [long_name(i) for i in range(5000)]
    for i, name in enumerate(names):
        engine.observe(obs(0, T0, component=name), T0)
    failed = {names[7], names[4000]}
    for name in failed:  # dead processes, sample after sample: a crash
        for seq in range(1, 8):
            engine.observe(Observation(robot="r1", component=name, seq=seq, t=T0 + seq, interval=1.0, alive=False,
                                       metrics={}), T0 + seq)
    state = engine.robot_state("r1", T0 + 8)
    data = encode(state)
    assert len(data) <= MAX_MESSAGE_BYTES
    assert state.omitted > 0 and len(state.components) + state.omitted == 5000
    assert set(state.failed) == failed and state.level == "ERROR" and state.p_failure > 0.99
    assert all(state.components[n] == "ERROR" for n in failed)


def test_the_never_seen_message_and_the_fleet_stay_bounded(tmp_path):
    """A structure naming 3,000 components never seen gives a short message; 3,000 robots fit one fleet state."""
    children = ", ".join(f'"{long_name(i)}"' for i in range(3000))
    config = tmp_path / "diagnoser.toml"
    config.write_text(f'[robots.r1]\nstructure = {{ gate = "all", children = [{children}] }}\n')
    engine = DiagnosisEngine(load_config(config))
    state = engine.robot_state("r1", T0)
    assert len(state.message) <= 600 and state.message.endswith("2992 more") and state.level != "OK"
    assert len(encode(state)) <= MAX_MESSAGE_BYTES
    fleet_engine = engine_for(warmup=0.0, warmup_min_samples=1)
    for i in range(3000):
        fleet_engine.observe(obs(0, T0, robot=long_name(i), component="c"), T0)
    states = fleet_engine.robot_states(fleet_engine.robots(), T0)
    fleet = fleet_engine.fleet_state(states, T0)
    assert len(encode(fleet)) <= MAX_MESSAGE_BYTES and fleet.omitted > 0
    assert len(fleet.robots) + fleet.omitted == 3000
    assert fleet.expected_failed == pytest.approx(sum(s.p_failure for s in states))


@pytest.mark.parametrize("robots, problem", [
    ('[robots.".."]\nstructure = { gate = "any", children = ["a"] }\n', "robot name '..' is refused"),
    (f'[robots.r1]\nstructure = {{ gate = "any", children = ["{"c" * 65}"] }}\n', "65 characters long"),
    ('[fleet]\nstructure = { gate = "any", children = ["r1", "."] }\n', "robot name '.' is refused"),
])
def test_names_in_a_structure_follow_the_rules_of_keys(tmp_path, robots, problem):
    """A configuration naming a robot or component no key could carry stops start-up, naming it."""
    config = tmp_path / "diagnoser.toml"
    config.write_text(robots)
    with pytest.raises(ConfigError, match=problem):
        load_config(config)


def test_thousands_forgotten_at_once_take_a_few_log_lines(caplog):
    """3,000 invented components forgotten in one call: ten named, one line for the rest."""
    engine = engine_for(forget_after=60.0)
    for i in range(3000):
        engine.observe(obs(0, T0, component=f"ghost{i}"), T0)
    with caplog.at_level("INFO", logger="qbfd.diagnoser"):
        assert len(engine.forget(T0 + 61.0)) == 3000
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 11 and lines[-1] == "forgot 2990 more components without evidence for over 60 s"
