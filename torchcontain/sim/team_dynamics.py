"""The closed-loop vector field of ``W`` quadrotor teams (the base of the simulator).

Controller protocol
-------------------
A controller is a callable ``controller(t, state)`` with ``t`` a 0-dim tensor [s] and
``state`` a :class:`TeamState`. It returns either the commands ``u`` of shape
``(W, n_f, 4)`` (``[u_z, u_phi, u_theta, u_psi]`` in (rad/s)^2), or a tuple
``(u, ctrl_dot, signals)``: ``ctrl_dot`` of shape ``(W, n_f, n_c)`` (or None) is the rate
of the controller's own state ``state.ctrl`` and ``signals`` a dict of tensors of shape
``(W, n_f, k)`` that are recorded in :class:`Trajectory`. ``n_c`` is read from the
controller's attribute ``n_states`` (default 0). Controllers may call
:meth:`TeamSimulator.observer_rate` for feed-forward. With ``integrator="ros2"`` the
controller is differentiated by ``torch.func`` (forward mode, vmapped over tangents), so
it must be pure tensor code: no ``.item()``, no in-place writes into the state, no
Python branching on values. A controller with the attribute ``uses_accelerometer = True``
is called as ``controller(t, state, accelerometer=f)`` with ``f(u_z (W, n_f, 1)) ->
p_ddot (W, n_f, 3)`` [m/s^2], the followers' measured translational acceleration under
that collective command (see :meth:`TeamSimulator._call`). A controller with
``accepts_world_time = True`` may also be called with per-world times ``t`` of shape
``(W, 1, 1)``: ``"radau5"`` then evaluates its three stages as one batch of ``3 W`` worlds
(``4 W`` in a reusing step's first Newton call, the step's start stacked on them; otherwise
stage by stage).

Layout
------
The flat layout is ``(W, n)`` per world: leaders, observers, followers, controller
states, each vehicle's components contiguous (:meth:`TeamState.pack`). Eager RK4 does its
stage arithmetic on that flat tensor (fewest operator calls); compiled RK4 carries the
followers as 12 component tensors ``(W, n_f)`` through the stages, which gives better
fused kernels. Both do the same elementwise arithmetic and agree bit for bit. The
:class:`TeamState` a controller sees may be a view into the flat state; treat it as
read-only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch.func import jvp, vmap

from torchcontain.checks import check_count, check_real
from torchcontain.sim import integrators
from torchcontain.sim.disturbances import ZeroDisturbance, check_disturbance_output
from torchcontain.sim.dynamics import (
    apply_rotor_limits,
    attitude_trig,
    follower_coefficients,
    follower_rhs_components,
    thrust_acceleration,
)
from torchcontain.sim.leaders import paper_leader_dynamics
from torchcontain.sim.observer import coupling_matrix, graph_tensors
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.state import (
    _FOLLOWER_COMPONENTS,
    _LEADER_COMPONENTS,
    NonFiniteStateError,
    StepInfo,
    TeamState,
    subset_cache,
    tile_worlds,
)


class _StepGraph(NamedTuple):
    """A packet-loss step's links (:meth:`TeamDynamics._begin_step`), each for the true batch."""

    A: torch.Tensor  # the links up (W, n_f, n_f)
    pinning: torch.Tensor  # (W, n_f, n_l)
    degree: torch.Tensor  # the full in-degree (W, n_f, 1)
    held: torch.Tensor  # the weights times the values held from lost links (W, n_f, 6)
    L: torch.Tensor  # coupling_matrix of the links up, with the full degree
    c: torch.Tensor  # observer_gain * held


