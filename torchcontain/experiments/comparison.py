"""Paired comparison of two cascades flown on the same worlds: is one's tail worse than the
other's beyond what the sample of worlds can tell?

A Monte Carlo's percentile is an estimate from ``n`` worlds. When two cascades differ by less
than the spread of that estimate (the learned cascade is the model-based one to within its
learning error, README "Monte Carlo"), the sign of the difference of their sample percentiles is
a coin flip. The paired bootstrap resamples the *worlds* (the same draw for both cascades, so
their shared world-to-world variation cancels) and reads the interval of the percentile
difference off the resamples (percentile method, 95 %).
"""

from __future__ import annotations

import numpy as np

__all__ = ["COMPARISON_RESAMPLES", "paired_percentile_difference"]

#: Bootstrap resamples of :func:`paired_percentile_difference`.
COMPARISON_RESAMPLES = 2000

# Resamples drawn at once: bounds the (block, n) index arrays at ~1e8 bytes for 1e5 worlds.
_BLOCK = 100


def _percentile(v: np.ndarray, q: float) -> np.ndarray:
    # "higher": an order statistic, as summarize's percentiles (no arithmetic on an infinity).
    return np.percentile(v, q, axis=-1, method="higher")


def paired_percentile_difference(
    a, b, q: float = 99.0, resamples: int = COMPARISON_RESAMPLES, seed: int = 0
) -> dict:
    """The ``q``-th percentile of ``a`` minus that of ``b``, paired over worlds.

    Parameters
    ----------
    a, b : array_like, shape (n,)
        One metric per world for two cascades, world ``k`` in entry ``k`` of both; a failed
        flight as ``+inf`` (or NaN, read as ``+inf``: the worst).
    q : float
        Percentile in (0, 100].
    resamples : int
        Bootstrap resamples (>= 100: the 2.5 % and 97.5 % points need some).
    seed : int
        The resampling stream: the result is a function of ``(a, b, q, resamples, seed)``, so a
        merged run's summary equals the single run's.

    Returns
    -------
    dict
        ``difference`` (the sample percentiles' difference, same unit as the metric),
        ``ci95_low``, ``ci95_high`` (paired bootstrap), ``verdict`` of ``a`` against ``b``
        (``"worse"`` if the interval lies above 0, ``"better"`` if below, ``"indistinguishable"`` if it holds 0,
        ``"undefined"`` where a percentile is a failed flight in both), ``max_abs_world_difference``
        (the largest ``|a_k - b_k|`` over worlds where both are finite) and ``a_worse_fraction``
        (the fraction of worlds with ``a_k > b_k``).
    """
    a = np.nan_to_num(np.asarray(a, dtype=float), nan=np.inf)
    b = np.nan_to_num(np.asarray(b, dtype=float), nan=np.inf)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise ValueError(
            f"a and b: expected equal shapes (n,) with n >= 1, got {a.shape} and {b.shape}"
        )
    if not 0.0 < q <= 100.0:
        raise ValueError(f"q: expected a percentile in (0, 100], got {q}")
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 100:
        raise ValueError(f"resamples: expected an integer >= 100, got {resamples!r}")
    with np.errstate(invalid="ignore"):  # inf - inf: undefined, NaN
        diff = float(_percentile(a, q) - _percentile(b, q))
        rng = np.random.default_rng(seed)
        boot = []
        for start in range(0, resamples, _BLOCK):
            idx = rng.integers(0, a.size, size=(min(_BLOCK, resamples - start), a.size))
            boot.append(_percentile(a[idx], q) - _percentile(b[idx], q))
        boot = np.concatenate(boot)
    finite = np.isfinite(a) & np.isfinite(b)
    out = {
        "difference": diff,
        "ci95_low": float("nan"),
        "ci95_high": float("nan"),
        "verdict": "undefined",
        "max_abs_world_difference": float(np.abs(a[finite] - b[finite]).max())
        if finite.any()
        else float("nan"),
        "a_worse_fraction": float(np.mean(a > b)),
    }
    if np.isnan(boot).any():
        return out
    # Order statistics again (conservative by at most one resample; defined with infinities).
    lo = np.percentile(boot, 2.5, method="lower")
    hi = np.percentile(boot, 97.5, method="higher")
    verdict = "worse" if lo > 0 else "better" if hi < 0 else "indistinguishable"
    return out | {"ci95_low": float(lo), "ci95_high": float(hi), "verdict": verdict}
