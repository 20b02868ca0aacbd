"""Paired comparison of two cascades flown on the same worlds: is one's tail worse than the
other's, as far as the sample of worlds can tell?

A Monte Carlo's percentile is an estimate from ``n`` worlds. The paired bootstrap resamples the
*worlds* (the same draw for both cascades, so the world-to-world variation they share cancels)
and reads the interval of the percentile difference off the resamples (percentile method,
95 %). Because of the pairing the interval is about as wide as the per-world differences near
the percentile, not as the spread of the worlds: a difference of micrometres that every world
near the tail shares is resolved, and called ``worse``. The verdict is statistical, not a
judgement of size; the difference itself says how large it is.
"""

from __future__ import annotations

import math
import operator

import numpy as np

__all__ = ["COMPARISON_RESAMPLES", "MIN_TAIL_WORLDS", "paired_percentile_difference", "worst_first"]

#: Bootstrap resamples of :func:`paired_percentile_difference`.
COMPARISON_RESAMPLES = 2000
#: A verdict needs the percentile to be at least the 10th largest of the worlds' values (the
#: p99 of >= 901 worlds): the bootstrap of a sample maximum, or of an order statistic next to
#: it, is inconsistent (one end of its interval sticks to the sample's).
MIN_TAIL_WORLDS = 10

_BLOCK_ELEMENTS = 10**7  # resampled worlds held at once (~0.5 GB with percentile's copies)


def worst_first(x) -> np.ndarray:
    """``x`` as floats with a failed flight (NaN, or any non-finite value) the worst, ``+inf``."""
    x = np.asarray(x, dtype=float)
    return np.where(np.isfinite(x), x, np.inf)


def _difference(a: np.ndarray, b: np.ndarray, q: float) -> np.ndarray:
    # "higher": an order statistic, as summarize's percentiles (no arithmetic on an infinity).
    pa = np.percentile(a, q, axis=-1, method="higher")
    pb = np.percentile(b, q, axis=-1, method="higher")
    with np.errstate(invalid="ignore"):
        return pa - pb  # inf - inf: NaN, both a failed flight


def paired_percentile_difference(
    a, b, q: float = 99.0, resamples: int = COMPARISON_RESAMPLES, seed: int = 0
) -> dict:
    """The ``q``-th percentile of ``a`` minus that of ``b``, paired over worlds.

    Parameters
    ----------
    a, b : array_like, shape (n,)
        One metric per world for two cascades (any unit, the same for both), world ``k`` in
        entry ``k`` of both; a failed flight as NaN or ``+inf``, read as the worst value.
    q : float
        Percentile in (0, 100].
    resamples : int
        Bootstrap resamples (>= 100: the 2.5 % and 97.5 % points need some).
    seed : int
        The resampling stream (``numpy.random.default_rng``): the result is a function of the
        arguments, so a merged run's summary equals the single run's.

    Returns
    -------
    dict
        ``difference``: the sample percentiles' difference (the metric's unit; NaN where both
        are a failed flight). ``ci95_low``, ``ci95_high``: its 95 % paired-bootstrap interval,
        the 2.5 % and 97.5 % points of the resampled differences read as order statistics
        (conservative by at most one resample; a resample in which both percentiles are a
        failed flight is a tie, 0). ``verdict`` of ``a`` against ``b``: ``"worse"`` (the
        interval above 0), ``"better"`` (below), ``"indistinguishable"`` (it holds 0),
        ``"undefined"`` (``difference`` is NaN; the interval NaN) or ``"too few worlds"`` (the
        percentile is not at least the :data:`MIN_TAIL_WORLDS`-th largest value, e.g. the p99
        of 900 worlds or fewer; the interval NaN). ``max_abs_world_difference``: the largest
        ``|a_k - b_k|`` over the worlds where both are finite (NaN if none).
        ``a_worse_fraction``: the fraction of worlds with ``a_k > b_k`` (a failure of ``a``
        alone counts).

    Raises
    ------
    ValueError
        If ``a`` and ``b`` are not of one shape ``(n,)``, ``n >= 1``, ``q`` is outside
        (0, 100] or ``resamples`` is not an integer >= 100.
    """
    a, b = worst_first(a), worst_first(b)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise ValueError(
            f"a and b: expected equal shapes (n,) with n >= 1, got {a.shape} and {b.shape}"
        )
    if not 0.0 < q <= 100.0:
        raise ValueError(f"q: expected a percentile in (0, 100], got {q}")
    try:
        count = -1 if isinstance(resamples, bool) else operator.index(resamples)
    except TypeError:
        count = -1
    if count < 100:
        raise ValueError(f"resamples: expected an integer >= 100, got {resamples!r}")
    resamples = count
    n = a.size
    finite = np.isfinite(a) & np.isfinite(b)
    diff = float(_difference(a, b, q))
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
    if np.isnan(diff):
        return out
    if n - math.ceil((n - 1) * q / 100.0) < MIN_TAIL_WORLDS:  # the percentile's rank from the top
        return out | {"verdict": "too few worlds"}
    rng = np.random.default_rng(seed)
    block = max(1, _BLOCK_ELEMENTS // n)
    boot = []
    for start in range(0, resamples, block):
        idx = rng.integers(0, n, size=(min(block, resamples - start), n))  # the same for both
        boot.append(_difference(a[idx], b[idx], q))
    boot = np.nan_to_num(np.concatenate(boot), nan=0.0, posinf=np.inf, neginf=-np.inf)
    lo = float(np.percentile(boot, 2.5, method="lower"))
    hi = float(np.percentile(boot, 97.5, method="higher"))
    verdict = "worse" if lo > 0 else "better" if hi < 0 else "indistinguishable"
    return out | {"ci95_low": lo, "ci95_high": hi, "verdict": verdict}
