"""The state file and the engine around restarts, without processes: save, restore, refuse, reset, and no drift to ok."""

from __future__ import annotations

import os
import random

import msgpack
import pytest

from qbfd.common import keys
from qbfd.common.errors import InvalidNameError
from qbfd.diagnoser import state
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import DiagnosisEngine
from tests.test_engine import DEADLOCK, NORMAL, obs, warmed

WALL = 1_800_000_000.0  # wall time of the save


def config(**overrides):
    return load_config(overrides={"warmup": 10.0, "stale_after": 5.0, **overrides})


def failing_engine():
    """r1/planner deadlocked (ERROR), r1/cam healthy (OK), r1/new still warming up, at the returned time."""
    engine = DiagnosisEngine(config())
    t, seq = warmed(engine, component="planner")
    warmed(engine, component="cam")
    for _ in range(4):
        engine.observe(obs(seq, t, component="planner", **DEADLOCK), t)
        engine.observe(obs(seq, t, component="cam", **NORMAL), t)
        t, seq = t + 1, seq + 1
    engine.observe(obs(0, t, component="new", **NORMAL), t)
    return engine, t, seq


def saved(engine, now, tmp_path, wall=WALL):
    path = tmp_path / state.FILE_NAME
    state.write_atomic(path, state.encode(state.capture(engine, now), wall))
    return path


def test_a_restored_engine_goes_on_where_it_stopped(tmp_path):
    """After save and restore a failing component is still ERROR with its diagnosis, a healthy one OK without warm-up."""
    engine, t, seq = failing_engine()
    before = {c: engine.components[("r1", c)].estimate for c in ("planner", "cam")}
    assert before["planner"].diagnosis == "deadlock" and before["cam"].level == "OK"
    path = saved(engine, t, tmp_path)
    fresh = DiagnosisEngine(config())
    restored = {e.component: e for e in state.restore(fresh, state.load(path), now=50.0, wall=WALL + 1.0)}
    assert set(restored) == {"planner", "cam", "new"}
    assert restored["planner"].level == "ERROR" and restored["planner"].diagnosis == "deadlock"
    assert restored["planner"].posterior == pytest.approx(before["planner"].posterior)
    assert restored["cam"].level == "OK" and restored["cam"].posterior == pytest.approx(before["cam"].posterior)
    assert "warming up" in restored["new"].message
    # the next observations are diagnosed at once, with the restored model: no new warm-up
    now = 51.0
    cam = fresh.observe(obs(seq, now, component="cam", **NORMAL), now)
    planner = fresh.observe(obs(seq, now, component="planner", **DEADLOCK), now)
    assert cam.level == "OK" and cam.posterior and "warming up" not in cam.message
    assert planner.diagnosis == "deadlock" and planner.level == "ERROR"
    # the sequence numbers went on too: an old observation is out of order
    assert fresh.observe(obs(seq - 3, now, component="cam", **NORMAL), now) is None


def test_the_agent_incarnation_is_kept(tmp_path):
    """An old observation of the same agent process, replayed after a restart, is out of order, not a new agent."""
    engine = DiagnosisEngine(config())
    t = 1000.0
    def incarnated(seq, at):
        return obs(seq, at, **NORMAL).model_copy(update={"incarnation": 77})

    for seq in range(12):
        engine.observe(incarnated(seq, t), t)
        t += 1.0
    fresh = DiagnosisEngine(config())
    state.restore(fresh, state.load(saved(engine, t, tmp_path)), now=2000.0, wall=WALL)
    assert fresh.observe(incarnated(5, 2000.0), 2000.0) is None
    cam = fresh.components[("r1", "planner")]
    assert cam.counters.out_of_order == 1 and cam.counters.agent_restarts == 0
    assert fresh.observe(incarnated(12, 2001.0), 2001.0).level == "OK"


