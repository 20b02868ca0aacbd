"""The paired comparison of two cascades' percentiles over the same worlds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchcontain.experiments.comparison import paired_percentile_difference
from torchcontain.experiments.montecarlo import merge_rows, summarize

# Model-based metric of 100 worlds, spaced 0.01 apart: a change of ±1e-3 keeps their order.
B = np.arange(1, 101) / 100.0


@pytest.mark.parametrize("shift, verdict", [(1e-3, "worse"), (-1e-3, "better")])
def test_a_shift_of_every_world_is_the_difference_and_its_whole_interval(shift, verdict):
    # Every world moves by `shift`, so every resample's percentile does: the interval is one point.
    c = paired_percentile_difference(B + shift, B)
    assert c["difference"] == pytest.approx(shift, abs=1e-15)
    assert c["ci95_low"] == pytest.approx(shift, abs=1e-15)
    assert c["ci95_high"] == pytest.approx(shift, abs=1e-15)
    assert c["verdict"] == verdict
    assert c["max_abs_world_difference"] == pytest.approx(abs(shift), abs=1e-15)
    assert c["a_worse_fraction"] == (1.0 if shift > 0 else 0.0)


def test_differences_of_either_sign_at_the_tail_are_indistinguishable():
    # World k changes by (-1)^k 1e-3: a resample's p99 is one of the top worlds, so its
    # difference is -1e-3 or +1e-3, and the interval is exactly [-1e-3, 1e-3].
    c = paired_percentile_difference(B + 1e-3 * (-1.0) ** np.arange(100), B)
    # p99 "higher" of 100 values is the largest, world index 99: (-1)^99 = -1.
    assert c["difference"] == pytest.approx(-1e-3, abs=1e-15)
    assert c["ci95_low"] == pytest.approx(-1e-3, abs=1e-15)
    assert c["ci95_high"] == pytest.approx(1e-3, abs=1e-15)
    assert c["verdict"] == "indistinguishable"
    assert c["a_worse_fraction"] == 0.5


def test_a_failure_at_the_percentile_in_both_is_undefined_and_the_result_is_seeded():
    a, b = B.copy(), B.copy()
    a[-1] = b[-1] = math.nan  # read as +inf, the worst: the p99 of both is a failed flight
    c = paired_percentile_difference(a, b)
    assert math.isnan(c["difference"]) and c["verdict"] == "undefined"
    assert c["max_abs_world_difference"] == 0.0  # over the worlds where both are finite
    # Continuous differences of 1024 worlds: the interval's ends depend on the resample stream.
    rng = np.random.default_rng(5)
    y = rng.random(1024)
    x = y + 1e-3 * rng.standard_normal(1024)
    assert paired_percentile_difference(x, y) == paired_percentile_difference(x, y)
    assert paired_percentile_difference(x, y, seed=1) != paired_percentile_difference(x, y)


def test_bad_input_names_the_argument():
    with pytest.raises(
        ValueError, match=r"a and b: expected equal shapes \(n,\).*\(3,\) and \(2,\)"
    ):
        paired_percentile_difference([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"q: expected a percentile in \(0, 100\], got 0"):
        paired_percentile_difference(B, B, q=0)
    with pytest.raises(ValueError, match="resamples: expected an integer >= 100, got 10"):
        paired_percentile_difference(B, B, resamples=10)


def _rows(n):
    rows = []
    for k in range(n):
        r = {"world": k}
        for c, d in (("learned", 1e-4 * math.sin(k)), ("model_based", 0.0)):
            r |= {f"{c}/position_error_max_m_after_7s": 0.1 + 0.002 * k + d,
                  f"{c}/attitude_error_max_deg_after_3s": 0.05 + 0.0001 * k,
                  f"{c}/hull_distance_max_m_after_10s": 0.0, f"{c}/failure": ""}  # fmt: skip
        rows.append(r)
    return rows


def test_summary_compares_every_claim_and_a_merged_run_equals_the_single_run():
    rows = _rows(120)
    s = summarize(rows)["comparison"]
    assert set(s) == {
        "position_error_max_m_after_7s",
        "attitude_error_max_deg_after_3s",
        "hull_distance_max_m_after_10s",
    }
    # The attitude metric is the same under both cascades: no difference, a one-point interval.
    att = s["attitude_error_max_deg_after_3s"]
    assert (att["difference"], att["ci95_low"], att["ci95_high"]) == (0.0, 0.0, 0.0)
    assert att["verdict"] == "indistinguishable"
    pos = s["position_error_max_m_after_7s"]
    # p99 "higher" of 120 worlds: position 119 * 0.99 = 117.81 -> world 118, 1e-4 sin(118).
    assert pos["difference"] == pytest.approx(1e-4 * math.sin(118), abs=1e-15)
    assert pos["ci95_low"] < 0 < pos["ci95_high"] and pos["verdict"] == "indistinguishable"
    merged = summarize(merge_rows([rows[70:], rows[:70]]))["comparison"]
    assert merged == s
