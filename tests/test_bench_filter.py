"""The filter benchmark's quick form runs and records sane figures (no timing assertions: the machine is shared)."""

from __future__ import annotations

import json
import math

from qbfd.bench.filter import main
from qbfd.bench.results import table


def test_quick_filter_bench_records_positive_rates_beside_other_sections(tmp_path, capsys):
    """--quick writes a filter section with positive rates and pgmpy's agreement, and keeps other benchmarks' sections."""
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"pipeline": {"kept": True}}))
    assert main(["--quick", "--results", str(results)]) == 0
    data = json.loads(results.read_text())
    assert data["pipeline"] == {"kept": True}
    section = data["filter"]
    assert set(section["sizes"]) == {"1000"}
    size = section["sizes"]["1000"]
    for key in ("step_updates_per_s", "step_one_slice_updates_per_s", "step_rows_updates_per_s",
                "floor_updates_per_s", "step_vs_floor", "pgmpy_vs_step"):
        assert math.isfinite(size[key]) and size[key] > 0, key
    assert isinstance(size["targets_met"], bool)
    assert section["pgmpy"]["updates_per_s"] > 0
    assert section["pgmpy"]["max_abs_difference"] <= 1e-9
    assert section["model"] == {"name": "generic", "states": 5, "observations": 10}
    assert "1,000" in capsys.readouterr().out  # the table


def test_table_aligns_columns():
    """Numbers right-aligned with thousands separators, text left-aligned, a rule under the header."""
    lines = table([["size", "rate", "note"], [1000, 2.5e6, "a"], [100000, 0.5, "bb"]]).splitlines()
    assert lines == [
        "   size       rate  note",
        "-------  ---------  ----",
        "  1,000  2,500,000  a",
        "100,000        0.5  bb",
    ]