def test_the_time_it_was_down_keeps_staleness_going_and_is_not_predicted_over(tmp_path):
    """Restored after a long stop, a failing component is STALE with its last diagnosis and p_failure."""
    engine, t, _ = failing_engine()
    p_before = engine.components[("r1", "planner")].estimate.p_failure
    path = saved(engine, t, tmp_path)
    fresh = DiagnosisEngine(config())
    restored = {e.component: e for e in state.restore(fresh, state.load(path), now=50.0, wall=WALL + 3600.0)}
    assert restored["planner"].level == "STALE" and restored["planner"].diagnosis == "deadlock"
    assert restored["planner"].p_failure == pytest.approx(p_before)


def test_the_file_is_versioned_msgpack_written_atomically(tmp_path):
    """The file says its format and version, holds the compiled model and belief; no temporary file is left; mode 0600."""
    engine, t, _ = failing_engine()
    path = saved(engine, t, tmp_path)
    data = msgpack.unpackb(path.read_bytes())
    assert data["format"] == "qbfd-diagnoser-state" and data["version"] == 1 and data["written"] == WALL
    planner = next(c for c in data["components"] if c["component"] == "planner")
    assert planner["model"]["format"] == "qbfd-compiled/1" and len(planner["belief"]["belief"]) == 5
    assert planner["estimate"]["diagnosis"] == "deadlock" and planner["last_seq"] == 14
    assert set(planner["adapted"]["samples"]) <= set(engine.components[("r1", "planner")].rule.model.needs_baseline)
    assert os.listdir(tmp_path) == [state.FILE_NAME]
    assert path.stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize(
    "content, names",
    [
        (random.Random(7).randbytes(300), "not msgpack"),
        (msgpack.packb({"format": "something-else", "version": 1}), "format"),
        (msgpack.packb([1, 2, 3]), "format"),
    ],
)
def test_a_foreign_file_is_refused_naming_it(tmp_path, content, names):
    """Random bytes or another format: a StateError that names the file and what is wrong."""
    path = tmp_path / state.FILE_NAME
    path.write_bytes(content)
    with pytest.raises(state.StateError) as err:
        state.load(path)
    assert str(path) in str(err.value) and names in str(err.value)


def test_a_bad_field_is_named_with_its_place(tmp_path):
    """A p_failure above 1 in the second component is refused as components.1.estimate.p_failure."""
    engine, t, _ = failing_engine()
    data = msgpack.unpackb(saved(engine, t, tmp_path).read_bytes())
    data["components"][1]["estimate"]["p_failure"] = 2.0
    path = tmp_path / "bad.state"
    path.write_bytes(msgpack.packb(data))
    with pytest.raises(state.StateError, match=r"bad\.state: components\.1\.estimate\.p_failure: "):
        state.load(path)
    aside = state.move_aside(path)
    assert not path.exists() and aside.name.startswith("bad.state.bad-")


def test_a_component_that_does_not_fit_starts_fresh_alone(tmp_path):
    """A belief of the wrong length is refused for its component only; the others are restored."""
    engine, t, _ = failing_engine()
    data = msgpack.unpackb(saved(engine, t, tmp_path).read_bytes())
    planner = next(c for c in data["components"] if c["component"] == "planner")
    planner["belief"]["belief"] = [1.0]
    path = tmp_path / state.FILE_NAME
    path.write_bytes(msgpack.packb(data))
    fresh = DiagnosisEngine(config())
    restored = {e.component for e in state.restore(fresh, state.load(path), now=50.0, wall=WALL)}
    assert restored == {"cam", "new"} and ("r1", "planner") not in fresh.components


