"""Solvers of the Bellman regression (18): closed-form least squares and Adam.

* :class:`LeastSquares` -- closed form, batched over learners: columns scaled to unit RMS,
  optional ridge, Householder QR; rank and condition number from the singular values of the
  triangular factor. Rank-deficient data raises :class:`RankDeficientError`.
* :class:`Adam` -- gradient descent (Adam) on the mean squared residual of the same equations,
  in the same column-normalised coordinates, warm-started from the previous iteration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Adam", "LeastSquares", "RankDeficientError", "adam_quadratic", "least_squares"]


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


@dataclass
class Adam:
    """Gradient descent (Adam) on the mean squared Bellman residual, per policy-iteration step.

    Every iteration starts from the previous weights with fresh Adam moments (the objective
    changes with ``u^n``, ``Delta^n``) and a cosine learning-rate decay from ``lr`` to ``lr_final``
    over ``steps``. Nothing of the optimizer outlives a step, so checkpoints between
    iterations need no optimizer state.

    Attributes
    ----------
    lr, lr_final : float
        Learning rate at the start / end of each iteration (normalised weights, dimensionless).
    steps : int
        Adam steps per iteration (at most).
    tol : float
        Linear-in-weights bases: stop early once ``|grad| <= tol |grad at 0|`` for every learner
        (``grad at 0`` is the gradient of the zero weights, the target's scale), checked every
        ``check_every`` steps.
    check_every : int
    betas : (float, float)
        Adam's moment decays; ``beta2 = 0.99`` (shorter than the usual 0.999) is measured to
        converge much faster on these deterministic quadratic objectives.
    warm_lr : bool
        Linear-in-weights bases: start each learner's cosine decay at
        ``min(lr, max(10 * max_i |grad_i| / 2, 100 lr_final))`` instead of ``lr``. Fresh Adam moves
        every coordinate by ~``lr`` in its first steps, which would throw away a warm start that
        is already close; ``|grad_i| / 2`` is the Jacobi estimate of the distance (unit-diagonal
        Gram matrix) and the factor 10 leaves room for ill-conditioning. Accuracy is still
        guarded by ``tol``.
    freeze_rcond : float
        Linear-in-weights bases: directions whose singular value (of the column-normalised
        matrix) is below ``freeze_rcond * s_max`` stay at the warm start. The data barely
        determine them (attitude channel: three directions at ~1e-6), and Adam's
        per-coordinate normalisation would otherwise random-walk along them. 0 disables.
    """

    lr: float = 0.05
    lr_final: float = 1e-6
    steps: int = 2000
    tol: float = 1e-10
    check_every: int = 50
    betas: tuple[float, float] = (0.95, 0.99)
    freeze_rcond: float = 1e-4
    warm_lr: bool = True


class _Adam:
    """Minimal Adam (Kingma & Ba 2015, bias-corrected) over a list of tensors.

    Used instead of ``torch.optim.Adam``: that one imports ``torch._dynamo`` on first
    construction (~1.4 s here, more than a whole 4-follower learning run) and adds per-step
    overhead; the update rule is the same.
    """

    def __init__(self, params: list[torch.Tensor], betas: tuple[float, float], eps: float = 1e-8):
        self.params, self.betas, self.eps, self.t = params, betas, eps, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    @torch.no_grad()
    def step(self, grads: list[torch.Tensor], lr: float | torch.Tensor) -> None:
        """One update; ``lr`` is a float or a tensor broadcasting against the parameters."""
        self.t += 1
        b1, b2 = self.betas
        bc1, rbc2 = 1.0 - b1**self.t, 1.0 / math.sqrt(1.0 - b2**self.t)
        for p, g, m, v in zip(self.params, grads, self.m, self.v, strict=True):
            m.lerp_(g, 1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            denom = v.sqrt().mul_(rbc2).add_(self.eps)
            if isinstance(lr, torch.Tensor):
                p.addcdiv_(m * (lr / bc1), denom, value=-1.0)
            else:
                p.addcdiv_(m, denom, value=-lr / bc1)


def _cosine(k: int, steps: int, lr: float, lr_final: float) -> float:
    return lr_final + 0.5 * (lr - lr_final) * (1.0 + math.cos(math.pi * k / max(steps - 1, 1)))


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


def adam_quadratic(Theta: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, solver: Adam):
    """Adam on the mean squared residual of ``Theta w = y`` (linear in the weights), from ``w0``.

    Returns the weights (B, P), the condition number (B,) and the numerical rank (B,).
    """
    B, N, P = Theta.shape
    s = solver
    tiny = torch.finfo(Theta.dtype).tiny
    col, ys, Tn, yn = _unit_columns(Theta, y)
    # The mean squared residual is theta^T G theta - 2 g^T theta + const: its gradient costs
    # O(P^2) per learner and step, independent of the number of intervals.
    G = Tn.transpose(1, 2) @ Tn / N  # (B, P, P), unit diagonal
    g = (Tn.transpose(1, 2) @ yn.unsqueeze(-1)).squeeze(-1) / N
    lam, U = torch.linalg.eigh(G)
    sv = lam.clamp_min(0).sqrt()  # singular values of Tn / sqrt(N)
    cond = sv[:, -1] / sv[:, 0].clamp_min(tiny)
    # From the Gram matrix the rank test is on eigenvalues (~singular values squared), so it
    # resolves singular values down to ~sqrt(eps) s_max only.
    rank = (lam > max(N, P) * torch.finfo(Theta.dtype).eps * lam[:, -1:]).sum(-1)
    keep = sv >= s.freeze_rcond * sv[:, -1:]
    proj = None if bool(keep.all()) else (U * keep[:, None, :].to(U.dtype)) @ U.transpose(1, 2)
    theta0 = w0 * col / ys[:, None]
    theta = theta0.clone()
    G2, mg2 = 2.0 * G, -2.0 * g.unsqueeze(-1)

    def gradient() -> torch.Tensor:
        gr = torch.baddbmm(mg2, G2, theta.unsqueeze(-1))
        return (gr if proj is None else proj @ gr).squeeze(-1)

    gscale = (2.0 * g).norm(dim=-1).clamp_min(tiny)
    lr0 = torch.full((B, 1), s.lr, dtype=Theta.dtype, device=Theta.device)
    if s.warm_lr:
        jacobi = 0.5 * gradient().abs().amax(dim=-1, keepdim=True)
        lr0 = torch.minimum(lr0, (10.0 * jacobi).clamp_min(100.0 * s.lr_final))
    k = torch.arange(s.steps, dtype=Theta.dtype, device=Theta.device)
    sched = (
        s.lr_final
        + 0.5
        * (lr0 - s.lr_final)
        * (1.0 + torch.cos(math.pi * k / max(s.steps - 1, 1)))[:, None, None]
    )
    opt = _Adam([theta], s.betas)
    for k in range(s.steps):
        grad = gradient()
        if (k + 1) % s.check_every == 0 and bool((grad.norm(dim=-1) <= s.tol * gscale).all()):
            break
        opt.step([grad], sched[k])
        if proj is not None:  # Adam's update is not in the kept subspace: project it back
            theta.copy_(theta0 + (proj @ (theta - theta0).unsqueeze(-1)).squeeze(-1))
    return theta * ys[:, None] / col, cond, rank
