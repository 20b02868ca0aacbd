"""Gradient learning of eq. (18): the mean squared integral Bellman residual, autograd, ``torch.optim``.

For a minibatch ``b`` of the buffered intervals and every learner (``y_rms`` its RMS target):

    loss_b = mean_{k in b} (res_k / y_rms)^2,
    res_k  = exp(-alpha dT) J(Z_k(t + dT)) - J(Z_k(t)) - int e grad J . w
             + 2 int e u_hat(Z)^T R (u - u^n) - 2 gamma2 int e Delta_hat(Z)^T (Delta - Delta^n)
             + int e r(delta, u^n, Delta^n),

summed over the learners (their parameters are separate, so the sum's gradient is each
learner's own). ``res_k`` is what :meth:`BellmanRegression.residual` computes from the
approximators' forward passes. The actor and the disturbance are linear in their weights, so
their part of ``res_k`` is the row ``Theta_k w`` of the regression (the same numbers to
rounding, residual and autograd gradient tested to 1e-10): the loop uses the rows (``O(P)`` per interval instead of ``O(S P)``) and keeps the
value's forward pass when the value is an MLP. Autograd differentiates either; ``torch.optim``
steps (:class:`Gradient`).

Conditioning by design (D28). The columns of the position channel's regression have a
condition number of ~1e6 (column-normalised): plain gradient descent needs ~1e12 steps there.
``precondition="whiten"`` optimises whitened coordinates ``phi``, ``w = w^n + T phi`` with
``T = V S^-1 sqrt(N)`` from the singular values ``S`` and right singular vectors ``V`` of the
buffer's linear columns (after unit-RMS scaling; via their QR factor): a Gauss-Newton
preconditioner fixed for the iteration, under which the full-batch Hessian is ``2 I``.
``phi = 0`` is the previous iteration's solution (warm start). Singular values below
``whiten_floor * s_max`` (numerically zero directions) are floored.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch

from torchcontain.checks import check_count, check_real
from torchcontain.irl.solvers import _unit_columns

__all__ = [
    "Gradient",
    "GradientHistory",
    "NonFiniteLossError",
    "gradient_solve",
    "hidden_layer_solve",
]


class NonFiniteLossError(FloatingPointError):
    """The Bellman loss of some learner became NaN or Inf.

    ``learners`` (the followers, for a cascade channel), ``step`` (gradient step),
    ``iteration`` (policy iteration) and ``channel`` as far as known where it is raised.
    """

    def __init__(
        self,
        learners: list[int],
        step: int,
        iteration: int | None = None,
        channel: str | None = None,
    ):
        self.learners, self.step, self.iteration, self.channel = learners, step, iteration, channel
        where = "" if iteration is None else f" of policy iteration {iteration}"
        who = "learner(s)" if channel is None else f"{channel} channel, follower(s)"
        super().__init__(
            f"the Bellman loss is not finite for {who} {learners[:8]} at gradient step "
            f"{step}{where}: lower the learning rate (learner.<channel>.gd_lr) or check the data "
            "for NaN/Inf"
        )


@dataclass
class Gradient:
    """Gradient descent on the mean squared integral Bellman residual, per policy iteration.

    Every iteration starts from the previous weights (``phi = 0``) with a fresh optimizer and
    schedule (the objective changes with ``u^n``, ``Delta^n``); nothing of the optimizer outlives
    an iteration, so checkpoints between iterations need no optimizer state.

    Attributes
    ----------
    optimizer : {"adam", "sgd", "lbfgs"}
        ``torch.optim.Adam``, ``torch.optim.SGD`` (momentum ``momentum``) or
        ``torch.optim.LBFGS`` (strong-Wolfe line search; one ``step`` runs up to 20 inner
        iterations).
    lr : float
        Initial learning rate (dimensionless: whitened, normalised coordinates). > 0.
    lr_final : float
        ``schedule="cosine"``: the rate at the last step; ``"exponential"``: reached at the last
        step by a constant decay factor. > 0.
    schedule : {"cosine", "exponential", "constant"}
        ``torch.optim.lr_scheduler.CosineAnnealingLR``, ``ExponentialLR`` or none.
    steps : int
        Optimizer steps per iteration (at most).
    batch_size : int or None
        Intervals per minibatch, drawn without replacement (a new permutation every epoch)
        from the learner's generator; ``None``: the whole buffer (full batch).
    tol : float
        Linear value, whitened: stop once the bound ``|T| |grad_phi| / 2`` on the remaining
        error of the (normalised) weights is at most ``tol |w|`` for every learner (the
        full-batch Hessian in ``phi`` is ``2 I``), checked every ``check_every`` steps; so an
        ill-conditioned iteration runs longer. Otherwise (MLP value, no whitening) all
        ``steps`` run.
    check_every : int
    betas : (float, float)
        Adam's moment decays.
    eps : float or None
        Adam's denominator offset. ``None``: ``eps(dtype)^2``. torch's default 1e-8 puts a
        floor of ``|grad| ~ 1e-8`` under these normalised coordinates (below it Adam turns into
        SGD with rate ``lr / eps``), and the whitening multiplies the floor by the condition
        number in the weights (D28).
    momentum : float
        SGD's momentum.
    precondition : {"whiten", "none"}
        See the module docstring.
    whiten_floor : float
        Singular values below ``whiten_floor * s_max`` are whitened as if they were that
        large (numerically zero directions stay bounded).
    hidden_steps : int
        :func:`hidden_layer_solve`: optimizer steps on the hidden layers per iteration (full
        batch; ``batch_size`` applies to the linear solves).
    hidden_lr : float
        :func:`hidden_layer_solve`: the hidden layers' initial learning rate (raw weights;
        the same optimizer and schedule). > 0.
    hidden_lr_decay : float
        :func:`hidden_layer_solve`: the hidden layers' rate at policy iteration ``n`` is
        ``hidden_lr * hidden_lr_decay**n`` (in (0, 1]): with data that leave the hidden layer
        free, a hidden layer that keeps fitting keeps moving the policies, and the iteration
        would not meet its tolerances (D45).
    output_ridge : float
        :func:`hidden_layer_solve`: weight decay of the network's output layer, relative to
        each of its columns' mean square (>= 0): combinations of hidden units that the data
        do not see would otherwise take any size (D45).
    """

    optimizer: Literal["adam", "sgd", "lbfgs"] = "adam"
    lr: float = 0.03
    lr_final: float = 1e-10
    schedule: Literal["cosine", "exponential", "constant"] = "cosine"
    steps: int = 3000
    batch_size: int | None = None
    tol: float = 1e-8
    check_every: int = 25
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float | None = None
    momentum: float = 0.9
    precondition: Literal["whiten", "none"] = "whiten"
    whiten_floor: float = 1e-13
    hidden_steps: int = 50
    hidden_lr: float = 1e-2
    hidden_lr_decay: float = 0.5
    output_ridge: float = 1e-6

    def __post_init__(self):
        choices = {
            "optimizer": ("adam", "sgd", "lbfgs"),
            "schedule": ("cosine", "exponential", "constant"),
            "precondition": ("whiten", "none"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"Gradient.{name}: expected one of {allowed}, got {getattr(self, name)!r}"
                )
        for name in ("lr", "lr_final", "hidden_lr"):
            check_real(f"Gradient.{name}", getattr(self, name), above=0)
        for name in ("steps", "check_every", "hidden_steps"):
            v = getattr(self, name)
            check_count(f"Gradient.{name}", v)
        if self.batch_size is not None:
            check_count("Gradient.batch_size", self.batch_size)
        if not (self.tol >= 0 and 0 <= self.whiten_floor < 1 and 0 <= self.momentum < 1):
            raise ValueError(
                "Gradient: expected tol >= 0, 0 <= whiten_floor < 1, 0 <= momentum < 1, got "
                f"{self.tol!r}, {self.whiten_floor!r}, {self.momentum!r}"
            )
        check_real("Gradient.hidden_lr_decay", self.hidden_lr_decay, above=0, at_most=1)
        check_real("Gradient.output_ridge", self.output_ridge, at_least=0)


@dataclass
class GradientHistory:
    """Per-step curves of one iteration (worst learner per step) and the conditioning.

    ``loss`` is the minibatch loss, ``grad_norm`` the norm of the gradient in the optimised
    coordinates, ``lr`` the rate used; ``cond_before``/``cond_after`` (B,) are the condition
    numbers of the linear columns before and after whitening.
    """

    loss: list[float] = field(default_factory=list)
    grad_norm: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    cond_before: torch.Tensor | None = None
    cond_after: torch.Tensor | None = None
    rank: torch.Tensor | None = None


def _optimizer(params: list[torch.Tensor], s: Gradient) -> torch.optim.Optimizer:
    if s.optimizer == "adam":
        eps = torch.finfo(params[0].dtype).eps ** 2 if s.eps is None else s.eps
        # fused: one kernel per step instead of a dozen (measured 18 % less wall time here).
        return torch.optim.Adam(params, lr=s.lr, betas=s.betas, eps=eps, fused=True)
    if s.optimizer == "sgd":
        return torch.optim.SGD(params, lr=s.lr, momentum=s.momentum)
    return torch.optim.LBFGS(params, lr=s.lr, line_search_fn="strong_wolfe")


def _scheduler(opt: torch.optim.Optimizer, s: Gradient):
    if s.schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=s.steps, eta_min=s.lr_final)
    if s.schedule == "exponential":
        gamma = (s.lr_final / s.lr) ** (1.0 / max(s.steps - 1, 1))
        return torch.optim.lr_scheduler.ExponentialLR(opt, gamma=gamma)
    return None


def _rows_loss(phi: torch.Tensor, X: torch.Tensor, r0: torch.Tensor) -> torch.Tensor:
    """Per-learner mean squared residual ``mean_k (X_k phi + r0_k)^2`` (B,)."""
    return ((X @ phi.unsqueeze(-1)).squeeze(-1) + r0).pow(2).mean(1)


def _gram_loss_and_grad(phi, h, b, c) -> tuple[torch.Tensor, torch.Tensor]:
    """The full-batch loss and its gradient in closed form, without an autograd graph.

    Whitened, the full-batch Hessian ``X^T X / N`` is the diagonal ``h = (S / S_floored)^2``
    (1 except in floored directions; :func:`_whitening`), so with ``b = X^T r0 / N`` and
    ``c = mean r0^2`` the loss is ``sum h phi^2 + 2 b^T phi + c`` and its gradient
    ``2 (h phi + b)``: ``O(P)`` per learner and step instead of ``O(N P)``, and no graph (measured:
    0.07 ms against 0.22 ms a step at 4 learners; 1.7 ms of a 2.4 ms step at 1024 learners was
    the dense ``P x P`` product). Tests: loss and gradient equal autograd's of the rows loss
    (measured 7e-15 and 2e-14 relative), and the rows equal the modules' forward passes
    (``residual``) to 1e-10.
    """
    hb = torch.addcmul(b, h, phi)  # h phi + b
    return (phi * (hb + b)).sum(-1) + c, 2.0 * hb


def _whitening(Tn: torch.Tensor, s: Gradient):
    """``T`` (B, P, P), the whitened columns ``X = Tn T`` (B, N, P), the condition numbers
    before and after, the numerical rank, the bound ``|T|`` and the whitened Hessian's
    diagonal ``h`` (None without whitening).

    From the SVD of the triangular QR factor of the columns (``Tn = Q R``, ``R = U S V^T``,
    ``T = V S^-1 sqrt(N)``): the singular values resolve condition numbers up to ~1/eps, where
    the Gram matrix's eigenvalues would stop at ~1/sqrt(eps) (the attitude channel passes 1e11).
    ``X`` is formed as ``Q U (S / S_floored) sqrt(N)``, not as the product ``Tn T``, whose
    rounding grows with the condition number (at 3e11 the product's ``X^T X / N`` is no longer
    diagonal and Adam on it left the LQ attitude system); so ``X^T X / N = diag(h)`` to rounding.
    """
    B, N, P = Tn.shape
    Q, R = torch.linalg.qr(Tn)
    U, S, Vh = torch.linalg.svd(R)
    tiny = torch.finfo(Tn.dtype).tiny
    cond_before = S[:, 0] / S[:, -1].clamp_min(tiny)
    rank = (S > max(N, P) * torch.finfo(Tn.dtype).eps * S[:, :1]).sum(-1)
    if s.precondition == "none":
        eye = torch.eye(P, dtype=Tn.dtype, device=Tn.device).expand(B, P, P)
        return eye, Tn, cond_before, cond_before, rank, None, None
    floored = torch.maximum(S, s.whiten_floor * S[:, :1]).clamp_min(tiny)
    T = Vh.transpose(1, 2) * (math.sqrt(N) / floored).unsqueeze(1)
    after = S / floored
    X = Q @ (U * (math.sqrt(N) * after).unsqueeze(1))
    cond_after = after.amax(-1) / after.amin(-1).clamp_min(tiny)
    return T, X, cond_before, cond_after, rank, math.sqrt(N) / floored.amin(-1), after.pow(2)


def gradient_solve(
    Theta: torch.Tensor,
    y: torch.Tensor,
    w0: torch.Tensor,
    solver: Gradient,
    generator: torch.Generator,
    value_part: Callable[[torch.Tensor], torch.Tensor] | None = None,
    value_params: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, GradientHistory]:
    """Minimise the Bellman loss over ``w`` (the weights of the linear columns ``Theta``).

    Parameters
    ----------
    Theta : (B, N, P)
        Linear columns of (18) (value and policy columns for a linear value; policy columns for
        an MLP value), so that ``res = Theta w [+ value_part] - y``.
    y : (B, N)
        Target of (18).
    w0 : (B, P)
        Warm start (the previous iteration's weights).
    value_part : callable ``idx -> (B, n)``, optional
        The MLP value's part of the residual on intervals ``idx`` (an index tensor, or None for
        all), with autograd graph.
    value_params : list of tensors
        The MLP value's parameters (optimised together with ``w``).

    Returns
    -------
    w : (B, P) and the :class:`GradientHistory`.
    """
    B, N, P = Theta.shape
    s = solver
    if s.batch_size is not None and s.batch_size > N:
        raise ValueError(
            f"Gradient.batch_size: {s.batch_size} intervals per minibatch, the buffer holds {N}"
        )
    bad = ~(torch.isfinite(Theta).all(dim=(1, 2)) & torch.isfinite(y).all(dim=1))
    if bool(bad.any()):  # the previous iteration's policies made the equations non-finite
        raise NonFiniteLossError(torch.nonzero(bad).flatten().tolist(), 0)
    col, ys, Tn, yn = _unit_columns(Theta, y)
    T, X, cond_before, cond_after, rank, T_norm, h = _whitening(Tn, s)
    theta0 = w0 * col / ys[:, None]
    r0 = (Tn @ theta0.unsqueeze(-1)).squeeze(-1) - yn  # residual of the warm start
    phi = torch.zeros(B, P, dtype=Theta.dtype, device=Theta.device, requires_grad=True)
    params = [phi, *(value_params or [])]
    opt, hist = (
        _optimizer(params, s),
        GradientHistory(cond_before=cond_before, cond_after=cond_after, rank=rank),
    )
    sched = _scheduler(opt, s)
    n_b = N if s.batch_size is None else s.batch_size
    order, pos, curves = None, N, []
    gram = n_b == N and value_part is None and h is not None
    if gram:
        bvec = (X.transpose(1, 2) @ r0.unsqueeze(-1)).squeeze(-1) / N
        c0 = r0.pow(2).mean(1)
    for k in range(s.steps):
        if n_b == N:
            idx, Xb, rb = None, X, r0
        else:
            if pos + n_b > N:  # a new epoch: a new permutation
                order = torch.randperm(N, generator=generator, device=generator.device)
                order = order.to(Theta.device)
                pos = 0
            idx = order[pos : pos + n_b]
            pos += n_b
            Xb, rb = X[:, idx], r0[:, idx]
        per = []

        def closure(idx=idx, Xb=Xb, rb=rb, per=per):
            if gram:
                with torch.no_grad():
                    lb, phi.grad = _gram_loss_and_grad(phi.detach(), h, bvec, c0)
                per.append(lb)
                return lb.sum()
            opt.zero_grad()
            with torch.enable_grad():
                if value_part is None:
                    lb = _rows_loss(phi, Xb, rb)
                else:
                    res = (Xb @ phi.unsqueeze(-1)).squeeze(-1) + rb + value_part(idx) / ys[:, None]
                    lb = res.pow(2).mean(1)
                lb.sum().backward()
            per.append(lb.detach())
            return lb.sum()

        lr = opt.param_groups[0]["lr"]
        if s.optimizer == "lbfgs":  # its line search re-evaluates the closure
            opt.step(closure)
        else:
            closure()
            opt.step()
        lb = per[0]
        if not bool(torch.isfinite(lb).all()):
            raise NonFiniteLossError(torch.nonzero(~torch.isfinite(lb)).flatten().tolist(), k)
        # The Gram form can round a ~0 loss to a tiny negative number: report it as 0.
        curves.append(torch.stack([lb.clamp_min(0).max(), phi.grad.norm(dim=-1).max()]))
        hist.lr.append(lr)
        if sched is not None:
            sched.step()
        if value_part is None and T_norm is not None and (k + 1) % s.check_every == 0:
            with torch.no_grad():
                if gram:
                    g = 2.0 * torch.addcmul(bvec, h, phi).norm(dim=-1)
                else:
                    r = (X @ phi.unsqueeze(-1)).squeeze(-1) + r0
                    g = (X.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1).norm(dim=-1) * (2.0 / N)
                theta = theta0 + (T @ phi.unsqueeze(-1)).squeeze(-1)
                # |w - w*| <= |T| |phi - phi*| = |T| |grad| / 2 (full-batch Hessian 2 I).
                bound = T_norm * g / 2.0
                size = theta.norm(dim=-1)
            bad = ~(torch.isfinite(bound) & torch.isfinite(size))
            if bool(bad.any()):  # overflowing weights: the loss would follow
                raise NonFiniteLossError(torch.nonzero(bad).flatten().tolist(), k)
            if bool((bound <= s.tol * size).all()):
                break
    if curves:  # one conversion at the end: no host sync per step
        hist.loss, hist.grad_norm = (
            list(v) for v in zip(*torch.stack(curves).tolist(), strict=True)
        )
    with torch.no_grad():
        theta = theta0 + (T @ phi.detach().unsqueeze(-1)).squeeze(-1)
    return theta * ys[:, None] / col, hist


def hidden_layer_solve(
    columns: Callable[[], torch.Tensor],
    y: torch.Tensor,
    w0: torch.Tensor,
    hidden_params: list[torch.Tensor],
    solver: Gradient,
    generator: torch.Generator,
    output: slice | None = None,
    iteration: int = 0,
) -> tuple[torch.Tensor, GradientHistory]:
    """Minimise the Bellman loss over a network's hidden layers and the weights ``w`` of the
    columns that are linear in them (the quadratic's, the network's output layer's, the policies').

    ``columns()`` gives the columns ``(B, N, P)`` at the current hidden layers, with autograd
    graph to ``hidden_params``. The loss is a least-squares problem in ``w`` for fixed hidden
    layers, whose columns are ill-conditioned (D28): a hidden-layer step that does not move
    ``w`` with it changes the actor read off them by up to the condition number times the step
    (measured: Adam on all weights at once diverges on the paper's channels, D45). So each
    hidden-layer step is preceded by :func:`gradient_solve` of ``w`` (whitened, warm-started:
    the linear weights are at their optimum for the current hidden layers), and the hidden
    layers' gradient at that optimum is the gradient of the loss minimised over ``w``
    (the envelope theorem: ``w``'s own gradient is zero there). ``hidden_steps`` steps of the
    same optimizer and schedule at rate ``hidden_lr * hidden_lr_decay**iteration``; ``w`` is
    solved once more at the end. ``output``: the output layer's columns (weight decay
    ``output_ridge``).

    Returns ``w`` (B, P) and the last linear solve's :class:`GradientHistory` (its rank and
    condition numbers are those of the solve with the weight-decay rows), whose curves are
    preceded by one entry per hidden-layer step (the loss and the hidden layers' gradient
    norm at the step's start, the step's rate).
    """
    if not hidden_params:
        raise ValueError("hidden_layer_solve: expected at least one hidden-layer parameter")
    s = solver
    hs = Gradient(
        optimizer=s.optimizer,
        lr=s.hidden_lr * s.hidden_lr_decay**iteration,
        lr_final=min(s.lr_final, s.hidden_lr * s.hidden_lr_decay**iteration),
        schedule=s.schedule,
        steps=s.hidden_steps,
        betas=s.betas,
        eps=s.eps,
        momentum=s.momentum,
    )
    opt = _optimizer(hidden_params, hs)
    sched = _scheduler(opt, hs)
    B, N = y.shape
    ys = y.pow(2).mean(1).sqrt().clamp_min(torch.finfo(y.dtype).tiny)
    P = w0.shape[-1]
    y_aug = y if output is None else torch.cat([y, y.new_zeros(B, P)], 1)

    def with_ridge(Th):  # rows sqrt(N ridge) rms_j e_j for the output layer's columns j
        # (P rows, zero outside the output layer: they also keep the solve's matrix tall
        # when the intervals are fewer than the unknowns, which PolicyIteration warns of)
        if output is None:
            return Th
        rms = Th.detach().pow(2).mean(1).sqrt()  # (B, P)
        keep = torch.zeros(P, dtype=Th.dtype, device=Th.device)
        keep[output] = 1.0
        rows = torch.diag_embed(rms * keep * math.sqrt(N * s.output_ridge))
        return torch.cat([Th, rows], 1)

    w, outer, outer_lr = w0, [], []
    for k in range(s.hidden_steps):
        with torch.no_grad():
            w, hist = gradient_solve(with_ridge(columns()), y_aug, w, s, generator)
        per = []

        def closure(w=w, per=per):
            opt.zero_grad()
            with torch.enable_grad():
                res = ((with_ridge(columns()) @ w.unsqueeze(-1)).squeeze(-1) - y_aug) / ys[:, None]
                lb = res.pow(2).mean(1)
                lb.sum().backward()
            g = torch.stack([p.grad.flatten(1).norm(dim=1) for p in hidden_params]).norm(dim=0)
            per.append(torch.stack([lb.detach(), g]))  # (2, B)
            return lb.sum()

        outer_lr.append(opt.param_groups[0]["lr"])
        if s.optimizer == "lbfgs":  # its line search re-evaluates the closure
            opt.step(closure)
        else:
            closure()
            opt.step()
        outer.append(per[0])  # one entry a step: the loss and gradient at the step's start
        bad = ~torch.isfinite(per[0]).all(0)
        if bool(bad.any()):
            raise NonFiniteLossError(torch.nonzero(bad).flatten().tolist(), k)
        if sched is not None:
            sched.step()
    with torch.no_grad():
        w, hist = gradient_solve(with_ridge(columns()), y_aug, w, s, generator)
    # The curves: the hidden-layer steps (their loss, gradient norm, rate), then the last solve.
    loss, grad = (list(v) for v in zip(*torch.stack(outer).amax(-1).tolist(), strict=True))
    hist.loss, hist.grad_norm, hist.lr = loss + hist.loss, grad + hist.grad_norm, outer_lr + hist.lr
    return w, hist