@pytest.mark.parametrize(
    "posterior, named",
    [
        ({"ok": float("nan"), "deadlock": 1.0}, "posterior['ok']"),
        ({"ok": 0.5, "deadlock": 0.2}, "sum to 0.7"),
        ({"": 1.0}, "state '' is not a name"),
    ],
)
def test_a_stored_estimate_a_plugin_could_not_return_starts_its_component_fresh_alone(tmp_path, caplog, posterior,
                                                                                      named):
    """The stored estimate is checked as a plug-in's result is (estimates built from it are not validated again):
    one a plug-in could not return starts its component fresh, the others are restored."""
    engine, t, _ = failing_engine()
    data = msgpack.unpackb(saved(engine, t, tmp_path).read_bytes())
    planner = next(c for c in data["components"] if c["component"] == "planner")
    planner["estimate"]["posterior"] = posterior
    path = tmp_path / state.FILE_NAME
    path.write_bytes(msgpack.packb(data))
    fresh = DiagnosisEngine(config())
    restored = {e.component for e in state.restore(fresh, state.load(path), now=50.0, wall=WALL)}
    assert restored == {"cam", "new"} and ("r1", "planner") not in fresh.components
    assert any("r1/planner: state not restored" in r.getMessage() and named in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    "field, value",
    [("last_seq", -5), ("evidence_age", float("inf")), ("step_age", float("nan")), ("intervals", [1.0, float("inf")]),
     ("last_source_t", float("-inf"))],
)
def test_a_stored_sequence_number_or_age_no_observation_could_give_is_refused_naming_it(tmp_path, field, value):
    """What goes on the wire from the state (the seq as obs_seq, ages as evidence times) or decides staleness (the
    intervals) must be what an observation could have given: else the file is refused, the field named."""
    engine, t, _ = failing_engine()
    data = msgpack.unpackb(saved(engine, t, tmp_path).read_bytes())
    data["components"][0][field] = value
    path = tmp_path / "bad.state"
    path.write_bytes(msgpack.packb(data))
    with pytest.raises(state.StateError, match=rf"bad\.state: components\.0\.{field}"):
        state.load(path)


def test_a_changed_rule_keeps_the_old_model_while_the_new_one_learns(tmp_path):
    """Saved under qbfd, restored under qbfd_soft: the old plug-in goes on and a new baseline is learned beside it."""
    engine, t, seq = failing_engine()
    path = saved(engine, t, tmp_path)
    fresh = DiagnosisEngine(load_config(overrides={"warmup": 10.0, "stale_after": 5.0}, default_plugin="qbfd_soft"))
    state.restore(fresh, state.load(path), now=50.0, wall=WALL)
    cam = fresh.components[("r1", "cam")]
    assert cam.plugin.name == "qbfd" and cam.relearn is not None
    now = 51.0
    for i in range(12):
        est = fresh.observe(obs(seq + i, now, component="cam", **NORMAL), now)
        now += 1.0
    assert cam.relearn is None and cam.plugin.name == "qbfd_soft" and est.level == "OK"


def test_a_stale_failure_does_not_drift_to_ok_and_fails_its_robot():
    """Minutes without evidence: the deadlock keeps its p_failure, STALE, and its robot lists it as failed (ERROR)."""
    engine, t, _ = failing_engine()
    last = engine.components[("r1", "planner")].estimate
    for k in range(1, 301):
        engine.tick(t + k)
    est = engine.components[("r1", "planner")].estimate
    assert est.level == "STALE" and est.diagnosis == "deadlock" and est.p_failure == last.p_failure
    robot = engine.robot_state("r1", t + 300)
    assert robot.failed == ["planner"] and robot.level == "ERROR" and robot.p_failure >= last.p_failure


def test_a_component_that_never_ran_stays_a_crash():
    """A process that is never alive reads crash after stale_after, and minutes of ticks do not make it ok."""
    engine = DiagnosisEngine(config())
    t = 1000.0
    for seq in range(8):
        est = engine.observe(obs(seq, t, component="ghost", alive=False), t)
        t += 1.0
    assert est.level == "ERROR" and est.diagnosis == "crash"
    for k in range(1, 121):
        engine.tick(t + k)
    est = engine.components[("r1", "ghost")].estimate
    assert est.diagnosis == "crash" and est.p_failure == 1.0 and est.level == "STALE"


