"""The pipeline benchmark's quick form runs and records sane figures (no timing assertions: the machine is shared)."""

from __future__ import annotations

import json
import math
import random

import msgpack
import pytest

from qbfd.bench.pipeline import PER_ROBOT, interval_field, main, observation_payload, observation_prefix
from qbfd.common.schema import decode_observation


@pytest.mark.slow
def test_quick_pipeline_bench_records_the_sustained_rate_the_ceilings_latency_and_memory(tmp_path, capsys):
    """--quick searches, counts, measures the half load and the memory, and records each consistently."""
    results = tmp_path / "results.json"
    assert main(["--quick", "--results", str(results)]) == 0
    section = json.loads(results.read_text())["pipeline"]

    trials = section["search"]["trials"]
    assert trials and all(t["rate"] > 0 and isinstance(t["passed"], bool) for t in trials)
    for t in trials:
        # a trial passes exactly when none of the reasons to fail it holds
        assert t["passed"] == (not t["why"]), t
        if t["passed"]:
            assert t["seq_gaps"] == 0 and t["dropped"] == 0 and t["applied"] >= t["put"] > 0
    sustained = section["sustained_per_s"]
    if sustained is not None:
        assert section["sustained"]["passed"] and section["sustained"]["rate"] == sustained
        assert section["sustained"]["cpu_cores"] > 0 and section["sustained"]["rss_mib"] > 0

    assert section["generator_ceiling_per_s"] > 0
    assert section["counting"]["trials"]
    counted = section["counting_ceiling_per_s"]
    if sustained and counted:
        assert math.isclose(section["sustained_vs_counting"], sustained / counted)

    half = section["half_load"]
    if sustained is not None:
        assert half["rate"] == sustained / 2
        assert 0 < half["matched"] <= half["observations"]
        assert half["latency_p50_s"] <= half["latency_p99_s"] <= half["latency_max_s"]
    else:
        assert half is None

    memory = section["memory"]
    assert memory["idle_rss_mib"] > 0
    assert [row["components"] for row in memory["sizes"]] == [500, 2000]
    for row in memory["sizes"]:
        # an observation zenoh dropped on the way leaves its name untracked: RSS is per component tracked
        assert 0 < row["tracked"] <= row["components"] and row["complete"] == (row["tracked"] == row["components"])
        assert row["rss_mib"] > memory["idle_rss_mib"]
        assert row["rss_kib_per_component"] == pytest.approx(
            1024 * (row["rss_mib"] - memory["idle_rss_mib"]) / row["tracked"])
        assert row["observations_per_component"] >= 1
    assert "the pipeline on" in capsys.readouterr().out


def test_generated_observations_are_valid_with_increasing_seq():
    """What the generator builds from its prefix, a reading and the stamps is an Observation the schema takes."""
    from qbfd.sim.fleet import readings

    metrics = readings("ok", random.Random(1))[1]
    prefix = observation_prefix("r1", f"c{PER_ROBOT - 1}", 7)
    observations = [decode_observation(observation_payload(prefix, msgpack.packb(metrics), interval_field(0.25),
                                                           seq, 1.7e9 + seq))
                    for seq in (1, 2, 300)]
    assert [o.seq for o in observations] == [1, 2, 300]
    assert [o.t for o in observations] == [1.7e9 + 1, 1.7e9 + 2, 1.7e9 + 300]
    assert all(o.robot == "r1" and o.component == "c24" and o.incarnation == 7 and o.alive for o in observations)
    assert observations[0].metrics == metrics and observations[0].interval == 0.25
