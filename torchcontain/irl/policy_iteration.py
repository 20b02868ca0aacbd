"""Off-policy integral RL for one channel of the discounted H-infinity game (Algorithm 1).

The equations are those of :mod:`~torchcontain.irl.bellman` (eq. (18)); the solvers are in
:mod:`~torchcontain.irl.solvers`.

The channel
-----------
State ``Z`` (``n_Z``), input ``u`` (``m``), disturbance ``Delta`` (``q``), tracking error
``delta(Z)`` (``n_delta``) with the running cost ``r = delta^T Q delta + u^T R u -
gamma2 Delta^T Delta`` and the discount rate ``alpha`` (eqs. (10)-(12)). Nothing about the
dynamics is used: only recorded samples of ``Z``, the applied ``u``, the measured ``Delta`` and
``delta`` (an :class:`~torchcontain.irl.buffer.IntervalBuffer`).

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

from torchcontain.checks import as_real_tensor, check_count, check_seed, check_symmetric
from torchcontain.control.policies import LinearPolicy
from torchcontain.irl.approximators import BatchedMLP, LinearApproximator, ResidualValue
from torchcontain.irl.bellman import BellmanRegression
from torchcontain.irl.buffer import IntervalBuffer, IntervalData
from torchcontain.irl.gradient import Gradient, GradientHistory, gradient_solve, hidden_layer_solve
from torchcontain.irl.solvers import LeastSquares, least_squares

__all__ = ["IterationReport", "PIResult", "PolicyIteration", "PolicyIterationWarning"]


class PolicyIterationWarning(UserWarning):
    """Policy iteration hit its iteration cap, or the initial policy looks inadmissible."""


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
        Of the column-normalised linear columns (max over learners; for an MLP value the
        policy columns). Both solvers: from the singular values of the columns' triangular
        QR factor.
    condition_number_whitened : float
        Gradient solver: the same after its whitening (NaN for least squares).
    rank : int
        Numerical rank (min over learners). Least squares raises
        :class:`RankDeficientError` below full rank; the gradient solver reports it.
    n_unknowns : int
    converged : bool
        Every learner met both tolerances.
    wall_s : float
        Wall time of the step [s].
    history : GradientHistory or None
        Gradient solver: the per-step loss, gradient norm and learning rate.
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
    condition_number_whitened: float = math.nan
    history: GradientHistory | None = field(repr=False, default=None)
    per_learner: dict[str, torch.Tensor] = field(repr=False, default_factory=dict)

    def scalars(self) -> dict[str, float]:
        """The scalar fields (for logging, e.g. as ``train/<name>`` in TensorBoard)."""
        d = asdict(self)
        d.pop("per_learner")
        d.pop("history")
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


def _as_batched_matrix(name: str, M, B: int, n: int, dtype, device, definite: bool) -> torch.Tensor:
    M = check_symmetric(name, M, n, definite=definite, batch=B, dtype=dtype, device=device)
    return M if M.ndim == 3 else M.unsqueeze(0)


def _as_batched_scalar(name: str, v, B: int, dtype, device, positive: bool) -> torch.Tensor:
    v = as_real_tensor(name, v, dtype, device)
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


class PolicyIteration(BellmanRegression):
    """Algorithm 1: off-policy integral policy iteration for a batch of ``B`` channel learners.

    Parameters
    ----------
    data : IntervalBuffer or IntervalData
        Recorded intervals: a snapshot of the buffer at construction, all used at every step
        (pass ``buffer.sample(n, generator)`` for a random subset; intervals appended later need
        a new object).
    value : LinearApproximator (n_out = 1) or BatchedMLP (n_out = 1)
        ``J_hat`` (an MLP needs the :class:`~torchcontain.irl.gradient.Gradient` solver).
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
    solver : LeastSquares, Gradient, or "lstsq" / "adam" / "sgd" / "lbfgs"
        The strings mean ``LeastSquares()`` and ``Gradient(optimizer=...)``.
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
        solver: LeastSquares | Gradient | str = "lstsq",
        eps_u: float = 1e-6,
        eps_delta: float = 1e-6,
        relative_change: bool = True,
        normalize: bool = True,
        seed: int = 0,
    ):
        if isinstance(data, IntervalBuffer):
            data = data.data()  # append checked it
        elif isinstance(data, IntervalData):
            data.check()  # one hand-made IntervalData of mismatched sizes once learned silently
        else:
            raise TypeError(
                f"data: expected an IntervalBuffer or IntervalData, got {type(data).__name__}"
            )
        if isinstance(solver, str):
            if solver not in ("lstsq", "adam", "sgd", "lbfgs"):
                raise ValueError(
                    "solver: expected 'lstsq', 'adam', 'sgd', 'lbfgs', LeastSquares(...) or "
                    f"Gradient(...), got {solver!r}"
                )
            solver = LeastSquares() if solver == "lstsq" else Gradient(optimizer=solver)
        if not isinstance(solver, (LeastSquares, Gradient)):
            raise TypeError(
                f"solver: expected LeastSquares or Gradient, got {type(solver).__name__}"
            )
        if isinstance(solver, Gradient) and solver.batch_size is not None:
            if solver.batch_size > data.Z.shape[1]:
                raise ValueError(
                    f"solver.batch_size: {solver.batch_size} intervals per minibatch, the "
                    f"buffer holds {data.Z.shape[1]}"
                )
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
        elif isinstance(value, (BatchedMLP, ResidualValue)):
            if isinstance(solver, LeastSquares):
                raise TypeError(
                    f"value: a {type(value).__name__} critic is nonlinear in its weights; use a "
                    "gradient solver (solver='adam' or Gradient(...))"
                )
            if value.n_out != 1 or value.in_dim != nZ or value.batch_size != B:
                raise ValueError(
                    f"value: expected a BatchedMLP with in_dim {nZ}, n_out 1, batch_size {B}, got "
                    f"in_dim {value.in_dim}, n_out {value.n_out}, batch_size {value.batch_size}"
                )
        else:
            raise TypeError(
                "value: expected a LinearApproximator, BatchedMLP or ResidualValue, got "
                f"{type(value).__name__}"
            )
        for name, mod in (("value", value), ("actor", actor), ("disturbance", disturbance)):
            p = next(mod.parameters())
            if p.dtype != dtype or p.device != device:
                raise ValueError(
                    f"{name}: expected dtype/device {dtype}/{device} like the data, got "
                    f"{p.dtype}/{p.device}"
                )
        self.value, self.actor, self.disturbance = value, actor, disturbance
        # The value's linear-in-weights part (its columns join the regression) and its network.
        self.value_linear = value if self.linear_value else getattr(value, "quadratic", None)
        self.value_net = None if self.linear_value else getattr(value, "mlp", value)
        if not self.linear_value:
            self._warn_underdetermined(N)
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
        # iteration uses the moment form of the integrals, and the gradient learner starts from u^0.
        self._u0_in_actor = False
        self._initial_policy: Callable | None = None
        if initial_policy is None:
            self._u0_in_actor = True
        elif isinstance(initial_policy, torch.Tensor):
            shape = tuple(initial_policy.shape)
            if shape not in ((m, nZ), (self.B, m, nZ)) and not (
                initial_policy.ndim == 3 and shape[0] == 1 and shape[1:] == (m, nZ)
            ):
                raise ValueError(
                    f"initial_policy: expected a gain of shape ({m}, {nZ}) or "
                    f"({self.B}, {m}, {nZ}) (inputs x the data's states Z), got {shape}"
                )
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
        self.generator.manual_seed(check_seed("seed", seed))
        self.iteration = 0
        self.started = False  # False: u^n is still the initial policy
        self.converged = False
        self._precompute()

    # ------------------------------------------------------------------ data-fixed quantities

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

    def _gradient(
        self, Theta, y, w0, value_part=None, value_params=None, columns=None, output=None
    ):
        """:func:`gradient_solve` (with ``columns``: :func:`hidden_layer_solve`), its non-finite
        loss reported with the iteration."""
        from torchcontain.irl.gradient import NonFiniteLossError

        saved = [p.detach().clone() for p in value_params or []]
        try:
            if columns is not None:
                return hidden_layer_solve(
                    columns,
                    y,
                    w0,
                    value_params,
                    self.solver,
                    self.generator,
                    output,
                    self.iteration,
                )
            return gradient_solve(
                Theta, y, w0, self.solver, self.generator, value_part, value_params
            )
        except NonFiniteLossError as e:
            with torch.no_grad():  # the MLP value keeps its last good weights
                for p, s in zip(value_params or [], saved, strict=True):
                    p.copy_(s)
            raise NonFiniteLossError(e.learners, e.step, self.iteration) from None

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
        hist, cond_w = None, torch.full((B,), math.nan, dtype=y.dtype, device=y.device)
        net, net_part, net_params = self.value_net, None, None
        with torch.no_grad():
            Theta, p1, w_prev = pcols, 0, w_pol
            if self.value_linear is not None:
                Theta = torch.cat([self.value_cols, pcols], -1)
                p1 = self.value_cols.shape[-1]
                w_prev = torch.cat([self.value_linear.weight.detach().reshape(B, -1), w_pol], -1)
        if isinstance(self.value, ResidualValue):
            out_w = net.weights[-1]
            with torch.no_grad():
                w_prev = torch.cat(
                    [w_prev[:, :p1], out_w.detach().reshape(B, -1), w_prev[:, p1:]], -1
                )
            p_q, p1 = p1, p1 + out_w.shape[-1]
            hidden = [p for p in net.parameters() if p is not out_w and p is not net.biases[-1]]
            Vq, Pc = Theta[..., :p_q], Theta[..., p_q:]

            def columns():  # the network's output-layer columns between the quadratic's and the policies'
                return torch.cat([Vq, self._hidden_columns(), Pc], -1)
        elif net is not None:
            net_params = list(net.parameters())

            def net_part(idx=None):
                return self._value_part(idx, net)

        if isinstance(self.solver, LeastSquares):
            w, cond, rank = least_squares(Theta, y, self.solver, self.names)
        else:
            if isinstance(self.value, ResidualValue):
                w, hist = self._gradient(
                    None, y, w_prev, value_params=hidden, columns=columns, output=slice(p_q, p1)
                )
                with torch.no_grad():
                    Theta = columns()
            else:
                w, hist = self._gradient(Theta, y, w_prev, net_part, net_params)
            cond, rank, cond_w = hist.cond_before, hist.rank, hist.cond_after
        with torch.no_grad():
            res_vec = (Theta @ w.unsqueeze(-1)).squeeze(-1) - y
            if net_part is not None:
                res_vec = res_vec + net_part().detach()
            if self.value_linear is not None:
                q = self.value_linear.weight
                q.copy_(w[:, : self.value_cols.shape[-1]].reshape_as(q))
            if isinstance(self.value, ResidualValue):
                net.weights[-1].copy_(w[:, p_q:p1].reshape_as(net.weights[-1]))
            wp = w[:, p1:]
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
            condition_number_whitened=float(cond_w.max()),
            history=hist,
            per_learner={
                "bellman_residual": res,
                "policy_change_u": du,
                "policy_change_delta": dD,
                "condition_number": cond,
                "condition_number_whitened": cond_w,
                "rank": rank,
                "converged": conv,
            },
        )
        self.iteration += 1
        self.converged = report.converged
        return report

    def _warn_underdetermined(self, N: int) -> None:
        """An MLP value with more weights than the buffer has equations leaves (18)
        underdetermined: the network can absorb any actor, so the actor is not identified
        (the default MLP has 488 weights per learner, the paper's buffers 80 and 96 intervals).

        A :class:`ResidualValue` counts its linear weights (the quadratic's and the output
        layer's): at any hidden layer they, and so the actor, are a least-squares problem of
        their own (D45); the hidden layer is not identified by few intervals, and need not be."""
        per = lambda mod: sum(p[0].numel() for p in mod.parameters())  # noqa: E731
        if isinstance(self.value, ResidualValue):
            net = self.value.mlp
            n_value = per(self.value.quadratic) + net.weights[-1][0].numel()
            what = "linear weights (the quadratic's and the network's output layer's)"
        else:
            n_value, what = per(self.value), "weights"
        n_policy = per(self.actor) + per(self.disturbance)
        if n_value + n_policy > N:
            warnings.warn(
                f"the MLP value has {n_value} {what} per learner; with the actor's and the "
                f"disturbance's {n_policy}, eq. (18) has {n_value + n_policy} unknowns and the "
                f"data {N} equations (intervals): underdetermined, the actor is not identified. "
                "Record more intervals (learner.<channel>.n_intervals) or narrow the MLP "
                "(learner.<channel>.mlp_width)",
                PolicyIterationWarning,
                stacklevel=3,
            )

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
        check_count("max_iter", max_iter)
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
        step (see :class:`~torchcontain.irl.gradient.Gradient`), so this is the complete state
        between iterations.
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
