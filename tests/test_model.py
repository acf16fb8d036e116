"""Tests of cause-effect model files (common/model.py) and the compiled format (common/compiled.py).

Every expected number below is worked out by hand from the rules written in
docs/models.md, never by calling the code under test a second way.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qbfd.common.compiled import FORMAT, CompiledModel, CompiledObservation
from qbfd.common.errors import ModelError
from qbfd.common.model import WINDOW_KEPT, Baseline, compile_model, load_any, load_builtin, load_model, parse_model, per_slice

ROOT = Path(__file__).resolve().parent.parent

# A small model exercising every effect keyword. Rules (docs/models.md):
#   chosen levels share (1 - noise); the other levels share noise;
#   unchanged = failure-free row; any = 1/K each; increased/decreased = the
#   levels above/below the failure-free ones, treated as a list of levels.
TINY = """\
[model]
name = "tiny"
slice = 1.0
prior_ok = 0.9

[observations.cpu]
levels = ["zero", "low", "normal", "high"]
edges = [1.0, 10.0, 50.0]
noise = 0.1

[observations.rate]
levels = ["zero", "normal", "high"]
edges = [0.5, 20.0]
noise = 0.06

[observations.temp]
levels = ["cold", "cool", "normal", "warm", "hot"]
edges = [10.0, 20.0, 40.0, 60.0]
noise = 0.2

[normal]
temp = ["normal", "warm"]

[root_causes.hang]
occurrence = 0.01
recovery = 0.2
[root_causes.hang.effects]
cpu = "zero"
rate = ["zero", "normal"]
temp = "decreased"

[root_causes.spin]
occurrence = 0.02
staying = 0.7
effects = { cpu = "increased", rate = "any", temp = "increased" }

[root_causes.gone]
occurrence = 0.005
recovery = 0.5
# cpu: the explicit row wins over the effect; rate is left out (unchanged)
effects = { cpu = "zero", temp = ["cold", "hot"] }
cpt = { cpu = [0.7, 0.1, 0.1, 0.1] }
"""


def write(tmp_path: Path, text: str, name: str = "model.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def compiled_tiny(tmp_path: Path) -> CompiledModel:
    result = compile_model(load_model(write(tmp_path, TINY)))
    assert result.dropped == {}
    return result.model


def problems_of(tmp_path: Path, text: str) -> tuple[str, Path, ModelError]:
    path = write(tmp_path, text)
    with pytest.raises(ModelError) as info:
        load_model(path)
    return str(info.value), path, info.value


def close(actual, expected) -> None:
    np.testing.assert_allclose(np.asarray(actual, dtype=float), np.asarray(expected, dtype=float), rtol=0, atol=1e-12)


# ------------------------------------------------------------------ CPT rows
def test_tiny_model_states_and_order(tmp_path):
    """States are the failure-free state followed by the root causes in file order."""
    m = compiled_tiny(tmp_path)
    assert m.states == ("ok", "hang", "spin", "gone")
    assert m.observation_names == ("cpu", "rate", "temp")
    assert m.observation("cpu").levels == ("zero", "low", "normal", "high")


def test_single_level_effect_gives_one_minus_noise_and_noise_over_k_minus_1(tmp_path):
    """A single level gets 1-ε and each of the K-1 other levels ε/(K-1): cpu has K=4, ε=0.1."""
    cpt = compiled_tiny(tmp_path).observation("cpu").cpt
    # ok (level 'normal'): 0.9 on normal, 0.1/3 = 0.0333... on zero, low, high
    close(cpt[0], [0.1 / 3, 0.1 / 3, 0.9, 0.1 / 3])
    # hang: cpu = "zero"
    close(cpt[1], [0.9, 0.1 / 3, 0.1 / 3, 0.1 / 3])


def test_list_of_levels_shares_one_minus_noise(tmp_path):
    """A list of n levels gets (1-ε)/n each and the others ε/(K-n): rate K=3, ε=0.06, temp K=5, ε=0.2."""
    m = compiled_tiny(tmp_path)
    rate, temp = m.observation("rate").cpt, m.observation("temp").cpt
    # hang: rate = ["zero", "normal"] -> 0.94/2 = 0.47 each, 0.06/1 on high
    close(rate[1], [0.47, 0.47, 0.06])
    # ok: temp = ["normal", "warm"] -> 0.8/2 = 0.4 each, 0.2/3 on cold, cool, hot
    close(temp[0], [0.2 / 3, 0.2 / 3, 0.4, 0.4, 0.2 / 3])
    # gone: temp = ["cold", "hot"] -> 0.4 on each, 0.2/3 on the three others
    close(temp[3], [0.4, 0.2 / 3, 0.2 / 3, 0.2 / 3, 0.4])


def test_any_is_uniform(tmp_path):
    """The keyword `any` gives 1/K on every level."""
    rate = compiled_tiny(tmp_path).observation("rate").cpt
    close(rate[2], [1 / 3, 1 / 3, 1 / 3])


def test_increased_and_decreased_spread_over_levels_beyond_the_normal_ones(tmp_path):
    """`increased`/`decreased` are the list of levels above/below the highest/lowest failure-free level."""
    m = compiled_tiny(tmp_path)
    cpu, temp = m.observation("cpu").cpt, m.observation("temp").cpt
    # spin: cpu increased, normal = 'normal' (index 2) -> only 'high': 0.9, 0.1/3 on the rest
    close(cpu[2], [0.1 / 3, 0.1 / 3, 0.1 / 3, 0.9])
    # hang: temp decreased, normal = normal..warm (indices 2-3) -> cold, cool: 0.8/2 = 0.4 each, 0.2/3 others
    close(temp[1], [0.4, 0.4, 0.2 / 3, 0.2 / 3, 0.2 / 3])
    # spin: temp increased -> only 'hot': 0.8, 0.2/4 = 0.05 on each of the four others
    close(temp[2], [0.05, 0.05, 0.05, 0.05, 0.8])


def test_explicit_cpt_row_overrides_effect(tmp_path):
    """An explicit `cpt` row is used verbatim even where an effect is also given."""
    cpu = compiled_tiny(tmp_path).observation("cpu").cpt
    close(cpu[3], [0.7, 0.1, 0.1, 0.1])


def test_left_out_and_unchanged_copy_the_failure_free_row(tmp_path):
    """An observation missing from a cause's effects gets exactly the failure-free row, like `unchanged`."""
    rate = compiled_tiny(tmp_path).observation("rate").cpt
    close(rate[0], [0.03, 0.94, 0.03])
    close(rate[3], [0.03, 0.94, 0.03])  # gone: rate left out
    text = TINY.replace('effects = { cpu = "zero", temp', 'effects = { cpu = "zero", rate = "unchanged", temp')
    explicit = compile_model(load_model(write(tmp_path, text, "unchanged.toml"))).model.observation("rate").cpt
    close(explicit[3], [0.03, 0.94, 0.03])


