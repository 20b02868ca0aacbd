"""Vectorised simulator of quadrotor teams: leaders, containment observers, followers.

``W`` independent worlds are simulated at once, each with ``n_l`` leaders
(``zeta_dot = f_l(zeta)``, eq. (4)), ``n_f`` containment observers (eq. (7)) and ``n_f``
quadrotor followers (eq. (1)) driven by a controller, plus an optional controller state.

Integrators
-----------
``"rk4"`` (explicit, fast), ``"ros2"`` (L-stable Rosenbrock with the exact per-world
Jacobian of the whole closed loop by forward-mode autodiff: n JVPs per step, ~10-25 ms
per step for one paper team in eager mode), ``"ros2w"`` (ROS2 as a W-method with
each follower's own Jacobian block by finite differences, ~2 ms per step), ``"exp2"``
(exponential Rosenbrock-Euler on the same blocks) and ``"radau5"`` (Radau IIA of order 5
on the same blocks, the evaluation default: accurate to ~1e-5 deg at 5 ms through the
paper's start-up; D27). Use an implicit scheme for stiff closed loops (the learned
attitude loop has eigenvalues near -3e7 1/s, where RK4 needs dt < 1e-7 s).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection

import torch
from torch._higher_order_ops.while_loop import while_loop

from torchcontain.checks import check_count, is_real
from torchcontain.sim import integrators
from torchcontain.sim.radau import RadauSteps
from torchcontain.sim.state import (
    NonFiniteStateError,
    StepInfo,
    TeamState,
    Trajectory,
    shared_exogenous,
)
from torchcontain.sim.team_dynamics import TeamDynamics


def _check_time(name: str, t) -> float:
    """A start time [s]: one finite number (a 0-d or one-element tensor too), as a float; a
    batch of times is the integrators' own business, not a caller's."""
    if isinstance(t, torch.Tensor):
        if t.numel() != 1:
            raise ValueError(
                f"{name}: expected one time [s], got a tensor of shape {tuple(t.shape)}"
            )
        t = t.item()
    if not is_real(t) or not math.isfinite(t):
        raise ValueError(f"{name}: expected a finite time [s], got {t!r}")
    return float(t)


class TeamSimulator(RadauSteps, TeamDynamics):
    """Fixed-step simulator of ``W`` quadrotor teams.

    Parameters
    ----------
    params : QuadrotorParams
        Followers' parameters, batch ``(n_f,)`` or ``(W, n_f)``. Its dtype and device are
        the simulation's.
    A : torch.Tensor (n_f, n_f) or (W, n_f, n_f), or a graph object
        Follower adjacency weights (``A[i, j] > 0``: follower ``i`` hears ``j``), or an
        object with ``.A`` and ``.pinning`` (then ``pinning`` must be None).
    pinning : torch.Tensor (n_f, n_l) or (W, n_f, n_l)
        Leader-to-follower weights.
    leader_dynamics : callable
        Batched ``f_l``: ``(..., 6) -> (..., 6)``, vehicle by vehicle (it is evaluated on the
        leaders and observers stacked, ``(W, n_l + n_f, 6)``).
    disturbance : callable
        ``d(t, W, n_f, dtype, device) -> (d_p [N], d_theta [N m])``, each (W, n_f, 3).
    observer_gain : float
        ``varrho_l`` of eq. (7) [1/s].
    integrator : {"rk4", "ros2", "ros2w", "exp2", "radau5"}
        Explicit RK4; the L-stable Rosenbrock ROS2 with the exact per-world Jacobian
        of the whole closed loop (leaders, observers, followers, controller state); or
        ROS2 as a W-method with each follower's own Jacobian block only
        (:meth:`block_solver`, finite-difference blocks from one batched evaluation):
        still order 2 and stable on the stiff vehicle modes, and much cheaper than the
        full forward-mode Jacobian (one JVP per team state); ``"exp2"``, the exponential
        Rosenbrock-Euler method on the same blocks (:meth:`_exp2_step`); or ``"radau5"``,
        Radau IIA on the same blocks (:meth:`_radau5_step`; D27).
    dt : float
        Step [s].
    w2_max : float or tensor broadcastable to (W, n_f), optional
        Upper limit of the squared rotor speeds [(rad/s)^2]; the lower limit is 0.
    exogenous_substeps : int
        ``"ros2w"``, ``"exp2"`` and ``"radau5"``: the leaders and the observers (an autonomous subsystem that no
        follower feeds back into) are advanced by RK4 with this many substeps per step (1:
        RK4 at the step; on the paper team its error is ~1e-10 m of leader position at 3 s), and
        the followers' Rosenbrock stages see them at the stage times (D26). The leaders'
        dynamics amplify an integration error by up to ~1e8 over 20 s, so ROS2's explicit
        second-order treatment of them (Heun) moved whole 20 s trajectories by metres.
    newton_iterations : int
        ``"radau5"``: simplified-Newton iterations per step (fixed, so that a compiled step
        has no data-dependent control flow). 3 is measured converged on the paper's flight:
        1.4e-7 deg from 4 iterations, where 2 leave 2.4e-3 deg (D27).
    max_newton_iterations : int
        ``"radau5"``, eager steps with a halving left: the worlds whose last increment is still
        above :attr:`RADAU_NEWTON_TOL` iterate on, each while its increment shrinks, up to this
        many iterations in all (RADAU5's 7; a value <= the fixed iterations turns it off; at
        the last halving allowed the step is accepted as the fixed iterations leave it; D29).
    local_tol : float or None
        ``"radau5"``, eager steps with a halving left: a converged world whose RADAU5 error
        estimate exceeds this, relative to ``1 + |y0| + |y1|`` per state, and then its refined
        estimate too, is halved like a world whose iteration has not converged, unless halving
        has stopped reducing its estimate (:attr:`RADAU_ESTIMATE_GAIN`) (None: no estimate, the
        halvings check convergence only; D29).
    max_halvings : int, optional
        ``"radau5"``: how often a step that fails those checks may be halved
        (default :attr:`RADAU_MAX_HALVINGS`, 10). Only the worlds that need it take the half
        steps (:func:`~torchcontain.sim.state.world_subset`), but one world that leaves the
        model's accurate range (a vehicle flipping) still takes up to ``2**max_halvings``
        substeps per step; an environment that restarts such worlds anyway caps it lower (D39).
    jacobian_reuse : int
        ``"radau5"``, eager: inside one :meth:`rollout` or :meth:`advance`, the followers'
        Jacobian blocks and their LU factors serve up to this many consecutive steps (renewed
        for all worlds at once at a call's first step and at the steps ``k`` with ``k %
        jacobian_reuse == 0``, ``t = k dt``), as RADAU5 reuses its Jacobian; the stage
        iteration, its checks and the halvings (which take fresh Jacobians) are unchanged
        (default 16; 1: fresh blocks at every step, as :meth:`step` always takes; D46).
    extrapolated_iterations : int
        ``"radau5"``, eager, inside one :meth:`rollout` or :meth:`advance`: a full step starts
        its iteration from the last step's collocation polynomial continued to its nodes
        (RADAU5's starting values) and makes this many fixed iterations instead of
        ``newton_iterations`` from ``Z = 0``; a world that does not continue the last step (its
        first step, one after half steps) starts from 0 and iterates on (default 2: on Monte
        Carlo states mid-flight closer to the converged stages than 3 from 0, on a smooth hover
        both far below the step's own error; 0: every step from 0; only where the iteration
        can go on: ``extrapolated_iterations < max_newton_iterations`` and a halving allowed;
        D47). ``max_newton_iterations`` counts from the fixed iterations made, so in a flight
        ``max_newton_iterations = 3`` leaves one iteration more to go on, not none.
    compile : bool or str
        ``torch.compile`` the step (True: the C++ wrapper and pointwise concatenation on
        CPU; a str: that compile ``mode``). With RK4, :meth:`advance` and the unrecorded
        steps of :meth:`rollout` then run as one compiled ``while_loop`` per chunk. The
        first call compiles (tens of seconds on 2 CPU cores); the controller must be
        traceable by ``torch.compile``.

    Notes
    -----
    A and pinning are converted to the params' dtype (they are constants, not data) but
    must be on its device. The topology checks of eq. (7) (reachability, the gain bound)
    live in :mod:`torchcontain.sim.graph`; here only shapes, finiteness and signs are checked.
    """

    def _vehicle_index(self, n_c: int, device) -> torch.Tensor:
        """(n_f, 12 + n_c) flat column indices of each follower's own states (vehicle, then controller)."""
        _, o2, o3, _ = self._sizes(n_c)
        i = torch.arange(self.n_f, device=device).unsqueeze(1)
        fol = o2 + 12 * i + torch.arange(12, device=device)
        ctl = o3 + n_c * i + torch.arange(n_c, device=device)
        return torch.cat([fol, ctl], dim=1)

    def _exp2_step(self, t, x: torch.Tensor, controller, n_c: int) -> torch.Tensor:
        """Exponential Rosenbrock-Euler step of the followers, RK4 substeps of the exogenous part.

        Per follower (its own ``m = 12 + n_c`` states ``y``, rate ``F``, Jacobian block ``J``,
        time derivative ``v = dF/dt`` along the leaders' and observers' motion):
        ``y(t + h) = y + h phi1(h J) F + h^2 phi2(h J) v``, both phi terms read off one
        ``matrix_exp`` of the ``(m + 2)``-square augmented matrix ``[[J, v, F], [0, 0, 1],
        [0, 0, 0]]``. The linear part, which carries the stiff attitude loop (eigenvalues
        near -3e7 1/s), is integrated exactly, so the stiff states follow their moving
        quasi-steady state without the order reduction of Rosenbrock methods (D27); the
        method is of order 2 with the exact Jacobian.
        """
        h = self.dt
        W = x.shape[0]
        o2 = 6 * (self.n_l + self.n_f)
        blocks, rate = self._follower_blocks(t, x.transpose(0, 1), controller, n_c)
        idx = self._vehicle_index(n_c, x.device)  # (n_f, m)
        n_f, m = idx.shape
        # dF/dt by a central difference in time, the exogenous states moved along their rate.
        et = torch.finfo(x.dtype).eps ** (1.0 / 3.0)  # [s]: balances truncation and rounding
        ends = []
        for s in (et, -et):
            xs = x.clone()
            xs[:, :o2] = x[:, :o2] + s * rate.transpose(0, 1)[:, :o2]
            ends.append(self._derivative(t + s, xs, controller, n_c)[0])
        v = (ends[0] - ends[1]).transpose(0, 1)[idx] / (2.0 * et)  # (n_f, m, W)
        F = rate[idx]  # (n_f, m, W)
        M = x.new_zeros(W, n_f, m + 2, m + 2)
        M[..., :m, :m] = blocks.permute(3, 0, 1, 2)
        M[..., :m, m] = v.permute(2, 0, 1)
        M[..., :m, m + 1] = F.permute(2, 0, 1)
        M[..., m, m + 1] = 1.0
        dy = torch.linalg.matrix_exp(h * M)[..., :m, m + 1]  # (W, n_f, m)
        out = x.clone()
        out[:, :o2] = self._exogenous_rk4(x[:, :o2], h)
        cols = idx.reshape(-1)
        out[:, cols] = x[:, cols] + dy.reshape(W, -1)
        return out

    def _exogenous_rk4(self, z: torch.Tensor, h: float) -> torch.Tensor:
        """Leaders and observers ``z`` (W, 6 (n_l + n_f)) advanced by ``h`` (RK4 substeps)."""
        W, n = z.shape[0], self.n_l + self.n_f

        def rate(_t, z):
            return self.exogenous_rates(z.view(W, n, 6)).reshape(W, -1)

        hs = h / self.exogenous_substeps
        for _ in range(self.exogenous_substeps):
            z = integrators.rk4_step(rate, 0.0, z, hs)
        return z

    def _follower_blocks(self, t, xT: torch.Tensor, controller, n_c: int, exogenous: bool = True):
        """Each follower's Jacobian block of its own ``12 + n_c`` states by one-sided finite
        differences in one evaluation on ``(13 + n_c) W`` worlds (see :meth:`block_solver`).
        Returns ``(blocks (n_f, m, m, W), rate (n, W))``, the rate at ``xT`` itself (zero in
        the leaders' and observers' rows unless ``exogenous``)."""
        n, W = xT.shape
        idx = self._vehicle_index(n_c, xT.device)  # (n_f, m)
        n_f, m = idx.shape
        eps = torch.finfo(xT.dtype).eps ** 0.5 * xT[idx].abs().clamp_min(1.0)  # (n_f, m, W)
        X = xT.unsqueeze(0).repeat(m + 1, 1, 1)  # (m + 1, n, W)
        cols = torch.arange(m, device=xT.device)
        X[(cols + 1).unsqueeze(0).expand(n_f, m), idx] += eps
        XT = X.permute(1, 0, 2).reshape(n, (m + 1) * W)
        # The copies differ only in the followers' own states, so what is computed of the
        # leaders and observers alone (the observer reference) is computed on one copy.
        with shared_exogenous(repeats=m + 1):
            F = self._derivative(t, XT.transpose(0, 1), controller, n_c, exogenous=exogenous)[0]
        F = F.transpose(0, 1).reshape(n, m + 1, W)
        blocks = (F[idx][:, :, 1:] - F[idx][:, :, :1]) / eps.unsqueeze(1)  # (n_f, m, m, W)
        return blocks, F[:, 0]

    def block_solver(self, t, xT: torch.Tensor, controller, n_c: int, h: float):
        """``r -> (I - gamma h W)^-1 r`` for the block-diagonal ``W`` of the "ros2w" integrator.

        ``xT`` and ``r`` are transposed flat states ``(n, W)``.

        ``W`` holds, for every follower, the Jacobian of its own 12 + n_c states (vehicle and
        controller) with respect to themselves, and zero elsewhere: the stiff modes (the
        learned attitude loop, eigenvalues near -3e7 1/s) live inside these blocks; leaders
        and observers are not stiff and are advanced explicitly (W = 0 there: Heun's method).

        The blocks come from one-sided finite differences, all in *one* evaluation of the
        right-hand side on ``(13 + n_c) W`` worlds: a follower's rates do not depend on
        another follower's states, so the same local coordinate of every follower is
        perturbed at once. Measured on this project's 2-core CPU this is ~10x cheaper than
        the exact forward-mode blocks (``torch.func`` runs eager forward-mode AD through
        Python decompositions), and exactness is not needed: ROS2 keeps order 2 for any
        ``W``, and its stability only needs ``W`` to carry the stiff eigenvalues, which a
        relative perturbation of ~1.5e-8 reproduces to ~1e-7 relative. Consequence: the
        controller and disturbance must accept a batch of ``k W`` worlds laid out as ``k``
        copies of the ``W`` worlds (tiling their per-world tensors, as the simulator tiles
        per-world parameters and graphs: ``_per_world``).
        """
        blocks, _ = self._follower_blocks(t, xT, controller, n_c, exogenous=False)
        idx = self._vehicle_index(n_c, xT.device)
        m = blocks.shape[1]
        eye = torch.eye(m, dtype=xT.dtype, device=xT.device)
        lu, piv = torch.linalg.lu_factor(
            eye - (integrators.ROS2_GAMMA * h) * blocks.permute(3, 0, 1, 2)
        )

        def solve(r: torch.Tensor) -> torch.Tensor:
            local = r[idx].permute(2, 0, 1).unsqueeze(-1)  # (W, n_f, m, 1)
            sol = torch.linalg.lu_solve(lu, piv, local).squeeze(-1).permute(1, 2, 0)
            return r.index_put((idx,), sol)

        return solve

    # ------------------------------------------------------------------ stepping
    def _rk4(self, t, x: torch.Tensor, controller, n_c: int, with_info: bool):
        """Classical RK4 (the tableau and operation order of integrators.rk4_step).

        Eager: stage combinations on the flat state (fewest operator calls). Compiled: on
        the stage parts with followers as components (best fused kernels). Both do the
        same elementwise arithmetic, so they agree to the last bit.
        """
        h = self.dt
        if not torch.compiler.is_compiling():
            k1, info = self._derivative(t, x, controller, n_c, with_info)
            k2 = self._derivative(t + 0.5 * h, x + (0.5 * h) * k1, controller, n_c)[0]
            k3 = self._derivative(t + 0.5 * h, x + (0.5 * h) * k2, controller, n_c)[0]
            k4 = self._derivative(t + h, x + h * k3, controller, n_c)[0]
            return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), info
        p0 = self._split(x, n_c)

        def comb(p, k, a):
            return (
                p[0] + a * k[0],
                p[1] + a * k[1],
                None,
                tuple(pi + a * ki for pi, ki in zip(p[3], k[3], strict=True)),
                p[4] + a * k[4],
            )

        k1, info = self._stage(t, p0, controller, n_c, with_info)
        k2 = self._stage(t + 0.5 * h, comb(p0, k1, 0.5 * h), controller, n_c)[0]
        k3 = self._stage(t + 0.5 * h, comb(p0, k2, 0.5 * h), controller, n_c)[0]
        k4 = self._stage(t + h, comb(p0, k3, h), controller, n_c)[0]

        def fin(x0, a, b, c, d):
            return x0 + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d)

        p1 = (
            fin(p0[0], k1[0], k2[0], k3[0], k4[0]),
            fin(p0[1], k1[1], k2[1], k3[1], k4[1]),
            None,
            tuple(fin(*z) for z in zip(p0[3], k1[3], k2[3], k3[3], k4[3], strict=True)),
            fin(p0[4], k1[4], k2[4], k3[4], k4[4]),
        )
        return self._join(p1), info

    def _step_T(self, t: torch.Tensor, x: torch.Tensor, controller, n_c: int, with_info: bool):
        """One step of the flat ``(W, n)`` state; returns (x_next, info at (t, x) or None)."""
        h = self.dt
        self._begin_step(t, x)
        if self.integrator == "rk4":
            return self._rk4(t, x, controller, n_c, with_info)
        info = self._derivative(t, x, controller, n_c, True)[1] if with_info else None
        f = lambda tt, X: self._derivative(tt, X, controller, n_c)[0]
        if self.integrator == "exp2":
            return self._exp2_step(t, x, controller, n_c), info
        if self.integrator == "radau5":
            return self._radau5_step(t, x, controller, n_c), info
        if self.integrator == "ros2w":
            xT = x.transpose(0, 1)
            solve_T = self.block_solver(t, xT, controller, n_c, h)
            solve = lambda r: solve_T(r.transpose(0, 1)).transpose(0, 1)
            # Leaders and observers: RK4 substeps; followers: ROS2 stages that see them at t
            # and t + h (the exogenous part of each stage is the accurate value).
            o2 = 6 * (self.n_l + self.n_f)
            exo = self._exogenous_rk4(x[:, :o2], h)
            with_exo = lambda y: torch.cat([exo, y[:, o2:]], 1)
            return with_exo(integrators.ros2_step(f, t, x, h, solve=solve, stage=with_exo)), info
        J, f_t = self.jacobian(t, x, controller, n_c)
        return integrators.ros2_step(f, t, x, h, jac=(J, f_t)), info

    def _advance_T(self, t0: torch.Tensor, x: torch.Tensor, n: torch.Tensor, controller, n_c: int):
        """``n`` (0-dim int64 tensor) steps from ``(t0, x)`` without diagnostics.

        Written with ``while_loop`` so that, compiled, the whole loop is one call: the
        per-call overhead of a compiled function (~20 us here) is paid once per chunk,
        not once per step.
        """
        h = self.dt

        def body(i, y):
            t = t0 + i.to(y.dtype) * h
            return i + 1, self._step_T(t, y, controller, n_c, False)[0]

        if torch.compiler.is_compiling():
            return while_loop(lambda i, y: i < n, body, (torch.zeros_like(n), x))[1]
        i = torch.zeros_like(n)
        for _ in range(int(n)):
            i, x = body(i, x)
        return x

    def _compiled_fn(self, name: str, fn):
        """``torch.compile`` ``fn`` once per simulator.

        ``compile=True`` on CPU uses the C++ wrapper and pointwise concatenation (measured:
        the per-call and per-step overheads of a small team drop ~2x, as fewer buffers are
        allocated); a str selects that compile mode instead.
        """
        if name not in self._compiled:
            if isinstance(self._compile, str):
                self._compiled[name] = torch.compile(fn, mode=self._compile, dynamic=False)
            else:
                opts = (
                    {"cpp_wrapper": True, "force_pointwise_cat": True}
                    if self.device.type == "cpu"
                    else None
                )
                self._compiled[name] = torch.compile(fn, options=opts, dynamic=False)
        return self._compiled[name]

    def _stepper(self, with_info: bool):
        """``(t, x, controller, n_c) -> (x_next, info)``, compiled if requested."""
        fn = lambda t, x, c, n_c: self._step_T(t, x, c, n_c, with_info)
        return self._compiled_fn(f"step{int(with_info)}", fn) if self._compile else fn

    def _advancer(self):
        """``(t0, x, n, controller, n_c) -> x`` after ``n`` steps, compiled if requested."""
        if not self._compile:
            return self._advance_T
        if self.integrator == "rk4":
            return self._compiled_fn("advance", self._advance_T)
        step = self._stepper(False)

        def loop(t0, x, n, controller, n_c):
            # Rosenbrock steps: a Python loop over the compiled step.
            for k in range(int(n)):
                x = step(t0 + k * self.dt, x, controller, n_c)[0]
            return x

        return loop

    def step(self, t, state: TeamState, controller) -> TeamState:
        """Advance ``state`` from ``t`` [s] by one step ``dt`` [s] under ``controller``.

        ``state``: a :class:`TeamState` of ``W`` worlds (``leaders (W, n_l, 6)``, ``observers
        (W, n_f, 6)``, ``followers (W, n_f, 12)``, ``ctrl (W, n_f, n_c)``; layouts and units in
        ``docs/conventions.md``); returns the state at ``t + dt``. A lone step starts Radau
        from fresh Jacobian blocks (D46, D47). No finiteness check; see :meth:`rollout`.
        """
        n_c = self._n_c(controller)
        state = self._check_state(state, n_c, "TeamSimulator.step")
        t = _check_time("TeamSimulator.step: t", t)
        with self._holding_flight(None):  # a lone step: fresh Jacobians, Z = 0 (D46, D47)
            x_next, _ = self._stepper(False)(self._time(t), state.pack(), controller, n_c)
        return TeamState.unpack(x_next, self.n_l, self.n_f, n_c)

    def advance(self, t, state: TeamState, controller, n_steps: int) -> TeamState:
        """``n_steps`` steps of ``dt`` [s] from ``(t [s], state)`` (a :class:`TeamState`, as
        for :meth:`step`), returning only the final state.

        With ``compile`` and RK4 the loop runs inside one compiled call (the fastest way
        to step a small team). No finiteness check; see :meth:`rollout`.
        """
        n_c = self._n_c(controller)
        state = self._check_state(state, n_c, "TeamSimulator.advance")
        t = _check_time("TeamSimulator.advance: t", t)
        check_count("TeamSimulator.advance: n_steps", n_steps, least=0)
        n = torch.tensor(n_steps, dtype=torch.int64, device=self.device)
        with self._radau_flight():
            x = self._advancer()(self._time(t), state.pack(), n, controller, n_c)
        return TeamState.unpack(x, self.n_l, self.n_f, n_c)

    def rollout(
        self,
        state0: TeamState,
        controller,
        duration: float,
        record_every: int = 1,
        progress: Callable[[float], None] | None = None,
        t0: float = 0.0,
        strict: bool = True,
        signals: Collection[str] | None = None,
    ) -> Trajectory:
        """Simulate ``duration`` seconds from ``state0`` at time ``t0``.

        Parameters
        ----------
        state0 : TeamState
        controller : callable
            See the module docstring.
        duration : float
            [s]; must be a whole number of steps ``dt`` (to 1e-9 relative).
        record_every : int
            Record every ``record_every``-th step; the final state is always recorded.
        progress : callable(fraction), optional
            Called after each record with the fraction of steps done.
        t0 : float
            Initial time [s].
        strict : bool
            True: a non-finite state raises. False: a world whose state becomes non-finite is
            recorded in ``Trajectory.nonfinite`` (world, vehicle, component, first time), its
            state is set to NaN, and the other worlds fly on (worlds never mix: each has its
            own Jacobian blocks and policies).
        signals : collection of str, optional
            The controller's signals to record (``Trajectory.signals``); default every one. A
            record's unlisted signals are dropped as it is taken: a long batched flight keeps
            what its reader uses (the recording is most of its memory). The controller must
            emit the same signals at every record, listed or not.

        Returns
        -------
        Trajectory

        Raises
        ------
        NonFiniteStateError
            The state became NaN/Inf; names the world, vehicle and first time. The state
            is checked at every record; on failure the last interval is replayed step by
            step to find the first non-finite step.
        ValueError
            ``signals`` names a signal the controller does not emit, or the controller's
            signal names change during the run.
        TypeError
            ``signals`` is a single string (a collection of names is expected).
        """
        n_c = self._n_c(controller)
        check_count("rollout: record_every", record_every)
        if not is_real(duration) or not math.isfinite(duration) or duration < 0:
            raise ValueError(
                f"rollout: duration must be a finite non-negative number of seconds, got {duration!r}"
            )
        t0 = _check_time("rollout: t0", t0)
        duration = float(duration)
        n_steps = round(duration / self.dt)
        if abs(n_steps * self.dt - duration) > 1e-9 * max(duration, self.dt):
            raise ValueError(
                f"rollout: duration {duration} s is not a whole number of steps dt = {self.dt} s"
            )
        state0 = self._check_state(state0, n_c, "rollout", t=t0)
        self._begin_step(self._time(t0), state0.pack())
        emitted = self._validate_controller(t0, state0, controller)
        if isinstance(signals, str):
            raise TypeError(
                f"rollout: signals must be a collection of names, got the str {signals!r}"
            )
        if signals is not None:
            signals = frozenset(signals)
            if unknown := sorted(signals - emitted):
                raise ValueError(
                    f"rollout: signals {unknown} are not the controller's; it emits "
                    f"{sorted(emitted)}"
                )

        def kept(info):
            if set(info.signals) != emitted:
                raise ValueError(
                    f"controller: the signal names changed during the run: {sorted(emitted)} "
                    f"vs {sorted(info.signals)}"
                )
            if signals is None:
                return info
            return info._replace(signals={k: v for k, v in info.signals.items() if k in signals})

        with self._radau_flight():
            return self._rollout(state0, controller, n_c, n_steps, record_every, progress, t0,
                                 strict, kept)  # fmt: skip

    def _rollout(self, state0, controller, n_c, n_steps, record_every, progress, t0, strict, kept):
        """:meth:`rollout` after its checks; ``kept(info)``: a record as it is kept (its
        signal names checked, the unlisted signals dropped)."""
        step = self._stepper(True)
        advance = self._advancer()
        times = lambda k: self._time(t0 + k * self.dt)
        x = state0.pack()
        rec_t, rec_x, rec_i = [], [], []
        lost: dict[int, NonFiniteStateError] = {}  # world -> what made it non-finite
        lost_mask = torch.zeros(state0.leaders.shape[0], dtype=torch.bool, device=self.device)
        k = 0
        last_good = (0, x, self._flight)
        while k < n_steps:
            # The first step after a record yields the diagnostics at that record (RK4's k1).
            n_here = min(record_every, n_steps - k)
            rec_t.append(t0 + k * self.dt)
            rec_x.append(x)
            x, info = step(times(k), x, controller, n_c)
            rec_i.append(kept(info))
            if n_here > 1:
                n_rest = torch.tensor(n_here - 1, dtype=torch.int64, device=self.device)
                x = advance(times(k + 1), x, n_rest, controller, n_c)
            k += n_here
            ok = torch.isfinite(x).all(1)
            new_bad = ok.logical_not() & ~lost_mask
            if bool(new_bad.any()):
                if strict:
                    raise self._locate_nonfinite(last_good, k, x, controller, n_c, t0)
                for w in new_bad.nonzero().flatten().tolist():
                    lost[w] = self._locate_nonfinite(last_good, k, x, controller, n_c, t0, world=w)
                lost_mask |= new_bad
                x = x.clone()
                x[list(lost)] = float("nan")
            last_good = (k, x, self._flight)
            if progress is not None:
                progress(k / n_steps)
        # Final record.
        self._begin_step(times(n_steps), x)
        _, info = self._derivative(times(n_steps), x, controller, n_c, with_info=True)
        rec_t.append(t0 + n_steps * self.dt)
        rec_x.append(x)
        rec_i.append(kept(info))
        if progress is not None and n_steps == 0:
            progress(1.0)
        traj = self._assemble(rec_t, rec_x, rec_i, n_c)
        traj.nonfinite = [lost[w] for w in sorted(lost)]
        return traj

    def _locate_nonfinite(
        self, last_good, k_bad: int, x_bad, controller, n_c: int, t0: float, world=None
    ) -> NonFiniteStateError:
        """Replay from the last good state one step at a time to find the first bad step (of
        any world not already lost, or of ``world``)."""
        k, x, reused = last_good
        with self._holding_flight(reused):  # what the flight carried there
            return self._replay(k, x, k_bad, x_bad, controller, n_c, t0, world)

    def _replay(self, k, x, k_bad, x_bad, controller, n_c, t0, world):
        """:meth:`_locate_nonfinite`'s replay from step ``k``."""
        watch = torch.isfinite(x).all(1) if world is None else None
        while k < k_bad:
            x, _ = self._step_T(self._time(t0 + k * self.dt), x, controller, n_c, False)
            k += 1
            fin = torch.isfinite(x).all(1)
            if world is None and bool((watch & ~fin).any()):
                w = int((watch & ~fin).nonzero()[0])
                return self._nonfinite_error(x, n_c, t0 + k * self.dt, world=w)
            if world is not None and not bool(fin[world]):
                return self._nonfinite_error(x, n_c, t0 + k * self.dt, world=world)
        return self._nonfinite_error(
            x_bad,
            n_c,
            t0 + k_bad * self.dt,
            note=" (replay did not reproduce it: time is that of detection)",
            world=world,
        )

    def _assemble(self, rec_t, rec_x, rec_i, n_c: int) -> Trajectory:
        """The records as time-first tensors; the lists are emptied as they are stacked, so
        that the peak is the recording once and one field, not twice (the states last: a
        signal may be a view of its record's state)."""
        sig_keys = sorted(rec_i[0].signals)
        columns = {f: [getattr(i, f) for i in rec_i] for f in StepInfo._fields if f != "signals"}
        columns |= {f"signals/{k}": [i.signals[k] for i in rec_i] for k in sig_keys}
        rec_i.clear()
        stacked = {name: torch.stack(columns.pop(name), 0) for name in list(columns)}
        X = torch.stack(rec_x, 0)  # (T, W, n)
        rec_x.clear()
        T, W = X.shape[:2]
        states = TeamState.unpack(X.reshape(T * W, -1), self.n_l, self.n_f, n_c)
        states = TeamState(*(v.reshape(T, W, *v.shape[1:]) for v in states))
        return Trajectory(
            t=torch.tensor(rec_t, dtype=self.dtype, device=self.device),
            leaders=states.leaders,
            observers=states.observers,
            followers=states.followers,
            ctrl=states.ctrl,
            **{f: stacked[f] for f in StepInfo._fields if f != "signals"},
            signals={k: stacked[f"signals/{k}"] for k in sig_keys},
        )

    # ------------------------------------------------------------------ helpers
    def initial_state(
        self,
        leaders: torch.Tensor,
        followers: torch.Tensor,
        observers: torch.Tensor | None = None,
        ctrl: torch.Tensor | None = None,
        n_worlds: int | None = None,
        n_c: int = 0,
    ) -> TeamState:
        """Build a :class:`TeamState`, broadcasting unbatched inputs to ``n_worlds``.

        ``leaders`` (n_l, 6) or (W, n_l, 6): ``[p (m), v (m/s)]``; ``followers`` (n_f, 12) or
        (W, n_f, 12): ``[p (m), v (m/s), Theta (rad), Theta_dot (rad/s)]``; ``observers``
        (n_f, 6) or (W, n_f, 6), ``[p_hat_r (m), v_hat_r (m/s)]``, default each follower's own
        ``[p, v]`` (the reference starts at the vehicle: the paper does not give the
        observers' initial states); ``ctrl`` (n_f, n_c) or (W, n_f, n_c), default zeros of
        width ``n_c``. ``n_worlds`` default: the largest ``W`` given (1 if none).
        """

        check_count("initial_state: n_c", n_c, least=0)

        def batch(name, v, rows, cols):
            v = torch.as_tensor(v, dtype=self.dtype, device=self.device)
            if v.ndim not in (2, 3) or tuple(v.shape[-2:]) != (rows, cols):
                raise ValueError(
                    f"initial_state: {name} must have shape ({rows}, {cols}) or (W, {rows}, {cols}), "
                    f"got {tuple(v.shape)}"
                )
            return v.unsqueeze(0) if v.ndim == 2 else v

        lead = batch("leaders", leaders, self.n_l, 6)
        fol = batch("followers", followers, self.n_f, 12)
        obs = fol[..., :6] if observers is None else batch("observers", observers, self.n_f, 6)
        c = (
            torch.zeros(1, self.n_f, n_c, dtype=self.dtype, device=self.device)
            if ctrl is None
            else batch("ctrl", ctrl, self.n_f, n_c)
        )
        if n_worlds is not None:  # 0 once read as "not given", and -1 as expand's "keep"
            check_count("initial_state: n_worlds", n_worlds)
        W = n_worlds or max(v.shape[0] for v in (lead, fol, obs, c))
        try:
            return TeamState(*(v.expand(W, *v.shape[1:]).clone() for v in (lead, obs, fol, c)))
        except RuntimeError:
            raise ValueError(
                "initial_state: world counts disagree: "
                f"leaders {lead.shape[0]}, followers {fol.shape[0]}, observers {obs.shape[0]}, "
                f"ctrl {c.shape[0]}, n_worlds {n_worlds}"
            ) from None
