"""Closed-form solver of the Bellman regression (18) (the gradient learner: ``irl.gradient``).

:class:`LeastSquares` -- batched over learners: columns scaled to unit RMS, optional ridge,
Householder QR; rank and condition number from the singular values of the triangular factor.
Rank-deficient data raises :class:`RankDeficientError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchcontain.checks import check_real

__all__ = ["LeastSquares", "RankDeficientError", "least_squares"]


class RankDeficientError(ValueError):
    """The Bellman regression matrix lacks full column rank: the data cannot fix the weights."""


@dataclass
class LeastSquares:
    """Closed-form least squares per policy-iteration step.

    Attributes
    ----------
    ridge : float
        Tikhonov weight ``lambda`` in ``mean(res^2) + lambda |w_n|^2`` where ``w_n`` are the weights
        of the unit-RMS columns against the unit-RMS target (dimensionless). 0: plain LS.
    rcond : float or None
        A singular value below ``rcond * s_max`` of the column-normalised matrix counts as zero
        for the rank; ``None``: ``max(N, P) * eps`` of the dtype (the LAPACK/numpy default).
    """

    ridge: float = 0.0
    rcond: float | None = None

    def __post_init__(self):
        check_real("LeastSquares.ridge", self.ridge, at_least=0)
        if self.rcond is not None:  # a negative one counted every singular value: no rank guard
            check_real("LeastSquares.rcond", self.rcond, at_least=0, below=1)


def _unit_columns(Theta: torch.Tensor, y: torch.Tensor):
    """Column RMS ``col`` (B, P), target RMS ``ys`` (B,), unit-RMS ``Theta / col``, ``y / ys``."""
    col = Theta.pow(2).mean(1).sqrt()
    col = torch.where(col > 0, col, torch.ones_like(col))
    ys = y.pow(2).mean(1).sqrt()
    ys = torch.where(ys > 0, ys, torch.ones_like(ys))
    return col, ys, Theta / col[:, None, :], y / ys[:, None]


def least_squares(Theta: torch.Tensor, y: torch.Tensor, solver: LeastSquares, names: list[str]):
    """Solve ``Theta w = y`` per learner (columns and target at unit RMS, Householder QR).

    Returns the weights (B, P), the condition number (B,) and the numerical rank (B,);
    ``names`` label the columns in the rank-deficiency message.
    """
    B, N, P = Theta.shape
    dtype = Theta.dtype
    col, ys, Tn, yn = _unit_columns(Theta, y)
    rows, rhs = [Tn], [yn]
    if solver.ridge > 0:
        rows.append(
            math.sqrt(solver.ridge * N)
            * torch.eye(P, dtype=dtype, device=Theta.device).expand(B, P, P)
        )
        rhs.append(torch.zeros(B, P, dtype=dtype, device=Theta.device))
    M, r = torch.cat(rows, 1), torch.cat(rhs, 1)
    # QR of [M | r] without forming Q: its triangular factor holds R_M and Q^T r.
    Ra = torch.linalg.qr(torch.cat([M, r.unsqueeze(-1)], -1), mode="r")[1]
    Rf, qty = Ra[:, :P, :P], Ra[:, :P, P:]
    Rd = Rf if solver.ridge == 0 else torch.linalg.qr(Tn, mode="r")[1]
    sv = torch.linalg.svdvals(Rd)  # singular values of Tn
    rcond = solver.rcond if solver.rcond is not None else max(N, P) * torch.finfo(dtype).eps
    rank = (sv > rcond * sv[:, :1]).sum(-1)
    cond = sv[:, 0] / sv[:, -1]
    if solver.ridge == 0 and bool((rank < P).any()):
        _raise_rank_deficient(rank, cond, Rd, P, N, rcond, names)
    wn = torch.linalg.solve_triangular(Rf, qty, upper=True).squeeze(-1)
    return wn * ys[:, None] / col, cond, rank


def _raise_rank_deficient(rank, cond, Rf, P, N, rcond, names):
    bad = torch.nonzero(rank < P).flatten().tolist()
    b = bad[0]
    v = torch.linalg.svd(Rf[b])[2][-1].abs()
    involved = ", ".join(
        names[i] for i in v.argsort(descending=True)[:4].tolist() if v[i] > 0.1 * v.max()
    )
    raise RankDeficientError(
        "the least-squares problem of the Bellman equation (18) is rank-deficient for "
        f"{len(bad)} of {rank.shape[0]} "
        f"learner(s) (first: learner {b}, numerical rank {int(rank[b])} of {P} unknowns, "
        "condition number "
        f"{float(cond[b]):.3g} with rcond = {rcond:.3g}; {N} intervals). The recorded data do "
        "not separate "
        f"the weights of [{involved}]. Excite the channel more: add exploration on u AND on "
        "Delta (sums of "
        "sinusoids with several distinct frequencies per input coordinate; a measured "
        "disturbance that is one "
        "signal shared by several coordinates, like the paper's printed d_p, cannot separate "
        "their Delta "
        "weights), record more intervals, or remove basis functions. (A ridge > 0 "
        "regularises but biases.)"
    )