def test_every_cpt_row_sums_to_one(tmp_path):
    """Every compiled CPT row is a probability distribution."""
    for o in compiled_tiny(tmp_path).observations:
        assert o.cpt.shape == (4, len(o.edges) + 1)
        close(o.cpt.sum(axis=1), np.ones(4))
        assert (o.cpt > 0).all()


# ---------------------------------------------------------------- transition
def test_transition_zero_pattern_and_given_parameters(tmp_path):
    """Eq. (14): ok->f_m is e_m, f_m->ok is r_m, f_m->f_m is θ_m, no failure->other failure, rows sum to 1."""
    t = compiled_tiny(tmp_path).transition
    # hang e=0.01 r=0.2; spin e=0.02 staying=0.7 so r=0.3; gone e=0.005 r=0.5
    # ok row: 1 - (0.01 + 0.02 + 0.005) = 0.965
    expected = [
        [0.965, 0.01, 0.02, 0.005],
        [0.2, 0.8, 0.0, 0.0],
        [0.3, 0.0, 0.7, 0.0],
        [0.5, 0.0, 0.0, 0.5],
    ]
    close(t, expected)
    for i in range(1, 4):
        for j in range(1, 4):
            if i != j:
                assert t[i, j] == 0.0
    close(t.sum(axis=1), np.ones(4))


MTBF_MODEL = """\
[model]
name = "timed"
slice = {slice}

[observations.alive]
levels = ["dead", "alive"]
edges = [0.5]

[normal]
alive = "alive"

[root_causes.crash]
mtbf = 100.0
mttr = 10.0
effects = {{ alive = "dead" }}

[root_causes.stall]
mtbf = 400.0
mttr = 40.0
"""


@pytest.mark.parametrize(
    "slice_s, e_crash, r_crash, e_stall, r_stall",
    [
        # series 1 - exp(-x) = x - x^2/2 + x^3/6 - x^4/24 ...
        # x = 1/100:  0.01 - 0.00005 + 0.000000167 - ...         = 0.009950166250832
        # x = 1/10:   0.1 - 0.005 + 0.000166667 - 0.000004167 ... = 0.095162581964040
        # x = 1/400:  0.0025 - 0.000003125 + 0.0000000026 ...     = 0.002496877602540
        # x = 1/40:   0.025 - 0.0003125 + 0.0000026042 - ...      = 0.024690087971667
        (1.0, 0.009950166250832, 0.095162581964040, 0.002496877602540, 0.024690087971667),
        # slice 2 s doubles x: 0.02, 0.2, 0.005, 0.05
        (2.0, 0.019801326693245, 0.181269246922018, 0.004987520807318, 0.048770575499286),
    ],
)
def test_mtbf_mttr_convert_with_one_minus_exp(tmp_path, slice_s, e_crash, r_crash, e_stall, r_stall):
    """mtbf and mttr become 1-exp(-slice/mean) per slice, for slice 1 s and 2 s."""
    # the hand-summed literals agree with the closed form
    assert e_crash == pytest.approx(1 - math.exp(-slice_s / 100.0), abs=1e-14)
    assert r_stall == pytest.approx(1 - math.exp(-slice_s / 40.0), abs=1e-14)
    m = compile_model(load_model(write(tmp_path, MTBF_MODEL.format(slice=slice_s)))).model
    assert m.slice_seconds == slice_s
    t = m.transition
    assert t[0, 1] == pytest.approx(e_crash, abs=1e-14)
    assert t[0, 2] == pytest.approx(e_stall, abs=1e-14)
    assert t[1, 0] == pytest.approx(r_crash, abs=1e-14)
    assert t[1, 1] == pytest.approx(1 - r_crash, abs=1e-14)
    assert t[2, 0] == pytest.approx(r_stall, abs=1e-14)
    assert t[0, 0] == pytest.approx(1 - e_crash - e_stall, abs=1e-14)
    assert t[1, 2] == 0.0 and t[2, 1] == 0.0
    assert per_slice(100.0, slice_s) == pytest.approx(e_crash, abs=1e-14)


