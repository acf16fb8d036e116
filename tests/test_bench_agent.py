"""The agent benchmark's quick form runs every monitor side by side and records sane figures (no timing assertions: the machine is shared)."""

from __future__ import annotations

import json
import math

from qbfd.bench.agent import KEYS, main, summarise_profile


def test_quick_agent_bench_records_every_monitor_beside_other_sections(tmp_path, capsys):
    """--quick on 2 processes: each monitor took samples and used CPU and memory; ratios and the other sections are kept."""
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"filter": {"kept": True}}))
    assert main(["--quick", "--counts", "2", "--seconds", "6", "--profile-seconds", "2", "--results", str(results),
                 "--profile-out", str(tmp_path / "profiles")]) == 0
    data = json.loads(results.read_text())
    assert data["filter"] == {"kept": True}
    section = data["agent"]
    assert set(section["counts"]) == {"2"}
    figures = section["counts"]["2"]
    assert figures["processes"] == 2 and figures["window_s"] >= 6
    for key in KEYS.values():
        monitor = figures["monitors"][key]
        assert monitor["samples"] > 0, key
        # the CPU clock counts every ns; clock ticks (10 ms) may not have moved for the floor in 6 s
        assert math.isfinite(monitor["cpu_clock_us_per_sample"]) and monitor["cpu_clock_us_per_sample"] > 0, key
        assert monitor["cpu_us_per_sample"] >= 0 and monitor["rss_mib"] > 0, key
    for key in ("agent", "agent_no_fast_check", "process_exporter"):
        assert figures["monitors"][key]["cpu_us_per_sample"] > 0, key
    assert figures["ratios"]["agent_vs_exporter"] > 0
    assert figures["exporter_groups"] == {"process-exporter": 2, "process-exporter, lean": 2}
    assert sum(figures["monitors"]["agent"]["threads_cpu_s"].values()) > 0
    assert isinstance(section["targets_met"], bool)
    assert set(section["profiles"]) == {"2"}  # the smallest count is the largest
    assert figures["ratios_clock"]["agent_vs_floor"] > 0
    out = capsys.readouterr().out
    assert "qbfd agent, no fast" in out and "process-exporter" in out  # the table


def test_profile_summary_counts_self_and_inclusive_shares():
    """py-spy's raw lines (outermost frame first, a count last): the top frame's share, and each own function's anywhere."""
    raw = "\n".join([
        "main (qbfd/cli.py:3);run (agent/service.py:10);sample (agent/service.py:20);pread (agent/procfs.py:5) 3",
        "main (qbfd/cli.py:3);run (agent/service.py:11);check (agent/fastcheck.py:7) 1",
        "main (qbfd/cli.py:3);run (agent/service.py:12);select (selectors.py:468) 5",
        "not a sample line",
    ])
    summary = summarise_profile(raw)
    assert summary["samples"] == 4 and summary["waiting"] == 5  # the loop's wait is no work
    assert summary["self"] == [["pread (agent/procfs.py)", 0.75], ["check (agent/fastcheck.py)", 0.25]]
    inclusive = dict(map(tuple, summary["inclusive"]))
    assert inclusive["sample (agent/service.py)"] == 0.75 and inclusive["check (agent/fastcheck.py)"] == 0.25
    assert "main (qbfd/cli.py)" not in inclusive  # under every sample, like the loop: left out
    assert "run (agent/service.py)" not in inclusive
    assert summarise_profile("") == {"samples": 0, "waiting": 0}
