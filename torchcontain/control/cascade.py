"""Cascade containment controller: position loop -> attitude reference -> attitude loop.

The paper's controller (Section III) is a cascade per follower:

1. **Position channel** (eqs (8)-(9), (16)-(19)). In error coordinates
   ``delta_p = [p - r; v - r_dot]`` (P8 of docs/paper-deviations.md) relative to the
   follower's own containment observer (``r = p_hat_r`` and its exact rates, see
   :class:`ObserverReference`) the translational dynamics read
   ``delta_p_dot = A delta_p + B nu_a + D d_p`` with ``A = [[0, I], [0, 0]]``,
   ``B = [0; b_p I]``, ``D = [0; I / m]``, where ``nu_a = u_z R(Theta) e3 - u_ff`` is the
   achieved virtual input minus the feedforward ``u_ff = (r_ddot + g e3) / b_p_hat``, with
   ``b_p_hat`` estimated from data (D1). A learned (or model-based) policy gives
   ``nu = K_p delta_p``.
2. **Attitude reference** (eq. (20), corrected): the exact inverse of the thrust direction
   ``R_IB(phi_r, theta_r, psi_r) e3 = u_p / |u_p|`` for a given yaw reference, with thrust
   positivity, a thrust bound and a tilt limit (smooth by default, D6), see
   :func:`attitude_reference`.
3. **Attitude channel** (eqs (21)-(22)): ``delta_Theta = [Theta - Theta_r;
   Theta_dot - Theta_r_dot]``, ``u_Theta = K_Theta delta_Theta``, with the exact rate of
   ``Theta_r`` along the measured motion (D3; or a prefilter's smoothed reference, or,
   paper-literal, zero rate).

Controller protocol (shared with :mod:`torchcontain.sim.simulator`): a controller is called
as ``controller(t, state)`` with a ``TeamState`` (fields ``leaders (W, n_l, 6)``,
``observers (W, n_f, 6)``, ``followers (W, n_f, 12)``, ``ctrl (W, n_f, n_c)``) and returns
``(u, ctrl_dot, signals)``: ``u (W, n_f, 4) = [u_z, u_phi, u_theta, u_psi]``,
``ctrl_dot (W, n_f, n_c)`` or ``None`` when ``n_states == 0``, and a dict of logged
signals of shape ``(W, n_f, k)``. ``controller.initial_state(state_or_followers)`` gives the
controller state at the start of a flight.

Every function here is batched over ``(W, n_f)``, keeps the dtype and device of its
inputs, and is composable with :mod:`torch.func` (``jacfwd``/``vmap``/``jvp``): no
``.item()``, no Python branching on tensor values (limits use ``torch.where`` and
``torch.maximum``), no in-place writes into inputs. This matters because the closed loop
is integrated with the Rosenbrock scheme of :mod:`torchcontain.sim.integrators`, whose
Jacobian is taken through the controller with ``vmap(jacfwd(...))``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from torchcontain.checks import check_real
from torchcontain.control.prefilter import PositionReferenceFilter, ReferencePrefilter
from torchcontain.control.reference import (
    DEFAULT_LIMIT_KNEE,
    DEFAULT_MAX_THRUST_FRACTION,
    DEFAULT_MIN_THRUST_FRACTION,
    DEFAULT_TILT_MAX,
    _attitude_reference,
    _check_limits,
    time_step_fd,
)
from torchcontain.sim.params import GRAVITY
from torchcontain.sim.signals import smoothstep

__all__ = [
    "ATTITUDE_REFERENCES",
    "POSITION_REFERENCES",
    "DEFAULT_SOFT_START_S",
    "CascadeController",
    "HoverAttitudeController",
    "smoothstep",
]

#: The references the attitude loop can track (see :class:`CascadeController`).
ATTITUDE_REFERENCES = ("exact", "prefilter", "raw")

#: The references the position loop can track (see :class:`CascadeController`).
POSITION_REFERENCES = ("observer", "filtered")

#: Default soft-start time [s] (D5): the position command fades in from hover over 1 s.
DEFAULT_SOFT_START_S = 1.0

TimeSignal = Callable[[torch.Tensor | float], torch.Tensor]


class _Default:
    """Sentinel: 'use the documented default' (distinct from ``None`` = 'disabled')."""

    def __repr__(self) -> str:
        return "DEFAULT"


_DEFAULT = _Default()


def _check_callable(name: str, v, where: str) -> None:
    if v is not None and not callable(v):
        raise TypeError(f"{where}: {name} must be callable or None, got {type(v).__name__}")


def _check_filter(name: str, f, cls, mode_name: str, mode: str, wanted: str, where: str) -> None:
    """A reference filter ``f`` is an instance of ``cls`` or None, and given only in its mode."""
    if f is not None and not isinstance(f, cls):
        raise TypeError(f"{where}: {name} must be a {cls.__name__} or None, got {type(f).__name__}")
    if f is not None and mode != wanted:
        raise ValueError(f"{where}: a {name} was given but {mode_name}={mode!r}")


def _followers_of(state) -> torch.Tensor:
    return state if isinstance(state, torch.Tensor) else state.followers


def _check_team(state, n_c: int, where: str) -> None:
    x, xi = state.followers, state.observers
    if x.ndim != 3 or x.shape[-1] != 12:
        raise ValueError(
            f"{where}: state.followers must have shape (W, n_f, 12), got {tuple(x.shape)}"
        )
    if xi.shape != x.shape[:-1] + (6,):
        raise ValueError(
            f"{where}: state.observers must have shape {tuple(x.shape[:-1]) + (6,)}, "
            f"got {tuple(xi.shape)}"
        )
    if n_c and state.ctrl.shape != x.shape[:-1] + (n_c,):
        raise ValueError(
            f"{where}: state.ctrl must have shape {tuple(x.shape[:-1]) + (n_c,)}, "
            f"got {tuple(state.ctrl.shape)}"
        )


class CascadeController(nn.Module):
    """Cascade containment controller of one team per world (the paper's Section III).

    For each follower, with ``(r, r_dot, r_ddot, r_dddot)`` its position reference and the
    reference's exact time derivatives (from its containment observer, see
    :class:`ObserverReference`; all from information the follower has, so they are a
    legitimate feedforward):

    1. ``delta_p = [p - r; v - r_dot]``, with ``(r, ..., r_dddot)`` the reference's own output
       (``position_reference="observer"``, default) or the state of a
       :class:`PositionReferenceFilter` driven by it (``"filtered"``: continuous rates under
       packet loss, D42);
    2. ``nu = position_policy(delta_p)`` (+ ``exploration_position(t)``);
    3. ``u_ff = (r_ddot + g e3) / b_p_hat`` and ``u_p = u_ff + nu``; with a soft start
       (D5) ``u_p <- u_h + sigma(t / soft_start) (u_p - u_h)``, ``u_h = g e3 / b_p_hat``;
    4. ``Theta_r, u_z = attitude_reference(u_p, psi_r)`` (eq. (20) corrected, limits applied);
    5. the reference the attitude loop tracks and its rate, by ``attitude_reference``:

       * ``"exact"`` (default): ``Theta_r`` itself and its exact rate
         ``Theta_r_dot = d Theta_r / d u_p . u_p_dot`` along the measured motion (a central
         difference in time, :meth:`_reference_rate`): ``u_p_dot`` needs ``delta_p_dot =
         [v - r_dot; p_ddot - r_ddot]``, with ``p_ddot`` from the accelerometer (the
         simulator's ``accelerometer`` argument, read once per evaluation), and ``r_dddot``
         (the reference must return it); no vehicle number enters. Exact while no rotor
         saturates: the accelerometer reports the commanded collective;
       * ``"prefilter"``: the state of a second-order :class:`ReferencePrefilter` (a
         smoothed reference; the claim is still measured against ``Theta_r``);
       * ``"raw"``: ``Theta_r`` with zero rate (the paper read literally);
    6. ``delta_Theta = [Theta - Theta_ref; Theta_dot - Theta_ref_dot]``;
    7. ``u_Theta = attitude_policy(delta_Theta)`` (+ ``exploration_attitude(t)``);
    8. ``u = [u_z, u_Theta]``.

    Model knowledge: none. ``b_p_hat`` is an *estimate* of the translational input gain
    ``k_omega / m`` from recorded data (:func:`torchcontain.experiments.collection.estimate_thrust_gain`);
    it sets the feedforward and the hover command. With ``b_p_hat = b_p`` the position
    channel is exactly ``delta_p_dot = A delta_p + B nu_a + D d_p`` with
    ``nu_a = u_z R(Theta) e3 - u_ff`` (the achieved virtual input), ``B = [0; b_p I]``,
    ``D = [0; I / m]``.

    Parameters
    ----------
    position_policy : callable
        ``delta_p (W, n_f, 6) -> nu (W, n_f, 3)`` (9 states with ``position_integral``), e.g.
        :class:`LinearPolicy`.
    attitude_policy : callable
        ``delta_Theta (W, n_f, 6) -> u_Theta (W, n_f, 3)`` (9 with ``attitude_integral``).
    reference : callable or None
        ``state -> (r, r_dot, r_ddot, r_dddot)``, each (W, n_f, 3), e.g.
        :class:`ObserverReference` (outside the exact mode a 3-tuple will do). ``None`` (not
        in the exact mode): ``r = p_hat_r``, ``r_dot = v_hat_r`` and no acceleration
        feedforward (gravity compensation only).
    b_p_hat : float or torch.Tensor of shape (n_f,)
        Estimated translational input gain [m/s^2 per (rad/s)^2], > 0.
    yaw_ref : float, torch.Tensor broadcastable to (W, n_f), or callable ``t -> tensor``
        Yaw reference ``psi_r`` [rad] (the paper does not give one; default 0). A callable
        must be differentiable in ``t`` (its rate enters the exact reference rate).
    tilt_max : float or None
        Tilt limit [rad]; default :data:`DEFAULT_TILT_MAX`; ``None`` disables.
    min_thrust, max_thrust : float, torch.Tensor of shape (n_f,), or None
        Bounds on ``u_p,z`` and ``|u_p|`` (units of ``u_p``). Defaults:
        ``DEFAULT_MIN_THRUST_FRACTION * g / b_p_hat`` and ``DEFAULT_MAX_THRUST_FRACTION * g / b_p_hat``;
        ``None`` disables.
    attitude_reference : {"exact", "prefilter", "raw"}
        See step 5.
    prefilter : ReferencePrefilter or None
        The prefilter of ``attitude_reference="prefilter"`` (default: a default one).
    position_reference : {"observer", "filtered"}
        See step 1; ``"filtered"`` needs a reference with four outputs.
    position_filter : PositionReferenceFilter or None
        The filter of ``position_reference="filtered"`` (default: a default one).
    soft_start : float or None
        Ramp time [s] of the position command (step 3), or None (no ramp).
    limit_knee : float in (0, 1) or None
        Smooth limits (see :func:`attitude_reference`), default :data:`DEFAULT_LIMIT_KNEE`;
        None: hard limits. With the exact reference rate the limits must be smooth: a kink
        makes ``Theta_r_dot`` jump, and the attitude loop (rate mode ~3e7 1/s) answers a jump
        with rotor commands that saturate the rotors (D6).
    position_integral, attitude_integral : bool
        Integral action (D38): the channel's state gets ``eta = int e dt`` appended,
        ``delta = [e; e_dot; eta]`` (9), and the policy must take that state. ``eta`` rides as
        3 controller states per follower and channel, starting at 0.
    integral_band : float or None
        Anti-windup of the position integral by conditional integration [m]:
        ``eta_dot = e / (1 + |e|^2 / integral_band^2)``, which is ``e`` near the target and
        fades out during large transients, where integrating the error of the approach would
        wind the integral up and overshoot (D38). ``None``: ``eta_dot = e`` (what data
        collection flies, so that the recorded ``eta`` obeys the learner's linear channel).
    exploration_position, exploration_attitude : callable or None
        ``t -> (W, n_f, 3)`` (or broadcastable) signals added to ``nu`` / ``u_Theta``
        (behaviour policy for off-policy learning), e.g. :class:`~torchcontain.signals.SumOfSinusoids`.
        The position exploration is added *before* the limits; it must be differentiable in
        ``t`` with ``attitude_reference="exact"``.

    Attributes
    ----------
    n_states : int
        Controller states per follower: the attitude prefilter's 6 (if any), the position
        filter's 12 (if any), then 3 per channel with integral action (``eta_p``, then
        ``eta_Theta``).
    uses_accelerometer : bool
        True for ``attitude_reference="exact"``.

    Signals (all ``(W, n_f, k)``): ``measured`` (12: the vehicle state ``p, p_dot, Theta,
    Theta_dot`` as the controller received it, with the sensors' noise and delay), ``r``,
    ``r_dot``, ``r_ddot``, ``u_p`` (after limits), ``u_p_raw``, ``u_ff``, ``nu`` (policy +
    exploration, before limits), ``u_z`` (1), ``theta_ref`` and ``theta_ref_dot`` (tracked by
    the attitude loop), ``theta_ref_raw`` (``Theta_r`` of eq. (20)), ``delta_p`` (6 or 9),
    ``delta_theta`` (6 or 9), ``u_theta``, ``p_ddot`` (accelerometer, exact mode only; else
    zeros), ``thrust_limited`` (1), ``tilt_limited`` (1).
    """

    def __init__(
        self,
        position_policy: Callable[[torch.Tensor], torch.Tensor],
        attitude_policy: Callable[[torch.Tensor], torch.Tensor],
        reference: Callable[[object], tuple] | None,
        b_p_hat: float | torch.Tensor,
        *,
        yaw_ref: float | torch.Tensor | TimeSignal = 0.0,
        tilt_max: float | None = DEFAULT_TILT_MAX,
        min_thrust: float | torch.Tensor | None | _Default = _DEFAULT,
        max_thrust: float | torch.Tensor | None | _Default = _DEFAULT,
        attitude_reference: str = "exact",
        prefilter: ReferencePrefilter | None = None,
        position_reference: str = "observer",
        position_filter: PositionReferenceFilter | None = None,
        soft_start: float | None = DEFAULT_SOFT_START_S,
        limit_knee: float | None = DEFAULT_LIMIT_KNEE,
        exploration_position: TimeSignal | None = None,
        exploration_attitude: TimeSignal | None = None,
        position_integral: bool = False,
        attitude_integral: bool = False,
        integral_band: float | None = None,
    ):
        super().__init__()
        where = "CascadeController"
        if integral_band is not None:
            if not position_integral:
                raise ValueError(f"{where}: integral_band needs position_integral=True")
            if not (math.isfinite(integral_band) and integral_band > 0):
                raise ValueError(
                    f"{where}: integral_band must be a positive distance in m or None, "
                    f"got {integral_band!r}"
                )
        for name, v in (("position_policy", position_policy), ("attitude_policy", attitude_policy)):
            if not callable(v):
                raise TypeError(f"{where}: {name} must be callable, got {type(v).__name__}")
        _check_callable("reference", reference, where)
        _check_callable("exploration_position", exploration_position, where)
        _check_callable("exploration_attitude", exploration_attitude, where)
        if attitude_reference not in ATTITUDE_REFERENCES:
            raise ValueError(
                f"{where}: attitude_reference must be one of {ATTITUDE_REFERENCES}, "
                f"got {attitude_reference!r}"
            )
        _check_filter("prefilter", prefilter, ReferencePrefilter, "attitude_reference",
                      attitude_reference, "prefilter", where)  # fmt: skip
        if attitude_reference == "prefilter" and prefilter is None:
            prefilter = ReferencePrefilter()
        if position_reference not in POSITION_REFERENCES:
            raise ValueError(
                f"{where}: position_reference must be one of {POSITION_REFERENCES}, "
                f"got {position_reference!r}"
            )
        _check_filter("position_filter", position_filter, PositionReferenceFilter,
                      "position_reference", position_reference, "filtered", where)  # fmt: skip
        if position_reference == "filtered":
            if reference is None:
                raise ValueError(
                    f"{where}: position_reference='filtered' needs a reference with exact "
                    f"rates (r, r_dot, r_ddot, r_dddot), e.g. ObserverReference; got None"
                )
            position_filter = position_filter or PositionReferenceFilter()
        if soft_start is not None:
            soft_start = check_real(f"{where}: soft_start", soft_start, above=0, unit="s")
        b = (
            torch.as_tensor(b_p_hat, dtype=torch.float64)
            if not isinstance(b_p_hat, torch.Tensor)
            else b_p_hat.detach().clone()
        )
        if b.ndim > 1:
            raise ValueError(
                f"{where}: b_p_hat must be a scalar or have shape (n_f,), "
                f"got shape {tuple(b.shape)}"
            )
        if not bool(torch.isfinite(b).all()) or not bool((b > 0).all()):
            raise ValueError(f"{where}: b_p_hat must be finite and > 0, got {b_p_hat!r}")
        bounds = {}
        for name, v, frac in (
            ("min_thrust", min_thrust, DEFAULT_MIN_THRUST_FRACTION),
            ("max_thrust", max_thrust, DEFAULT_MAX_THRUST_FRACTION),
        ):
            if isinstance(v, _Default):
                v = frac * GRAVITY / b
            elif v is not None:
                v = torch.as_tensor(v, dtype=b.dtype)
                if v.ndim > 1:
                    raise ValueError(
                        f"{where}: {name} must be a scalar or have shape (n_f,), "
                        f"got shape {tuple(v.shape)}"
                    )
            bounds[name] = v
        _check_limits(
            tilt_max, bounds["min_thrust"], where, bounds["max_thrust"], limit_knee, "limit_knee"
        )
        if not callable(yaw_ref):
            y = (
                torch.as_tensor(yaw_ref, dtype=torch.float64)
                if not isinstance(yaw_ref, torch.Tensor)
                else yaw_ref.detach().clone()
            )
            if not bool(torch.isfinite(y).all()):
                raise ValueError(f"{where}: yaw_ref contains NaN or Inf")
            if y.ndim > 2:
                raise ValueError(
                    f"{where}: yaw_ref must broadcast to (W, n_f), got shape {tuple(y.shape)}"
                )
            self.register_buffer("yaw_ref", y)
        else:
            self.yaw_ref = yaw_ref
        self.position_policy = position_policy
        self.attitude_policy = attitude_policy
        self.reference = reference
        self.register_buffer("b_p_hat", b)
        self.tilt_max = None if tilt_max is None else float(tilt_max)
        for name, v in bounds.items():
            if v is None:
                setattr(self, name, None)
            else:
                self.register_buffer(name, v)
        self.attitude_reference = attitude_reference
        self.prefilter = prefilter
        self.soft_start = None if soft_start is None else float(soft_start)
        self.limit_knee = None if limit_knee is None else float(limit_knee)
        self.exploration_position = exploration_position
        self.exploration_attitude = exploration_attitude
        self.position_integral = bool(position_integral)
        self.attitude_integral = bool(attitude_integral)
        self.integral_band = None if integral_band is None else float(integral_band)
        self.position_reference = position_reference
        self.position_filter = position_filter
        self._n_prefilter = 0 if prefilter is None else prefilter.n_states
        self._n_filters = self._n_prefilter + (
            0 if position_filter is None else position_filter.n_states
        )
        self.n_states = self._n_filters + 3 * (self.position_integral + self.attitude_integral)
        self.uses_accelerometer = attitude_reference == "exact"
        # Per-world times ``t`` of shape (W, 1, 1) (the simulator stacks Radau stages as
        # worlds) reach only the soft start and the reference rate; user time signals might
        # not broadcast, so their presence turns the stacking off.
        self.accepts_world_time = (
            exploration_position is None and exploration_attitude is None and not callable(yaw_ref)
        )
        if self.uses_accelerometer and reference is None:
            raise ValueError(
                f"{where}: attitude_reference='exact' needs a reference with exact rates "
                f"(r, r_dot, r_ddot, r_dddot), e.g. ObserverReference; got reference=None"
            )

    def initial_state(self, state) -> torch.Tensor:
        """Controller state at the start of a flight, shape ``(W, n_f, n_states)``.

        ``state`` is a ``TeamState`` or the followers' tensor ``(W, n_f, 12)``; the prefilter
        starts at the current attitude with zero rate, the position filter (which needs the
        ``TeamState``) at the reference and its rates.
        """
        x = _followers_of(state)
        if self.position_filter is not None and isinstance(state, torch.Tensor):
            raise TypeError(
                "CascadeController.initial_state: the position filter starts at the reference, "
                "which needs the TeamState, got the followers' tensor only"
            )
        if x.ndim != 3 or x.shape[-1] != 12:
            raise ValueError(
                f"CascadeController.initial_state: followers must have shape "
                f"(W, n_f, 12), got {tuple(x.shape)}"
            )
        c = x.new_zeros(x.shape[:-1] + (self.n_states,))
        if self.prefilter is not None:
            c[..., : self._n_prefilter] = self.prefilter.initial_state(x[..., 6:9])
        if self.position_filter is not None:
            raw = self._raw_reference(state)
            c[..., self._n_prefilter : self._n_filters] = self.position_filter.initial_state(raw)
        return c

    def _raw_reference(self, state) -> tuple:
        """``self.reference(state)``, checked to give the four outputs where they are needed."""
        out = self.reference(state)
        if len(out) < 4 and (self.uses_accelerometer or self.position_filter is not None):
            needs = "attitude_reference='exact'" if self.uses_accelerometer else ""
            if self.position_filter is not None:
                needs += (" and " if needs else "") + "position_reference='filtered'"
            raise ValueError(
                f"CascadeController: {needs} needs the reference's jerk: reference(state) must "
                f"return (r, r_dot, r_ddot, r_dddot), got {len(out)} outputs"
            )
        return tuple(out)

    def _integrals(self, c: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(eta_p, eta_Theta)`` of the controller state (None where off)."""
        i = self._n_filters
        eta_p = c[..., i : i + 3] if self.position_integral else None
        i += 3 * self.position_integral
        eta_th = c[..., i : i + 3] if self.attitude_integral else None
        return eta_p, eta_th

    def _psi_r(self, t, like: torch.Tensor) -> torch.Tensor:
        y = self.yaw_ref(t) if callable(self.yaw_ref) else self.yaw_ref
        return torch.as_tensor(y, dtype=like.dtype, device=like.device).expand(like.shape[:-1])

    def _bound(self, name: str, like: torch.Tensor):
        v = getattr(self, name)
        if v is None:
            return None
        v = v.to(like.dtype)
        return v if v.ndim == 0 else v.expand(like.shape[:-1])

    def _command(self, t, delta_p, r_ddot, explore):
        """Virtual input before the limits, ``u_p (W, n_f, 3)``, and ``(nu, u_ff)``.

        ``t`` is a 0-dim tensor or broadcasts as ``(W, 1, 1)``; ``explore`` is the position
        exploration at ``t`` (or None).
        """
        b = self.b_p_hat.to(delta_p.dtype)
        b = b.unsqueeze(-1) if b.ndim == 1 else b
        nu = self.position_policy(delta_p)
        if explore is not None:
            nu = nu + explore
        g_e3 = torch.tensor((0.0, 0.0, GRAVITY), dtype=delta_p.dtype, device=delta_p.device)
        u_ff = (r_ddot + g_e3) / b
        u_p = u_ff + nu
        if self.soft_start is not None:
            u_h = g_e3 / b
            u_p = u_h + smoothstep(t / self.soft_start) * (u_p - u_h)
        return u_p, nu, u_ff

    def _explore(self, t, like):
        if self.exploration_position is None:
            return None
        return torch.as_tensor(
            self.exploration_position(t), dtype=like.dtype, device=like.device
        ).expand_as(like)

    def _reference_rate(self, t, delta_p, delta_p_dot, r_ddot, r_dddot, x):
        """``d Theta_r / dt`` along the motion: one central difference of the whole map
        ``(t, delta_p, r_ddot) -> Theta_r`` (command, limits, inversion; yaw reference
        included) in the direction ``(1, delta_p_dot, r_dddot)``, both ends in one batch.
        ``torch.func.jvp`` gives the same rate but costs ~3.5 ms per call in eager mode here,
        against ~0.1 ms for the map itself (D3)."""
        h = time_step_fd(x.dtype)
        W = x.shape[0]
        tt = torch.cat(((t + h).expand(W, 1, 1), (t - h).expand(W, 1, 1)))
        two = lambda a, b: torch.cat((a, b), dim=0)  # noqa: E731
        dp = two(delta_p + h * delta_p_dot, delta_p - h * delta_p_dot)
        rdd = two(r_ddot + h * r_dddot, r_ddot - h * r_dddot)
        ex = self._explore(t + h, delta_p[..., :3]), self._explore(t - h, delta_p[..., :3])
        ex = None if ex[0] is None else two(*ex)
        xx = two(x, x)
        psi = two(self._psi_r(t + h, x), self._psi_r(t - h, x))
        u_p = self._command(tt, dp, rdd, ex)[0]
        th = _attitude_reference(
            u_p,
            psi,
            self.tilt_max,
            self._bound("min_thrust", xx),
            self._bound("max_thrust", xx),
            self.limit_knee,
        ).theta_r
        return (th[:W] - th[W:]) / (2.0 * h)

    def _check_sizes(self, n_f: int) -> None:
        """The per-follower settings are for this team (a mismatch once surfaced as a
        broadcast error deep in the command)."""
        for name in ("b_p_hat", "min_thrust", "max_thrust", "yaw_ref"):
            v = getattr(self, name)
            if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[-1] not in (1, n_f):
                raise ValueError(
                    f"CascadeController: {name} has entries for {v.shape[-1]} followers, the "
                    f"team {n_f}"
                )

    def forward(self, t, state, accelerometer=None):
        """The cascade's command at time ``t`` [s] for ``state`` (a ``TeamState``).

        ``accelerometer(u_z (W, n_f, 1)) -> p_ddot (W, n_f, 3)`` [m/s^2]: the followers'
        measured acceleration under the collective ``u_z`` it is called with (the one this
        call returns; needed by ``attitude_reference="exact"``, passed by the simulator).
        Returns ``(u, ctrl_dot, signals)``: ``u (W, n_f, 4) = [u_z, u_phi, u_theta, u_psi]``
        [(rad/s)^2], the controller states' rates ``(W, n_f, n_states)`` (or None) and the
        recorded signals (the class docstring lists them).
        """
        _check_team(state, self.n_states, "CascadeController")
        self._check_sizes(state.followers.shape[-2])
        x, xi = state.followers, state.observers
        p, v, th, th_dot = x[..., 0:3], x[..., 3:6], x[..., 6:9], x[..., 9:12]
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)

        # Position channel.
        ctrl_dot = []
        r_dddot = torch.zeros_like(p)
        if self.reference is None:
            r, r_dot, r_ddot = xi[..., :3], xi[..., 3:], torch.zeros_like(p)
        else:
            out = self._raw_reference(state)
            if self.position_filter is not None:
                c = state.ctrl[..., self._n_prefilter : self._n_filters]
                position_filter_dot = self.position_filter.derivative(t, c, out)
                out = self.position_filter.output(c)
            r, r_dot, r_ddot = out[:3]
            if len(out) > 3:
                r_dddot = out[3]
        eta_p, eta_th = self._integrals(state.ctrl)
        parts_p = (p - r, v - r_dot) if eta_p is None else (p - r, v - r_dot, eta_p)
        delta_p = torch.cat(parts_p, dim=-1)
        u_p_raw, nu, u_ff = self._command(t, delta_p, r_ddot, self._explore(t, p))

        # Attitude reference (eq. (20) corrected) with limits.
        ref = _attitude_reference(
            u_p_raw,
            self._psi_r(t, x),
            self.tilt_max,
            self._bound("min_thrust", x),
            self._bound("max_thrust", x),
            self.limit_knee,
        )
        u_z = ref.u_z.unsqueeze(-1)
        p_ddot = torch.zeros_like(p)
        eta_p_dot = None
        if eta_p is not None:
            e = p - r
            if self.integral_band is not None:
                e = e / (1.0 + e.pow(2).sum(-1, keepdim=True) / self.integral_band**2)
            eta_p_dot = e
        if self.attitude_reference == "exact":
            if accelerometer is None:
                raise TypeError(
                    "CascadeController: attitude_reference='exact' needs the accelerometer "
                    "argument (the simulator passes it to controllers with uses_accelerometer)"
                )
            p_ddot = accelerometer(u_z)
            parts = (v - r_dot, p_ddot - r_ddot)
            delta_p_dot = torch.cat(parts if eta_p_dot is None else (*parts, eta_p_dot), dim=-1)
            th_ref = ref.theta_r
            th_ref_dot = self._reference_rate(t, delta_p, delta_p_dot, r_ddot, r_dddot, x)
        elif self.attitude_reference == "prefilter":
            c = state.ctrl[..., : self._n_prefilter]
            th_ref, th_ref_dot = self.prefilter.output(c)
            ctrl_dot.append(self.prefilter.derivative(c, ref.theta_r))
        else:
            th_ref, th_ref_dot = ref.theta_r, torch.zeros_like(ref.theta_r)
        if self.position_filter is not None:
            ctrl_dot.append(position_filter_dot)
        if eta_p_dot is not None:
            ctrl_dot.append(eta_p_dot)

        # Attitude channel.
        parts_th = (th - th_ref, th_dot - th_ref_dot)
        if eta_th is not None:
            parts_th = (*parts_th, eta_th)
            ctrl_dot.append(th - th_ref)
        delta_th = torch.cat(parts_th, dim=-1)
        ctrl_dot = torch.cat(ctrl_dot, dim=-1) if ctrl_dot else None
        u_th = self.attitude_policy(delta_th)
        if self.exploration_attitude is not None:
            u_th = u_th + self.exploration_attitude(t)
        u = torch.cat((u_z, u_th), dim=-1)
        signals = {
            "measured": x,
            "r": r,
            "r_dot": r_dot,
            "r_ddot": r_ddot,
            "u_p": ref.u_p,
            "u_p_raw": u_p_raw,
            "u_ff": u_ff,
            "nu": nu,
            "u_z": u_z,
            "p_ddot": p_ddot,
            "theta_ref": th_ref,
            "theta_ref_dot": th_ref_dot,
            "theta_ref_raw": ref.theta_r,
            "delta_p": delta_p,
            "delta_theta": delta_th,
            "u_theta": u_th,
            "thrust_limited": ref.saturated[..., 0:1],
            "tilt_limited": ref.saturated[..., 1:2],
        }
        return u, ctrl_dot, signals


class HoverAttitudeController(nn.Module):
    """Attitude-channel data collection: constant thrust, attitude loop only.

    The rotational dynamics do not depend on the translational state, so the attitude
    channel can be excited alone: ``u = [u_z_hover, u_Theta]`` with
    ``u_Theta = attitude_policy(delta_Theta) + exploration_attitude(t)`` and
    ``delta_Theta = [Theta - Theta_ref; Theta_dot]`` for a constant reference (zero rate).

    Parameters
    ----------
    attitude_policy : callable
        ``delta_Theta (W, n_f, 6) -> u_Theta (W, n_f, 3)`` (9 with ``integral``).
    u_z_hover : float or torch.Tensor broadcastable to (W, n_f)
        Constant collective command (e.g. ``g / b_p``, units of ``u_z``).
    exploration_attitude : callable or None
        ``t -> (W, n_f, 3)`` (or broadcastable) added to ``u_Theta``.
    attitude_ref : float or torch.Tensor broadcastable to (W, n_f, 3)
        Constant attitude reference [rad]; default 0.

    integral : bool
        Integral action (D38): ``delta_Theta = [Theta - Theta_ref; Theta_dot; eta]`` with
        ``eta = int (Theta - Theta_ref) dt`` as 3 controller states (``n_states = 3``; else 0).

    Signals: ``measured`` (12: the vehicle state as the controller received it),
    ``delta_theta`` (6 or 9), ``u_theta`` (3), ``theta_ref`` (3), ``u_z`` (1).
    """

    def __init__(
        self,
        attitude_policy: Callable[[torch.Tensor], torch.Tensor],
        u_z_hover: float | torch.Tensor,
        exploration_attitude: TimeSignal | None = None,
        attitude_ref: float | torch.Tensor = 0.0,
        integral: bool = False,
    ):
        super().__init__()
        where = "HoverAttitudeController"
        if not callable(attitude_policy):
            raise TypeError(
                f"{where}: attitude_policy must be callable, got {type(attitude_policy).__name__}"
            )
        _check_callable("exploration_attitude", exploration_attitude, where)
        uz = (
            torch.as_tensor(u_z_hover, dtype=torch.float64)
            if not isinstance(u_z_hover, torch.Tensor)
            else u_z_hover.detach().clone()
        )
        if uz.ndim > 2 or not bool(torch.isfinite(uz).all()) or not bool((uz >= 0).all()):
            raise ValueError(
                f"{where}: u_z_hover must be finite, >= 0 and broadcast to (W, n_f), "
                f"got {u_z_hover!r}"
            )
        ref = (
            torch.as_tensor(attitude_ref, dtype=torch.float64)
            if not isinstance(attitude_ref, torch.Tensor)
            else attitude_ref.detach().clone()
        )
        if (
            ref.ndim > 3
            or (ref.ndim >= 1 and ref.shape[-1] not in (1, 3))
            or not bool(torch.isfinite(ref).all())
        ):
            raise ValueError(
                f"{where}: attitude_ref must be finite and broadcast to (W, n_f, 3), "
                f"got shape {tuple(ref.shape)}"
            )
        self.attitude_policy = attitude_policy
        self.exploration_attitude = exploration_attitude
        self.register_buffer("u_z_hover", uz)
        self.register_buffer("attitude_ref", ref)
        self.n_states = 3 if integral else 0

    def initial_state(self, state) -> torch.Tensor:
        """Controller state at the start, zeros of shape ``(W, n_f, n_states)``."""
        x = _followers_of(state)
        return x.new_zeros(x.shape[:-1] + (self.n_states,))

    def forward(self, t, state):
        x = state.followers
        if x.ndim != 3 or x.shape[-1] != 12:
            raise ValueError(
                f"HoverAttitudeController: state.followers must have shape (W, n_f, 12), "
                f"got {tuple(x.shape)}"
            )
        if self.n_states and state.ctrl.shape != x.shape[:-1] + (3,):
            raise ValueError(
                f"HoverAttitudeController: state.ctrl must have shape "
                f"{tuple(x.shape[:-1]) + (3,)} (the attitude integral), got "
                f"{tuple(state.ctrl.shape)}"
            )
        th, th_dot = x[..., 6:9], x[..., 9:12]
        th_ref = self.attitude_ref.to(x.dtype).expand_as(th)
        parts = (th - th_ref, th_dot) if not self.n_states else (th - th_ref, th_dot, state.ctrl)
        delta_th = torch.cat(parts, dim=-1)
        u_th = self.attitude_policy(delta_th)
        if self.exploration_attitude is not None:
            u_th = u_th + self.exploration_attitude(t)
        u_z = self.u_z_hover.to(x.dtype).expand(x.shape[:-1]).unsqueeze(-1)
        u = torch.cat((u_z, u_th), dim=-1)
        ctrl_dot = th - th_ref if self.n_states else None
        return (
            u,
            ctrl_dot,
            {
                "measured": x,
                "delta_theta": delta_th,
                "u_theta": u_th,
                "theta_ref": th_ref,
                "u_z": u_z,
            },
        )