def test_prior_ok_is_split_equally_among_root_causes(tmp_path):
    """prior_ok = 0.9 with three root causes gives 0.1/3 to each of them."""
    close(compiled_tiny(tmp_path).prior, [0.9, 0.1 / 3, 0.1 / 3, 0.1 / 3])


def test_default_prior_ok_is_0_97(tmp_path):
    """Without prior_ok the belief starts at 0.97 on ok, 0.015 on each of two causes."""
    m = compile_model(load_model(write(tmp_path, MTBF_MODEL.format(slice=1.0)))).model
    close(m.prior, [0.97, 0.015, 0.015])


def test_explicit_prior_is_used(tmp_path):
    """An explicit [model].prior table is used as given, states left out get 0."""
    text = MTBF_MODEL.format(slice=1.0).replace('slice = 1.0', 'slice = 1.0\nprior = { ok = 0.5, stall = 0.5 }')
    m = compile_model(load_model(write(tmp_path, text))).model
    close(m.prior, [0.5, 0.0, 0.5])


# ------------------------------------------------------------- relative bins
RELATIVE = """\
[model]
name = "rel"

[observations.load]
levels = ["low", "normal", "high"]
relative = true
edges = [0.5, 2.0]
min_edges = [1.5, 5.0]
max_edges = [20.0, 60.0]
baseline_min = 2.0

[observations.plain]
levels = ["low", "normal", "high"]
relative = true
edges = [0.5, 2.0]
baseline_min = 2.0

[observations.rate]
levels = ["zero", "low", "normal", "high"]
relative = true
edges = [0.1, 0.5, 2.0]
noise = 0.1

[observations.beat]
levels = ["off", "on"]
edges = [0.5]

[normal]
rate = "learned"
beat = "learned"

[root_causes.slow]
occurrence = 0.01
recovery = 0.1
effects = { rate = "decreased", load = "increased" }
"""


@pytest.mark.parametrize(
    "samples, expected",
    [
        # median 10 -> [5, 20]; inside [1.5, 20] and [5, 60]: no clipping
        ([8.0, 10.0, 12.0], [5.0, 20.0]),
        # median 7 (not the mean 36) -> [3.5, 14]
        ([1.0, 100.0, 7.0], [3.5, 14.0]),
        # median 0.2 raised to baseline_min 2 -> [1, 4], clipped up to min_edges [1.5, 5]
        ([0.1, 0.2, 0.3], [1.5, 5.0]),
        # median 100 -> [50, 200], clipped down to max_edges [20, 60]
        ([100.0], [20.0, 60.0]),
        # median 40 -> [20, 80]: first edge exactly at its maximum, second clipped to 60
        ([40.0, 40.0], [20.0, 60.0]),
    ],
)
def test_relative_edges_are_clipped_factor_times_median(tmp_path, samples, expected):
    """Relative edges = clip(factor × max(median, baseline_min), min_edges, max_edges)."""
    baseline = Baseline()
    for v in samples:
        baseline.add({"load": v})
    result = compile_model(load_model(write(tmp_path, RELATIVE)), baseline)
    close(result.model.observation("load").edges, expected)


def test_relative_edges_without_clip_bounds_use_baseline_min(tmp_path):
    """Without min/max_edges the baseline is only raised to baseline_min: median 0.2 -> 2 -> [1, 4]."""
    baseline = Baseline({"plain": [0.2, 0.2, 0.3]})
    result = compile_model(load_model(write(tmp_path, RELATIVE)), baseline)
    close(result.model.observation("plain").edges, [1.0, 4.0])
    # even count: median of 2, 4, 6, 100 is 5 -> [2.5, 10]
    result = compile_model(load_model(write(tmp_path, RELATIVE)), Baseline({"plain": [2.0, 4.0, 6.0, 100.0]}))
    close(result.model.observation("plain").edges, [2.5, 10.0])


def test_learned_failure_free_row_is_the_histogram_mixed_with_noise(tmp_path):
    """learned row = (1-ε)·counts/n + ε/K, with a value on an edge counted in the upper bin."""
    # rate samples: sorted 4, 5, 10, 10, 10, 10, 30 -> median 10 -> edges 0.1, 0.5, 2 x 10 = [1, 5, 20]
    # bins: 4 -> low; 5 (on the edge) -> normal; 10 x4 -> normal; 30 -> high
    # counts [0, 1, 5, 1], n = 7, K = 4, ε = 0.1: row = 0.9 * [0, 1, 5, 1] / 7 + 0.1/4
    #   = [0.025, 0.9/7 + 0.025, 4.5/7 + 0.025, 0.9/7 + 0.025]
    baseline = Baseline({"rate": [4.0, 5.0, 10.0, 10.0, 10.0, 10.0, 30.0]})
    result = compile_model(load_model(write(tmp_path, RELATIVE)), baseline)
    rate = result.model.observation("rate")
    close(rate.edges, [1.0, 5.0, 20.0])
    close(rate.cpt[0], [0.025, 0.9 / 7 + 0.025, 4.5 / 7 + 0.025, 0.9 / 7 + 0.025])
    # 'decreased' is relative to the most frequent learned level (normal): zero, low share 0.9
    close(rate.cpt[1], [0.45, 0.45, 0.05, 0.05])


