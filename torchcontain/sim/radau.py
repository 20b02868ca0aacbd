"""Radau IIA steps of the followers (order 5, stiffly accurate, L-stable; D27, D29, D46, D47).

:class:`RadauSteps` is the ``"radau5"`` integrator of
:class:`~torchcontain.sim.simulator.TeamSimulator`, kept in a module of its own: the step, its
Newton iteration, convergence and error checks, world-subset halvings, and what a flight
carries from step to step (Jacobian blocks, the last step's collocation polynomial). It is a
mixin: it reads the simulator's ``dt``, ``n_f``, ``n_l``, its step options and its
``_exogenous_rk4``, ``_follower_blocks``, ``_vehicle_index`` and ``_derivative``.
"""

from __future__ import annotations

import contextlib
import math

import torch

from torchcontain.sim import integrators
from torchcontain.sim.state import shared_exogenous, world_subset


class RadauSteps:
    """The Radau IIA step and its flight state, for :class:`~torchcontain.sim.simulator.TeamSimulator`."""

    #: Radau (D29): a world whose last simplified-Newton increment exceeds this, relative to
    #: ``1 + |y0| + |Z_i|`` per state and stage, iterates on while the increment shrinks, up to
    #: ``max_newton_iterations`` in all; a world whose iteration then has not converged, or whose
    #: error estimate exceeds ``local_tol`` (relative to ``1 + |y0| + |y1|``), redoes the step
    #: as two half steps (up to :attr:`RADAU_MAX_HALVINGS`, or ``max_halvings``).
    RADAU_NEWTON_TOL = 1e-5
    RADAU_MAX_HALVINGS = 10
    #: Radau (D29): halving for the error estimate stops where it does not pay. A world's chain
    #: of halvings starts at its first step whose iteration converged, with that step's
    #: estimate ``e0``; ``n >= 2`` halvings on, a half step whose iteration converged and whose
    #: estimate is still above ``e0 / RADAU_ESTIMATE_GAIN**n`` is accepted. The estimate falls
    #: as ``h**4`` (16x a halving) where the step resolves the solution; where it does not fall,
    #: the step holds a mode that no step near it resolves (a 20 ms rotor lag's ringing, period
    #: 0.16 ms, D33), and halving on would cost up to ``2**10`` times as much.
    RADAU_ESTIMATE_GAIN = 2.0

    def _radau5_step(
        self,
        t,
        x: torch.Tensor,
        controller,
        n_c: int,
        h: float | None = None,
        depth: int = 0,
        chain: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Radau IIA step (order 5, stiffly accurate, L-stable) of the followers.

        Leaders and observers (autonomous: no follower feeds back into them) are advanced by
        RK4 to the three nodes ``t + c_i h``; given them, every follower's own ``m = 12 + n_c``
        states form an independent system. Its stage equations ``Z = h (A (x) I) F(y + Z)``
        are solved by ``newton_iterations`` simplified-Newton steps from ``Z = 0`` (inside a
        rollout or advance, ``extrapolated_iterations`` from the last step's collocation
        polynomial where a world continues it: :meth:`_radau_start`, D47) with the
        finite-difference Jacobian block at ``(t, y)`` (inside a rollout or advance, that of
        up to ``jacobian_reuse - 1`` steps earlier: :meth:`_radau_jacobians`); their ``3m``-square system with
        ``I - h A (x) J`` is solved as one real and one complex ``m``-square LU per follower
        and step (in the eigenbasis of ``A^-1``: ``integrators.radau_newton_solver``). Stiffly
        accurate: the stiff attitude states land on their quasi-steady state, with none of
        the order reduction of the Rosenbrock and exponential-Euler schemes (D27).

        Eager steps check the last Newton increment: where the frozen Jacobian does not
        describe the step (a fast manoeuvre of a stiff attitude loop, a rotor limit reached
        within it) the iteration has not converged, and those worlds iterate on while it
        contracts (:meth:`_radau_iterate_on`). The converged steps are judged by RADAU5's error
        estimate (:meth:`_radau_error`), and a world that fails either check redoes the step
        as two half steps with fresh Jacobians (D29), as a subset of the batch
        (:func:`~torchcontain.sim.state.world_subset`), unless halving for the estimate does
        not pay (:attr:`RADAU_ESTIMATE_GAIN`; ``chain``: ``(e0, d0)``, each ``(W,)``, the first
        estimate of each world's chain of halvings, inf where none converged yet, and its
        depth). A compiled step skips the checks (no
        data-dependent control flow).
        """
        h = self.dt if h is None else h
        W = x.shape[0]
        o2 = 6 * (self.n_l + self.n_f)
        eager = not torch.compiler.is_compiling()
        reuse = eager and depth == 0 and self._flight is not None
        k = round(float(t) / self.dt) if reuse else None  # full steps start at k dt
        idx = self._vehicle_index(n_c, x.device)  # (n_f, m); covers x[:, o2:]
        n_f, m = idx.shape
        cols = idx.reshape(-1)
        y0 = x[:, cols].reshape(W, n_f, 1, m)
        # Inside a flight the iteration starts from the last step's collocation polynomial
        # where a world continues that step (D47); read before a renewal replaces the cache.
        # Only where the unconverged worlds (those starting from 0 among them) can iterate on.
        extrapolate = (
            reuse
            and 0 < self.extrapolated_iterations < self.max_newton_iterations
            and depth < self.RADAU_MAX_HALVINGS
        )
        Z = self._radau_start(k, x, n_f, m) if extrapolate else x.new_zeros(W, n_f, 3, m)
        iterations = self.extrapolated_iterations if extrapolate else self.newton_iterations
        if reuse:  # f0 None where the blocks are reused
            hJ, solver, f0 = self._radau_jacobians(k, t, x, controller, n_c, h)
        else:
            hJ, solver, f0 = self._fresh_radau_jacobians(t, x, controller, n_c, h)
        exo, z, prev = [], x[:, :o2], 0.0
        for c in integrators.RADAU_C:
            z = self._exogenous_rk4(z, (c - prev) * h)
            exo.append(z)
            prev = c
        # The checks and what they lead to go together: at the last halving allowed (and in a
        # compiled step) the step is accepted as the fixed iterations leave it.
        check = depth < self.RADAU_MAX_HALVINGS and eager
        # The error estimate's f(y0), where no fresh Jacobian brought it, in the first Newton call.
        stack_start = check and self.local_tol is not None and f0 is None
        stages, start_rates = self._radau_stage_rates(t, x, exo, controller, n_c, h, stack_start)
        for _ in range(iterations):
            Z, err = self._radau_newton(stages, solver.solve, y0, Z, h)
        if check:
            Z, err = self._radau_iterate_on(
                t, x, exo, controller, n_c, h, solver, hJ, y0, Z, err, iterations
            )
            if self.local_tol is not None:
                hf0 = h * (start_rates() if f0 is None else f0[idx].permute(2, 0, 1))  # (W, n_f, m)
                est = self._radau_error(t, x, controller, n_c, h, solver, hf0, y0, Z, err)
                est = torch.where(err <= self.RADAU_NEWTON_TOL, est, math.inf)
                if chain is None:
                    chain = (est, torch.full_like(est, depth))
                else:  # a chain starts at its first converged iteration
                    start = ~torch.isfinite(chain[0])
                    chain = (torch.where(start, est, chain[0]), chain[1].masked_fill(start, depth))
                n = depth - chain[1]  # halvings since the chain's first estimate
                stalled = (n >= 2) & (est * torch.pow(self.RADAU_ESTIMATE_GAIN, n) >= chain[0])
                ok = (est <= self.local_tol) | stalled
                err = torch.where(ok, err, math.inf)
        out = torch.cat([exo[-1], x[:, o2:]], 1)
        out[:, cols] = (y0[:, :, 0] + Z[:, :, 2]).reshape(W, -1)
        if check:
            redo = ~(err <= self.RADAU_NEWTON_TOL)  # also catches NaN
            if bool(redo.any()):
                # Only the worlds that ask for it take the half steps, on their own (their
                # vehicles, graphs and streams read at their rows): a world's flight does not
                # depend on the other worlds of its batch, and one hard world costs its own
                # half steps, not the batch's.
                half = 0.5 * h
                idx = torch.nonzero(redo).flatten()
                context, rows = self._rows(idx, W)
                with context:
                    xs = rows(x)
                    ch = None if chain is None else tuple(map(rows, chain))
                    xs = self._radau5_step(t, xs, controller, n_c, half, depth + 1, ch)
                    xs = self._radau5_step(t + half, xs, controller, n_c, half, depth + 1, ch)
                out[idx] = xs
        if extrapolate:  # a new dict, never changed in place (a rollout's snapshot for a replay)
            # (extrapolate implies check: err is inf where the step was redone as half steps)
            kept = err <= self.RADAU_NEWTON_TOL
            # A copy: the caller's state is a view of ``out`` and may be changed in place.
            self._flight = {**self._flight, "Z": Z, "Z_kept": kept, "Z_k": k, "Z_x": out.clone()}
        return out

    def _radau_start(self, k: int, x: torch.Tensor, n_f: int, m: int) -> torch.Tensor:
        """``Z (W, n_f, 3, m)``: the starting stage increments of the full step ``k`` from ``x``
        inside a flight (D47): the last step's collocation polynomial continued to this step's
        nodes (``integrators.RADAU_EXTRAPOLATION``) for the worlds that continue it (the last
        step was the one before, on the same worlds, not redone as half steps, and ended at
        this world's ``x``), 0 for the others. Which worlds continue depends on each world's
        own flight alone, not on its batch."""
        cache = self._flight
        W = x.shape[0]
        if cache.get("Z_k") != k - 1 or cache["Z"].shape != (W, n_f, 3, m):
            return x.new_zeros(W, n_f, 3, m)
        Zp = cache["Z"]
        E = torch.tensor(integrators.RADAU_EXTRAPOLATION, dtype=x.dtype, device=x.device)
        Z = torch.einsum("ij,wfjm->wfim", E, Zp) - Zp[:, :, 2:3]
        go_on = cache["Z_kept"] & (x == cache["Z_x"]).all(1)  # NaN worlds do not go on
        return torch.where(go_on.view(W, 1, 1, 1), Z, 0.0)

    def _radau_jacobians(self, k: int, t, x: torch.Tensor, controller, n_c: int, h: float):
        """``(hJ, solver, f0)`` for the full step ``k`` (``t = k dt``) inside a rollout or
        advance (``jacobian_reuse = K``; D46; with K = 1, which D47's flights allow, renewed at
        every step). The Jacobian blocks and their LU factors
        are renewed, for every world at once, at the first step of the outermost call and at
        the steps ``k`` (``t = k dt``) with ``k % K == 0``, and reused in between. When they
        are renewed depends on the step's index alone, not on any world's flight, so a world's
        Jacobians do not depend on the other worlds of its batch. ``f0 (n, W)``: the rates at
        ``(t, x)`` that the finite differences of renewed blocks bring; None where the blocks
        are reused (the step evaluates them where it needs them: with its first Newton
        iteration, :meth:`_radau_stage_rates`)."""
        cache = self._flight
        shape = (x.shape[0], self.n_f, 12 + n_c, 12 + n_c)
        if "hJ" in cache and cache["hJ"].shape == shape and k % self.jacobian_reuse:
            return cache["hJ"], cache["solver"], None
        hJ, solver, f0 = self._fresh_radau_jacobians(t, x, controller, n_c, h)
        # A new dict, never changed in place: a rollout keeps it as its snapshot for a replay.
        self._flight = {"hJ": hJ, "solver": solver}
        return hJ, solver, f0

    def _fresh_radau_jacobians(self, t, x: torch.Tensor, controller, n_c: int, h: float):
        """``(hJ (W, n_f, m, m), solver, f0 (n, W))``: the Jacobian blocks at ``(t, x)`` times
        ``h``, their factored Newton system and the rates there."""
        blocks, f0 = self._follower_blocks(t, x.transpose(0, 1), controller, n_c, exogenous=False)
        hJ = h * blocks.permute(3, 0, 1, 2)
        return hJ, integrators.radau_newton_solver(hJ), f0

    @contextlib.contextmanager
    def _radau_flight(self):
        """Inside: one flight, whose Radau steps carry what they reuse from step to step (the
        Jacobians with ``jacobian_reuse > 1``, D46; the last step's stages with
        ``extrapolated_iterations > 0``, D47), from a fresh start; nested calls share the
        outer one's."""
        carried = self.jacobian_reuse > 1 or self.extrapolated_iterations > 0
        off = not carried or self.integrator != "radau5" or self._compile
        if off or self._flight is not None:  # a compiled step never reuses: nor its replay
            yield
            return
        with self._holding_flight({}):
            yield

    @contextlib.contextmanager
    def _holding_flight(self, flight: dict | None):
        """Inside: what the Radau steps carry is ``flight`` (None: nothing, every step fresh);
        the outer one is restored after."""
        kept, self._flight = self._flight, flight
        try:
            yield
        finally:
            self._flight = kept

    @staticmethod
    def _rows(idx: torch.Tensor, W: int):
        """``(context, rows)`` for the worlds ``idx`` of a batch of ``W``: evaluate inside
        ``context`` (a :func:`~torchcontain.sim.state.world_subset`, or nothing when ``idx`` is
        the whole batch) on ``rows(v)``, their rows of a per-world tensor ``v``."""
        if len(idx) == W:
            return contextlib.nullcontext(), lambda v: v
        return world_subset(idx, W), lambda v: v[idx]

    @staticmethod
    def _radau_newton(stages, solve, y0: torch.Tensor, Z: torch.Tensor, h: float):
        """One simplified-Newton iteration on the stage increments ``Z (W, n_f, 3, m)``:
        ``(Z - dZ, err)``, ``err (W,)`` the largest increment relative to ``1 + |y0| + |Z_i|``."""
        W, n_f, _, m = Z.shape
        A = torch.tensor(integrators.RADAU_A, dtype=Z.dtype, device=Z.device)
        F = stages(y0 + Z).reshape(W, 3, n_f, m).transpose(1, 2)  # (W, n_f, 3, m)
        dZ = solve(Z - h * torch.einsum("ij,wfjb->wfib", A, F))
        Z = Z - dZ
        return Z, (dZ.abs() / (1.0 + y0.abs() + Z.abs())).amax(dim=(1, 2, 3))

    def _radau_iterate_on(self, t, x, exo, controller, n_c, h, solver, hJ, y0, Z, err, done):
        """The worlds whose Newton increment is above :attr:`RADAU_NEWTON_TOL` iterate on, as
        a subset of the batch, each while its increment shrinks, up to
        ``max_newton_iterations`` in all: ``(Z, err)`` with their rows replaced (``err`` inf
        where an iteration diverged; ``done``: the iterations made). Cheaper than the half steps
        with fresh Jacobians, which remain for the worlds that do not converge (D29)."""
        extra = self.max_newton_iterations - done
        idx = torch.nonzero(~(err <= self.RADAU_NEWTON_TOL)).flatten()
        if extra <= 0 or len(idx) == 0:
            return Z, err
        W = x.shape[0]
        whole = len(idx) == W
        context, rows = self._rows(idx, W)
        with context:
            stages = self._radau_stage_rates(
                t, rows(x), [rows(e) for e in exo], controller, n_c, h
            )[0]
            solve = (solver if whole else integrators.radau_newton_solver(hJ[idx])).solve
            Zs, es, y0s = rows(Z), rows(err), rows(y0)
            active = torch.ones_like(es, dtype=torch.bool)
            for _ in range(extra):
                Zn, en = self._radau_newton(stages, solve, y0s, Zs, h)
                Zs = torch.where(active.view(-1, 1, 1, 1), Zn, Zs)
                diverged = active & ~(en < es)  # or NaN
                es = torch.where(active, torch.where(diverged, math.inf, en), es)
                active = active & ~diverged & ~(en <= self.RADAU_NEWTON_TOL)
                if not bool(active.any()):
                    break
        if whole:
            return Zs, es
        return Z.index_put((idx,), Zs), err.index_put((idx,), es)

    def _radau_error(self, t, x, controller, n_c, h, solver, hf0, y0, Z, err):
        """``(W,)``: RADAU5's error estimate, its largest entry relative to ``1 + |y0| + |y1|``.
        Where the first estimate exceeds ``local_tol``, the refined one is returned
        (``h f(y0 + est)`` for ``h f(y0)``, on those worlds as a subset): the first tends to
        ``-(y0 - y_qss)`` on a stiff state, so it rejects every step that starts off the
        quasi-steady state, e.g. after a sensor sample has moved the stiff attitude loop's
        command, and its half steps would start off it again (Hairer & Wanner IV.8)."""
        scale = 1.0 + y0[:, :, 0].abs() + (y0[:, :, 0] + Z[:, :, 2]).abs()  # (W, n_f, m)
        est = solver.error_estimate(hf0, Z)
        rel = (est.abs() / scale).amax(dim=(1, 2))
        idx = torch.nonzero(~(rel <= self.local_tol) & (err <= self.RADAU_NEWTON_TOL)).flatten()
        if len(idx) == 0:
            return rel
        W, n_f, m = x.shape[0], Z.shape[1], Z.shape[3]
        cols = self._vehicle_index(n_c, x.device).reshape(-1)
        context, rows = self._rows(idx, W)
        xs = rows(x).clone()
        xs[:, cols] = (rows(y0)[:, :, 0] + rows(est)).reshape(len(idx), -1)
        with context:
            F = self._derivative(t, xs, controller, n_c, exogenous=False)[0]
        hf = hf0.index_put((idx,), h * F[:, cols].reshape(len(idx), n_f, m))
        est = solver.error_estimate(hf, Z)[idx]
        return rel.index_put((idx,), (est.abs() / scale[idx]).amax(dim=(1, 2)))

    def _radau_stage_rates(
        self, t, x: torch.Tensor, exo: list, controller, n_c: int, h: float, start: bool = False
    ):
        """``(rates, start_rates)`` of a Radau step from ``(t, x)``: ``rates``, ``Y (W, n_f, 3, m)
        -> (W, 3, n_f m)``, the followers' own rates at the three Radau stages (stage ``i``: time
        ``t + c_i h``, exogenous part ``exo[i]``, own states ``Y[..., i, :]``); ``start_rates()
        -> (W, n_f, m)``, their rates at ``(t, x)`` (the error estimate's ``f(y0)``).

        A controller with ``accepts_world_time`` is evaluated once on the three stages stacked
        as ``3 W`` worlds with per-world times ``(3 W, 1, 1)`` and the disturbance evaluated per
        stage (one call instead of three: the eager cost is per operation, not per world). With
        ``start``, its first call of ``rates`` stacks ``(t, x)`` as a fourth block, which
        ``start_rates`` then returns (one call fewer a step); else, and for a controller evaluated
        stage by stage, ``start_rates`` evaluates them in a call of their own.
        """
        W, o2 = x.shape[0], 6 * (self.n_l + self.n_f)
        idx = self._vehicle_index(n_c, x.device)
        cols = idx.reshape(-1)
        times = [t + c * h for c in integrators.RADAU_C]
        base = [torch.cat([z, x[:, o2:]], 1) for z in exo]
        held = {}  # the start's rates, where the first call of ``rates`` evaluated them

        def start_rates() -> torch.Tensor:
            if "F0" not in held:
                held["F0"] = self._derivative(t, x, controller, n_c, exogenous=False)[0][:, cols]
            return held["F0"].reshape(W, *idx.shape)

        def fill(xi, Yi):
            xi = xi.clone()
            xi[:, cols] = Yi.reshape(W, -1)
            return xi

        if getattr(controller, "accepts_world_time", False):
            blocks = times + [t] if start else times
            X0 = torch.cat(base + [x] if start else base, 0)
            T = torch.cat([ti.expand(W, 1, 1) for ti in blocks])
            dist = None
            if not getattr(self.disturbance, "is_zero", False):
                parts = [
                    self.disturbance(ti, W, self.n_f, self.dtype, self.device) for ti in blocks
                ]
                dist = tuple(torch.cat(d, 0) for d in zip(*parts, strict=True))
            n = 3 * W
            X3, T3, dist3 = X0, T, dist  # the stages alone (sliced only where start is stacked)
            if start:
                X3, T3 = X0[:n], T[:n]
                dist3 = None if dist is None else tuple(d[:n] for d in dist)
            memo = {}  # the Newton iterations see the same leaders and observers

            def rates(Y):
                with_start = start and "F0" not in held  # the first call
                Xs = (X0 if with_start else X3).clone()
                Xs[:n, cols] = Y.transpose(1, 2).transpose(0, 1).reshape(n, -1)
                Ts, ds = (T, dist) if with_start else (T3, dist3)
                with shared_exogenous(memo=memo):
                    F = self._derivative(Ts, Xs, controller, n_c, dist=ds, exogenous=False)[0]
                if with_start:
                    held["F0"] = F[n:, cols]
                return F[:n, cols].reshape(3, W, -1).transpose(0, 1)

            return rates, start_rates

        memos = [{} for _ in times]  # a stage's leaders and observers are its own

        def rates(Y):
            F = []
            for i, (ti, xi) in enumerate(zip(times, base, strict=True)):
                with shared_exogenous(memo=memos[i]):
                    Fi = self._derivative(
                        ti, fill(xi, Y[:, :, i]), controller, n_c, exogenous=False
                    )
                F.append(Fi[0][:, cols])
            return torch.stack(F, 1)

        return rates, start_rates
