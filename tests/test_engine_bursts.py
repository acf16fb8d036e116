"""A burst of observations through DiagnosisEngine.observe_many equals the same observations one by one.

The engine steps the plug-ins of a burst together (the QBFD filter's batched
form); the reference is :meth:`DiagnosisEngine.observe`, the path every other
engine test checks, on a second engine fed the same stream.
"""

from __future__ import annotations

import math
import random

import pytest

from qbfd.common.schema import Observation
from qbfd.diagnoser.config import load_config
from qbfd.diagnoser.engine import DiagnosisEngine
from qbfd.diagnoser.plugins.qbfd import QbfdPlugin

RULES = """
[[components]]
match = "soft*"
plugin = "qbfd_soft"
[[components]]
match = "kf*"
plugin = "mmae"
[[components]]
match = "sig*"
plugin = "fault_signature"
"""
NAMES = [f"c{i}" for i in range(24)] + ["soft0", "soft1", "soft2", "kf0", "kf1", "sig0", "sig1"]


def engine(tmp_path) -> DiagnosisEngine:
    path = tmp_path / "diagnoser.toml"
    path.write_text("[diagnoser]\nwarmup = 8.0\nwarmup_min_samples = 4\nstale_after = 6.0\nadapt_every = 5.0\n"
                    "adapt_window = 10\n" + RULES)
    return DiagnosisEngine(load_config(path))


def stream(seed: int) -> list[tuple[float, Observation]]:
    """Two robots' components at about 1 Hz over 80 s, each its own normal level, with deadlocks, endless loops,
    crashes, a silent spell, repeats and sequence numbers going back, in arrival order."""
    rng = random.Random(seed)
    out = []
    for robot in ("r1", "r2"):
        for name in NAMES:
            base = {"cpu": rng.uniform(5, 60), "memory": rng.uniform(2e7, 2e8), "threads": float(rng.randint(2, 12)),
                    "msg_rate": rng.uniform(1, 50), "console_rate": rng.uniform(0, 5)}
            fault_at = 1000.0 + rng.uniform(25, 60)
            fault = rng.choice(["deadlock", "loop", "crash", None])
            t, seq = 1000.0 + rng.uniform(0, 1), 0
            while t < 1080.0:
                alive, metrics = True, {k: v * rng.uniform(0.9, 1.1) for k, v in base.items()}
                if fault and fault_at <= t < fault_at + 10:
                    if fault == "deadlock":
                        metrics.update(cpu=0.0, msg_rate=0.0, console_rate=0.0)
                    elif fault == "loop":
                        metrics.update(cpu=99.0, msg_rate=0.0)
                    else:
                        alive, metrics = False, {"msg_rate": 0.0, "console_rate": 0.0}
                obs = Observation(robot=robot, component=name, seq=seq, t=t, interval=1.0, alive=alive, metrics=metrics)
                out.append((t + rng.uniform(0, 0.05), obs))
                if rng.random() < 0.03:
                    out.append((t + 0.06, obs))  # a repeat: out of order
                seq += 1
                t += rng.uniform(0.8, 1.2) if not (1040 <= t < 1048 and name == "c3") else 9.0  # c3 goes quiet once
    return sorted(out, key=lambda item: item[0])


def same(a, b) -> None:
    if a is None or b is None:
        assert a is b
        return
    x, y = a.model_dump(), b.model_dump()
    assert x.keys() == y.keys()
    for k in x:
        if k == "posterior":
            assert list(x[k]) == list(y[k])
            assert list(x[k].values()) == pytest.approx(list(y[k].values()), abs=1e-9)
        elif isinstance(x[k], float):
            assert x[k] == pytest.approx(y[k], abs=1e-9), k
        else:
            assert x[k] == y[k], k


