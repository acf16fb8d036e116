"""Tests of agent.rate: the adaptive sampling interval, a pure policy."""

from __future__ import annotations

import random

import pytest

from qbfd.agent.rate import DEFAULT_FLOORS, RatePolicy, SamplingRate, significant_change

STEADY = {"cpu": 10.0, "memory": 100e6, "threads": 4.0, "msg_rate": 20.0}


def settled(policy: RatePolicy | None = None) -> SamplingRate:
    """A rate that has seen the STEADY metrics long enough to sit at its maximum."""
    rate = SamplingRate(policy or RatePolicy(min_interval=1.0, max_interval=5.0, growth=1.5))
    for _ in range(10):
        rate.update(STEADY, alive=True)
    assert rate.interval == rate.policy.max_interval
    return rate


def test_first_sample_counts_as_a_change():
    """With nothing to compare with, the first sample keeps the fastest interval."""
    rate = SamplingRate(RatePolicy(min_interval=0.5, max_interval=4.0))
    assert rate.update(STEADY, alive=True) is True
    assert rate.changed == "alive"
    assert rate.next_interval(now=0.0) == 0.5


def test_steady_samples_lengthen_geometrically_up_to_max():
    """Each steady sample multiplies the interval by growth, capped at max_interval."""
    rate = SamplingRate(RatePolicy(min_interval=1.0, max_interval=5.0, growth=1.5))
    intervals = []
    for _ in range(7):
        rate.update(STEADY, alive=True)
        intervals.append(rate.interval)
    assert intervals == pytest.approx([1.0, 1.5, 2.25, 3.375, 5.0, 5.0, 5.0])


def test_significant_change_resets_to_min():
    """A metric moving by more than the threshold and its floor brings back the fastest rate."""
    rate = settled()
    assert rate.update({**STEADY, "cpu": 95.0}, alive=True) is True
    assert rate.changed == "cpu"
    assert rate.interval == 1.0


def test_change_below_the_absolute_floor_is_steady():
    """Near zero a large relative change is noise when its size is below the floor."""
    rate = settled()
    idle = {**STEADY, "cpu": 0.1}
    rate.update(idle, alive=True)
    for _ in range(10):
        rate.update(idle, alive=True)
    # 0.1 % -> 3 % is thirty-fold, but 2.9 points is below the cpu floor
    assert rate.update({**idle, "cpu": 3.0}, alive=True) is False
    assert rate.interval == 5.0


def test_change_below_the_relative_threshold_is_steady():
    """A change above the floor but below the threshold (10 % of 100 MB) is steady."""
    rate = settled(RatePolicy(threshold=0.25))
    assert rate.update({**STEADY, "memory": 110e6}, alive=True) is False
    assert rate.update({**STEADY, "memory": 150e6}, alive=True) is True


def test_liveness_and_appearing_metrics_are_changes():
    """Death, a metric lost (missing evidence) and a metric gained each count as a change."""
    rate = settled()
    assert rate.update({"msg_rate": 20.0}, alive=False) is True
    assert rate.changed == "alive"
    rate = settled()
    without_cpu = {k: v for k, v in STEADY.items() if k != "cpu"}
    assert rate.update(without_cpu, alive=True) is True
    assert rate.changed == "cpu"
    assert rate.update(STEADY, alive=True) is True
    assert rate.changed == "cpu"


def test_significant_change_names_the_metric_and_uses_floors():
    """significant_change reports the first changed metric, with per-metric floors."""
    floors = {"a": 10.0}
    assert significant_change({"a": 100.0}, {"a": 105.0}, 0.01, floors) is None  # 5 < floor 10
    assert significant_change({"a": 100.0}, {"a": 111.0}, 0.01, floors) == "a"
    assert significant_change({"b": 4.0}, {"b": 6.0}, 0.25, floors, default_floor=1.0) == "b"
    assert significant_change({"b": 4.0}, {}, 0.25, floors) == "b"


def test_configured_floors_override_the_defaults():
    """A floor given in the policy replaces the default one of that metric only."""
    rate = settled(RatePolicy(floors={"cpu": 50.0}))
    assert DEFAULT_FLOORS["cpu"] < 30.0
    assert rate.update({**STEADY, "cpu": 40.0}, alive=True) is False  # +30 < 50
    assert rate.update({**STEADY, "cpu": 40.0, "threads": 6.0}, alive=True) is True  # +50 % > 25 %


def test_hint_shortens_the_interval_until_its_deadline():
    """A hint bounds the interval while it holds and expires on its own."""
    rate = settled()
    rate.request(interval=1.5, until=100.0, now=90.0)
    assert rate.next_interval(now=90.0) == 1.5
    assert rate.next_interval(now=99.9) == 1.5
    assert rate.next_interval(now=100.0) == 5.0
    assert rate.requested(now=100.0) is None


def test_hint_cannot_go_below_min_or_slow_down_sampling():
    """A hint faster than min_interval is raised to it; a slower one changes nothing."""
    rate = settled()
    rate.request(interval=0.01, until=10.0, now=0.0)
    assert rate.next_interval(now=1.0) == 1.0
    rate.update({**STEADY, "cpu": 99.0}, alive=True)  # interval back to min
    rate.request(interval=4.0, until=10.0, now=1.0)
    assert rate.next_interval(now=1.0) == 1.0


def test_new_hint_replaces_the_old_and_expired_hint_is_ignored():
    """A renewal replaces the previous request; a request already past its deadline does nothing."""
    rate = settled()
    rate.request(interval=1.0, until=10.0, now=0.0)
    rate.request(interval=2.0, until=20.0, now=1.0)
    assert rate.next_interval(now=15.0) == 2.0
    fresh = settled()
    fresh.request(interval=1.0, until=5.0, now=6.0)
    assert fresh.next_interval(now=6.0) == 5.0
    with pytest.raises(ValueError):
        fresh.request(interval=float("nan"), until=10.0, now=0.0)


def test_policy_is_checked_at_construction():
    """Impossible settings are refused with a message naming them."""
    with pytest.raises(ValueError, match="min_interval"):
        RatePolicy(min_interval=5.0, max_interval=1.0)
    with pytest.raises(ValueError, match="growth"):
        RatePolicy(growth=1.0)
    with pytest.raises(ValueError, match="threshold"):
        RatePolicy(threshold=-0.1)
    with pytest.raises(ValueError, match="floor of 'cpu'"):
        RatePolicy(floors={"cpu": -1.0})


def test_interval_always_stays_within_bounds():
    """Whatever the metrics and hints, the next interval is within [min, max]."""
    rng = random.Random(1234)
    policy = RatePolicy(min_interval=0.2, max_interval=3.0, growth=1.3)
    rate = SamplingRate(policy)
    now = 0.0
    for _ in range(2000):
        metrics = {"cpu": rng.choice([0.0, 5.0, 50.0, 100.0]), "threads": float(rng.randint(1, 3))}
        rate.update(metrics, alive=rng.random() > 0.05)
        if rng.random() < 0.1:
            rate.request(rng.uniform(0.01, 5.0), now + rng.uniform(-1.0, 5.0), now)
        interval = rate.next_interval(now)
        assert policy.min_interval <= interval <= policy.max_interval
        now += interval
