"""The paired comparison of two cascades' percentiles over the same worlds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchcontain.experiments.comparison import paired_percentile_difference
from torchcontain.experiments.montecarlo import merge_rows, summarize

# Model-based metric of 1000 worlds, spaced 1e-3 apart: a change of +-1e-4 keeps their order.
# The p99 ("higher") of 1000 values is index ceil(999 * 0.99) = 990, the 10th largest: a
# verdict needs at least that.
N = 1000
B = np.arange(1, N + 1) / N


@pytest.mark.parametrize("shift, verdict", [(1e-4, "worse"), (-1e-4, "better")])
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
    # World k changes by (-1)^k 1e-4: a resample's p99 is one of the top worlds, so its
    # difference is -1e-4 or +1e-4, and the interval is exactly [-1e-4, 1e-4].
    c = paired_percentile_difference(B + 1e-4 * (-1.0) ** np.arange(N), B)
    assert c["difference"] == pytest.approx(1e-4, abs=1e-15)  # world 990: (-1)^990 = +1
    assert c["ci95_low"] == pytest.approx(-1e-4, abs=1e-15)
    assert c["ci95_high"] == pytest.approx(1e-4, abs=1e-15)
    assert c["verdict"] == "indistinguishable"
    assert c["a_worse_fraction"] == 0.5


def test_the_interval_is_the_paired_95_percent_bootstrap_of_the_seeded_stream():
    # A reference written out plainly: one (resamples, n) draw of world indices from
    # default_rng(seed), the same indices for both cascades, the 2.5 % and 97.5 % points.
    rng = np.random.default_rng(5)
    b = rng.random(1024)
    a = b + 1e-3 * rng.standard_normal(1024)
    for seed in (0, 3):
        idx = np.random.default_rng(seed).integers(0, 1024, size=(2000, 1024))
        boot = np.percentile(a[idx], 99, axis=1, method="higher") - np.percentile(
            b[idx], 99, axis=1, method="higher"
        )
        c = paired_percentile_difference(a, b, seed=seed)
        assert c["ci95_low"] == np.percentile(boot, 2.5, method="lower")
        assert c["ci95_high"] == np.percentile(boot, 97.5, method="higher")
        assert c["difference"] == np.percentile(a, 99, method="higher") - np.percentile(
            b, 99, method="higher"
        )


def test_failed_flights_are_the_worst_and_a_tie_of_them_is_no_difference():
    # One world failed under a only (+inf): above the p99, so the p99s are the finite ones; it
    # counts as a worse world but has no finite difference.
    a = B + 1e-4
    a[-1] = math.inf
    c = paired_percentile_difference(a, B)
    assert c["difference"] == pytest.approx(1e-4, abs=1e-15)
    assert c["max_abs_world_difference"] == pytest.approx(1e-4, abs=1e-15)
    assert c["a_worse_fraction"] == 1.0
    # The 10 worst worlds failed under both (NaN and +inf read alike): both p99s are a failed
    # flight, no difference to report.
    a, b = B.copy(), B.copy()
    a[-10:], b[-10:] = math.nan, math.inf
    c = paired_percentile_difference(a, b)
    assert math.isnan(c["difference"]) and c["verdict"] == "undefined"
    assert math.isnan(c["ci95_low"]) and math.isnan(c["ci95_high"])
    assert c["max_abs_world_difference"] == 0.0 and c["a_worse_fraction"] == 0.0
    # The 9 worst failed under both: the sample p99 is finite, and the resamples whose p99 is a
    # failure under both (those with >= 10 draws of the 9, ~41 %) are ties (0), not a void interval.
    a, b = B + 1e-4, B.copy()
    a[-9:] = b[-9:] = math.nan
    c = paired_percentile_difference(a, b)
    assert c["difference"] == pytest.approx(1e-4, abs=1e-15)
    assert c["ci95_low"] == 0.0 and c["ci95_high"] == pytest.approx(1e-4, abs=1e-15)
    assert c["verdict"] == "indistinguishable"


def test_too_few_worlds_above_the_percentile_get_no_verdict():
    # The p99 of 901 worlds is index ceil(900 * 0.99) = 891, the 10th largest: a verdict; of
    # 900, index ceil(899 * 0.99) = 891, the 9th: its bootstrap would stick to the extremes.
    assert paired_percentile_difference(B[:901] + 1e-4, B[:901])["verdict"] == "worse"
    c = paired_percentile_difference(B[:900] + 1e-4, B[:900])
    assert c["verdict"] == "too few worlds" and math.isnan(c["ci95_low"])
    assert c["difference"] == pytest.approx(1e-4, abs=1e-15)
    assert paired_percentile_difference([1.0], [0.5])["verdict"] == "too few worlds"
    assert paired_percentile_difference(B[:100] + 1e-4, B[:100], q=90)["verdict"] == "worse"


def test_bad_input_names_the_argument():
    with pytest.raises(
        ValueError, match=r"a and b: expected equal shapes \(n,\).*\(3,\) and \(2,\)"
    ):
        paired_percentile_difference([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"q: expected a percentile in \(0, 100\], got 0"):
        paired_percentile_difference(B, B, q=0)
    with pytest.raises(ValueError, match="resamples: expected an integer >= 100, got 10"):
        paired_percentile_difference(B, B, resamples=10)
    with pytest.raises(ValueError, match=r"resamples: expected an integer >= 100, got 150\.0$"):
        paired_percentile_difference(B, B, resamples=150.0)
    with pytest.raises(ValueError, match="resamples: expected an integer >= 100, got True"):
        paired_percentile_difference(B, B, resamples=True)
    assert paired_percentile_difference(B, B, resamples=np.int64(100))["verdict"] == (
        "indistinguishable"
    )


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
    rows = _rows(1200)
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
    # p99 "higher" of 1200 worlds: ceil(1199 * 0.99) = 1188, so the difference is 1e-4 sin(1188).
    assert pos["difference"] == pytest.approx(1e-4 * math.sin(1188), abs=1e-15)
    assert pos["ci95_low"] < 0 < pos["ci95_high"] and pos["verdict"] == "indistinguishable"
    merged = summarize(merge_rows([rows[700:], rows[:700]]))["comparison"]
    assert merged == s
    assert "comparison" not in summarize(rows, compare=False)
