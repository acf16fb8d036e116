"""The growth evidence (common.evidence._Trend) against a recomputation of the whole window at every sample."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qbfd.common.evidence import GROWING_METRICS, _Trend
from tests.oracles import trend_growth

WINDOW = 45.0


@st.composite
def traces(draw: st.DrawFn) -> tuple[float, list[tuple[float, float, float]]]:
    """A level sampled at irregular times: leaks, plateaus, one-off steps, noise, restarts of the clock."""
    floor = draw(st.sampled_from(sorted(GROWING_METRICS.values())))
    big = floor > 100  # memory in bytes, else counts of threads or descriptors
    t = draw(st.floats(0.0, 2.0e9))
    value = draw(st.floats(1.0e7, 2.0e9)) if big else float(draw(st.integers(1, 500)))
    out = []
    for _ in range(draw(st.integers(1, 400))):
        kind = draw(st.sampled_from(["leak", "flat", "noise", "step", "gap", "back"]))
        if kind == "back":
            t -= draw(st.floats(0.0, 30.0))  # a restarted trace: the history starts again
        else:
            t += draw(st.floats(40.0, 200.0)) if kind == "gap" else draw(st.floats(0.05, 3.0))
        if kind == "leak":
            value += draw(st.floats(0.0, 2.0e6)) if big else draw(st.integers(0, 2))
        elif kind == "noise":
            value = max(0.0, value + (draw(st.floats(-5.0e6, 5.0e6)) if big else draw(st.integers(-3, 3))))
        elif kind == "step":
            value += draw(st.floats(1.0e7, 1.0e8)) if big else draw(st.integers(5, 50))
        scale = value * draw(st.sampled_from([1.0, 1.0, 3.0]))  # memory_private is relative to the RSS
        out.append((t, value, scale))
    return floor, out


@settings(derandomize=True, database=None, deadline=None, max_examples=400)
@given(traces())
def test_the_running_sums_give_what_the_whole_window_gives(trace: tuple[float, list[tuple[float, float, float]]]) -> None:
    floor, points = trace
    trend = _Trend(WINDOW, floor)
    history: list[tuple[float, float, float]] = []
    for i, (t, value, scale) in enumerate(points):
        if history and t <= history[-1][0]:
            history = []
        history.append((t, value, scale))
        got = trend.add(t, value, scale)
        want, least = trend_growth(history, WINDOW, floor)
        if want is None or got is None:
            assert got == want, f"sample {i}"
            continue
        if (want == 0.0) != (got == 0.0):
            # only a slope that ties the floor (or zero) to rounding may fall on the other side
            assert least is not None and (math.isclose(least, floor, rel_tol=1e-9) or abs(least) < 1e-9 * floor), f"sample {i}"
            continue
        assert got == pytest.approx(want, rel=1e-7, abs=1e-15), f"sample {i}"


def test_a_steady_leak_grows_and_a_flat_level_does_not() -> None:
    trend = _Trend(WINDOW, GROWING_METRICS["threads"])
    got = [trend.add(float(t), 10.0 + t / 10.0) for t in range(120)]  # 6 threads more a minute
    assert got[:29] == [None] * 29  # not two thirds of the window yet
    # the window is t = 74 .. 119: 46 points, relative to their mean level
    assert got[-1] == pytest.approx(6.0 / (10.0 + sum(range(74, 120)) / 10.0 / 46), rel=1e-9)
    flat = _Trend(WINDOW, GROWING_METRICS["threads"])
    assert [flat.add(float(t), 10.0) for t in range(120)][-1] == 0.0


def test_a_restarted_process_starts_a_new_history() -> None:
    trend = _Trend(WINDOW, GROWING_METRICS["threads"])
    for t in range(100):
        trend.add(float(t), 10.0 + t)
    trend.clear()
    assert len(trend) == 0
    assert trend.add(100.0, 5.0) is None
