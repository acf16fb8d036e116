"""The detection benchmark's quick form injects real failures and records both sides' latencies (no timing assertions)."""

from __future__ import annotations

import json
import math

import pytest

from qbfd.bench.detection import SIDES, main, percentile, summarise
from qbfd.sim.component import FAILURE_KINDS


@pytest.mark.slow
def test_quick_detection_bench_records_each_failure_for_both_sides(tmp_path, capsys):
    """One injection of each type into 3 components: qbfd diagnosed each, every latency is positive or missed, sections kept."""
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"filter": {"kept": True}}))
    assert main(["--quick", "--injections", "1", "--slots", "3", "--results", str(results)]) == 0
    data = json.loads(results.read_text())
    assert data["filter"] == {"kept": True}
    section = data["detection"]
    assert sorted(i["kind"] for i in section["injections"]) == sorted(FAILURE_KINDS)
    for injection in section["injections"]:
        assert set(injection["latency_s"]) == set(SIDES)
        assert all(v is None or (math.isfinite(v) and v > 0) for v in injection["latency_s"].values()), injection
    for kind in FAILURE_KINDS:
        per = section["per_type"][kind]
        assert per["injections"] == 1
        assert per["qbfd"]["median_s"] > 0 and per["qbfd"]["missed"] == 0, per  # a diagnosis, however late
        assert set(per) >= {*SIDES, "qbfd_vs_prometheus", "target_met"}
    alarms = section["false_alarms"]
    assert alarms["healthy_s"] > 0 and set(alarms["counts"]) == {"qbfd", "prometheus", "prometheus_irate"}
    assert section["prometheus"]["polls"] > 0
    assert "Prometheus, rate rules" in capsys.readouterr().out  # the table


def test_percentiles_count_a_missed_detection_as_slower_than_any():
    """Nearest rank; a None (missed) sorts last, so a p95 that falls on it is None."""
    assert percentile([3.0, 1.0, 2.0], 0.5) == 2.0
    assert percentile([float(v) for v in range(1, 21)], 0.95) == 19.0
    assert percentile([1.0] * 19 + [None], 0.95) == 1.0
    assert percentile([1.0] * 18 + [None, None], 0.95) is None
    assert percentile([], 0.5) is None


def test_summary_per_type_and_the_target():
    """Median per side and type, missed counted, the target met only below 1.5 s and below Prometheus' median."""
    rows = [{"kind": kind, "latency_s": {"qbfd": q, "qbfd_error": q, "prometheus": p, "prometheus_irate": None}}
            for kind, q, p in (("deadlock", 1.0, 3.0), ("deadlock", 1.2, 3.2), ("crash", 0.5, 0.4),
                               ("endless_loop", 2.0, None))]
    summary = summarise(rows)
    assert summary["deadlock"]["qbfd"]["median_s"] == 1.0 and summary["deadlock"]["target_met"]
    assert not summary["crash"]["target_met"]  # below 1.5 s, but not below Prometheus
    assert summary["endless_loop"]["prometheus"]["missed"] == 1 and not summary["endless_loop"]["target_met"]
    assert summary["deadlock"]["prometheus_irate"]["median_s"] is None
