"""The diagnoser's pure core: warm-up, stepping, staleness, plug-in isolation and recombination, with a fake clock."""

from __future__ import annotations

import pytest

from qbfd.common.schema import Observation
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import DiagnosisEngine


def obs(seq, t, robot="r1", component="planner", alive=True, **metrics):
    return Observation(robot=robot, component=component, seq=seq, t=t, interval=1.0, alive=alive, metrics=metrics)


NORMAL = {"cpu": 20.0, "memory": 30e6, "threads": 4.0, "msg_rate": 10.0, "console_rate": 2.0}
DEADLOCK = {"cpu": 0.0, "memory": 30e6, "threads": 4.0, "msg_rate": 0.0, "console_rate": 0.0}


def warmed(engine, t0=1000.0, seconds=10, component="planner", robot="r1"):
    t = t0
    for i in range(seconds + 1):
        est = engine.observe(obs(i, t, robot, component, **NORMAL), t)
        t += 1.0
    return t, seconds + 1


@pytest.fixture
def engine():
    return DiagnosisEngine(load_config(overrides={"warmup": 10.0, "stale_after": 5.0}))


def test_warmup_is_warn_then_normal_operation_is_ok(engine):
    """During warm-up the estimate is WARN 'warming up'; afterwards normal readings are OK."""
    first = engine.observe(obs(0, 1000.0, **NORMAL), 1000.0)
    assert first.level == "WARN" and "warming up" in first.message and first.posterior == {}
    t, seq = warmed(engine, 1001.0, 10)
    est = engine.observe(obs(seq, t, **NORMAL), t)
    assert est.level == "OK" and est.diagnosis == "ok" and est.detection == "ok"
    assert abs(sum(est.posterior.values()) - 1) < 1e-9


def test_deadlock_readings_are_diagnosed_and_recovery_returns_to_ok(engine):
    """A few deadlock readings make the MAP diagnosis 'deadlock' (ERROR); normal readings bring it back to OK."""
    t, seq = warmed(engine)
    for _ in range(3):
        est = engine.observe(obs(seq, t, **DEADLOCK), t)
        t, seq = t + 1, seq + 1
    assert est.diagnosis == "deadlock" and est.level == "ERROR" and est.detection == "failure"
    for _ in range(5):
        est = engine.observe(obs(seq, t, **NORMAL), t)
        t, seq = t + 1, seq + 1
    assert est.diagnosis == "ok" and est.level == "OK"


def test_crash_is_diagnosed_from_a_dead_process(engine):
    """alive false with rates at zero and no process metrics is a crash."""
    t, seq = warmed(engine)
    for _ in range(3):
        est = engine.observe(obs(seq, t, alive=False, msg_rate=0.0, console_rate=0.0), t)
        t, seq = t + 1, seq + 1
    assert est.diagnosis == "crash"


def test_ticks_restamp_without_evidence_and_staleness_is_never_ok(engine):
    """With no evidence the tick re-stamps every slice, the belief unchanged; after stale_after the estimate is STALE."""
    t, seq = warmed(engine)
    last = engine.observe(obs(seq, t, **NORMAL), t)
    out = engine.tick(t + 1.0)
    assert len(out) == 1 and out[0].level == "OK" and not out[0].stale
    assert out[0].t == last.t + 1.0 and out[0].posterior == last.posterior
    out = engine.tick(t + 6.0)
    assert out[0].stale and out[0].level == "STALE" and "no evidence" in out[0].message


def test_agent_gone_makes_its_components_stale(engine):
    """When the robot's agent liveliness token goes, its components are STALE at once, others untouched."""
    t, seq = warmed(engine, component="a")
    warmed(engine, component="b", robot="r2")
    out = engine.agent_alive("r1", False, t)
    assert [(e.robot, e.level) for e in out] == [("r1", "STALE")]
    assert engine.components[("r2", "b")].estimate.level != "STALE"
    out = engine.agent_alive("r1", True, t)
    # back, it says nothing new until it sends a new observation
    assert out[0].level == "STALE" and out[0].message == "agent back, no new evidence yet"
    est = engine.observe(obs(seq, t + 0.5, component="a", **NORMAL), t + 0.5)
    assert est.level == "OK" and not est.stale


