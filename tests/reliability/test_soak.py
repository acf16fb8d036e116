"""The soak's short form (``make soak`` runs the full 10 minutes and checks its latency and memory targets too):
100 robots × 10 components at 1 Hz, failures injected and recovered, through a real router and a real diagnoser
process, for a minute and a half. Here: nothing lost, every injected failure diagnosed while it lasted, queries answered."""

from __future__ import annotations

import pytest

from qbfd.bench.soak import run

pytestmark = pytest.mark.slow


def test_ninety_seconds_of_a_hundred_robots_lose_nothing_and_diagnose_every_injected_failure():
    result = run(minutes=1.5, robots=100, components=10, seed=7)
    print("\n", {k: v for k, v in result.items() if k != "missed_injections"})
    assert result["observations_received"] == result["observations_published"]
    assert result["seq_gaps"] == 0 and result["dropped"] == 0 and result["missed"] == 0
    assert result["injections"] >= 6
    assert result["missed_injections"] == [], "every injected failure diagnosed while it lasted"
    assert result["gets"] >= 0.9 * 80, "zenoh get answered about once a second"
