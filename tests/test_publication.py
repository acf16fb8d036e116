"""What the diagnoser publishes of each step (DiagnosisEngine.due): changes at once, the rest at most once a slice,
a heartbeat when nothing changes; queries and history always see the latest step. A session double records puts."""

from __future__ import annotations

from qbfd.common import keys
from qbfd.common.schema import Observation, decode_estimate, encode
from tests.test_service_isolation import NORMAL, Session, service_with

KEY = keys.estimate_key("r1", "a")


def observe(service, seq, now, alive=True, metrics=NORMAL):
    obs = Observation(robot="r1", component="a", seq=seq, t=now, interval=0.1, alive=alive,
                      metrics=metrics if alive else {})
    service._handle("obs", KEY.replace("/estimate", "/obs"), encode(obs), now)


def published(session):
    return [decode_estimate(p) for k, p in session.puts if k == KEY]


def warmed(session, clock):
    service = service_with(session, clock, republish_every=5.0)
    for seq in range(20):  # warm-up done, OK
        clock[0] += 0.1
        observe(service, seq, clock[0])
    assert decode_estimate(service.latest(KEY)).level == "OK"
    return service


def test_a_steady_component_observed_ten_times_a_slice_is_published_about_once_a_slice():
    session, clock = Session(), [1000.0]
    service = warmed(session, clock)
    session.puts.clear()
    held = service.counters.estimates_held
    for seq in range(20, 50):  # 3 s at 10 Hz
        clock[0] += 0.1
        observe(service, seq, clock[0])
        # a query answers the latest step, published or not
        assert decode_estimate(service.latest(KEY)).obs_seq == seq
    out = published(session)
    assert 3 <= len(out) <= 4, [e.obs_seq for e in out]
    assert all(b.t - a.t >= 1.0 - 1e-9 for a, b in zip(out, out[1:]))
    assert service.counters.estimates_held - held == 30 - len(out)
    # the history ends with the latest step too
    assert decode_estimate(service.history(KEY, 5)[-1]).obs_seq == 49 and len(service.history(KEY, 5)) == 5
    # the tick publishes the held-back latest step within a slice
    clock[0] += 1.0
    service._tick_estimates(clock[0])
    assert published(session)[-1].obs_seq == 49 and service.latest(KEY) == session.puts[-1][1]


def test_a_change_of_level_is_published_at_the_step_that_makes_it():
    session, clock = Session(), [1000.0]
    service = warmed(session, clock)
    before = decode_estimate(service.latest(KEY))
    session.puts.clear()
    seq = 20
    while decode_estimate(service.latest(KEY)).level == before.level:  # the process is gone
        clock[0] += 0.1
        observe(service, seq, clock[0], alive=False)
        seq += 1
        assert seq < 60, "the crash is never seen"
    changed = decode_estimate(service.latest(KEY))
    assert published(session)[-1] == changed, "the step that changed the level went out at once"


def test_nothing_changes_and_the_estimate_is_republished_every_republish_every():
    session, clock = Session(), [1000.0]
    service = warmed(session, clock)
    clock[0] += 1.0
    service._tick_estimates(clock[0])  # the held-back step goes out
    session.puts.clear()
    for _ in range(12):  # 12 s without evidence, stale_after is 30 s
        clock[0] += 1.0
        service._tick_estimates(clock[0])
    out = published(session)
    assert len(out) == 2 and out[1].t - out[0].t == 5.0  # republish_every
    assert all(e.level == "OK" and not e.stale for e in out)
