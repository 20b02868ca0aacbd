"""The integral Bellman equation (18)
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

:class:`BellmanRegression` builds these equations from the data and the approximators; the
policy iteration (:mod:`~torchcontain.irl.policy_iteration`) solves them.
"""

from __future__ import annotations

import torch

from torchcontain.irl.buffer import simpson_discount_weights

__all__ = ["BellmanRegression"]


class BellmanRegression:
    """The regression of eq. (18) for ``B`` learners: columns and target from the raw samples.

    A base of :class:`~torchcontain.irl.policy_iteration.PolicyIteration`, which sets the
    data (``data``, ``B``, ``N``, ``S``), the approximators (``value``, ``actor``,
    ``disturbance``, ``linear_value``), the cost (``Q``, ``R``, ``gamma2``, ``alpha``) and the
    iteration state (``started``, ``_u0_in_actor``, ``_initial_policy``) before
    :meth:`_precompute`.
    """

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
        lin = self.value_linear
        self.value_cols = None if lin is None else self._value_columns(lin.features)
        self.names = self._column_names()
        if self.value_net is not None and self._fit_output_scale:
            # Data-based output scale of an MLP critic: the RMS running cost times 1 s (a value
            # is a cost rate times a closed-loop time), so that the network's outputs are O(1).
            self._fit_output_scale = False
            rate = (self.cost_Q / d.delta_T).pow(2).mean(1).sqrt()
            self.value_net.set_output_scale(torch.where(rate > 0, rate, torch.ones_like(rate)))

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
        if self.value_linear is not None:
            names += [f"J:{n}" for n in self.value_linear.features.feature_names()]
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

    def _value_part(self, idx: torch.Tensor | None = None, value=None) -> torch.Tensor:
        """``exp(-alpha dT) J(Z_end) - J(Z_0) - int e grad J . w`` from the forward pass (with
        graph) of the value module (or of its part ``value``), on the intervals ``idx`` (all:
        None), (B, n)."""
        value = self.value if value is None else value
        d = self.data
        Z = d.Z if idx is None else d.Z[:, idx]
        v = self.disc_end[:, None] * value(Z[:, :, -1])[..., 0] - value(Z[:, :, 0])[..., 0]
        if d.drift is not None:
            drift = d.drift if idx is None else d.drift[:, idx]
            Zg = Z.detach().requires_grad_(True)
            with torch.enable_grad():
                (gJ,) = torch.autograd.grad(value(Zg).sum(), Zg, create_graph=True)
            v = v - self._integrate((gJ * drift).sum(-1))
        return v

    def _hidden_columns(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """The value columns of a :class:`~torchcontain.irl.ResidualValue`'s output layer,
        ``exp(-alpha dT) h(Z_end) - h(Z_0) - int e (dh/dZ) w`` of its last hidden layer ``h``, on
        the intervals ``idx`` (all: None), with autograd graph to the hidden layers, (B, n, width).
        """
        d, net = self.data, self.value_net
        Z = d.Z if idx is None else d.Z[:, idx]
        h = net.hidden_features
        cols = self.disc_end[:, None, None] * h(Z[:, :, -1]) - h(Z[:, :, 0])
        if d.drift is not None:
            drift = d.drift if idx is None else d.drift[:, idx]
            _, dh = torch.func.jvp(h, (Z,), (drift,))
            cols = cols - self._integrate(dh)
        return cols

    def residual(self, idx=None, u_n=None, D_n=None) -> torch.Tensor:
        """The Bellman residual of (18) on the intervals ``idx`` (all: None), (B, n), from the
        approximators' forward passes at every sample, with autograd graph to their parameters.

        ``u_n``, ``D_n`` (B, N, S, m / q): the policies being evaluated at every sample (default:
        :meth:`current_u`, :meth:`current_delta`, i.e. the modules' weights before the step);
        the modules themselves give ``J^n``, ``u^{n+1}`` and ``Delta^{n+1}``.

        The definition the gradient learner minimises; for linear-in-weights approximators it
        equals the row form ``Theta w - y`` of :meth:`regression` (tests/test_gradient.py), which the
        learner uses because it costs ``O(P)`` per interval instead of ``O(S P)``.
        """
        d = self.data
        sel = (lambda a: a) if idx is None else (lambda a: a[:, idx])
        Z, u, Delta = sel(d.Z), sel(d.u), sel(d.Delta)
        v = self._value_part(idx)
        u_n = sel(self.current_u() if u_n is None else u_n)
        D_n = sel(self.current_delta() if D_n is None else D_n)
        R = self.R.expand(self.B, -1, -1)
        g2 = self.gamma2[:, None, None]
        c = self.c[:, None, :]
        pol = 2.0 * ((self.actor(Z) @ R[:, None]) * (u - u_n)).sum(-1) - 2.0 * g2 * (
            self.disturbance(Z) * (Delta - D_n)
        ).sum(-1)
        r_n = ((u_n @ R[:, None]) * u_n).sum(-1) - g2 * D_n.pow(2).sum(-1)
        return v + (pol * c).sum(-1) + sel(self.cost_Q) + (r_n * c).sum(-1)
