"""Attitude reference of the cascade (eq. (20), corrected) and the position reference.

* :func:`attitude_reference` -- the exact inverse of the thrust direction
  ``R_IB(phi_r, theta_r, psi_r) e3 = u_p / |u_p|`` for a given yaw reference, with thrust
  positivity, a thrust bound and a tilt limit (smooth by default, D6 of
  ``docs/paper-deviations.md``).
* :class:`ObserverReference` -- each follower's containment-observer state and its exact
  time derivatives, the position channel's reference ``r`` (D3).

Batched over ``(W, n_f)``, composable with :mod:`torch.func` (no ``.item()``, no branching
on tensor values): the closed loop is differentiated by the Rosenbrock integrators.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from torchcontain.checks import is_real
from torchcontain.sim.observer import coupling_matrix
from torchcontain.sim.params import GRAVITY
from torchcontain.sim.state import exogenous_sharing

__all__ = [
    "DEFAULT_LIMIT_KNEE",
    "DEFAULT_MAX_THRUST_FRACTION",
    "DEFAULT_MIN_THRUST_FRACTION",
    "DEFAULT_TILT_MAX",
    "AttitudeReference",
    "ObserverReference",
    "attitude_reference",
    "time_step_fd",
]

#: Default tilt limit [rad] (45 deg): the largest angle allowed between ``u_p`` and ``e3``.
#: At hover thrust it allows a horizontal acceleration of ``g``, twice the largest leader
#: acceleration of the paper's example (``5 sin(.)`` in x), so the limit is only active
#: during the initial transient, where it prevents the flips of the unlimited cascade (three of
#: the four followers flip within 0.5 s at the paper's initial conditions without limits).
DEFAULT_TILT_MAX = math.pi / 4.0

#: Default minimum vertical virtual input, as a fraction of the hover value ``g / b_p``.
#: 10 % of hover: a follower that must descend may fall at up to 0.9 g but never commands
#: a thrust vector pointing down (which makes ``theta_r`` jump to ~180 deg).
DEFAULT_MIN_THRUST_FRACTION = 0.1

#: Default upper bound of ``|u_p|`` as a fraction of hover: a thrust-to-weight ratio of 2,
#: typical of small quadrotors (D6). Without it the feedforward of the observers' start-up
#: transient (hundreds of m/s^2) commands unbounded thrust.
DEFAULT_MAX_THRUST_FRACTION = 2.0

#: Default knee of the smooth limits: each limit is exact up to 80 % of its value (D6).
DEFAULT_LIMIT_KNEE = 0.8


# --------------------------------------------------------------------------------------
# Attitude reference (eq. (20), corrected)
# --------------------------------------------------------------------------------------


class AttitudeReference(NamedTuple):
    """Result of :func:`attitude_reference`.

    Attributes
    ----------
    theta_r : torch.Tensor, shape (..., 3)
        Attitude reference ``[phi_r, theta_r, psi_r]`` [rad]; ``phi_r`` in ``[-pi/2, pi/2]``,
        ``theta_r`` in ``(-pi, pi]`` (in ``(-tilt_max, tilt_max)`` when limits are on).
    u_z : torch.Tensor, shape (...,)
        Collective thrust command ``|u_p|`` (per unit ``b_p``; same units as ``u_p``).
    u_p : torch.Tensor, shape (..., 3)
        The virtual input after the limits (thrust positivity, thrust bound, tilt);
        ``u_z R e3 = u_p``.
    saturated : torch.Tensor, shape (..., 2)
        0/1 flags (dtype of ``u_p``): ``[..., 0]`` a limit of the vertical part (lower or
        upper) was active, ``[..., 1]`` the horizontal part was limited (the tilt limit, or the
        room ``sqrt(max_thrust^2 - u_p,z^2)`` the thrust bound leaves); with smooth limits
        (``knee``) a flag marks the region beyond the knee.
    """

    theta_r: torch.Tensor
    u_z: torch.Tensor
    u_p: torch.Tensor
    saturated: torch.Tensor


def _check_limits(
    tilt_max, min_thrust, where: str, max_thrust=None, knee=None, knee_name: str = "knee"
) -> None:
    if tilt_max is not None:
        if not is_real(tilt_max):
            raise TypeError(
                f"{where}: tilt_max must be a float in (0, pi/2) rad or None, "
                f"got {type(tilt_max).__name__}"
            )
        if not (0.0 < float(tilt_max) < math.pi / 2):
            raise ValueError(f"{where}: tilt_max must lie in (0, pi/2) rad, got {tilt_max!r}")
        if min_thrust is None:
            raise ValueError(
                f"{where}: the tilt limit needs a positive min_thrust (the allowed "
                f"horizontal part is tan(tilt_max) * u_p,z), got min_thrust=None"
            )
    if min_thrust is not None:
        m = torch.as_tensor(min_thrust)
        if m.is_complex() or not (m.is_floating_point() or m.dtype in (torch.int32, torch.int64)):
            raise TypeError(f"{where}: min_thrust must be a real number or tensor, got {m.dtype}")
        if not bool(torch.isfinite(m).all()) or not bool((m > 0).all()):
            raise ValueError(
                f"{where}: min_thrust must be finite and > 0 (or None to disable "
                f"thrust positivity), got {min_thrust!r}"
            )
    if max_thrust is not None:
        M = torch.as_tensor(max_thrust, dtype=torch.float64)
        if not bool(torch.isfinite(M).all()) or not bool((M > 0).all()):
            raise ValueError(
                f"{where}: max_thrust must be finite and > 0 (or None), got {max_thrust!r}"
            )
        if min_thrust is not None and not bool(
            (M > torch.as_tensor(min_thrust, dtype=torch.float64)).all()
        ):
            raise ValueError(
                f"{where}: max_thrust must exceed min_thrust, got max_thrust={max_thrust!r}, "
                f"min_thrust={min_thrust!r}"
            )
    if knee is not None and not (is_real(knee) and 0.0 < knee < 1.0):
        raise ValueError(f"{where}: {knee_name} must lie in (0, 1) or be None, got {knee!r}")


#: Order ``n`` of the soft limits' knee function ``s (1 + s^n)^(-1/n)``: C^n at the knee.
KNEE_ORDER = 6
assert KNEE_ORDER % 2 == 0  # _knee is finite for negative s only for an even order


def _knee(s: torch.Tensor) -> torch.Tensor:
    """``s (1 + s^n)^(-1/n)`` for ``s >= 0``: ``s - s^(n+1) / n + ...``, so it leaves the identity
    with its first ``n`` derivatives continuous, is increasing and tends to 1. (A tanh knee is
    only C^2: its third derivative jumps, and a stiffly accurate integrator then drops to low
    order at every knee crossing, D6.) The callers select it where ``s > 0`` by ``torch.where``;
    elsewhere it is finite for finite ``s`` (``n`` even), so no clamp is needed in the forward
    mode the integrators differentiate in (under reverse-mode autograd an unselected branch
    that overflows, ``|u_p|`` beyond ~1e50, would give NaN gradients)."""
    s2 = s * s
    # s^6 by products and the root as exp(log1p): 2.3x cheaper than two pows in float64 on the
    # CPU (the knees were the largest part of the rates' arithmetic), equal to ~1 ulp.
    sn = s2 * s2 * s2 if KNEE_ORDER == 6 else s.pow(KNEE_ORDER)
    return s * torch.exp(torch.log1p(sn) * (-1.0 / KNEE_ORDER))


def _upper(x: torch.Tensor, limit, knee: float | None):
    """``min(x, limit)``, or with ``knee`` the smooth version: ``x`` up to ``knee * limit``, then
    ``k + (limit - k) _knee((x - k) / (limit - k))`` (C^6 at the knee ``k``; approaches
    ``limit`` from below). Returns ``(y, active)``."""
    if knee is None:
        return torch.minimum(x, limit), x > limit
    k = knee * limit
    w = limit - k
    on = x > k
    return torch.where(on, k + w * _knee((x - k) / w), x), on


def _lower(x: torch.Tensor, limit, knee: float | None):
    """``max(x, limit)`` (``limit > 0``), or its soft version mirrored about the knee
    ``limit / knee``. Returns ``(y, active)``."""
    if knee is None:
        return torch.maximum(x, limit), x < limit
    k = limit / knee
    w = k - limit
    on = x < k
    return torch.where(on, k - w * _knee((k - x) / w), x), on


def _attitude_reference(
    u_p: torch.Tensor, psi_r, tilt_max, min_thrust, max_thrust=None, knee: float | None = None
) -> AttitudeReference:
    """:func:`attitude_reference` without argument validation (for the hot path)."""
    ux, uy, uz = u_p.unbind(-1)
    kw = dict(dtype=u_p.dtype, device=u_p.device)
    zero = torch.zeros_like(uz)
    one = torch.ones_like(uz)  # the placeholder of the double wheres below
    thrust_limited = None
    if min_thrust is not None:
        uz, thrust_limited = _lower(uz, torch.as_tensor(min_thrust, **kw), knee)
    if max_thrust is not None:
        # Vertical priority: the vertical part may use the whole bound M (a follower that
        # must brake a fall or carry more mass than nominal needs it); the horizontal part
        # gets what the tilt limit and |u_p| <= M leave (D6).
        M = torch.as_tensor(max_thrust, **kw)
        uz, hi = _upper(uz, M, knee)
        thrust_limited = hi if thrust_limited is None else thrust_limited | hi
    h2 = ux * ux + uy * uy
    pos = h2 > 0
    # Double-where: the sqrt is only differentiated where |h| > 0, so hover has finite rates.
    h_norm = torch.where(pos, torch.sqrt(torch.where(pos, h2, one)), zero)
    h_lim, over = h_norm, None
    if tilt_max is not None:
        # The tilt angle (between u_p and e3) of the (limited) vertical part, limited.
        tau = torch.atan2(h_norm, uz)
        tau_lim, over = _upper(tau, torch.as_tensor(tilt_max, **kw), knee)
        h_lim = torch.where(over, torch.tan(tau_lim) * uz, h_norm)
    if max_thrust is not None:
        d = M * M - uz * uz
        dpos = d > 0
        # At uz = M (a hard bound, or a soft one in rounding) no room is left: h = 0 there,
        # and the soft limit is evaluated on a safe placeholder so no NaN is formed.
        room = torch.sqrt(torch.where(dpos, d, one))
        h_soft, over_m = _upper(h_lim, room, knee)
        h_lim = torch.where(dpos, h_soft, zero)
        over = over_m | ~dpos if over is None else over | over_m | ~dpos
    if tilt_max is not None or max_thrust is not None:
        scale = torch.where(over & pos, h_lim / torch.where(pos, h_norm, one), one)
        ux, uy = ux * scale, uy * scale
        tilt_limited = over.to(u_p.dtype)
    else:
        tilt_limited = zero
    thrust_limited = zero if thrust_limited is None else thrust_limited.to(u_p.dtype)
    u_lim = torch.stack((ux, uy, uz), dim=-1)
    u_z = torch.linalg.vector_norm(u_lim, dim=-1)
    psi = torch.as_tensor(psi_r, dtype=u_p.dtype, device=u_p.device).expand_as(u_z)
    c_psi, s_psi = torch.cos(psi), torch.sin(psi)
    # n' = Rz(psi)^T u = u_z [c_phi s_theta, -s_phi, c_phi c_theta]; atan2 needs no
    # normalisation and is better conditioned than asin near |phi| = 90 deg.
    a = c_psi * ux + s_psi * uy  # u_z c_phi s_theta
    b = s_psi * ux - c_psi * uy  # u_z s_phi
    phi = torch.atan2(b, torch.sqrt(a * a + uz * uz))  # c_phi >= 0 branch
    theta = torch.atan2(a, uz)
    theta_r = torch.stack((phi, theta, psi), dim=-1)
    return AttitudeReference(theta_r, u_z, u_lim, torch.stack((thrust_limited, tilt_limited), -1))


def attitude_reference(
    u_p: torch.Tensor,
    psi_r: torch.Tensor | float = 0.0,
    tilt_max: float | None = DEFAULT_TILT_MAX,
    min_thrust: torch.Tensor | float | None = DEFAULT_MIN_THRUST_FRACTION * GRAVITY,
    max_thrust: torch.Tensor | float | None = None,
    knee: float | None = None,
) -> AttitudeReference:
    """Attitude reference and thrust from the virtual input: the exact inverse of eq. (2).

    Solves ``u_z R_IB(phi_r, theta_r, psi_r) e3 = u_p`` for ``(phi_r, theta_r, u_z)`` at the
    given yaw reference ``psi_r``, with ``R_IB = Rz(psi) Ry(theta) Rx(phi)``. With
    ``n' = Rz(psi_r)^T u_p / |u_p| = [c_phi s_theta, -s_phi, c_phi c_theta]``::

        phi_r   = asin(s_psi n_x - c_psi n_y)      (computed as an atan2, same value)
        theta_r = atan2(c_psi n_x + s_psi n_y, n_z)
        u_z     = |u_p|

    Corrections to the paper's eq. (20) (P1, P2 of docs/paper-deviations.md):

    * eq. (20) uses the *current* angles ``phi_i, theta_i, psi_i`` where the *reference*
      angles belong (it is then an implicit equation; the true reference is its fixed
      point, which this function returns in closed form);
    * it divides by ``cos psi`` and ``cos phi`` (singular at ``psi = +-90 deg``); the
      closed form above has no such singularity;
    * ``u_z = u_p^z / (cos theta cos phi)`` with current angles is the thrust only once the
      attitude is reached; the exact inverse gives ``u_z = |u_p|``;
    * the second row of eq. (2) it inverts has a misprint (``cos psi sin psi`` for
      ``sin phi cos psi``).

    Limits (applied *before* the inversion, in this order; without them three of
    the four followers flip at the paper's initial conditions):

    1. thrust positivity: ``u_p,z <- max(u_p,z, min_thrust)``;
    2. thrust bound (optional): ``u_p,z <- min(u_p,z, max_thrust)``;
    3. tilt limit: if the angle between ``u_p`` and ``e3`` exceeds ``tilt_max``, the
       horizontal part is scaled down to ``tan(tilt_max) u_p,z``;
    4. with a thrust bound, the horizontal part is further scaled down to
       ``sqrt(max_thrust^2 - u_p,z^2)``. The vertical part is kept (altitude control has
       priority over horizontal motion), and ``|u_p| <= max_thrust``.

    Parameters
    ----------
    u_p : torch.Tensor, shape (..., 3)
        Virtual input of eq. (2) (commanded acceleration divided by ``b_p``).
    psi_r : float or torch.Tensor broadcastable to ``u_p.shape[:-1]``
        Yaw reference [rad].
    tilt_max : float or None
        Tilt limit [rad], in ``(0, pi/2)``; default :data:`DEFAULT_TILT_MAX` (45 deg).
        ``None`` disables it (requires ``min_thrust=None`` too to be paper-literal).
    min_thrust : float, torch.Tensor or None
        Lower bound on ``u_p,z`` (units of ``u_p``), > 0. Default ``0.1 g`` (10 % of hover
        at ``b_p = 1``, the paper's value); for other ``b_p`` use ``0.1 g / b_p``. ``None``
        disables it (paper-literal; then ``u_p,z < 0`` gives ``|theta_r| > 90 deg`` and
        ``u_p = 0`` gives NaN).
    max_thrust : float, torch.Tensor or None
        Upper bound on ``|u_p|`` (units of ``u_p``), > ``min_thrust``; ``None`` (default): none.
        The vertical part may use all of it; the horizontal part gets the rest (step 4).
    knee : float in (0, 1) or None
        ``None`` (default): hard limits (``min``/``max``, kinks at the limits). A number: each
        limit is C6-smooth (:data:`KNEE_ORDER`), exact below ``knee`` times an upper limit
        (above ``limit / knee`` for the lower one) and approaching the limit asymptotically
        beyond (D6); the flags then mark the smooth region.

    Returns
    -------
    AttitudeReference
        ``(theta_r (..., 3), u_z (...,), u_p limited (..., 3), saturated (..., 2))``.

    Notes
    -----
    Piecewise smooth in ``u_p`` (``torch.maximum``/``torch.where``, no Python branching on
    values), so ``torch.func.jacfwd`` through it is finite everywhere, hover included.
    """
    if not isinstance(u_p, torch.Tensor):
        raise TypeError(f"attitude_reference: u_p must be a torch.Tensor, got {type(u_p).__name__}")
    if u_p.ndim < 1 or u_p.shape[-1] != 3:
        raise ValueError(
            f"attitude_reference: u_p must have shape (..., 3), got {tuple(u_p.shape)}"
        )
    if not u_p.is_floating_point():
        raise TypeError(f"attitude_reference: u_p must be floating point, got {u_p.dtype}")
    _check_limits(tilt_max, min_thrust, "attitude_reference", max_thrust, knee)
    psi_t = torch.as_tensor(psi_r, dtype=u_p.dtype, device=u_p.device)
    for name, v in (("psi_r", psi_t), ("min_thrust", min_thrust), ("max_thrust", max_thrust)):
        if isinstance(v, torch.Tensor):  # per-vehicle values: one per u_p, never more
            _check_batch(name, v.shape, u_p.shape[:-1])
    return _attitude_reference(u_p, psi_t, tilt_max, min_thrust, max_thrust, knee)


def _check_batch(name: str, shape, batch) -> None:
    """A ``ValueError`` unless ``shape`` broadcasts to ``batch`` without enlarging it."""
    try:
        out = torch.broadcast_shapes(shape, batch)
    except RuntimeError:
        raise ValueError(
            f"attitude_reference: {name} must broadcast to {tuple(batch)}, got shape {tuple(shape)}"
        ) from None
    if out != batch:
        raise ValueError(
            f"attitude_reference: {name} of shape {tuple(shape)} would enlarge the batch shape "
            f"{tuple(batch)} of u_p"
        )


def time_step_fd(dtype: torch.dtype) -> float:
    """Step [s] of the central differences along the motion: ``0.1 s * eps^(1/3)``.

    The signals differentiated this way change on time scales of >= 0.1 s, so the
    truncation and the rounding error are both ~``eps^(2/3)`` relative (6e-7 s in float64;
    5e-4 s in float32). Measured in float64 against ``torch.func.jvp`` of the reference map:
    1.4e-10 rad/s on a rate of 1.2 rad/s (rounding grows with ``|u_p|``).
    """
    return 0.1 * torch.finfo(dtype).eps ** (1.0 / 3.0)


def _blocks_equal(v: torch.Tensor, n: int) -> bool:
    """Whether ``v`` (W, ...) is ``W / n`` copies of its first ``n`` rows."""
    return bool((v.unflatten(0, (-1, n)) == v[:n]).all())


class ObserverReference:
    """Each follower's position reference from its containment observer, with exact rates.

    ``r = p_hat_r`` and its first three time derivatives along the observer dynamics (7)
    and the leader dynamics (4). The leader state is ``[p; v]`` by definition, so
    ``f_l(zeta)[:3] = zeta[3:]``, and ``eps`` is linear in its arguments; hence, with
    ``xi_dot = f_l(xi) + rho eps(xi, zeta)``, ``zeta_dot = f_l(zeta)``::

        r_dot   = xi_dot[:3]
        r_ddot  = xi_ddot[:3]  = xi_dot[3:] + rho eps(xi_dot, zeta_dot)[:3]
        r_dddot = xi_dddot[:3] = xi_ddot[3:] + rho eps(xi_ddot, zeta_ddot)[:3]
        xi_ddot = Df_l(xi) xi_dot + rho eps(xi_dot, zeta_dot),  zeta_ddot = Df_l(zeta) zeta_dot

    The directional derivatives ``Df_l(.) .`` are central differences of ``f_l`` (any
    callable; step :func:`time_step_fd`): ``torch.func.jvp`` gives the same numbers but costs
    ~1.4 ms per call in eager mode here, against ~30 us for ``f_l`` itself (D3). Everything
    uses the follower's own observer, its neighbours' observers and the leaders it hears:
    nothing of the vehicle. Using ``r_dot`` rather than ``v_hat_r`` makes the position error
    channel exactly linear; ``r_dddot`` enters the exact attitude-reference rate.

    Parameters
    ----------
    sim : TeamSimulator (or any object with ``leader_dynamics``, ``A``, ``pinning`` and
        ``observer_gain``: one graph for every world, no packet loss; a simulator's
        ``observer_coupling(W)`` gives per-world graphs and packet loss)
    """

    def __init__(self, sim):
        self.sim = sim

    def __call__(self, state):
        """``(r, r_dot, r_ddot, r_dddot)``, each ``(W, n_f, 3)`` [m, m/s, m/s^2, m/s^3]."""
        xi, zeta = state.observers, state.leaders
        # An implicit step evaluates the same leaders and observers many times over
        # (torchcontain.sim.state.shared_exogenous): compute them once and copy or reuse the
        # result, after checking that the inputs are what was declared (a few comparisons
        # against ~60 operations). The result may be shared: do not modify it in place.
        # A batch that is the first rows of the one kept reuses those rows (a Radau step's
        # first Newton call stacks the step's start after its three stages, the others not).
        W = xi.shape[0]
        k, memo = exogenous_sharing(W)
        key = ("observer_reference", id(self))
        if memo is not None and key in memo:
            xi0, zeta0, out = memo[key]
            if xi0.shape[0] >= W and torch.equal(xi, xi0[:W]) and torch.equal(zeta, zeta0[:W]):
                return out if xi0.shape[0] == W else tuple(o[:W] for o in out)
        n = W // k
        if k > 1 and _blocks_equal(xi, n) and _blocks_equal(zeta, n):
            out = tuple(o.repeat(k, 1, 1) for o in self._rates(xi[:n], zeta[:n]))
        else:
            out = self._rates(xi, zeta)
        if memo is not None:
            memo[key] = (xi, zeta, out)
        return out

    def _rates(self, xi, zeta):
        sim = self.sim
        f = sim.leader_dynamics
        W, n_l = xi.shape[0], zeta.shape[-2]
        # On z = [zeta; xi]: L z = rho eps (coupling_matrix), c the values held from lost
        # packets (constant over the step, so only in xi_dot).
        if hasattr(sim, "observer_coupling"):
            L, c = sim.observer_coupling(W)
        else:
            L, c = coupling_matrix(sim.A, sim.pinning, sim.observer_gain), None
        z = torch.cat((zeta, xi), dim=-2)
        fz = f(z)
        e0 = L @ z if c is None else L @ z + c
        xi_dot = fz[..., n_l:, :] + e0
        z_dot = torch.cat((fz[..., :n_l, :], xi_dot), dim=-2)
        h = time_step_fd(z.dtype)
        ends = f(torch.stack((z + h * z_dot, z - h * z_dot)))
        df = (ends[0] - ends[1]) / (2.0 * h)  # Df_l(z) z_dot
        e1 = L @ z_dot
        xi_ddot = df[..., n_l:, :] + e1
        z_ddot = torch.cat((df[..., :n_l, :], xi_ddot), dim=-2)
        r_ddot = xi_dot[..., 3:] + e1[..., :3]
        r_dddot = xi_ddot[..., 3:] + (L @ z_ddot)[..., :3]
        return xi[..., :3], xi_dot[..., :3], r_ddot, r_dddot