def test_sequence_gaps_are_counted(engine):
    """Observations lost between agent and diagnoser show up as a sequence gap count."""
    t, seq = warmed(engine)
    engine.observe(obs(seq + 5, t, **NORMAL), t)
    assert engine.components[("r1", "planner")].counters.seq_gaps == 5


def test_a_failing_plugin_is_isolated_as_error(engine, monkeypatch):
    """A plug-in that raises turns only its component ERROR with the reason; others go on."""
    t, seq = warmed(engine, component="a")
    warmed(engine, component="b")
    comp = engine.components[("r1", "a")]

    def boom(evidence, dt):
        raise RuntimeError("broken model")

    monkeypatch.setattr(comp.plugin, "step", boom)
    est = engine.observe(obs(seq, t, component="a", **NORMAL), t)
    assert est.level == "ERROR" and "broken model" in est.message
    est_b = engine.observe(obs(seq, t, component="b", **NORMAL), t)
    assert est_b.level == "OK"


def test_robot_and_fleet_state_follow_components(engine):
    """A deadlocked component fails its robot (series by default) and the fleet counts one failed robot."""
    t, seq = warmed(engine, component="a")
    warmed(engine, component="b")
    warmed(engine, component="c", robot="r2")
    for _ in range(4):
        engine.observe(obs(seq, t, component="a", **DEADLOCK), t)
        t, seq = t + 1, seq + 1
    r1 = engine.robot_state("r1", t)
    r2 = engine.robot_state("r2", t)
    assert r1.level == "ERROR" and r1.failed == ["a"] and r1.detection == "failure"
    assert r2.detection == "ok"
    fleet = engine.fleet_state([r1, r2], t)
    assert fleet.level == "ERROR" and fleet.p_failure > 0.5
    assert fleet.expected_failed == pytest.approx(r1.p_failure + r2.p_failure)


def test_redundant_pair_from_config(tmp_path):
    """With structure any(sensor, all(a, b)), one failed planner leaves the robot ok; both fail it."""
    cfg = tmp_path / "d.toml"
    cfg.write_text(
        '[diagnoser]\nwarmup = 5.0\n[robots.r1]\nstructure = { gate = "any", children = '
        '["sensor", { gate = "all", children = ["a", "b"] }] }\n'
    )
    engine = DiagnosisEngine(load_config(cfg))
    t = 1000.0
    for name in ("sensor", "a", "b"):
        warmed(engine, t, 6, component=name)
    t, seq = 1007.0, 7
    for _ in range(4):
        engine.observe(obs(seq, t, component="a", **DEADLOCK), t)
        for name in ("sensor", "b"):
            engine.observe(obs(seq, t, component=name, **NORMAL), t)
        t, seq = t + 1, seq + 1
    state = engine.robot_state("r1", t)
    assert state.detection == "ok" and state.level == "WARN" and state.failed == ["a"]
    for _ in range(4):
        engine.observe(obs(seq, t, component="a", **DEADLOCK), t)
        engine.observe(obs(seq, t, component="b", **DEADLOCK), t)
        t, seq = t + 1, seq + 1
    state = engine.robot_state("r1", t)
    assert state.detection == "failure" and state.level == "ERROR" and state.failed == ["a", "b"]


def test_hints_ask_for_evidence_while_failing(engine):
    """A failing component gets a hint for faster sampling; a healthy one does not."""
    t, seq = warmed(engine, component="a")
    warmed(engine, component="b")
    for _ in range(3):
        engine.observe(obs(seq, t, component="a", **DEADLOCK), t)
        engine.observe(obs(seq, t, component="b", **NORMAL), t)
        t, seq = t + 1, seq + 1
    hints = engine.hints(t)
    assert [(h.component, h.interval) for h in hints] == [("a", 1.0)]
    assert engine.hints(t + 0.1) == []  # not repeated before half its ttl


