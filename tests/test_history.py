"""EstimateHistory answers ?history=N byte for byte as the estimates were published (the oracle: encode of each)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from qbfd.common.schema import Estimate, encode
from qbfd.diagnoser.history import EstimateHistory

STATES = ("ok", "deadlock", "endless_loop", "crash", "resource_leak")


def _posterior(weights):
    total = sum(weights)
    return dict(zip(STATES, (w / total for w in weights)))


estimates = st.builds(
    lambda t, warm, weights, level, stale, seq, msg, ev, diag: Estimate(
        robot="r1", component="a", t=t, plugin="qbfd",
        posterior={} if warm else _posterior(weights),
        p_failure=0.0 if warm else 1.0 - _posterior(weights)["ok"],
        detection="failure" if level == "ERROR" else "ok", diagnosis="ok" if warm else diag,
        level=level, stale=stale, obs_seq=seq, message=msg, evidence_t=ev,
    ),
    t=st.floats(1e9, 2e9),
    warm=st.booleans(),
    weights=st.lists(st.floats(0.01, 1.0), min_size=5, max_size=5),
    level=st.sampled_from(["OK", "WARN", "ERROR", "STALE"]),
    stale=st.booleans(),
    seq=st.none() | st.integers(0, 2**64 - 1),
    msg=st.sampled_from(["", "warming up: 3 samples, 20 s left", "no evidence for 16 s", "crash (p_failure 0.99)"]),
    ev=st.none() | st.floats(1e9, 2e9),
    diag=st.sampled_from(STATES),
)


@settings(derandomize=True, database=None, deadline=None, max_examples=200)
@given(seq=st.lists(estimates, max_size=40), capacity=st.integers(1, 17), n=st.integers(0, 50))
def test_last_n_are_the_published_bytes_oldest_first(seq, capacity, n):
    history = EstimateHistory(capacity)
    for est in seq:
        history.append(est)
    kept = seq[-capacity:] if seq else []
    want = [encode(e) for e in kept][-n:] if n else []
    assert history.last(n) == want
    assert len(history) == len(kept)


def test_rows_grow_by_doubling_while_warming_up_and_take_the_capacity_once_diagnosed():
    history = EstimateHistory(300)
    warming = Estimate(robot="r1", component="a", t=1e9, plugin="qbfd", posterior={}, p_failure=0.0,
                       detection="ok", diagnosis="ok", level="WARN", stale=False, obs_seq=1)
    est = Estimate(robot="r1", component="a", t=1e9, plugin="qbfd", posterior=_posterior([1, 1, 1, 1, 1]),
                   p_failure=0.8, detection="failure", diagnosis="crash", level="ERROR", stale=False, obs_seq=3)
    for _ in range(5):
        history.append(warming)
    assert len(history._rows) == 8  # 4, then doubled: a short life (an invented name) costs little
    history.append(est)
    assert len(history._rows) == 300 and len(history) == 6  # diagnosed: what it keeps, at once
    for _ in range(400):
        history.append(est)
    assert len(history._rows) == 300 and len(history) == 300
    assert history._rows.itemsize <= 90  # what a row costs, against ~400 bytes encoded
    assert history.last(2) == [encode(est)] * 2