@pytest.mark.parametrize("seed", range(3))
def test_bursts_give_the_estimates_of_one_observation_at_a_time(tmp_path, seed):
    """Every estimate of every observation is the same, whatever the bursts (1 to 80 observations, several of
    one component in some), over warm-up, adaptation, failures, repeats and a stale spell; QBFD rows were
    stepped together."""
    one, many = engine(tmp_path), engine(tmp_path)
    items = stream(seed)
    rng = random.Random(100 + seed)
    stepped_together = []
    seen: set[tuple[str, str]] = set()
    original = QbfdPlugin.step_many.__func__

    def counting(cls, plugins, evidence, dts):
        stepped_together.append(len(plugins))
        return original(cls, plugins, evidence, dts)

    QbfdPlugin.step_many = classmethod(counting)  # type: ignore[method-assign]
    try:
        i = 0
        while i < len(items):
            size = rng.choice([1, 2, 5, 17, 80])
            burst = items[i:i + size]
            now = burst[-1][0]
            got = many.observe_many([o for _, o in burst], now)
            expected = [one.observe(o, now) for _, o in burst]
            for g, e in zip(got, expected):
                same(g, e)
            seen.update((g.level, g.diagnosis) for g in got if g is not None)
            for t in range(math.floor(burst[0][0]), math.floor(now)):
                if t % 3 == 0:  # ticks between bursts, as the service's
                    ticked = many.tick(now)
                    for g, e in zip(ticked, one.tick(now)):
                        same(g, e)
                    seen.update((g.level, g.diagnosis) for g in ticked)
            i += size
    finally:
        QbfdPlugin.step_many = classmethod(original)  # type: ignore[method-assign]
    assert max(stepped_together) >= 20  # the burst's QBFD rows in one call
    # the comparison went through warm-up, health, each failure and a stale spell
    levels = {level for level, _ in seen}
    assert {"WARN", "OK", "ERROR", "STALE"} <= levels, seen
    assert {"deadlock", "crash"} <= {d for level, d in seen if level == "ERROR"}, seen
    for key, c in one.components.items():
        assert c.counters == many.components[key].counters


def test_a_plugin_that_raises_in_a_burst_is_isolated_and_no_filter_steps_twice(tmp_path, monkeypatch):
    """A QBFD plug-in whose step raises in a burst: the batched step raises and steps none (all or none), the
    engine steps each on its own, so only that component reads ERROR plug-in failed and every other filter of
    the burst stepped exactly once; MMAE plug-ins, which do not step together, are stepped one by one, once."""
    eng = engine(tmp_path)
    items = [o for _, o in stream(7) if o.robot == "r1"]
    per_round = len(NAMES)
    for k in range(0, 12 * per_round, per_round):
        eng.observe_many(items[k:k + per_round], items[k + per_round - 1].t)
    broken = eng.components[("r1", "c5")].plugin
    assert all(eng.components[("r1", n)].plugin is not None for n in NAMES)  # all diagnosed by now
    real_step = QbfdPlugin.step

    def step(self, evidence, dt):
        if self is broken:
            raise FloatingPointError("boom")
        return real_step(self, evidence, dt)

    monkeypatch.setattr(QbfdPlugin, "step", step)
    monkeypatch.setattr(QbfdPlugin, "steps_together", classmethod(lambda cls: True))  # still batched
    from qbfd.diagnoser.plugins import qbfd as qbfd_module

    real_step_filters = qbfd_module.step_filters
    batched: list[int] = []

    def step_filters(filters, evidence, slices):
        batched.append(len(filters))
        if broken.filter in filters:  # as the real one does with a row it cannot bin: raises, none stepped
            raise FloatingPointError("boom")
        return real_step_filters(filters, evidence, slices)

    monkeypatch.setattr(qbfd_module, "step_filters", step_filters)
    mmae_steps: list[object] = []
    mmae = type(eng.components[("r1", "kf0")].plugin)
    real_mmae = mmae.step
    monkeypatch.setattr(mmae, "step", lambda self, e, dt: (mmae_steps.append(self), real_mmae(self, e, dt))[1])
    # one observation of each component (the latest of the next stretch): one step each
    burst = list({o.component: o for o in items[12 * per_round:14 * per_round]}.values())
    filters = {n: eng.components[("r1", n)].plugin.filter for n in NAMES if n.startswith("c")}
    before = {n: f.steps for n, f in filters.items()}
    results = eng.observe_many(burst, burst[-1].t)
    by_name = {o.component: r for o, r in zip(burst, results) if r is not None}
    assert by_name["c5"].level == "ERROR" and "plug-in qbfd failed: FloatingPointError: boom" in by_name["c5"].message
    assert all("failed" not in r.message for n, r in by_name.items() if n != "c5")
    assert eng.components[("r1", "c5")].counters.plugin_errors >= 1
    stepped = {n for n in filters if n in by_name}
    assert {n: filters[n].steps - before[n] for n in stepped - {"c5"}} == {n: 1 for n in stepped - {"c5"}}
    kf = [eng.components[("r1", n)].plugin for n in ("kf0", "kf1") if n in by_name]
    assert kf and sorted(map(id, mmae_steps)) == sorted(map(id, kf))
    assert batched and max(batched) >= 20  # the QBFD rows were handed over together first