def test_bad_config_names_file_and_field(tmp_path):
    """An unknown key, a bad gate or an unknown plug-in stops start-up with the file and field named."""
    from qbfd.common.errors import ConfigError

    cfg = tmp_path / "d.toml"
    cfg.write_text("[diagnoser]\nslise = 1.0\n")
    with pytest.raises(ConfigError, match="slise"):
        load_config(cfg)
    cfg.write_text('[[components]]\nmatch = "*"\nplugin = "nosuch"\n')
    with pytest.raises(ConfigError, match="nosuch"):
        load_config(cfg)
    cfg.write_text('[[components]]\nmatch = "*"\nmodel = "missing.toml"\n')
    with pytest.raises(ConfigError, match="components\\[0\\].model"):
        load_config(cfg)
    cfg.write_text('[[components]]\nmatch = "*"\nplugin = "mmae"\nsettings = { phi = 3.0 }\n')
    with pytest.raises(ConfigError, match="phi"):
        load_config(cfg)


def test_a_restarted_agent_is_recognised_even_if_its_first_samples_are_lost(engine):
    """A lower sequence number with a later source time is a new agent run, used at once; an old sample is not."""
    t, seq = warmed(engine)
    comp = engine.components[("r1", "planner")]
    est = engine.observe(obs(3, t, **DEADLOCK), t)  # seq 0..2 of the new run were lost
    assert est is not None and comp.counters.agent_restarts == 1
    assert engine.observe(obs(2, t - 5.0, **NORMAL), t) is None  # a late duplicate of the old run
    assert comp.counters.out_of_order == 1


def test_a_plugin_returning_an_invalid_estimate_is_error_not_frozen(engine, monkeypatch):
    """A posterior that does not sum to 1 makes the component ERROR with the reason, instead of raising."""
    from qbfd.diagnoser.plugins import PluginEstimate

    t, seq = warmed(engine)
    comp = engine.components[("r1", "planner")]
    monkeypatch.setattr(
        comp.plugin, "step", lambda e, dt: PluginEstimate({"ok": 0.5, "deadlock": 0.2}, 0.5, "failure", "ok")
    )
    est = engine.observe(obs(seq, t, **NORMAL), t)
    assert est.level == "ERROR" and "sum" in est.message
    assert engine.tick(t + 2.0)[0].level == "ERROR"


def test_a_model_that_does_not_compile_is_error_not_warm_up_forever(tmp_path):
    """When the learned baseline makes the model invalid, the component reads ERROR with the model named."""
    model = tmp_path / "m.toml"
    model.write_text(
        """
[model]
name = "m"
[observations.cpu]
levels = ["low", "normal", "high"]
relative = true
edges = [0.5, 2.0]
max_edges = [1.0, 2.0]
[normal]
cpu = "learned"
[root_causes.hot]
occurrence = 0.01
mttr = 10.0
effects = { cpu = "increased" }
"""
    )
    cfg = tmp_path / "d.toml"
    cfg.write_text(f'[diagnoser]\nwarmup = 2.0\n[[components]]\nmatch = "*"\nmodel = "{model}"\n')
    engine = DiagnosisEngine(load_config(cfg))
    t = 1000.0
    for i in range(6):  # edges clipped to [1, 2]: warm-up at 100 puts the learned normal level at the top
        est = engine.observe(obs(i, t, cpu=100.0), t)
        t += 1.0
    assert est.level == "ERROR" and "m.toml" in est.message and est.detection == "failure"


