"""The fault-signature reference method on hand-made traces whose right answer is obvious."""

from __future__ import annotations

import random

import pytest

from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import ConfigError
from qbfd.common.model import compile_model, parse_model
from qbfd.diagnoser.plugins import create
from qbfd.diagnoser.plugins.fault_signature import FaultSignaturePlugin, expected_levels

NORMAL = {"cpu": 20.0, "rate": 3.0, "alive": 1.0}
DEADLOCK = {"cpu": 0.1, "rate": 0.0, "alive": 1.0}
LOOP = {"cpu": 99.0, "rate": 0.0, "alive": 1.0}
CRASH = {"rate": 0.0, "alive": 0.0}  # a dead process sends no cpu


def small_model() -> CompiledModel:
    """cpu {zero, normal, high}, rate {zero, normal}, alive {dead, alive}; deadlock, loop, crash."""
    spec = parse_model(
        {
            "model": {"name": "small", "slice": 1.0, "prior_ok": 0.97},
            "observations": {
                "cpu": {"levels": ["zero", "normal", "high"], "edges": [1.0, 50.0]},
                "rate": {"levels": ["zero", "normal"], "edges": [0.5]},
                "alive": {"levels": ["dead", "alive"], "edges": [0.5], "noise": 0.01},
            },
            "normal": {"alive": "alive"},
            "root_causes": {
                "deadlock": {"mtbf": 3600.0, "mttr": 60.0, "effects": {"cpu": "zero", "rate": "zero"}},
                "loop": {"mtbf": 3600.0, "mttr": 60.0, "effects": {"cpu": "high", "rate": "zero"}},
                "crash": {
                    "mtbf": 3600.0,
                    "mttr": 60.0,
                    "effects": {"alive": "dead", "rate": "zero", "cpu": "any"},
                },
            },
        }
    )
    return compile_model(spec).model


@pytest.fixture()
def model() -> CompiledModel:
    return small_model()


def run(plugin, trace, dt=1.0):
    return [plugin.step(ev, dt).diagnosis for ev in trace]


def test_created_through_registry(model):
    """The registry builds the plug-in by name with its default settings."""
    plugin = create("fault_signature", model)
    assert isinstance(plugin, FaultSignaturePlugin)
    assert plugin.name == "fault_signature"
    assert plugin.hold_seconds == 5.0


def test_signatures_come_from_the_cpt(model):
    """Expected level sets are the CPT levels at >= 1/K and an 'any' effect is no literal."""
    e = expected_levels(model)
    cpu, rate, alive = 0, 1, 2
    assert e[0] == [{1}, {1}, {1}]  # ok: cpu normal, rate normal, alive
    assert e[1] == [{0}, {0}, {1}]  # deadlock: cpu zero, rate zero, alive (unchanged)
    assert e[2] == [{2}, {0}, {1}]  # loop: cpu high, rate zero, alive
    assert e[3][cpu] is None and e[3][rate] == {0} and e[3][alive] == {0}  # crash


def test_normal_readings_give_ok(model):
    """Failure-free readings are diagnosed ok with a crisp posterior."""
    plugin = create("fault_signature", model)
    est = plugin.step(NORMAL, 1.0)
    assert est.diagnosis == "ok" and est.detection == "ok"
    assert est.posterior == {"ok": 1.0, "deadlock": 0.0, "loop": 0.0, "crash": 0.0}
    assert est.p_failure == 0.0


def test_failures_and_recovery(model):
    """Deadlock, loop and crash readings are diagnosed at once, and normal readings recover to ok."""
    plugin = create("fault_signature", model)
    trace = [NORMAL, DEADLOCK, DEADLOCK, NORMAL, LOOP, NORMAL, CRASH, CRASH]
    # the crash trace sends no cpu: with 1 s steps the last cpu (normal) is still
    # held, and crash has no cpu literal, so it matches on rate and alive
    assert run(plugin, trace) == ["ok", "deadlock", "deadlock", "ok", "loop", "ok", "crash", "crash"]
    est = plugin.step(DEADLOCK, 1.0)
    assert est.detection == "failure" and est.p_failure == 1.0


def test_symbol_held_for_hold_seconds_then_forgotten(model):
    """A cpu symbol is used for hold_seconds after it arrived and is unknown afterwards."""
    plugin = create("fault_signature", model, {"hold_seconds": 5.0})
    assert plugin.step(DEADLOCK, 1.0).diagnosis == "deadlock"
    # cpu zero (held, 4 s old) with rate normal: no rule matches, deadlock is kept
    assert plugin.step({"rate": 3.0, "alive": 1.0}, 4.0).diagnosis == "deadlock"
    assert plugin.known_symbols() == {"cpu": 0, "rate": 1, "alive": 1}
    assert plugin.last_matches == {}
    # 6 s old: cpu is forgotten, the ok rule matches on rate and alive
    assert plugin.step({"rate": 3.0, "alive": 1.0}, 2.0).diagnosis == "ok"
    assert plugin.known_symbols() == {"rate": 1, "alive": 1}
    assert plugin.last_matches == {"ok": 2}