def test_learned_above_moves_mass_to_the_levels_the_warm_up_never_reached(tmp_path):
    """learned_above a: the levels above the highest one seen get a in total, taken from the seen levels in proportion."""
    spec = load_model(write(tmp_path, RELATIVE))
    spec.observations["rate"] = spec.observations["rate"].model_copy(update={"learned_above": 0.2})
    # samples 4, 5, 10 x4 -> edges [1, 5, 20], counts [0, 1, 5, 0]: 'high' never seen
    baseline = Baseline({"rate": [4.0, 5.0, 10.0, 10.0, 10.0, 10.0]})
    row = compile_model(spec, baseline).model.observation("rate").cpt[0]
    plain = 0.9 * np.array([0, 1, 5, 0]) / 6 + 0.025
    # the seen levels zero..normal (shares 0.025, 0.175, 0.775: 0.975 in all) give 0.2 in proportion
    expected = np.concatenate([plain[:3] * (1 - 0.2 / plain[:3].sum()), [plain[3] + 0.2]])
    close(row, expected)
    assert abs(row.sum() - 1.0) < 1e-12
    # the top level seen: nothing to move
    seen_top = Baseline({"rate": [4.0, 5.0, 10.0, 10.0, 10.0, 30.0]})
    close(compile_model(spec, seen_top).model.observation("rate").cpt[0],
          0.9 * np.array([0, 1, 4, 1]) / 6 + 0.025)


def test_learned_below_moves_mass_to_slower_levels_but_never_to_silence(tmp_path):
    """learned_below b: the levels between the lowest of all and the lowest seen get b, the lowest of all nothing."""
    spec = load_model(write(tmp_path, RELATIVE))
    spec.observations["rate"] = spec.observations["rate"].model_copy(update={"learned_below": 0.2})
    # samples 10 x5, 30 -> median 10, edges [1, 5, 20], counts [0, 0, 5, 1]: 'low' and 'zero' never seen
    baseline = Baseline({"rate": [10.0, 10.0, 10.0, 10.0, 10.0, 30.0]})
    row = compile_model(spec, baseline).model.observation("rate").cpt[0]
    plain = 0.9 * np.array([0, 0, 5, 1]) / 6 + 0.025
    donors = plain[2:].sum()
    close(row, [plain[0], plain[1] + 0.2, plain[2] * (1 - 0.2 / donors), plain[3] * (1 - 0.2 / donors)])
    # a warm-up that was slow already ('low' seen): only silence is below, and it gets nothing
    slow = Baseline({"rate": [4.0, 4.0, 10.0, 10.0, 10.0, 10.0]})
    close(compile_model(spec, slow).model.observation("rate").cpt[0], 0.9 * np.array([0, 2, 4, 0]) / 6 + 0.025)


def test_learned_row_for_absolute_bins(tmp_path):
    """A learned absolute observation histograms the samples over its fixed edges."""
    # beat: edges [0.5], K = 2, noise 0.05; samples 1, 1, 1, 0 -> counts [1, 3], n = 4
    # row = 0.95 * [1, 3] / 4 + 0.05/2 = [0.2375 + 0.025, 0.7125 + 0.025] = [0.2625, 0.7375]
    baseline = Baseline({"beat": [1.0, 1.0, 1.0, 0.0]})
    result = compile_model(load_model(write(tmp_path, RELATIVE)), baseline)
    beat = result.model.observation("beat")
    close(beat.edges, [0.5])
    close(beat.cpt[0], [0.2625, 0.7375])
    close(beat.cpt[1], [0.2625, 0.7375])  # slow: beat left out -> unchanged


def test_observations_without_baseline_are_dropped_with_a_reason(tmp_path):
    """Relative or learned observations with no warm-up value are left out and each gets a reason."""
    spec = load_model(write(tmp_path, RELATIVE))
    assert set(spec.needs_baseline) == {"load", "plain", "rate", "beat"}
    result = compile_model(spec, Baseline({"load": [10.0]}))
    assert result.model.observation_names == ("load",)
    assert set(result.dropped) == {"plain", "rate", "beat"}
    assert "baseline" in result.dropped["plain"]
    assert "baseline" in result.dropped["rate"]
    assert "learned" in result.dropped["beat"]
    # no baseline at all: everything needing one is gone
    assert compile_model(spec, None).model.observations == ()


def test_baseline_median_and_summary():
    """Baseline.value is the median of the samples added, and summary lists every observation seen."""
    b = Baseline()
    for v in (3.0, 1.0, 2.0, 50.0, 4.0):
        b.add({"cpu": v, "mem": 10.0})
    assert b.value("cpu") == 3.0
    assert b.count("cpu") == 5
    assert b.value("nothing") is None
    assert b.summary() == {"cpu": 3.0, "mem": 10.0}


# ---------------------------------------------------------------- validation
def test_unknown_key_is_rejected(tmp_path):
    """An unknown key names the file, the dotted field and the value."""
    msg, path, _ = problems_of(tmp_path, TINY.replace('prior_ok = 0.9', 'prior_ok = 0.9\ncolour = "red"'))
    assert str(path) in msg and "model.colour" in msg and "'red'" in msg and "Extra inputs" in msg


def test_wrong_type_is_rejected(tmp_path):
    """A string where a number belongs names the file, field and value."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("slice = 1.0", 'slice = "fast"'))
    assert str(path) in msg and "model.slice" in msg and "'fast'" in msg


def test_wrong_type_in_nested_table(tmp_path):
    """A bad probability deep in a root cause is reported with its full dotted path."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("occurrence = 0.01", "occurrence = 1.5"))
    assert str(path) in msg and "root_causes.hang.occurrence" in msg and "1.5" in msg