def test_components_beyond_the_limit_are_refused_and_counted():
    """Memory stays bounded: past max_components new names are dropped and counted."""
    engine = DiagnosisEngine(load_config(overrides={"warmup": 1.0, "max_components": 2}))
    assert engine.observe(obs(0, 1.0, component="a", **NORMAL), 1.0) is not None
    assert engine.observe(obs(0, 1.0, component="b", **NORMAL), 1.0) is not None
    assert engine.observe(obs(0, 1.0, component="c", **NORMAL), 1.0) is None
    assert engine.refused_components == 1 and len(engine.components) == 2


def test_default_staleness_follows_the_agents_longest_interval():
    """Without --stale-after, a component sampled every 10 s goes STALE after 30 s of silence, not 15."""
    engine = DiagnosisEngine(load_config(overrides={"warmup": 0.0}))
    o = Observation(robot="r1", component="slow", seq=0, t=0.0, interval=10.0, alive=True, metrics=NORMAL)
    engine.observe(o, 100.0)
    comp = engine.components[("r1", "slow")]
    assert engine.stale_after(comp) == 30.0
    assert not engine._is_stale(comp, 125.0) and engine._is_stale(comp, 131.0)


def test_a_component_that_never_runs_during_warm_up_is_reported_not_warming_forever(engine):
    """A process gone from the start is WARN for a while, then ERROR 'crash' once down for stale_after."""
    t = 1000.0
    est = engine.observe(obs(0, t, alive=False, msg_rate=0.0, console_rate=0.0), t)
    assert est.level == "WARN" and "not running" in est.message
    for i in range(1, 7):  # stale_after is 5 s in this fixture
        t += 1.0
        est = engine.observe(obs(i, t, alive=False, msg_rate=0.0, console_rate=0.0), t)
    assert est.level == "ERROR" and est.diagnosis == "crash" and est.detection == "failure"
    assert "not been running" in est.message
    t += 1.0
    est = engine.observe(obs(7, t, **NORMAL), t)  # it starts: back to warming up
    assert est.level == "WARN" and "warming up" in est.message


def test_a_component_gone_stale_is_forgotten_and_comes_back_warming_up():
    """No evidence for forget_after s (and STALE): dropped with its robot, counters kept; back later, it warms up anew."""
    engine = DiagnosisEngine(load_config(overrides={"warmup": 10.0, "stale_after": 5.0, "forget_after": 20.0}))
    t, seq = warmed(engine)
    camera_last, _ = warmed(engine, 990.0, 10, component="camera", robot="r2")
    camera_last -= 1.0  # its last observation
    engine.observe(obs(seq + 3, t, **NORMAL), t)  # three observations lost
    engine.observe(obs(0, 500.0, **NORMAL), t)  # out of order (older source time)
    last = t
    assert engine.forget(camera_last + 20.0) == []  # 20 s without evidence is the limit, not yet past it
    assert [(c.robot, c.name) for c in engine.forget(last + 20.0)] == [("r2", "camera")]
    assert engine.robots() == ["r1"]
    assert [(c.robot, c.name) for c in engine.forget(last + 20.5)] == [("r1", "planner")]
    assert engine.components == {} and engine.robots() == []
    totals = engine.counter_totals()
    assert totals.seq_gaps == 3 and totals.out_of_order == 1 and totals.observations == 2 * 11 + 2
    back = engine.observe(obs(0, last + 30.0, **NORMAL), last + 30.0)
    assert back.level == "WARN" and "warming up" in back.message
    assert engine.counter_totals().observations == totals.observations + 1


def test_forget_after_zero_keeps_components_for_ever():
    """forget_after = 0: a component stays (STALE) however long it is silent."""
    engine = DiagnosisEngine(load_config(overrides={"warmup": 10.0, "stale_after": 5.0, "forget_after": 0.0}))
    t, _ = warmed(engine)
    assert engine.forget(t + 1e7) == [] and list(engine.components) == [("r1", "planner")]
    assert engine.tick(t + 1e7)[0].level == "STALE"