def test_hold_exactly_at_the_limit_and_zero_hold(model):
    """A symbol exactly hold_seconds old is still held; with hold_seconds 0 only this step's symbols count."""
    plugin = create("fault_signature", model, {"hold_seconds": 2.5})
    plugin.step(DEADLOCK, 1.0)
    plugin.step(None, 2.5)
    assert plugin.known_symbols() == {"cpu": 0, "rate": 0, "alive": 1}
    plugin.step(None, 1e-9)
    assert plugin.known_symbols() == {}
    zero = create("fault_signature", model, {"hold_seconds": 0.0})
    zero.step(DEADLOCK, 1.0)
    assert zero.known_symbols() == {"cpu": 0, "rate": 0, "alive": 1}
    zero.step({"rate": 3.0}, 0.1)
    assert zero.known_symbols() == {"rate": 1}


def test_no_match_keeps_previous_estimate(model):
    """Evidence no signature explains (cpu high with messages flowing) keeps the previous decision."""
    plugin = create("fault_signature", model)
    unexplained = {"cpu": 99.0, "rate": 3.0, "alive": 1.0}
    assert plugin.step(unexplained, 1.0).diagnosis == "ok"  # initially ok
    assert plugin.step(DEADLOCK, 1.0).diagnosis == "deadlock"
    assert plugin.step(unexplained, 1.0).diagnosis == "deadlock"
    assert plugin.last_matches == {}


def test_no_known_literal_does_not_match(model):
    """No evidence, unknown names, NaN and a crash rule whose only known observation is unconstrained never match."""
    plugin = create("fault_signature", model)
    plugin.step(DEADLOCK, 1.0)
    for ev in (None, {}, {"temperature": 80.0}, {"cpu": float("nan")}, {"rate": None}):
        assert plugin.step(ev, 10.0).diagnosis == "deadlock"
        assert plugin.last_matches == {} and plugin.known_symbols() == {}
    # only cpu known: crash has no cpu literal, so it is not among the matches
    plugin.step({"cpu": 99.0}, 10.0)
    assert plugin.last_matches == {"loop": 1}


def test_most_specific_rule_wins(model):
    """With alive unknown, cpu zero and rate zero match deadlock (2 literals) over crash (1 literal)."""
    plugin = create("fault_signature", model)
    est = plugin.step({"cpu": 0.1, "rate": 0.0}, 1.0)
    assert plugin.last_matches == {"deadlock": 2, "crash": 1}
    assert est.diagnosis == "deadlock"


def test_tie_keeps_previous_if_tied(model):
    """Only rate zero known ties deadlock, loop and crash: the previous decision (loop) is kept."""
    plugin = create("fault_signature", model)
    assert plugin.step(LOOP, 1.0).diagnosis == "loop"
    assert plugin.step({"rate": 0.0}, 10.0).diagnosis == "loop"
    assert plugin.last_matches == {"deadlock": 1, "loop": 1, "crash": 1}


def test_tie_without_previous_takes_first_in_model_order(model):
    """A tie not containing the previous decision (ok) goes to the first tied state in model order."""
    plugin = create("fault_signature", model)
    assert plugin.step({"rate": 0.0}, 1.0).diagnosis == "deadlock"


def test_tie_with_ok_prefers_ok_over_other_failures(model):
    """Only alive known ties ok, deadlock and loop: after a crash the decision is ok, after a deadlock it stays."""
    plugin = create("fault_signature", model)
    assert plugin.step(CRASH, 1.0).diagnosis == "crash"
    assert plugin.step({"alive": 1.0}, 10.0).diagnosis == "ok"
    assert plugin.last_matches == {"ok": 1, "deadlock": 1, "loop": 1}
    plugin.step(DEADLOCK, 1.0)
    assert plugin.step({"alive": 1.0}, 10.0).diagnosis == "deadlock"


def test_snapshot_restore_continues_identically(model):
    """A restored plug-in continues a random trace exactly like the original."""
    rng = random.Random(7)
    pool = [NORMAL, DEADLOCK, LOOP, CRASH, {"rate": 0.0}, {"cpu": 30.0}, {"alive": 1.0}, None]
    a = create("fault_signature", model)
    for _ in range(20):
        a.step(rng.choice(pool), rng.uniform(0.0, 3.0))
    b = create("fault_signature", model)
    b.restore(a.snapshot())
    assert b.snapshot() == a.snapshot()
    for _ in range(50):
        ev, dt = rng.choice(pool), rng.uniform(0.0, 3.0)
        assert a.step(ev, dt) == b.step(ev, dt)


def test_restore_rejects_bad_snapshots(model):
    """Snapshots naming unknown states, observations or out-of-range bins are refused."""
    plugin = create("fault_signature", model)
    for bad in (
        {"previous": "melted", "held": {}},
        {"previous": "ok", "held": {"temperature": [0, 0.0]}},
        {"previous": "ok", "held": {"cpu": [3, 0.0]}},
        {"previous": "ok", "held": {"cpu": [0, -1.0]}},
        {"previous": "ok", "held": {"cpu": "zero"}},
    ):
        with pytest.raises(ValueError):
            plugin.restore(bad)


@pytest.mark.parametrize(
    "settings, key",
    [({"hold_seconds": -1.0}, "hold_seconds"), ({"hold_seconds": "soon"}, "hold_seconds"), ({"hold": 5.0}, "hold")],
)
def test_invalid_settings_raise_config_error(model, settings, key):
    """A negative or non-numeric hold or an unknown key stops construction with a ConfigError naming it."""
    with pytest.raises(ConfigError, match=key):
        create("fault_signature", model, settings)