def test_edges_not_increasing(tmp_path):
    """Edges that go down are reported with the observation, the field `edges` and the list."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("edges = [1.0, 10.0, 50.0]", "edges = [1.0, 50.0, 10.0]"))
    assert str(path) in msg and "observations.cpu" in msg and "edges" in msg
    assert "not strictly increasing" in msg and "[1.0, 50.0, 10.0]" in msg


def test_wrong_number_of_edges(tmp_path):
    """K levels need K-1 edges; the message says how many and shows them."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("edges = [1.0, 10.0, 50.0]", "edges = [1.0, 10.0]"))
    assert str(path) in msg and "observations.cpu" in msg and "edges" in msg
    assert "need 3 edges" in msg and "[1.0, 10.0]" in msg


def test_effect_with_unknown_level(tmp_path):
    """An effect naming a level the observation does not have is reported."""
    msg, path, _ = problems_of(tmp_path, TINY.replace('cpu = "zero"\nrate', 'cpu = "sky"\nrate'))
    assert str(path) in msg and "root_causes.hang.effects.cpu" in msg and "'sky'" in msg


def test_effect_on_unknown_observation(tmp_path):
    """An effect on an observation that is not declared is reported."""
    msg, path, _ = problems_of(tmp_path, TINY.replace('cpu = "zero"\nrate', 'gpu = "zero"\nrate'))
    assert str(path) in msg and "root_causes.hang.effects.gpu" in msg and "'gpu'" in msg


def test_both_mtbf_and_occurrence(tmp_path):
    """Giving both mtbf and occurrence is an error naming the cause and both fields."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("occurrence = 0.01", "occurrence = 0.01\nmtbf = 50.0"))
    assert str(path) in msg and "root_causes.hang" in msg
    assert "occurrence" in msg and "mtbf" in msg and "50.0" in msg


def test_neither_mtbf_nor_occurrence(tmp_path):
    """Giving neither mtbf nor occurrence is an error naming the cause."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("occurrence = 0.01\n", ""))
    assert str(path) in msg and "root_causes.hang" in msg and "neither" in msg


def test_neither_recovery_staying_nor_mttr(tmp_path):
    """A cause without recovery, staying or mttr is an error naming the cause."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("staying = 0.7\n", ""))
    assert str(path) in msg and "root_causes.spin" in msg and "recovery, staying, mttr" in msg


def test_occurrence_sum_at_least_one(tmp_path):
    """Occurrences summing to ≥ 1 per slice leave no room to stay ok and are rejected with the sum."""
    text = TINY.replace("occurrence = 0.01", "occurrence = 0.6").replace("occurrence = 0.02", "occurrence = 0.4")
    # 0.6 + 0.4 + 0.005 = 1.005
    msg, path, _ = problems_of(tmp_path, text)
    assert str(path) in msg and "root_causes" in msg and "1.005" in msg


def test_cpt_row_of_wrong_length(tmp_path):
    """An explicit CPT row with the wrong number of entries names the row and both lengths."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("[0.7, 0.1, 0.1, 0.1]", "[0.7, 0.3]"))
    assert str(path) in msg and "root_causes.gone.cpt.cpu" in msg and "expected 4" in msg and "got 2" in msg


def test_cpt_row_not_summing_to_one(tmp_path):
    """An explicit CPT row not summing to 1 names the row and its sum."""
    msg, path, _ = problems_of(tmp_path, TINY.replace("[0.7, 0.1, 0.1, 0.1]", "[0.7, 0.1, 0.1, 0.2]"))
    assert str(path) in msg and "root_causes.gone.cpt.cpu" in msg and "sums to 1.1" in msg


def test_invalid_toml_names_the_file(tmp_path):
    """A TOML syntax error names the file and the parser's position."""
    msg, path, err = problems_of(tmp_path, "[model\nname = 'x'\n")
    assert str(path) in msg and "not valid TOML" in msg and "line 1" in msg
    assert err.source == str(path)


def test_missing_file_names_the_file(tmp_path):
    """A file that does not exist is a ModelError naming it."""
    path = tmp_path / "absent.toml"
    with pytest.raises(ModelError) as info:
        load_model(path)
    assert str(path) in str(info.value) and "cannot read" in str(info.value)
    with pytest.raises(ModelError):
        load_any(path)


def test_several_field_problems_reported_together(tmp_path):
    """Field-level problems in different tables all appear in one error."""
    text = (
        TINY.replace("prior_ok = 0.9", 'prior_ok = 0.9\ncolour = "red"')
        .replace("noise = 0.06", "noise = 1.5")
        .replace("recovery = 0.5", 'recovery = "half"')
    )
    msg, path, err = problems_of(tmp_path, text)
    assert len(err.problems) == 3
    assert "model.colour" in msg and "observations.rate.noise" in msg and "root_causes.gone.recovery" in msg


def test_several_cross_reference_problems_reported_together(tmp_path):
    """Cross-reference problems (levels, observations, cpt rows) all appear in one error."""
    text = (
        TINY.replace('cpu = "zero"\nrate', 'cpu = "sky"\nrate')
        .replace('rate = "any"', 'gpu = "any"')
        .replace("[0.7, 0.1, 0.1, 0.1]", "[0.5, 0.1, 0.1, 0.1]")
    )
    msg, path, err = problems_of(tmp_path, text)
    assert len(err.problems) == 3
    assert "root_causes.hang.effects.cpu" in msg
    assert "root_causes.spin.effects.gpu" in msg
    assert "root_causes.gone.cpt.cpu" in msg


