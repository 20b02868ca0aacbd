"""Off-policy integral RL for one channel of the discounted H-infinity game (Algorithm 1).

The channel
-----------
State ``Z`` (``n_Z``), input ``u`` (``m``), disturbance ``Delta`` (``q``), tracking error
``delta(Z)`` (``n_delta``) with the running cost ``r = delta^T Q delta + u^T R u -
gamma2 Delta^T Delta`` and the discount rate ``alpha`` (eqs. (10)-(12)). Nothing about the
dynamics is used: only recorded samples of ``Z``, the applied ``u``, the measured ``Delta`` and
``delta`` (an :class:`~torchcontain.irl.buffer.IntervalBuffer`).

The integral Bellman equation (18)
----------------------------------
For the current policies ``u^n`` and ``Delta^n`` (``u^0`` given and admissible, ``Delta^0 = 0``)
and every recorded interval ``[t, t + delta_T]``, with ``e(tau) = exp(-alpha (tau - t))``:

    exp(-alpha delta_T) J^n(Z(t + delta_T)) - J^n(Z(t)) - int e grad J^n . w
      + 2 int e (u^{n+1})^T R (u - u^n) - 2 gamma2 int e (Delta^{n+1})^T (Delta - Delta^n)
      = - int e r(delta, u^n, Delta^n)

where ``w`` is the optional recorded ``drift`` (the paper's ``T_p eps_o`` term of (16)-(18):
a known part of ``dZ/dt`` that the value's HJI equation excludes). With ``J^n = K1 sigma1``,
``u^{n+1} = K2 sigma2``, ``Delta^{n+1} = K3 sigma3`` (eq. (19)) every interval gives one
equation, linear in ``(K1, K2, K3)``: the regression matrix ``Theta`` ``(B, N, p1 + m p2 + q p3)``
and the target ``y`` ``(B, N)`` (:meth:`PolicyIteration.regression`). Solving it is policy
evaluation and improvement at once; repeating it is Algorithm 1. Derivation: differentiate
``J^n`` along the recorded trajectory, use the policy-evaluation HJI equation of
``(u^n, Delta^n)`` and the improvement rules of eq. (14), ``B^T grad J^n = -2 R u^{n+1}`` and
``D^T grad J^n = 2 gamma2 Delta^{n+1}``; multiply by ``e`` and integrate. The integrals depend on
``u^n`` and ``Delta^n`` and are re-evaluated at every iteration from the raw samples (composite
Simpson times the discount; see ``PolicyIteration._precompute`` for how this is organised).

Solvers
-------
* :class:`LeastSquares` -- closed form, batched over learners: columns scaled to unit RMS,
  optional ridge, Householder QR; rank and condition number from the singular values of the
  triangular factor. Rank-deficient data raises :class:`RankDeficientError`.
* :class:`Adam` -- gradient descent (Adam) on the mean squared residual of the same equations,
  in the same column-normalised coordinates, warm-started from the previous iteration; for
  linear-in-weights bases (closed-form gradient through the Gram matrix) and for
  :class:`~torchcontain.irl.bases.BatchedMLP` critics (autograd).

Convergence measure (a documented choice; the paper leaves the norm open)
------------------------------------------------------------------------
``policy_change_u = rms(u^{n+1} - u^n) / max(rms(u^{n+1}), rms(u_recorded))`` over every
buffered sample (all intervals, all samples of each interval) of the learner, with
``rms(v) = sqrt(mean |v|^2)``; the same for ``Delta`` with the measured disturbance. The
recorded signal in the denominator keeps the measure meaningful when the worst-case
disturbance is negligible (attitude channel: ``|Delta^{n+1}| ~ 1e-6 |Delta_recorded|``, whose
relative changes are noise). With ``relative_change=False`` the denominators are dropped
(units of ``u``, ``Delta``). The iteration has converged when both changes are at most
``eps_u`` and ``eps_delta`` for every learner.

Conditioning (measured; what data a channel needs)
--------------------------------------------------
The actor weights are identified through ``u - u^n``. When the recorded input is much smaller
than the evaluated policy's (``|u| << |K^n Z|``, e.g. a weak behaviour loop on a channel with a
huge input gain), the actor columns become nearly collinear with known quadratic functions of
``Z`` and the condition number grows like ``|K^n Z| / |u|``. Rescaling coordinates cannot
change that ratio (for polynomial bases a diagonal rescaling of ``Z`` or ``u`` only rescales
columns, which the unit-RMS column normalisation already does); the data have to carry it.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from torchcontain.control.policies import LinearPolicy
from torchcontain.irl.bases import BatchedMLP, LinearApproximator
from torchcontain.irl.buffer import IntervalBuffer, IntervalData, simpson_discount_weights

__all__ = [
    "Adam",
    "IterationReport",
    "LeastSquares",
    "PIResult",
    "PolicyIteration",
    "PolicyIterationWarning",
    "RankDeficientError",
]


class RankDeficientError(ValueError):
    """The Bellman regression matrix lacks full column rank: the data cannot fix the weights."""


class PolicyIterationWarning(UserWarning):
    """Policy iteration hit its iteration cap, or the initial policy looks inadmissible."""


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


@dataclass
class IterationReport:
    """Outcome of one policy-iteration step (worst learner; per-learner values in ``per_learner``).

    Attributes
    ----------
    iteration : int
        Index ``n`` of the step just done (0 for the first, which evaluates ``u^0``).
    bellman_residual : float
        ``|Theta w - y| / |y|`` of the solved equations (max over learners).
    policy_change_u, policy_change_delta : float
        See the module docstring (max over learners).
    condition_number : float
        Of the column-normalised regression matrix (max over learners; NaN for MLP critics).
        Least squares: from the triangular QR factor; Adam: from the Gram matrix, meaningful up
        to ~1e8 in float64.
    rank : int
        Numerical rank (min over learners; -1 for MLP critics). Least squares raises
        :class:`RankDeficientError` below full rank; Adam reports it and leaves the directions
        below ``freeze_rcond`` at the warm start.
    n_unknowns : int
    converged : bool
        Every learner met both tolerances.
    wall_s : float
        Wall time of the step [s].
    per_learner : dict of str -> tensor (B,)
        ``bellman_residual``, ``policy_change_u``, ``policy_change_delta``, ``condition_number``,
        ``rank``, ``converged``.
    """

    iteration: int
    bellman_residual: float
    policy_change_u: float
    policy_change_delta: float
    condition_number: float
    rank: int
    n_unknowns: int
    converged: bool
    wall_s: float
    per_learner: dict[str, torch.Tensor] = field(repr=False, default_factory=dict)

    def scalars(self) -> dict[str, float]:
        """The scalar fields (for logging, e.g. as ``train/<name>`` in TensorBoard)."""
        d = asdict(self)
        d.pop("per_learner")
        return d


@dataclass
class PIResult:
    """Outcome of :meth:`PolicyIteration.run`."""

    converged: bool
    iterations: int
    hit_iteration_cap: bool
    reports: list[IterationReport]

    @property
    def last(self) -> IterationReport | None:
        return self.reports[-1] if self.reports else None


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
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            m.lerp_(g, 1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            denom = v.sqrt().mul_(rbc2).add_(self.eps)
            if isinstance(lr, torch.Tensor):
                p.addcdiv_(m * (lr / bc1), denom, value=-1.0)
            else:
                p.addcdiv_(m, denom, value=-lr / bc1)


def _cosine(k: int, steps: int, lr: float, lr_final: float) -> float:
    return lr_final + 0.5 * (lr - lr_final) * (1.0 + math.cos(math.pi * k / max(steps - 1, 1)))


def _as_batched_matrix(name: str, M, B: int, n: int, dtype, device, definite: bool) -> torch.Tensor:
    M = torch.as_tensor(M, dtype=dtype, device=device)
    if M.ndim == 0 and n == 1:
        M = M.reshape(1, 1)
    if M.ndim == 2:
        M = M.unsqueeze(0)
    cond = "positive-definite" if definite else "positive-semidefinite"
    if M.ndim != 3 or M.shape[-2:] != (n, n) or M.shape[0] not in (1, B):
        raise ValueError(
            f"{name}: expected a symmetric {cond} matrix of shape ({n}, {n}) or ({B}, {n}, {n}), "
            f"got shape {tuple(M.shape)}"
        )
    if not torch.isfinite(M).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    scale = M.abs().amax().clamp_min(torch.finfo(dtype).tiny)
    asym = float((M - M.transpose(-1, -2)).abs().amax() / scale)
    if asym > 100 * torch.finfo(dtype).eps:
        raise ValueError(f"{name}: expected a symmetric matrix, got relative asymmetry {asym:.3g}")
    M = 0.5 * (M + M.transpose(-1, -2))
    emin = float(torch.linalg.eigvalsh(M).min())
    if (definite and emin <= 0) or (
        not definite and emin < -100 * torch.finfo(dtype).eps * float(scale)
    ):
        raise ValueError(
            f"{name}: expected a symmetric {cond} matrix, got minimum eigenvalue {emin:.6g}"
        )
    return M


def _as_batched_scalar(name: str, v, B: int, dtype, device, positive: bool) -> torch.Tensor:
    v = torch.as_tensor(v, dtype=dtype, device=device)
    if v.ndim > 1 or (v.ndim == 1 and v.shape[0] not in (1, B)):
        raise ValueError(
            f"{name}: expected a scalar or a tensor of shape ({B},), got shape {tuple(v.shape)}"
        )
    if (
        not torch.isfinite(v).all()
        or (positive and not (v > 0).all())
        or (not positive and not (v >= 0).all())
    ):
        raise ValueError(
            f"{name}: expected finite values {'> 0' if positive else '>= 0'}, got {v.tolist()}"
        )
    return v.reshape(-1).expand(B).clone()


def _unit_columns(Theta: torch.Tensor, y: torch.Tensor):
    """Column RMS ``col`` (B, P), target RMS ``ys`` (B,), unit-RMS ``Theta / col``, ``y / ys``."""
    col = Theta.pow(2).mean(1).sqrt()
    col = torch.where(col > 0, col, torch.ones_like(col))
    ys = y.pow(2).mean(1).sqrt()
    ys = torch.where(ys > 0, ys, torch.ones_like(ys))
    return col, ys, Theta / col[:, None, :], y / ys[:, None]


class PolicyIteration:
    """Algorithm 1: off-policy integral policy iteration for a batch of ``B`` channel learners.

    Parameters
    ----------
    data : IntervalBuffer or IntervalData
        Recorded intervals: a snapshot of the buffer at construction, all used at every step
        (pass ``buffer.sample(n, generator)`` for a random subset; intervals appended later need
        a new object).
    value : LinearApproximator (n_out = 1) or BatchedMLP (n_out = 1)
        ``J_hat`` (an MLP needs the :class:`Adam` solver).
    actor : LinearApproximator (n_out = m)
        ``u_hat``; after step ``n`` it holds ``u^{n+1}``.
    disturbance : LinearApproximator (n_out = q)
        ``Delta_hat``; after step ``n`` it holds ``Delta^{n+1}``.
    Q : (n_delta, n_delta) or (B, n_delta, n_delta)
        Tracking-error weight (symmetric PSD).
    R : (m, m) or (B, m, m)
        Input weight (symmetric PD).
    gamma2 : float or (B,)
        Attenuation level ``gamma^2 > 0``.
    alpha : float or (B,)
        Discount rate [1/s] ``>= 0``.
    initial_policy : None, tensor (m, n_Z) / (B, m, n_Z), or callable ``Z -> u``
        ``u^0``; must be admissible (stabilizing for the discounted problem). It need not be the
        behaviour policy that recorded the data. A gain the actor's basis can represent is
        written into the actor (which is then ``u^0``, and the gradient solver's warm start);
        ``None`` means the actor's current weights are ``u^0``.
    solver : LeastSquares or Adam or "lstsq" or "adam"
    eps_u, eps_delta : float
        Convergence tolerances (see the module docstring).
    relative_change : bool
        Relative (default) or absolute policy-change measure.
    normalize : bool
        Fit the feature normalisation of the three approximators from ``data`` (keeping the
        functions they currently represent).
    seed : int
        Seeds :attr:`generator` (saved in the state; the solvers themselves are deterministic).

    Notes
    -----
    :meth:`step` is atomic and the object resumable: :meth:`state_dict` after any step, and
    :meth:`load_state_dict` into a freshly built object with the same data and arguments,
    continue exactly as an uninterrupted run.
    """

    def __init__(
        self,
        data: IntervalBuffer | IntervalData,
        value: nn.Module,
        actor: LinearApproximator,
        disturbance: LinearApproximator,
        *,
        Q,
        R,
        gamma2,
        alpha=0.0,
        initial_policy=None,
        solver: LeastSquares | Adam | str = "lstsq",
        eps_u: float = 1e-6,
        eps_delta: float = 1e-6,
        relative_change: bool = True,
        normalize: bool = True,
        seed: int = 0,
    ):
        if isinstance(data, IntervalBuffer):
            data = data.data()
        if not isinstance(data, IntervalData):
            raise TypeError(
                f"data: expected an IntervalBuffer or IntervalData, got {type(data).__name__}"
            )
        if isinstance(solver, str):
            if solver not in ("lstsq", "adam"):
                raise ValueError(
                    "solver: expected 'lstsq', 'adam', LeastSquares(...) or Adam(...), got "
                    f"{solver!r}"
                )
            solver = LeastSquares() if solver == "lstsq" else Adam()
        if not isinstance(solver, (LeastSquares, Adam)):
            raise TypeError(f"solver: expected LeastSquares or Adam, got {type(solver).__name__}")
        self.data = data
        self.solver = solver
        Z = data.Z
        dtype, device = Z.dtype, Z.device
        B, N, S, nZ = Z.shape
        m, q, nd = data.u.shape[-1], data.Delta.shape[-1], data.error.shape[-1]
        self.B, self.N, self.S = B, N, S
        for name, mod, n_out in (("actor", actor, m), ("disturbance", disturbance, q)):
            if not isinstance(mod, LinearApproximator):
                raise TypeError(
                    f"{name}: expected a LinearApproximator (linear in its weights), got "
                    f"{type(mod).__name__}"
                )
            if mod.in_dim != nZ or mod.n_out != n_out or mod.batch_size != B:
                raise ValueError(
                    f"{name}: expected in_dim {nZ}, n_out {n_out}, batch_size {B} (from the "
                    "data), got "
                    f"in_dim {mod.in_dim}, n_out {mod.n_out}, batch_size {mod.batch_size}"
                )
        self.linear_value = isinstance(value, LinearApproximator)
        if self.linear_value:
            if value.n_out != 1 or value.in_dim != nZ or value.batch_size != B:
                raise ValueError(
                    f"value: expected a scalar approximator with in_dim {nZ} and batch_size {B}, "
                    "got "
                    f"n_out {value.n_out}, in_dim {value.in_dim}, batch_size {value.batch_size}"
                )
        elif isinstance(value, BatchedMLP):
            if isinstance(solver, LeastSquares):
                raise TypeError(
                    "value: a BatchedMLP critic is nonlinear in its weights; use solver=Adam(...)"
                )
            if value.n_out != 1 or value.in_dim != nZ or value.batch_size != B:
                raise ValueError(
                    f"value: expected a BatchedMLP with in_dim {nZ}, n_out 1, batch_size {B}, got "
                    f"in_dim {value.in_dim}, n_out {value.n_out}, batch_size {value.batch_size}"
                )
        else:
            raise TypeError(
                f"value: expected a LinearApproximator or BatchedMLP, got {type(value).__name__}"
            )
        for name, mod in (("value", value), ("actor", actor), ("disturbance", disturbance)):
            p = next(mod.parameters())
            if p.dtype != dtype or p.device != device:
                raise ValueError(
                    f"{name}: expected dtype/device {dtype}/{device} like the data, got "
                    f"{p.dtype}/{p.device}"
                )
        self.value, self.actor, self.disturbance = value, actor, disturbance
        self.Q = _as_batched_matrix("Q", Q, B, nd, dtype, device, definite=False)
        self.R = _as_batched_matrix("R", R, B, m, dtype, device, definite=True)
        self.gamma2 = _as_batched_scalar("gamma2", gamma2, B, dtype, device, positive=True)
        self.alpha = _as_batched_scalar("alpha", alpha, B, dtype, device, positive=False)
        for name, eps in (("eps_u", eps_u), ("eps_delta", eps_delta)):
            if not (eps >= 0 and math.isfinite(eps)):
                raise ValueError(f"{name}: expected a finite tolerance >= 0, got {eps}")
        self.eps_u, self.eps_delta = float(eps_u), float(eps_delta)
        self.relative_change = bool(relative_change)

        # u^0 lives in the actor's weights whenever the basis can represent it: then every
        # iteration uses the moment form of the integrals, and Adam starts from u^0.
        self._u0_in_actor = False
        self._initial_policy: Callable | None = None
        if initial_policy is None:
            self._u0_in_actor = True
        elif isinstance(initial_policy, torch.Tensor):
            K0 = initial_policy.to(dtype=dtype, device=device)
            # The policies' convention puts the follower (= learner) axis at -2.
            u0 = LinearPolicy(K0 if K0.ndim == 2 else K0.expand(self.B, -1, -1))
            self._initial_policy = lambda Z: u0(Z.movedim(0, -2)).movedim(-2, 0)
            try:
                actor.set_gain(K0)
                self._u0_in_actor = True
            except (TypeError, ValueError):
                pass
        elif callable(initial_policy):
            self._initial_policy = initial_policy
        else:
            raise TypeError(
                f"initial_policy: expected None, a gain tensor or a callable, got "
                f"{type(initial_policy).__name__}"
            )
        self._fit_output_scale = bool(normalize)
        if normalize:
            for mod in (value, actor, disturbance):
                mod.fit_normalization(Z)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(int(seed))
        self.iteration = 0
        self.started = False  # False: u^n is still the initial policy
        self.converged = False
        self._precompute()

    # ------------------------------------------------------------------ data-fixed quantities
    @torch.no_grad()
    def _precompute(self) -> None:
        """Quantities fixed by the data and the bases, computed once from the raw samples.

        For linear-in-weights policies ``u^n = W2 sigma2``, ``Delta^n = W3 sigma3`` every
        integral of (18) is a fixed linear function of the per-interval discounted moments
        ``int e sigma2 sigma2^T`` and ``int e u sigma2^T`` (the same with ``Delta``, ``sigma3``):
        ``int e (u - u^n) (x) sigma2 = int e u sigma2^T - W2 int e sigma2 sigma2^T``. The moments
        are formed once by Simpson's rule from the raw samples, so each iteration costs
        ``O(N p^2)`` instead of ``O(N S p)``. It is the same quadrature summed in another order
        (equal up to rounding; a test compares it with the sample-by-sample evaluation, which is
        used for a callable ``u^0``).
        """
        d = self.data
        Z = d.Z
        self.c = simpson_discount_weights(
            self.S, d.dt, self.alpha, dtype=Z.dtype, device=Z.device
        )  # (B, S)
        self.disc_end = torch.exp(-self.alpha * d.delta_T)  # (B,)
        cS = self.c[:, None, :, None]
        count = self.N * self.S
        sig2 = self.actor.features(Z)  # (B, N, S, p2)
        self.M22 = (sig2 * cS).transpose(-1, -2) @ sig2  # (B, N, p2, p2)
        self.Mu2 = (d.u * cS).transpose(-1, -2) @ sig2  # (B, N, m, p2)
        flat = sig2.reshape(self.B, count, -1)
        self.Sig2 = flat.transpose(1, 2) @ flat / count  # (B, p2, p2) sample second moment
        if self.disturbance.features.same_as(self.actor.features):
            self.M33, self.Sig3, sig3 = self.M22, self.Sig2, sig2  # usual case: both linear in Z
        else:
            del sig2
            sig3 = self.disturbance.features(Z)
            self.M33 = (sig3 * cS).transpose(-1, -2) @ sig3
            flat = sig3.reshape(self.B, count, -1)
            self.Sig3 = flat.transpose(1, 2) @ flat / count
        self.Md3 = (d.Delta * cS).transpose(-1, -2) @ sig3
        del sig3, flat
        self.rms_u_rec = d.u.pow(2).sum(-1).mean(dim=(1, 2)).sqrt()
        self.rms_d_rec = d.Delta.pow(2).sum(-1).mean(dim=(1, 2)).sqrt()
        e = d.error
        qform = ((e @ self.Q[:, None]) * e).sum(-1)  # delta^T Q delta, (B, N, S)
        self.cost_Q = self._integrate(qform)
        self.value_cols = self._value_columns(self.value.features) if self.linear_value else None
        self.names = self._column_names()
        if not self.linear_value and self._fit_output_scale:
            # Data-based output scale of an MLP critic: the RMS running cost times 1 s (a value
            # is a cost rate times a closed-loop time), so that the network's outputs are O(1).
            self._fit_output_scale = False
            rate = (self.cost_Q / d.delta_T).pow(2).mean(1).sqrt()
            self.value.set_output_scale(torch.where(rate > 0, rate, torch.ones_like(rate)))

    def _integrate(self, f: torch.Tensor) -> torch.Tensor:
        """Discounted Simpson integral over each interval: (B, N, S[, k]) -> (B, N[, k])."""
        c = self.c[:, None, :]
        if f.ndim == 3:
            return (f * c).sum(-1)
        return (f * c.unsqueeze(-1)).sum(-2)

    def _integrate_outer(self, a: torch.Tensor, sig: torch.Tensor) -> torch.Tensor:
        """``int e a sigma^T``: (B, N, S, k), (B, N, S, p) -> (B, N, k * p), row-major (k, p)."""
        out = (a * self.c[:, None, :, None]).transpose(-1, -2) @ sig  # (B, N, k, p)
        return out.reshape(*out.shape[:2], -1)

    def _value_columns(self, features) -> torch.Tensor:
        d = self.data
        Z = d.Z
        cols = self.disc_end[:, None, None] * features(Z[:, :, -1]) - features(Z[:, :, 0])
        if d.drift is not None:
            _, dphi = torch.func.jvp(features, (Z,), (d.drift,))
            cols = cols - self._integrate(dphi)
        return cols

    def _column_names(self) -> list[str]:
        names = []
        if self.linear_value:
            names += [f"J:{n}" for n in self.value.features.feature_names()]
        for label, mod in (("u", self.actor), ("Delta", self.disturbance)):
            fn = mod.features.feature_names()
            names += [f"{label}[{i}]:{n}" for i in range(mod.n_out) for n in fn]
        return names

    # ------------------------------------------------------------------ current policies
    def _apply(self, sig: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        B, N, S, p = sig.shape
        return torch.bmm(sig.reshape(B, N * S, p), weight.transpose(1, 2)).reshape(B, N, S, -1)

    @property
    def _u_is_linear(self) -> bool:
        """True when ``u^n`` is the actor's weights (always after the first step)."""
        return self.started or self._u0_in_actor

    @torch.no_grad()
    def current_u(self) -> torch.Tensor:
        """``u^n`` at every buffered sample, (B, N, S, m)."""
        if not self._u_is_linear:
            u = self._initial_policy(self.data.Z)
            if u.shape != self.data.u.shape:
                raise ValueError(
                    f"initial_policy: expected output shape {tuple(self.data.u.shape)}, got "
                    f"{tuple(u.shape)}"
                )
            return u
        return self._apply(self.actor.features(self.data.Z), self.actor.weight.detach())

    @torch.no_grad()
    def current_delta(self) -> torch.Tensor:
        """``Delta^n`` at every buffered sample, (B, N, S, q); ``Delta^0 = 0``."""
        if not self.started:
            return torch.zeros_like(self.data.Delta)
        return self._apply(self.disturbance.features(self.data.Z), self.disturbance.weight.detach())

    def _policy_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        W2 = self.actor.weight.detach()
        W3 = (
            self.disturbance.weight.detach()
            if self.started
            else torch.zeros_like(self.disturbance.weight)
        )
        return W2, W3

    # ------------------------------------------------------------------ regression
    @torch.no_grad()
    def regression(self) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """The Bellman equations of the current step: ``(value_cols, policy_cols, y)``.

        ``value_cols`` (B, N, p1) (None for an MLP critic), ``policy_cols`` (B, N, m p2 + q p3)
        and ``y`` (B, N), so that ``[value_cols, policy_cols] @ [K1; vec K2; vec K3] = y`` with the
        weights flattened row-major.
        """
        if self._u_is_linear:
            pcols, y = self._policy_regression_moments()
        else:
            pcols, y = self._policy_regression_samples(self.current_u(), self.current_delta())
        return self.value_cols, pcols, y

    def _policy_regression_moments(self) -> tuple[torch.Tensor, torch.Tensor]:
        W2, W3 = self._policy_weights()
        R = self.R.expand(self.B, -1, -1)
        g2 = self.gamma2[:, None, None, None]
        cols_u = 2.0 * (R[:, None] @ (self.Mu2 - W2[:, None] @ self.M22))  # (B, N, m, p2)
        cols_d = -2.0 * g2 * (self.Md3 - W3[:, None] @ self.M33)  # (B, N, q, p3)
        int_uRu = torch.einsum("bij,bnij->bn", W2.transpose(1, 2) @ R @ W2, self.M22)
        int_dd = torch.einsum("bij,bnij->bn", W3.transpose(1, 2) @ W3, self.M33)
        y = -(self.cost_Q + int_uRu - self.gamma2[:, None] * int_dd)
        pcols = torch.cat(
            [cols_u.reshape(self.B, self.N, -1), cols_d.reshape(self.B, self.N, -1)], -1
        )
        return pcols, y

    def _policy_regression_samples(
        self, u_n: torch.Tensor, D_n: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Policy columns and target integrated sample by sample (any ``u^n``, ``Delta^n``)."""
        d = self.data
        R = self.R.expand(self.B, -1, -1)
        a = (d.u - u_n) @ R.transpose(1, 2)[:, None]  # R (u - u^n)
        cols_u = 2.0 * self._integrate_outer(a, self.actor.features(d.Z))
        g2 = self.gamma2[:, None, None, None]
        cols_d = -2.0 * self._integrate_outer(g2 * (d.Delta - D_n), self.disturbance.features(d.Z))
        r_n = ((u_n @ R[:, None]) * u_n).sum(-1) - self.gamma2[:, None, None] * D_n.pow(2).sum(-1)
        y = -(self.cost_Q + self._integrate(r_n))
        return torch.cat([cols_u, cols_d], -1), y

    # ------------------------------------------------------------------ solvers
    def _solve_lstsq(self, Theta: torch.Tensor, y: torch.Tensor):
        B, N, P = Theta.shape
        dtype = Theta.dtype
        col, ys, Tn, yn = _unit_columns(Theta, y)
        rows, rhs = [Tn], [yn]
        if self.solver.ridge > 0:
            rows.append(
                math.sqrt(self.solver.ridge * N)
                * torch.eye(P, dtype=dtype, device=Theta.device).expand(B, P, P)
            )
            rhs.append(torch.zeros(B, P, dtype=dtype, device=Theta.device))
        M, r = torch.cat(rows, 1), torch.cat(rhs, 1)
        # QR of [M | r] without forming Q: its triangular factor holds R_M and Q^T r.
        Ra = torch.linalg.qr(torch.cat([M, r.unsqueeze(-1)], -1), mode="r")[1]
        Rf, qty = Ra[:, :P, :P], Ra[:, :P, P:]
        Rd = Rf if self.solver.ridge == 0 else torch.linalg.qr(Tn, mode="r")[1]
        sv = torch.linalg.svdvals(Rd)  # singular values of Tn
        rcond = (
            self.solver.rcond
            if self.solver.rcond is not None
            else max(N, P) * torch.finfo(dtype).eps
        )
        rank = (sv > rcond * sv[:, :1]).sum(-1)
        cond = sv[:, 0] / sv[:, -1]
        if self.solver.ridge == 0 and bool((rank < P).any()):
            self._raise_rank_deficient(rank, cond, Rd, P, N, rcond)
        wn = torch.linalg.solve_triangular(Rf, qty, upper=True).squeeze(-1)
        return wn * ys[:, None] / col, cond, rank

    def _raise_rank_deficient(self, rank, cond, Rf, P, N, rcond):
        bad = torch.nonzero(rank < P).flatten().tolist()
        b = bad[0]
        v = torch.linalg.svd(Rf[b])[2][-1].abs()
        involved = ", ".join(
            self.names[i] for i in v.argsort(descending=True)[:4].tolist() if v[i] > 0.1 * v.max()
        )
        raise RankDeficientError(
            "the least-squares problem of the Bellman equation (18) is rank-deficient for "
            f"{len(bad)} of {self.B} "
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

    def _solve_adam_linear(self, Theta: torch.Tensor, y: torch.Tensor, w0: torch.Tensor):
        B, N, P = Theta.shape
        s = self.solver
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

    def _solve_adam_mlp(self, cols: torch.Tensor, y: torch.Tensor, w0: torch.Tensor):
        """Adam on (MLP value parameters, normalised policy weights) with autograd."""
        B = cols.shape[0]
        s = self.solver
        col, ys, Tn, yn = _unit_columns(cols, y)
        theta = (w0 * col / ys[:, None]).clone().requires_grad_(True)
        params = [theta, *self.value.parameters()]
        opt = _Adam(params, s.betas)
        for k in range(s.steps):
            with torch.enable_grad():
                res = (
                    (Tn @ theta.unsqueeze(-1)).squeeze(-1)
                    + self._mlp_value_part() / ys[:, None]
                    - yn
                )
                loss = res.pow(2).mean(1).sum()  # learners are independent: sum of their losses
                grads = torch.autograd.grad(loss, params)
            opt.step(list(grads), _cosine(k, s.steps, s.lr, s.lr_final))
        nan = torch.full((B,), float("nan"), dtype=cols.dtype, device=cols.device)
        return theta.detach() * ys[:, None] / col, nan, torch.full((B,), -1, device=cols.device)

    def _mlp_value_part(self) -> torch.Tensor:
        """``exp(-alpha dT) J(Z_end) - J(Z_0) - int e grad J . w`` of an MLP critic (with graph)."""
        d = self.data
        v = (
            self.disc_end[:, None] * self.value(d.Z[:, :, -1])[..., 0]
            - self.value(d.Z[:, :, 0])[..., 0]
        )
        if d.drift is not None:
            Zg = d.Z.detach().requires_grad_(True)
            (gJ,) = torch.autograd.grad(self.value(Zg).sum(), Zg, create_graph=True)
            v = v - self._integrate((gJ * d.drift).sum(-1))
        return v

    # ------------------------------------------------------------------ the step
    def _change(
        self, dW: torch.Tensor, W_new: torch.Tensor, Sig: torch.Tensor, rms_rec: torch.Tensor
    ) -> torch.Tensor:
        """Policy change of a linear-in-weights policy, from the sample second moment ``Sig``."""
        diff = torch.einsum("bij,bij->b", dW.transpose(1, 2) @ dW, Sig).clamp_min(0).sqrt()
        if not self.relative_change:
            return diff
        rms_new = torch.einsum("bij,bij->b", W_new.transpose(1, 2) @ W_new, Sig).clamp_min(0).sqrt()
        return diff / torch.maximum(rms_new, rms_rec).clamp_min(torch.finfo(diff.dtype).tiny)

    def _change_samples(
        self, new: torch.Tensor, old: torch.Tensor, rms_rec: torch.Tensor
    ) -> torch.Tensor:
        diff = (new - old).pow(2).sum(-1).mean(dim=(1, 2)).sqrt()
        if not self.relative_change:
            return diff
        rms_new = new.pow(2).sum(-1).mean(dim=(1, 2)).sqrt()
        return diff / torch.maximum(rms_new, rms_rec).clamp_min(torch.finfo(new.dtype).tiny)

    def step(self) -> IterationReport:
        """One policy iteration: solve (18) for ``(J^n, u^{n+1}, Delta^{n+1})``; update modules."""
        t0 = time.perf_counter()
        B = self.B
        with torch.no_grad():
            u_linear = self._u_is_linear
            u_old = None if u_linear else self.current_u()
            W2_old, W3_old = (w.clone() for w in self._policy_weights())
            if u_linear:
                pcols, y = self._policy_regression_moments()
            else:
                pcols, y = self._policy_regression_samples(u_old, torch.zeros_like(self.data.Delta))
        n_u = W2_old[0].numel()
        w_pol = torch.cat([W2_old.reshape(B, -1), W3_old.reshape(B, -1)], -1)
        if self.linear_value:
            with torch.no_grad():
                Theta = torch.cat([self.value_cols, pcols], -1)
                p1 = self.value_cols.shape[-1]
                w_prev = torch.cat([self.value.weight.detach().reshape(B, -1), w_pol], -1)
                if isinstance(self.solver, LeastSquares):
                    w, cond, rank = self._solve_lstsq(Theta, y)
                else:
                    w, cond, rank = self._solve_adam_linear(Theta, y, w_prev)
                self.value.weight.copy_(w[:, :p1].reshape_as(self.value.weight))
                wp = w[:, p1:]
                res_vec = (Theta @ w.unsqueeze(-1)).squeeze(-1) - y
        else:
            w_prev = w_pol
            wp, cond, rank = self._solve_adam_mlp(pcols, y, w_pol)
            with torch.no_grad():
                res_vec = (
                    (pcols @ wp.unsqueeze(-1)).squeeze(-1) + self._mlp_value_part().detach() - y
                )
        with torch.no_grad():
            res = res_vec.norm(dim=-1) / y.norm(dim=-1).clamp_min(torch.finfo(y.dtype).tiny)
            self.actor.weight.copy_(wp[:, :n_u].reshape_as(self.actor.weight))
            self.disturbance.weight.copy_(wp[:, n_u:].reshape_as(self.disturbance.weight))
            first = not self.started
            self.started = True
            W2_new, W3_new = self._policy_weights()
            if u_linear:
                du = self._change(W2_new - W2_old, W2_new, self.Sig2, self.rms_u_rec)
            else:
                du = self._change_samples(self.current_u(), u_old, self.rms_u_rec)
            dD = self._change(W3_new - W3_old, W3_new, self.Sig3, self.rms_d_rec)
            conv = (du <= self.eps_u) & (dD <= self.eps_delta)
            if first and self.linear_value and isinstance(self.solver, LeastSquares):
                self._check_admissible()
        report = IterationReport(
            iteration=self.iteration,
            bellman_residual=float(res.max()),
            policy_change_u=float(du.max()),
            policy_change_delta=float(dD.max()),
            condition_number=float(cond.max()),
            rank=int(rank.min()),
            n_unknowns=int(w_prev.shape[-1]),
            converged=bool(conv.all()),
            wall_s=time.perf_counter() - t0,
            per_learner={
                "bellman_residual": res,
                "policy_change_u": du,
                "policy_change_delta": dD,
                "condition_number": cond,
                "rank": rank,
                "converged": conv,
            },
        )
        self.iteration += 1
        self.converged = report.converged
        return report

    def _check_admissible(self) -> None:
        """``J^0`` (value of ``u^0`` with ``Delta^0 = 0``, a positive cost) must be >= 0 on data."""
        J = self.value(self.data.Z[:, :, 0])[..., 0]  # (B, N)
        bad = torch.nonzero(J.amin(dim=1) < -1e-6 * J.abs().amax(dim=1)).flatten().tolist()
        if bad:
            warnings.warn(
                "the value of the initial policy u^0 is negative on recorded samples for "
                "learner(s) "
                f"{bad[:8]}: u^0 is probably not admissible (the discounted closed loop is not "
                "stable); "
                f"policy iteration may not converge",
                PolicyIterationWarning,
                stacklevel=3,
            )

    def run(
        self,
        max_iter: int,
        callback: Callable[[PolicyIteration, IterationReport], bool | None] | None = None,
    ) -> PIResult:
        """Iterate until convergence or ``max_iter`` iterations in total (resumed ones count).

        ``callback(self, report)`` is called after every step (checkpointing, logging); a true
        return value stops the loop. Hitting the cap without convergence sets
        ``hit_iteration_cap`` and emits a :class:`PolicyIterationWarning` naming the remaining
        policy changes.
        """
        if int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter: expected a positive integer, got {max_iter!r}")
        reports: list[IterationReport] = []
        while not self.converged and self.iteration < max_iter:
            rep = self.step()
            reports.append(rep)
            if callback is not None and callback(self, rep):
                break
        hit = not self.converged and self.iteration >= max_iter
        if hit:
            last = reports[-1] if reports else None
            detail = (
                (
                    f"; last policy change u = {last.policy_change_u:.3g} (eps_u = "
                    f"{self.eps_u:g}), Delta = "
                    f"{last.policy_change_delta:.3g} (eps_delta = {self.eps_delta:g})"
                )
                if last
                else ""
            )
            warnings.warn(
                f"policy iteration stopped at the iteration cap max_iter = {max_iter} without "
                "converging"
                f"{detail}. More iterations may help; if the changes do not decrease, the initial "
                "policy "
                "may not be admissible or gamma2 may be below the achievable attenuation level "
                "(then no "
                f"saddle point exists)",
                PolicyIterationWarning,
                stacklevel=2,
            )
        return PIResult(
            converged=self.converged,
            iterations=self.iteration,
            hit_iteration_cap=hit,
            reports=reports,
        )

    # ------------------------------------------------------------------ results and persistence
    def solution(self) -> dict[str, torch.Tensor]:
        """Physical quantities where the bases allow: ``P`` (value kernel), ``K``, ``L`` (gains)."""
        out = {}
        for key, mod, fn in (
            ("P", self.value, "kernel"),
            ("K", self.actor, "gain"),
            ("L", self.disturbance, "gain"),
        ):
            try:
                out[key] = getattr(mod, fn)()
            except (TypeError, ValueError, AttributeError):
                pass
        return out

    def state_dict(self) -> dict:
        """Weights (with normalisation), counters and generator state: tensors only.

        Loadable with ``torch.load(..., weights_only=True)``. Nothing of the optimizer outlives a
        step (see :class:`Adam`), so this is the complete state between iterations.
        """
        return {
            "iteration": torch.tensor(self.iteration),
            "started": torch.tensor(self.started),
            "converged": torch.tensor(self.converged),
            "value": self.value.state_dict(),
            "actor": self.actor.state_dict(),
            "disturbance": self.disturbance.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, sd: dict) -> None:
        """Restore a :meth:`state_dict` into an object built with the same data, bases, solver."""
        missing = [
            k
            for k in (
                "iteration",
                "started",
                "converged",
                "value",
                "actor",
                "disturbance",
                "generator",
            )
            if k not in sd
        ]
        if missing:
            raise ValueError(f"state_dict: missing keys {missing}")
        self.value.load_state_dict(sd["value"])
        self.actor.load_state_dict(sd["actor"])
        self.disturbance.load_state_dict(sd["disturbance"])
        self.iteration = int(sd["iteration"])
        self.started = bool(sd["started"])
        self.converged = bool(sd["converged"])
        self.generator.set_state(sd["generator"])
        self._precompute()  # the loaded normalisation may differ from the one fitted in __init__
