"""The shards benchmark's quick form runs and records sane figures (no timing assertions: the machine is shared)."""

from __future__ import annotations

import json
import math

import pytest

from qbfd.bench.shards import main


@pytest.mark.slow
def test_quick_shards_bench_records_what_both_setups_handled(tmp_path, capsys):
    """--quick runs one process and two shards under the same small load and records both, and their ratio."""
    results = tmp_path / "results.json"
    assert main(["--quick", "--results", str(results)]) == 0
    section = json.loads(results.read_text())["shards"]
    assert set(section["setups"]) == {"one", "two"}
    for name, processes in (("one", 1), ("two", 2)):
        setup = section["setups"][name]
        assert setup["offered_per_s"] > 0 and setup["handled_per_s"] > 0, name
        assert len(setup["cpu_per_process"]) == processes
    assert math.isfinite(section["two_vs_one_handled"]) and section["two_vs_one_handled"] > 0
    assert len(section["two_vs_one_per_round"]) == section["rounds"] == 1
    assert "two shards handle" in capsys.readouterr().out