def test_keyword_misuse_is_rejected(tmp_path):
    """`learned` outside [normal], `unchanged` inside it, and a keyword in a list are rejected."""
    msg, _, _ = problems_of(tmp_path, TINY.replace('cpu = "zero"\nrate', 'cpu = "learned"\nrate'))
    assert "root_causes.hang.effects.cpu" in msg and "learned" in msg
    msg, _, _ = problems_of(tmp_path, TINY.replace('temp = ["normal", "warm"]', 'temp = "unchanged"'))
    assert "normal.temp" in msg and "unchanged" in msg
    msg, _, _ = problems_of(tmp_path, TINY.replace('rate = ["zero", "normal"]', 'rate = ["any", "zero"]'))
    assert "root_causes.hang.effects.rate" in msg and "any" in msg


def test_observation_without_normal_level_needs_normal_entry(tmp_path):
    """An observation with no level named `normal` and no [normal] entry is rejected."""
    msg, _, _ = problems_of(tmp_path, TINY.replace('temp = ["normal", "warm"]\n', "").replace('"normal", "warm", "hot"', '"mild", "warm", "hot"'))
    assert "normal.temp" in msg


def test_increased_without_room_is_a_model_error(tmp_path):
    """`increased` on an observation already normal at its top level is refused at load, naming the cause."""
    text = TINY.replace('temp = ["normal", "warm"]', 'temp = ["normal", "warm", "hot"]')
    msg, path, _ = problems_of(tmp_path, text)
    assert str(path) in msg and "root_causes.spin.effects.temp" in msg and "increased" in msg


@pytest.mark.parametrize(
    "old, new",
    [
        ('temp = ["normal", "warm"]', 'temp = "any"'),
        ('temp = ["normal", "warm"]', 'temp = "increased"'),
        ('rate = ["zero", "normal"]', 'rate = ["any"]'),
    ],
)
def test_keyword_edge_cases_never_crash(tmp_path, old, new):
    """A file that passes validation compiles to valid rows, or else is rejected with a ModelError."""
    try:
        result = compile_model(load_model(write(tmp_path, TINY.replace(old, new))))
    except ModelError:
        return
    for o in result.model.observations:
        close(o.cpt.sum(axis=1), np.ones(len(result.model.states)))


# ----------------------------------------------------- built-in paper model
def normal_baseline(cpu=(18.0, 22.0), msg=(9.5, 10.5), console=(0.8, 1.2), n=30) -> Baseline:
    rng = np.random.default_rng(7)
    b = Baseline()
    for _ in range(n):
        b.add(
            {
                "cpu": rng.uniform(*cpu),
                "memory": rng.uniform(50e6, 52e6),
                "threads": 8.0,
                "msg_rate": rng.uniform(*msg),
                "console_rate": rng.uniform(*console),
                "alive": 1.0,
            }
        )
    return b


def likelihood(m: CompiledModel, reading: dict[str, float]) -> np.ndarray:
    p = np.ones(m.n_states)
    for name, value in reading.items():
        o = m.observation(name)
        p *= o.cpt[:, o.bin(value)]
    return p


def test_paper_model_loads_with_expected_states_and_observations():
    """The built-in paper model declares ok, deadlock, endless_loop, crash and six observations."""
    spec = load_builtin("paper")
    assert spec.states == ("ok", "deadlock", "endless_loop", "crash")
    assert tuple(spec.observations) == ("cpu", "memory", "threads", "msg_rate", "console_rate", "alive")
    assert set(spec.needs_baseline) == {"cpu", "memory", "threads", "msg_rate", "console_rate"}
    assert load_any("paper").spec == spec


def test_paper_model_edges_and_rows_for_a_busy_component():
    """With cpu around 20 % the cpu edges are 0.25, 0.6, 2 × 20 = [5, 12, 40] and the rows follow the rules."""
    m = compile_model(load_builtin("paper"), normal_baseline()).model
    assert m.observation_names == ("cpu", "memory", "threads", "msg_rate", "console_rate", "alive")
    cpu = m.observation("cpu")
    # the median lies in [18, 22]: edges within [4.5, 5.5], [10.8, 13.2], [36, 44], all inside the clip bounds
    assert 4.5 <= cpu.edges[0] <= 5.5 and 10.8 <= cpu.edges[1] <= 13.2 and 36 <= cpu.edges[2] <= 44
    # all 30 samples in 'normal': ok row = 0.95 × counts/30 + 0.05/4
    #   zero, low, high: 0.0125; normal: 0.95 + 0.0125 = 0.9625
    close(cpu.cpt[0], [0.0125, 0.0125, 0.9625, 0.0125])
    close(cpu.cpt[1], [0.95, 0.05 / 3, 0.05 / 3, 0.05 / 3])  # deadlock: zero
    close(cpu.cpt[2], [0.05 / 3, 0.05 / 3, 0.05 / 3, 0.95])  # endless_loop: high
    close(cpu.cpt[3], [0.25] * 4)  # crash: any
    close(m.observation("alive").cpt, [[0.01, 0.99], [0.01, 0.99], [0.01, 0.99], [0.99, 0.01]])
    # transition: 1 - exp(-1/3600) = 0.000277739 per cause, recovery 1 - exp(-1/60) = 0.016528546
    close(m.transition[0], [1 - 3 * 0.00027773920110285566] + [0.00027773920110285566] * 3)
    close(m.transition[1], [0.01652854617838251, 1 - 0.01652854617838251, 0.0, 0.0])