def test_a_reset_learns_a_new_baseline_only_from_what_is_not_failing():
    """While the running model reads deadlock nothing is learned; once it reads ok the new warm-up learns and takes over."""
    engine, t, seq = failing_engine()
    assert engine.reset_baseline("r1", "nosuch", t) is None
    said = engine.reset_baseline("r1", "planner", t)
    assert said.startswith("baseline of r1/planner reset: ")
    planner = engine.components[("r1", "planner")]
    old_plugin = planner.plugin
    for _ in range(15):  # still deadlocked: nothing learned, the diagnosis goes on
        est = engine.observe(obs(seq, t, component="planner", **DEADLOCK), t)
        t, seq = t + 1, seq + 1
    assert planner.relearn.samples == 0 and est.diagnosis == "deadlock" and "learning a new baseline" in est.message
    for _ in range(25):  # recovered: learned until the warm-up is complete, then the new model is used
        est = engine.observe(obs(seq, t, component="planner", **NORMAL), t)
        t, seq = t + 1, seq + 1
    assert planner.relearn is None and planner.plugin is not old_plugin and est.level == "OK"
    warming = engine.components[("r1", "new")]
    engine.reset_baseline("r1", "new", t)
    assert warming.plugin is None and warming.warm.samples == 0


def test_a_reset_during_a_restart_is_kept(tmp_path):
    """A reset's warm-up in progress is saved and restored with what it learned."""
    engine, t, seq = failing_engine()
    engine.reset_baseline("r1", "cam", t)
    for _ in range(3):
        engine.observe(obs(seq, t, component="cam", **NORMAL), t)
        t, seq = t + 1, seq + 1
    fresh = DiagnosisEngine(config())
    state.restore(fresh, state.load(saved(engine, t, tmp_path)), now=50.0, wall=WALL)
    assert fresh.components[("r1", "cam")].relearn.samples == 3


def test_baseline_reset_keys():
    """The reset key is built from two valid names and parsed back; wildcards are refused, other keys are no reset."""
    key = keys.baseline_reset_key("r1", "planner")
    assert key == "qbfd/r1/planner/baseline/reset" and keys.parse_baseline_reset(key) == ("r1", "planner")
    for other in ("qbfd/**", "qbfd/r1/planner/estimate", "qbfd/r1/planner/baseline", "x/r1/planner/baseline/reset"):
        assert keys.parse_baseline_reset(other) is None
    with pytest.raises(InvalidNameError):
        keys.parse_baseline_reset("qbfd/r1/*/baseline/reset")


def test_default_state_dir(monkeypatch, tmp_path):
    """systemd's STATE_DIRECTORY, else an absolute XDG_STATE_HOME, else ~/.local/state, each with qbfd."""
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/qbfd")
    assert str(state.default_state_dir()) == "/var/lib/qbfd"
    monkeypatch.delenv("STATE_DIRECTORY")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert state.default_state_dir() == tmp_path / "qbfd"
    monkeypatch.setenv("XDG_STATE_HOME", "relative/dir")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert state.default_state_dir() == tmp_path / ".local" / "state" / "qbfd"


@pytest.mark.parametrize("target, says", [("r1", "expected ROBOT/COMPONENT"), ("r1/*", "'*'"), ("../x", "'..'")])
def test_baseline_reset_takes_one_robot_and_component(target, says, capsys):
    """`qbfd baseline reset` refuses anything but ROBOT/COMPONENT with two valid names, naming the problem."""
    from qbfd.cli import build_parser

    with pytest.raises(SystemExit) as exit_:
        build_parser("baseline").parse_args(["baseline", "reset", target])
    assert exit_.value.code == 2 and says in capsys.readouterr().err
    args = build_parser("baseline").parse_args(["baseline", "reset", "r1/planner"])
    assert args.target == ("r1", "planner")
