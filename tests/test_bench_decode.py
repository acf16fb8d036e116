"""The decode benchmark's quick form runs and records sane figures (no timing assertions: the machine is shared)."""

from __future__ import annotations

import json
import math

import pytest

from qbfd.bench.decode import BASELINE, DECODERS, POISON, VALID, main


@pytest.mark.slow
def test_quick_decode_bench_records_every_decoder_on_every_payload_set(tmp_path, capsys):
    """--quick times every decoder on the agent's, the fleet's and each reason's poison payloads, beside other sections."""
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"filter": {"kept": True}}))
    assert main(["--quick", "--results", str(results)]) == 0
    data = json.loads(results.read_text())
    assert data["filter"] == {"kept": True}
    section = data["decode"]
    assert set(section["sets"]) == {*VALID, *POISON}
    for name, payload_set in section["sets"].items():
        assert payload_set["payloads"] > 0 and payload_set["bytes_median"] > 0, name
        assert set(payload_set["decoders"]) == set(DECODERS), name
        for decoder, figures in payload_set["decoders"].items():
            for key in ("us", "vs_unpack", "vs_pydantic"):
                assert math.isfinite(figures[key]) and figures[key] > 0, (name, decoder, key)
        assert payload_set["decoders"][BASELINE]["vs_unpack"] == 1.0
    # the agent's own samples carry its metrics; a crashed component of the fleet none
    assert section["sets"]["agent"]["metrics_median"] >= 10
    assert section["sets"]["too_large"]["bytes_median"] > 64 * 1024
    assert set(section["fast_vs_pydantic"]) == set(section["sets"])
    assert section["rounds"] == 3
    out = capsys.readouterr().out
    assert "fast / pydantic" in out and "msgspec, patterns" in out