def test_paper_model_distinguishes_the_three_failures():
    """Deadlock, endless-loop and crash readings are each most likely under their own cause."""
    m = compile_model(load_builtin("paper"), normal_baseline()).model
    normal = {"cpu": 20.0, "memory": 51e6, "threads": 8.0, "msg_rate": 10.0, "console_rate": 1.0, "alive": 1.0}
    p = likelihood(m, normal)
    assert int(np.argmax(p)) == 0
    deadlock = {**normal, "cpu": 0.0, "msg_rate": 0.0, "console_rate": 0.0}
    p = likelihood(m, deadlock)
    # cpu, msg_rate and console_rate each give 0.95 / 0.0125 = 76, so the ratio is 76^3 ≈ 439 000
    assert p[1] / p[0] > 1000
    assert int(np.argmax(p)) == 1
    cpu = m.observation("cpu")
    assert int(np.argmax(cpu.cpt[:, cpu.bin(100.0)])) == 2
    p = likelihood(m, {**deadlock, "cpu": 100.0})
    assert int(np.argmax(p)) == 2
    alive = m.observation("alive")
    assert int(np.argmax(alive.cpt[:, alive.bin(0.0)])) == 3
    p = likelihood(m, {"alive": 0.0, "msg_rate": 0.0, "console_rate": 0.0})
    assert int(np.argmax(p)) == 3


def test_paper_model_idle_component_does_not_look_deadlocked():
    """An idle component's learned rows put its quiet readings in ok nearly as strongly as in deadlock."""
    b = normal_baseline(cpu=(0.0, 0.3), msg=(0.0, 0.0), console=(0.0, 0.0))
    m = compile_model(load_builtin("paper"), b).model
    # cpu baseline raised to 1 -> edges [0.25, 0.6, 2] clipped up to min_edges [0.5, 1, 30]
    close(m.observation("cpu").edges, [0.5, 1.0, 30.0])
    # msg_rate baseline 0 raised to 0.1 -> [0.015, 0.06, 0.2] clipped up to [0.05, 0.1, 0.2]
    close(m.observation("msg_rate").edges, [0.05, 0.1, 0.2])
    p = likelihood(m, {"cpu": 0.1, "msg_rate": 0.0, "console_rate": 0.0, "alive": 1.0})
    # ok: 0.95 + 0.0125 = 0.9625 per quiet observation, deadlock: 0.95 -> (0.95/0.9625)^3 < 1
    assert p[1] / p[0] == pytest.approx((0.95 / 0.9625) ** 3, rel=1e-9)
    assert p[1] / p[0] < 1.0


def test_paper_model_idle_component_stays_ok_over_time():
    """After the default 30-sample warm-up, two minutes of idle readings are still diagnosed as ok."""
    from qbfd.diagnoser.dbn import QbfdFilter

    b = normal_baseline(cpu=(0.0, 0.3), msg=(0.0, 0.0), console=(0.0, 0.0))
    f = QbfdFilter(compile_model(load_builtin("paper"), b).model)
    idle = {"cpu": 0.1, "memory": 51e6, "threads": 8.0, "msg_rate": 0.0, "console_rate": 0.0, "alive": 1.0}
    for _ in range(120):
        decision = f.step(idle)
    assert decision.diagnosis == "ok"


# ------------------------------------------------------------ compiled JSON
def test_compiled_json_round_trip(tmp_path):
    """to_dict -> JSON text -> from_dict gives back the same states and arrays."""
    m = compiled_tiny(tmp_path)
    data = json.loads(json.dumps(m.to_dict()))
    assert data["format"] == FORMAT == "qbfd-compiled/1"
    back = CompiledModel.from_dict(data)
    assert back.states == m.states and back.name == "tiny" and back.slice_seconds == 1.0
    np.testing.assert_array_equal(back.prior, m.prior)
    np.testing.assert_array_equal(back.transition, m.transition)
    assert back.observation_names == m.observation_names
    for a, b in zip(back.observations, m.observations):
        np.testing.assert_array_equal(a.edges, b.edges)
        np.testing.assert_array_equal(a.cpt, b.cpt)
        assert a.levels == b.levels
    path = tmp_path / "tiny.json"
    path.write_text(m.to_json())
    loaded = load_any(path)
    assert loaded.spec is None
    np.testing.assert_array_equal(loaded.compile().model.transition, m.transition)


def test_value_on_an_edge_goes_to_the_upper_bin():
    """Bin 0 is (-inf, e0), bin k is [e_{k-1}, e_k), and a value on an edge belongs to the upper bin."""
    o = CompiledObservation("x", np.array([1.0, 10.0]), np.full((1, 3), 1 / 3))
    assert [o.bin(v) for v in (-5.0, 0.999, 1.0, 9.99, 10.0, 1e9)] == [0, 0, 1, 1, 2, 2]
    np.testing.assert_array_equal(o.bins(np.array([0.0, 1.0, 10.0])), [0, 1, 2])


def bad_compiled(tmp_path: Path, mutate) -> str:
    data = copy.deepcopy(compiled_tiny(tmp_path).to_dict())
    mutate(data)
    with pytest.raises(ModelError) as info:
        CompiledModel.from_dict(data, "bad.json")
    assert "bad.json" in str(info.value)
    return str(info.value)


def test_from_dict_rejects_bad_format(tmp_path):
    """A wrong format string is named with the value found."""
    msg = bad_compiled(tmp_path, lambda d: d.__setitem__("format", "qbfd-compiled/2"))
    assert "format" in msg and "'qbfd-compiled/2'" in msg


def test_from_dict_rejects_row_not_summing_to_one(tmp_path):
    """A transition row that does not sum to 1 is named with its index and sum."""
    def mutate(d):
        d["transition"][1] = [0.2, 0.7, 0.0, 0.0]
    msg = bad_compiled(tmp_path, mutate)
    assert "transition[1]" in msg and "sums to 0.9" in msg