class TeamDynamics:
    """Leaders, observers, followers and a controller as one vector field (layout, checks, the
    controller protocol, evaluation and Jacobian). :class:`~torchcontain.sim.simulator.TeamSimulator`
    adds the time stepping; its docstring lists the constructor's parameters."""

    def __init__(
        self,
        params: QuadrotorParams,
        A,
        pinning=None,
        leader_dynamics: Callable = paper_leader_dynamics,
        disturbance: Callable | None = None,
        observer_gain: float = 10.0,
        integrator: str = "rk4",
        dt: float = 1e-3,
        w2_max=None,
        compile: bool | str = False,
        exogenous_substeps: int = 1,
        newton_iterations: int = 3,
        max_newton_iterations: int = 7,
        local_tol: float | None = 1e-5,
        max_halvings: int | None = None,
        jacobian_reuse: int = 16,
        extrapolated_iterations: int = 2,
        links=None,
        sensors=None,
    ):
        if not isinstance(params, QuadrotorParams):
            raise TypeError(
                f"TeamSimulator: params must be a QuadrotorParams, got {type(params).__name__}"
            )
        self.params = params
        self.dtype, self.device = params.dtype, params.device
        self.n_f = params.n_followers
        A, pinning = graph_tensors(A, pinning, n_f=self.n_f, fn="TeamSimulator")
        mats = []
        for name, M in (("A", A), ("pinning", pinning)):
            if M.device != self.device:
                raise ValueError(f"TeamSimulator: {name} is on {M.device}, params on {self.device}")
            if M.ndim not in (2, 3):
                raise ValueError(
                    f"TeamSimulator: {name} must be 2-D or (W, ., .), got shape {tuple(M.shape)}"
                )
            M = M.to(self.dtype)
            if not torch.isfinite(M).all():
                raise ValueError(f"TeamSimulator: {name} contains NaN or Inf")
            if (M < 0).any():
                idx = tuple(int(i) for i in (M < 0).nonzero()[0])
                raise ValueError(
                    f"TeamSimulator: {name} must be non-negative, got {name}{list(idx)} = {M[idx].item()}"
                )
            mats.append(M)
        self.A, self.pinning = mats
        self.n_l = self.pinning.shape[-1]
        self._fixed_W = None
        for name, batch in (
            ("params", params.batch_shape[:-1]),
            ("A", self.A.shape[:-2]),
            ("pinning", self.pinning.shape[:-2]),
        ):
            if batch:
                if self._fixed_W is not None and self._fixed_W != batch[0]:
                    raise ValueError(
                        f"TeamSimulator: {name} has {batch[0]} worlds, another input {self._fixed_W}"
                    )
                self._fixed_W = batch[0]
        if not callable(leader_dynamics):
            raise TypeError(
                f"TeamSimulator: leader_dynamics must be callable, got {type(leader_dynamics).__name__}"
            )
        self.leader_dynamics = leader_dynamics
        self.disturbance = ZeroDisturbance() if disturbance is None else disturbance
        if not callable(self.disturbance):
            raise TypeError(
                f"TeamSimulator: disturbance must be callable, got {type(disturbance).__name__}"
            )
        self.observer_gain = check_real("TeamSimulator: observer_gain", observer_gain, above=0)
        # The observers' coupling as one product on [leaders; observers] (observer_coupling),
        # derived once: A, pinning and the gain are fixed after construction.
        self._L = coupling_matrix(self.A, self.pinning, self.observer_gain)
        if integrator not in integrators.INTEGRATORS:
            raise ValueError(
                f"TeamSimulator: integrator must be one of {sorted(integrators.INTEGRATORS)}, "
                f"got {integrator!r}"
            )
        self.integrator = integrator
        self.dt = check_real("TeamSimulator: dt", dt, above=0, unit="s")
        if w2_max is not None:
            w = torch.as_tensor(w2_max, dtype=self.dtype, device=self.device)
            if not (torch.isfinite(w) & (w > 0)).all():
                raise ValueError(
                    f"TeamSimulator: w2_max must be finite and positive, got {w2_max!r}"
                )
            try:
                torch.broadcast_shapes(w.shape, params.batch_shape)
            except RuntimeError:
                raise ValueError(
                    f"TeamSimulator: w2_max of shape {tuple(w.shape)} does not broadcast to the "
                    f"vehicles' batch shape {tuple(params.batch_shape)}"
                ) from None
            w2_max = w if w.ndim else float(w)
        self.w2_max = w2_max
        self._coeffs = follower_coefficients(params)  # batch (n_f,) or (W, n_f)
        self._compile = compile
        self.exogenous_substeps = check_count(
            "TeamSimulator: exogenous_substeps", exogenous_substeps
        )
        self.newton_iterations = check_count("TeamSimulator: newton_iterations", newton_iterations)
        self.max_newton_iterations = check_count(
            "TeamSimulator: max_newton_iterations", max_newton_iterations
        )
        self.jacobian_reuse = check_count("TeamSimulator: jacobian_reuse", jacobian_reuse)
        self.extrapolated_iterations = check_count(
            "TeamSimulator: extrapolated_iterations", extrapolated_iterations, least=0
        )
        # What the Radau steps carry within one rollout/advance (Jacobians, last stages).
        self._flight = None
        self.local_tol = (
            None
            if local_tol is None
            else check_real("TeamSimulator: local_tol", local_tol, above=0)
        )
        if max_halvings is not None:  # else the class's RADAU_MAX_HALVINGS
            self.RADAU_MAX_HALVINGS = check_count(
                "TeamSimulator: max_halvings", max_halvings, least=0
            )
        self._compiled = {}
        self._tiles = {}
        # The world's step-synchronous parts: sampled at the start of every step (_begin_step).
        self.links, self.sensors = links, sensors
        self._step_graph = None
        # A delay or packet period that is not a whole number of steps raises now.
        if sensors is not None:
            sensors.delay_steps(self.dt)
        if links is not None:
            links.period_steps(self.dt)
        if compile and (links is not None or sensors is not None):
            raise ValueError(
                "TeamSimulator: packet loss and sensors are sampled per step in Python; "
                "they do not run with compile"
            )

    def _per_world(self, W: int):
        """``(coefficients, w2_max, A, pinning, L)`` for a batch of ``W`` worlds (``L``: the
        observers' coupling matrix, :meth:`observer_coupling`).

        Per-world values (given for ``P`` worlds) are tiled when an integrator evaluates
        ``W = k P`` copies of the batch (its finite-difference and stacked-stage batches are laid
        out as blocks: copy 0 of worlds ``0..P-1``, then copy 1, ...), so that every copy of a
        world sees that world's own vehicle and graph.
        """
        if self._step_graph is not None:  # packet loss: the links up in this step, tiled for W
            g = self._step_graph
            A, Pn, L = (tile_worlds(m, W) for m in (g.A, g.pinning, g.L))
            return (*self._per_world_fixed(W)[:2], A, Pn, L)
        return self._per_world_fixed(W)

    def link_terms(self, W: int):
        """``(degree (W, n_f, 1), held (W, n_f, 6))`` of this step's packet loss
        (:meth:`~torchcontain.sim.links.LinkLoss.begin_step`), or ``(None, None)``: the observer
        error is ``observer_error(xi, zeta, *graph_for(W), degree) + held``."""
        if self._step_graph is None:
            return None, None
        return tile_worlds(self._step_graph.degree, W), tile_worlds(self._step_graph.held, W)

    def _per_world_fixed(self, W: int):
        P = self._fixed_W
        cache = None if P is None else subset_cache()
        if cache is not None:  # some worlds on their own (D29)
            # Once per subset block and batch size: a Radau step reads them ~40 times.
            key = ("per_world", id(self), W)
            if key not in cache:
                cache[key] = self._tiled_per_world(W)
            return cache[key]
        if P is None or W == P:
            return self._coeffs, self.w2_max, self.A, self.pinning, self._L
        if W % P:
            raise ValueError(
                f"TeamSimulator: the parameters/graph are given for {P} worlds, a batch has {W}"
            )
        if W not in self._tiles:  # a Radau step tiles for 3 or 4 W rows and (13 + n_c) W
            if len(self._tiles) >= 4:
                del self._tiles[next(iter(self._tiles))]  # the oldest
            self._tiles[W] = self._tiled_per_world(W)
        return self._tiles[W]

    def _tiled_per_world(self, W: int):
        def tile(v, ndim):  # only the per-world tensors: (P, n_f) or (P, n, n)
            return tile_worlds(v, W) if torch.is_tensor(v) and v.ndim == ndim else v

        c = self._coeffs
        coeffs = type(c)(
            *(tuple(tile(x, 2) for x in f) if isinstance(f, tuple) else tile(f, 2) for f in c)
        )
        return (
            coeffs,
            tile(self.w2_max, 2),
            tile(self.A, 3),
            tile(self.pinning, 3),
            tile(self._L, 3),
        )

    def _begin_step(self, t, x: torch.Tensor) -> None:
        """Sample what the world holds over the step that starts at ``(t, x)`` (flat, the true
        batch): the links that carry data (packet loss) and the sensors' readings."""
        if self.links is None and self.sensors is None:
            return
        k = math.floor(float(t) / self.dt + 1e-6)
        W = x.shape[0]
        if self.links is not None:
            A, P = self._per_world_fixed(W)[2:4]  # the full graph, not the last step's
            o1, o2 = 6 * self.n_l, 6 * (self.n_l + self.n_f)
            zeta, xi = (
                x[:, :o1].unflatten(1, (self.n_l, 6)),
                x[:, o1:o2].unflatten(1, (self.n_f, 6)),
            )
            A_up, P_up, degree, held = self.links.begin_step(k, self.dt, A, P, xi, zeta)
            # The step's coupling and held term, once a step (observer_coupling tiles them).
            L = coupling_matrix(A_up, P_up, self.observer_gain, degree)
            self._step_graph = _StepGraph(A_up, P_up, degree, held, L, self.observer_gain * held)
        if self.sensors is not None:
            fol = x[:, 6 * (self.n_l + self.n_f) : 18 * self.n_f + 6 * self.n_l]
            self.sensors.begin_step(k, fol.unflatten(1, (self.n_f, 12)), self.dt)

    def graph_for(self, W: int):
        """``(A, pinning)`` for a batch of ``W`` worlds (per-world graphs tiled, :meth:`_per_world`)."""
        return self._per_world(W)[2:4]

    def observer_coupling(self, W: int):
        """``(L, c)`` for a batch of ``W`` worlds: the observers' rates are
        ``f_l(xi) + L z + c`` for ``z = [zeta; xi] (W, n_l + n_f, 6)``, eq. (7).

        ``L`` (``(n_f, n)``, ``n = n_l + n_f``, or ``(P, n_f, n)`` for ``P`` in ``(1, W)``) is
        the observer gain times the graph's coupling
        (:func:`~torchcontain.sim.observer.coupling_matrix`), per-world graphs tiled and, under
        packet loss, this step's links; ``c`` ``(W or 1, n_f, 6)`` is the gain times the
        values held from lost packets, or None without packet loss.
        """
        L = self._per_world(W)[4]
        if self._step_graph is None:
            return L, None
        return L, tile_worlds(self._step_graph.c, W)

    def exogenous_rates(self, z: torch.Tensor) -> torch.Tensor:
        """Rates ``(W, n_l + n_f, 6)`` of the leaders and observers ``z = [zeta; xi]``
        (stacked as in the flat state): ``f_l(z)``, plus ``L z (+ c)`` on the observers' rows
        (:meth:`observer_coupling`). The leaders' rows are ``f_l(zeta)`` alone, so an observer
        that overflows leaves the leaders finite."""
        L, c = self.observer_coupling(z.shape[0])
        if self.n_f <= 16 and torch.compiler.is_compiling():
            # Compiled small teams: broadcast-multiply-sum fuses into the surrounding kernel
            # (a matmul is an opaque library call).
            eps = (L.unsqueeze(-1) * z.unsqueeze(-3)).sum(-2)
        else:
            eps = torch.matmul(L, z)
        if c is not None:
            eps = eps + c
        f = self.leader_dynamics(z)
        return torch.cat((f[:, : self.n_l], f[:, self.n_l :] + eps), 1)

    # ------------------------------------------------------------------ layout
    def _sizes(self, n_c: int):
        n_l, n_f = self.n_l, self.n_f
        return 6 * n_l, 6 * n_l + 6 * n_f, 6 * n_l + 18 * n_f, TeamState.size(n_l, n_f, n_c)

    def _views(self, x: torch.Tensor, n_c: int) -> TeamState:
        """TeamState views into a flat ``(W, n)`` state."""
        o1, o2, o3, _ = self._sizes(n_c)
        return TeamState(
            x[:, :o1].unflatten(1, (self.n_l, 6)),
            x[:, o1:o2].unflatten(1, (self.n_f, 6)),
            x[:, o2:o3].unflatten(1, (self.n_f, 12)),
            x[:, o3:].unflatten(1, (self.n_f, n_c)),
        )

    def _split(self, x: torch.Tensor, n_c: int):
        """Flat state -> stage parts ``(leaders, observers, followers, follower components, ctrl)``."""
        s = self._views(x, n_c)
        return (s.leaders, s.observers, s.followers, s.followers.unbind(-1), s.ctrl)

    @staticmethod
    def _join(parts) -> torch.Tensor:
        """Stage parts (followers as 12 components) -> flat ``(W, n)``."""
        lead, obs, _, fc, ctrl = parts
        W = lead.shape[0]
        return torch.cat(
            [
                lead.reshape(W, -1),
                obs.reshape(W, -1),
                torch.stack(fc, -1).reshape(W, -1),
                ctrl.reshape(W, -1),
            ],
            dim=1,
        )

    # ------------------------------------------------------------------ checks
    def _check_state(self, state, n_c: int, fn: str, t: float | None = None) -> TeamState:
        if not isinstance(state, tuple) or len(state) != 4:
            raise TypeError(
                f"{fn}: state must be a TeamState (leaders, observers, followers, ctrl), "
                f"got {type(state).__name__}"
            )
        state = TeamState(*state)
        W = (
            state.followers.shape[0]
            if torch.is_tensor(state.followers) and state.followers.ndim
            else None
        )
        expect = {
            "leaders": (self.n_l, 6),
            "observers": (self.n_f, 6),
            "followers": (self.n_f, 12),
            "ctrl": (self.n_f, n_c),
        }
        for name, v in zip(TeamState._fields, state, strict=True):
            if not torch.is_tensor(v):
                raise TypeError(
                    f"{fn}: state.{name} must be a torch.Tensor, got {type(v).__name__}"
                )
            if v.ndim != 3 or tuple(v.shape[1:]) != expect[name] or v.shape[0] != W:
                raise ValueError(
                    f"{fn}: state.{name} must have shape (W, {expect[name][0]}, {expect[name][1]}) "
                    f"with W = {W} (from followers), got {tuple(v.shape)}"
                )
            if v.dtype != self.dtype or v.device != self.device:
                raise TypeError(
                    f"{fn}: state.{name} must be {self.dtype} on {self.device} (the params'), "
                    f"got {v.dtype} on {v.device}"
                )
        if self._fixed_W is not None and W != self._fixed_W:
            raise ValueError(
                f"{fn}: the parameters/graph are given for {self._fixed_W} worlds, the state has {W}"
            )
        if W == 0:
            raise ValueError(f"{fn}: the state has no worlds (W = 0)")
        if t is not None:
            x = state.pack()
            if not torch.isfinite(x).all():
                raise self._nonfinite_error(x, n_c, t, note=" (initial state)")
        return state

    def _nonfinite_error(
        self, x: torch.Tensor, n_c: int, t: float, note: str = "", world: int | None = None
    ) -> NonFiniteStateError:
        """Describe the first non-finite entry of ``x`` (W, n), or of world ``world``."""
        bad = ~torch.isfinite(x)  # (W, n)
        w = int(bad.any(1).nonzero()[0]) if world is None else world
        col = int(bad[w].nonzero()[0])
        o1, o2, o3, _ = self._sizes(n_c)
        if col < o1:
            kind, veh, comp = "leader", col // 6, _LEADER_COMPONENTS[col % 6]
        elif col < o2:
            kind, veh, comp = "observer", (col - o1) // 6, _LEADER_COMPONENTS[(col - o1) % 6]
        elif col < o3:
            kind, veh, comp = "follower", (col - o2) // 12, _FOLLOWER_COMPONENTS[(col - o2) % 12]
        else:
            kind, veh, comp = "controller", (col - o3) // n_c, f"c[{(col - o3) % n_c}]"
        return NonFiniteStateError(w, kind, veh, comp, float(t), int(bad.sum()), note)

    def _controller_outputs(self, out, W: int, n_c: int):
        """Normalise and shape-check a controller's return value."""
        if torch.is_tensor(out):
            u, cdot, signals = out, None, {}
        elif isinstance(out, tuple) and len(out) == 3:
            u, cdot, signals = out
            signals = {} if signals is None else signals
        else:
            raise TypeError(
                "controller: must return a tensor u (W, n_f, 4) or a tuple (u, ctrl_dot, signals), "
                f"got {type(out).__name__}"
                + (f" of length {len(out)}" if isinstance(out, tuple) else "")
            )
        if not torch.is_tensor(u) or tuple(u.shape) != (W, self.n_f, 4):
            raise ValueError(
                f"controller: u must have shape (W, n_f, 4) = {(W, self.n_f, 4)}, got "
                f"{tuple(u.shape) if torch.is_tensor(u) else type(u).__name__}"
            )
        if cdot is None:
            cdot = u.new_zeros((W, self.n_f, n_c))
        elif not torch.is_tensor(cdot) or tuple(cdot.shape) != (W, self.n_f, n_c):
            raise ValueError(
                f"controller: ctrl_dot must have shape (W, n_f, n_states) = {(W, self.n_f, n_c)}, got "
                f"{tuple(cdot.shape) if torch.is_tensor(cdot) else type(cdot).__name__}"
            )
        if not isinstance(signals, dict):
            raise TypeError(
                f"controller: signals must be a dict of tensors, got {type(signals).__name__}"
            )
        for k, s in signals.items():
            if not torch.is_tensor(s) or s.ndim != 3 or tuple(s.shape[:2]) != (W, self.n_f):
                raise ValueError(
                    f"controller: signal {k!r} must have shape (W, n_f, k) with (W, n_f) = "
                    f"{(W, self.n_f)}, got {tuple(s.shape) if torch.is_tensor(s) else type(s).__name__}"
                )
        return u, cdot, signals

    def _validate_controller(self, t, state: TeamState, controller) -> frozenset[str]:
        """One checked call of the controller at the start of a run (dtype, device, finiteness);
        the names of the signals it emits."""
        n_c = self._n_c(controller)
        W = state.followers.shape[0]
        d_p = (
            None
            if getattr(self.disturbance, "is_zero", False)
            else self.disturbance(self._time(t), W, self.n_f, self.dtype, self.device)[0]
        )
        u, cdot, signals = self._controller_outputs(
            self._call(controller, self._time(t), state, None, d_p), W, n_c
        )
        for name, v in [("u", u), ("ctrl_dot", cdot)] + [
            (f"signal {k!r}", s) for k, s in signals.items()
        ]:
            if v.device != self.device or (v.dtype != self.dtype and v.dtype != torch.bool):
                raise TypeError(
                    f"controller: {name} must be {self.dtype} on {self.device}, got {v.dtype} on {v.device}"
                )
            if v.is_floating_point() and not torch.isfinite(v).all():
                w, i = (int(j) for j in (~torch.isfinite(v)).nonzero()[0][:2])
                raise ValueError(
                    f"controller: {name} is not finite at t = {float(t):.9g} s for world {w}, follower {i}"
                )
        check_disturbance_output(
            self.disturbance(self._time(t), W, self.n_f, self.dtype, self.device),
            W,
            self.n_f,
            self.dtype,
            self.device,
        )
        return frozenset(signals)

    @staticmethod
    def _n_c(controller) -> int:
        n_c = getattr(controller, "n_states", 0)
        return check_count("controller.n_states", n_c, least=0)

    def _time(self, t) -> torch.Tensor:
        if torch.is_tensor(t):
            return t.to(dtype=self.dtype, device=self.device)
        return torch.tensor(float(t), dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ dynamics
    def observer_rate(self, state: TeamState) -> torch.Tensor:
        """``xi_dot = f_l(xi) + varrho_l eps`` of eq. (7) for ``state``, shape (W, n_f, 6).

        This is the acceleration reference each follower knows locally (feed-forward).
        """
        z = torch.cat((state.leaders, state.observers), 1)
        return self.exogenous_rates(z)[:, self.n_l :]

    def _stage(
        self, t, parts, controller, n_c: int, with_info: bool = False, dist=None, exogenous=True
    ):
        """Rates of the stage parts at ``(t, parts)``; followers as 12 components.

        ``dist``: the disturbance ``(d_p, d_theta)`` already evaluated (a stacked evaluation
        with per-world times ``t`` of shape (W, 1, 1), see :meth:`_radau5_step`).
        ``exogenous=False``: the leaders' and observers' rates are left zero (an implicit step
        of the followers alone reads only theirs), unless ``with_info`` needs them.

        The follower model is evaluated component by component and the stage
        combinations of RK4 act on the components, so that under ``torch.compile`` the
        follower arithmetic of a whole step fuses into vectorised loops (the flat
        vehicle-major layout is only read at the start and written at the end of a step).
        """
        lead, obs, fol, fc, ctrl = parts
        if fol is None:
            fol = torch.stack(fc, -1)
        W = lead.shape[0]
        state = TeamState(lead, obs, fol, ctrl)
        if exogenous or with_info:
            z_dot = self.exogenous_rates(torch.cat((lead, obs), 1))
            lead_dot, xi_dot = z_dot[:, : self.n_l], z_dot[:, self.n_l :]
        else:
            lead_dot, xi_dot = torch.zeros_like(lead), torch.zeros_like(obs)
        if getattr(self.disturbance, "is_zero", False):
            d_p = d_t = None
        elif dist is not None:
            d_p, d_t = dist
        else:
            d_p, d_t = self.disturbance(t, W, self.n_f, self.dtype, self.device)
        trig = attitude_trig(fc)  # read by the accelerometer and the rates
        u_cmd, cdot, signals = self._controller_outputs(
            self._call(controller, t, state, fc, d_p, trig), W, n_c
        )
        coeffs, w2_max = self._per_world(W)[:2]
        u_app, sat = apply_rotor_limits(u_cmd, w2_max)
        fdot = follower_rhs_components(
            fc,
            u_app.unbind(-1),
            None if d_p is None else d_p.unbind(-1),
            None if d_t is None else d_t.unbind(-1),
            coeffs,
            trig,
        )
        fdot = tuple(torch.broadcast_tensors(*fdot))
        rates = (lead_dot, xi_dot, None, fdot, cdot)
        if not with_info:
            return rates, None
        if d_p is None:
            d_p = d_t = u_app.new_zeros((W, self.n_f, 3))
        accel = torch.stack([fdot[k] for k in (3, 4, 5, 9, 10, 11)], dim=-1)
        return rates, StepInfo(xi_dot, u_cmd, u_app, sat, d_p, d_t, accel, dict(signals))

    def _call(self, controller, t, state: TeamState, fc, d_p, trig=None):
        """Call the controller; one that sets ``uses_accelerometer`` also gets the sensor
        (``trig``: :func:`~torchcontain.sim.dynamics.attitude_trig` of ``fc`` where computed).

        The accelerometer is ``u_z (W, n_f, 1) -> p_ddot (W, n_f, 3)`` [m/s^2]: the followers'
        translational acceleration under the collective command ``u_z`` at the current state
        and disturbance, as an accelerometer (plus the known gravity) reports it once the
        rotors produce ``u_z``, with the sensors' accelerometer noise (none by default; not
        delayed, D36). It is the plant's response, not a model handed to the controller: the
        controller sees numbers only, never the vehicle parameters.
        """
        plant = state.followers  # the accelerometer reads the plant's response, not a reading
        if self.sensors is not None:  # the controller sees its measurements
            state = state._replace(followers=self.sensors.measure(plant))
        if not getattr(controller, "uses_accelerometer", False):
            return controller(t, state)
        if fc is None:
            fc = plant.unbind(-1)

        readings = []

        def accelerometer(u_z: torch.Tensor) -> torch.Tensor:
            # One reading per evaluation: the response to the command the controller gives,
            # not a model it could query at other commands.
            if readings:
                raise RuntimeError("accelerometer: one reading per controller evaluation")
            readings.append(True)
            out = thrust_acceleration(
                attitude_trig(fc) if trig is None else trig,
                u_z[..., 0],
                None if d_p is None else d_p.unbind(-1),
                self._per_world(state.leaders.shape[0])[0],
            )
            p_ddot = torch.stack(torch.broadcast_tensors(*out), dim=-1)
            noise = None if self.sensors is None else self.sensors.accelerometer_noise(len(p_ddot))
            return p_ddot if noise is None else p_ddot + noise.to(p_ddot)

        return controller(t, state, accelerometer=accelerometer)

    def _derivative(
        self,
        t,
        x: torch.Tensor,
        controller,
        n_c: int,
        with_info: bool = False,
        dist=None,
        exogenous: bool = True,
    ):
        """Flat ``(W, n)`` state -> flat rate, and a StepInfo if ``with_info`` (``exogenous``:
        :meth:`_stage`)."""
        parts = self._split(x, n_c)
        rates, info = self._stage(t, parts, controller, n_c, with_info, dist, exogenous)
        return self._join(rates), info

    def evaluate(self, t, state: TeamState, controller):
        """Rates and diagnostics at ``(t, state)``.

        Returns
        -------
        rate : TeamState
            Time derivative of every part of the state.
        info : StepInfo
        """
        n_c = self._n_c(controller)
        state = self._check_state(state, n_c, "TeamSimulator.evaluate")
        xdot, info = self._derivative(self._time(t), state.pack(), controller, n_c, with_info=True)
        return TeamState.unpack(xdot, self.n_l, self.n_f, n_c), info

    def rhs(self, t, flat_x: torch.Tensor, controller) -> torch.Tensor:
        """Closed-loop ``dx/dt`` in the flat layout of :meth:`TeamState.pack`: ``(W, n) -> (W, n)``.

        Row-wise (worlds are independent) and composable with ``torch.func`` given a
        pure controller, e.g. for Jacobians or for ``integrators.rk4_step``.
        """
        n_c = self._n_c(controller)
        n = TeamState.size(self.n_l, self.n_f, n_c)
        if not torch.is_tensor(flat_x) or flat_x.ndim != 2 or flat_x.shape[1] != n:
            got = tuple(flat_x.shape) if torch.is_tensor(flat_x) else type(flat_x).__name__
            raise ValueError(f"TeamSimulator.rhs: flat_x must have shape (W, {n}), got {got}")
        return self._derivative(self._time(t), flat_x, controller, n_c)[0]

    def jacobian(self, t, x: torch.Tensor, controller, n_c: int | None = None):
        """Per-world Jacobian ``(W, n, n)`` and ``df/dt`` ``(W, n)`` of :meth:`rhs` at flat ``x``.

        Worlds are independent, so pushing the tangent ``e_k`` for *all* worlds at once
        gives column ``k`` of every world's Jacobian: ``n`` forward-mode JVPs (vmapped over
        ``k``) of the full-batch RHS. Unlike vmapping over worlds, the controller and the
        disturbance always see the whole batch, so per-world parameters work.
        """
        n_c = self._n_c(controller) if n_c is None else n_c
        W, n = x.shape
        t = self._time(t)
        f = lambda y: self._derivative(t, y, controller, n_c)[0]
        basis = (
            torch.eye(n, dtype=x.dtype, device=x.device).unsqueeze(1).expand(n, W, n).contiguous()
        )
        cols = vmap(lambda v: jvp(f, (x,), (v,))[1])(basis)  # (k, W, n_out)
        _, f_t = jvp(
            lambda tt: self._derivative(tt, x, controller, n_c)[0], (t,), (torch.ones_like(t),)
        )
        return cols.permute(1, 2, 0), f_t