def test_an_observation_that_raises_in_a_burst_loses_none_of_the_others(tmp_path, monkeypatch):
    """An exception while taking one observation in goes to on_error; the burst's others are estimated."""
    eng = engine(tmp_path)
    items = [o for _, o in stream(8) if o.robot == "r2"][:300]
    eng.observe_many(items[:200], items[199].t)
    deriver = eng.components[("r2", "c2")].deriver
    monkeypatch.setattr(deriver, "derive", lambda now, evidence: (_ for _ in ()).throw(KeyError("bad")))
    errors = []
    burst = items[200:300]
    results = eng.observe_many(burst, burst[-1].t, lambda o, exc: errors.append((o.component, type(exc))))
    assert errors and all(e == ("c2", KeyError) for e in errors)
    assert all(r is None for o, r in zip(burst, results) if o.component == "c2")
    assert all(r is not None for o, r in zip(burst, results) if o.component in ("c1", "c7"))
    last = [o for o in burst if o.component == "c2"][-1]
    with pytest.raises(KeyError):  # without on_error, it is the caller's
        eng.observe_many([last.model_copy(update={"seq": last.seq + 1, "t": last.t + 1.0})], last.t + 1.0)


def test_without_on_error_what_came_before_the_error_is_stepped_and_what_came_after_is_not_taken_in(
        tmp_path, monkeypatch):
    """A burst c1, c7, c2 (raises), c3 without on_error: the error is raised after c1 and c7 were stepped
    (each filter one step further, its estimate the engine's latest), and c3 was not taken in at all."""
    eng = engine(tmp_path)
    items = [o for _, o in stream(8) if o.robot == "r2" and o.t < 1020.0]  # warmed up, before any failure
    for k in range(0, len(items), 30):
        eng.observe_many(items[k:k + 30], items[min(k + 29, len(items) - 1)].t)
    monkeypatch.setattr(eng.components[("r2", "c2")].deriver, "derive",
                        lambda now, evidence: (_ for _ in ()).throw(KeyError("bad")))
    comps = {n: eng.components[("r2", n)] for n in ("c1", "c7", "c2", "c3")}
    before = {n: (c.plugin.filter.steps, c.last_seq, c.counters.observations) for n, c in comps.items()}
    now, latest = items[-1].t + 1.0, {o.component: o for o in items}
    burst = [latest[n].model_copy(update={"seq": latest[n].seq + 1, "t": now}) for n in ("c1", "c7", "c2", "c3")]
    with pytest.raises(KeyError):
        eng.observe_many(burst, now)
    for n in ("c1", "c7"):
        steps, seq, _ = before[n]
        assert (comps[n].plugin.filter.steps, comps[n].last_seq) == (steps + 1, seq + 1)
        assert comps[n].estimate.obs_seq == seq + 1
    assert (comps["c3"].plugin.filter.steps, comps["c3"].last_seq, comps["c3"].counters.observations) == before["c3"]
    assert comps["c2"].plugin.filter.steps == before["c2"][0]


def test_the_states_and_hints_the_engine_builds_unvalidated_are_what_validation_would_make(tmp_path):
    """Robot states, the fleet state and hints are built without validation: each one, over a stream with
    failures and stale spells, validates to an equal message and encodes to the same bytes."""
    from qbfd.common.schema import FleetState, Hint, RobotState, encode

    eng = engine(tmp_path)
    checked = {"robot": 0, "fleet": 0, "hint": 0}
    items = stream(4)
    for k in range(0, len(items), 50):
        burst = items[k:k + 50]
        now = burst[-1][0]
        eng.observe_many([o for _, o in burst], now)
        states = eng.robot_states(eng.robots(), now)
        made = [(RobotState, rs, "robot") for rs in states] + [(FleetState, eng.fleet_state(states, now), "fleet")]
        made += [(Hint, h, "hint") for h in eng.hints(now)]
        for cls, message, kind in made:
            again = cls.model_validate(message.model_dump())
            assert again == message and encode(again) == encode(message)
            checked[kind] += 1
    assert checked["robot"] > 100 and checked["fleet"] > 50 and checked["hint"] > 10, checked