def test_from_dict_rejects_wrong_cpt_shape(tmp_path):
    """A CPT with a missing row is named with the expected and actual shape."""
    msg = bad_compiled(tmp_path, lambda d: d["observations"][0]["cpt"].pop())
    assert "observations[0] (cpu).cpt" in msg and "expected 4x4" in msg and "got 3x4" in msg


def test_from_dict_rejects_non_increasing_edges(tmp_path):
    """Edges that are not strictly increasing are named with the list."""
    msg = bad_compiled(tmp_path, lambda d: d["observations"][0].__setitem__("edges", [1.0, 1.0, 50.0]))
    assert "observations[0] (cpu).edges" in msg and "not strictly increasing" in msg and "[1.0, 1.0, 50.0]" in msg


def test_from_dict_rejects_nan(tmp_path):
    """A NaN anywhere in the numbers is named with its field."""
    def mutate(d):
        d["observations"][1]["cpt"][0][0] = float("nan")
    msg = bad_compiled(tmp_path, mutate)
    assert "observations[1] (rate).cpt" in msg and "NaN" in msg
    msg = bad_compiled(tmp_path, lambda d: d.__setitem__("prior", [0.9, float("nan"), 0.05, 0.05]))
    assert "prior" in msg and "NaN" in msg


def test_from_dict_reports_several_problems_together(tmp_path):
    """Independent problems in a compiled model are all listed in one error."""
    def mutate(d):
        d["format"] = "other"
        d["prior"] = [0.5, 0.5, 0.5, 0.5]
        d["observations"][2]["edges"] = [60.0, 40.0, 20.0, 10.0]
    msg = bad_compiled(tmp_path, mutate)
    assert "format" in msg and "prior: sums to 2" in msg and "observations[2] (temp).edges" in msg


def test_non_finite_baseline_never_gives_an_invalid_compiled_model(tmp_path):
    """Compiling with a non-finite baseline value either raises ModelError or yields a model from_dict accepts."""
    try:
        result = compile_model(load_model(write(tmp_path, RELATIVE)), Baseline({"load": [float("nan")]}))
    except ModelError:
        return
    if "load" in result.model.observation_names:
        CompiledModel.from_dict(json.loads(result.model.to_json()))


# ----------------------------------------------------------------------- CLI
def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "qbfd", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )


def test_cli_model_check_good_and_bad(tmp_path):
    """`qbfd model check` exits 0 on a good file and 2 on a bad one, naming file and field on stderr."""
    good = write(tmp_path, TINY, "good.toml")
    proc = run_cli("model", "check", str(good))
    assert proc.returncode == 0, proc.stderr
    assert str(good) in proc.stdout and "'hang'" in proc.stdout
    bad = write(tmp_path, TINY.replace("noise = 0.06", "noise = 1.5"), "bad.toml")
    proc = run_cli("model", "check", str(bad))
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "observations.rate.noise" in proc.stderr and "1.5" in proc.stderr
    assert proc.stdout == ""


def test_cli_model_compile_matches_compile_model(tmp_path):
    """`qbfd model compile --baseline` prints JSON that from_dict accepts and that equals compile_model."""
    text = TINY + '\n[observations.load]\nlevels = ["low", "normal", "high"]\nrelative = true\nedges = [0.5, 2.0]\n'
    path = write(tmp_path, text, "cli.toml")
    proc = run_cli("model", "compile", str(path), "--baseline", "load=8")
    assert proc.returncode == 0, proc.stderr
    printed = CompiledModel.from_dict(json.loads(proc.stdout))
    expected = compile_model(load_model(path), Baseline({"load": [8.0]})).model
    assert printed.states == expected.states
    np.testing.assert_array_equal(printed.prior, expected.prior)
    np.testing.assert_array_equal(printed.transition, expected.transition)
    assert printed.observation_names == ("cpu", "rate", "temp", "load")
    close(printed.observation("load").edges, [4.0, 16.0])  # 0.5 × 8, 2 × 8
    for a, b in zip(printed.observations, expected.observations):
        np.testing.assert_array_equal(a.edges, b.edges)
        np.testing.assert_array_equal(a.cpt, b.cpt)
    # without the baseline the relative observation is left out, with a note on stderr
    proc = run_cli("model", "compile", str(path))
    assert proc.returncode == 0
    assert "'load' left out" in proc.stderr
    assert [o["name"] for o in json.loads(proc.stdout)["observations"]] == ["cpu", "rate", "temp"]


def test_an_adapting_window_spans_its_samples_keeping_every_stride_th():
    """1,800 samples spanned with at most WINDOW_KEPT values: every 8th, the newest last, the warm-up's first."""
    warm = [float(-i) for i in range(24)]
    window = Baseline.adapting({"cpu": warm}, 1800)
    assert (window.stride, window.max_samples) == (8, 225) and WINDOW_KEPT >= 225
    assert list(window.samples["cpu"]) == warm
    for i in range(5000):
        window.add({"cpu": float(i)})
        if i == 99:  # not full yet: the warm-up's values, then every 8th sample from the first
            assert list(window.samples["cpu"]) == warm + [float(j) for j in range(0, 100, 8)]
    assert list(window.samples["cpu"]) == [float(j) for j in range(0, 5000, 8)][-225:]
    assert window.offered == 5000
    small = Baseline.adapting({}, 100)  # a window under the bound keeps every sample
    assert (small.stride, small.max_samples) == (1, 100)
