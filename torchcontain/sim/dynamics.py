"""Rigid-body model of the quadrotor followers (eq. (1)/(3) of the paper).

State ``x = [p, v, Theta, Theta_dot]`` (12), commands ``u = [u_z, u_phi, u_theta, u_psi]``
(4), both batch-first with any batch shape ``...`` (typically ``(W, n_f)``). Units SI,
angles in rad, commands in (rad/s)^2. ``docs/conventions.md`` is the contract.

Model (conventions.md; ``docs/paper-deviations.md`` P1, P6 and "Rotor map")::

    m p_ddot       = k_omega u_z R_IB(Theta) e3 - m g e3 + d_p
    J Theta_ddot   = -C(Theta, Theta_dot) Theta_dot + b_Theta u_Theta + d_Theta
    C(Theta, Theta_dot) = S(Theta_dot) J,   so  C Theta_dot = Theta_dot x (J Theta_dot)

The hot path (:func:`follower_rhs`) is written component by component with a handful
of fused elementwise operations: no 3x3 matrices are formed, so ``torch.compile`` turns a
whole RK4 step into one or two vectorised loops. :func:`rotation_matrix` and
:func:`coriolis_matrix` build the matrices explicitly for analysis and tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from torchcontain.sim.params import GRAVITY, QuadrotorParams

__all__ = [
    "ALLOCATION",
    "ALLOCATION_INV",
    "FollowerCoefficients",
    "apply_rotor_limits",
    "attitude_trig",
    "commands_to_rotor_speeds_sq",
    "coriolis_matrix",
    "follower_accelerations",
    "follower_coefficients",
    "follower_rhs",
    "follower_rhs_components",
    "follower_rk4_step",
    "rotation_matrix",
    "rotor_speeds_sq_to_commands",
    "skew",
    "thrust_acceleration",
    "thrust_direction",
]

#: Rotor map ``u = ALLOCATION @ w2`` with ``w2 = (omega_1^2, ..., omega_4^2)``:
#: ``u_z = w1+w2+w3+w4, u_phi = w2-w4, u_theta = w1-w3, u_psi = w1-w2+w3-w4``
#: (the paper's definitions of the commands; its torque formulas swap the roll/pitch pairs,
#: ``tau_x`` with ``w1 - w3``; we take the command definitions and ``tau = b_Theta u_Theta``,
#: ``docs/paper-deviations.md``, D8).
ALLOCATION = torch.tensor(
    [[1.0, 1.0, 1.0, 1.0], [0.0, 1.0, 0.0, -1.0], [1.0, 0.0, -1.0, 0.0], [1.0, -1.0, 1.0, -1.0]],
    dtype=torch.float64,
)
#: Exact inverse of :data:`ALLOCATION` (entries are multiples of 1/4).
ALLOCATION_INV = torch.tensor(
    [
        [0.25, 0.0, 0.5, 0.25],
        [0.25, 0.5, 0.0, -0.25],
        [0.25, 0.0, -0.5, 0.25],
        [0.25, -0.5, 0.0, -0.25],
    ],
    dtype=torch.float64,
)


def _check_last(name: str, x: torch.Tensor, n: int, fn: str) -> None:
    if not torch.is_tensor(x):
        raise TypeError(f"{fn}: {name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{fn}: {name} must have shape (..., {n}), got {tuple(x.shape)}")


# ---------------------------------------------------------------------- kinematics
def rotation_matrix(Theta: torch.Tensor) -> torch.Tensor:
    """Body-to-inertial rotation ``R_IB = Rz(psi) Ry(theta) Rx(phi)``.

    Parameters
    ----------
    Theta : torch.Tensor, shape (..., 3)
        z-y-x Euler angles ``(phi, theta, psi)`` [rad].

    Returns
    -------
    torch.Tensor, shape (..., 3, 3)
    """
    _check_last("Theta", Theta, 3, "rotation_matrix")
    phi, theta, psi = Theta.unbind(-1)
    sf, cf = torch.sin(phi), torch.cos(phi)
    st, ct = torch.sin(theta), torch.cos(theta)
    ss, cs = torch.sin(psi), torch.cos(psi)
    rows = (
        (cs * ct, cs * st * sf - ss * cf, cs * st * cf + ss * sf),
        (ss * ct, ss * st * sf + cs * cf, ss * st * cf - cs * sf),
        (-st, ct * sf, ct * cf),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def thrust_direction(Theta: torch.Tensor) -> torch.Tensor:
    """Body z axis in the inertial frame, ``R_IB(Theta) e3``, shape (..., 3).

    Eq. (2) of the paper with its second row corrected to
    ``cos phi sin theta sin psi - sin phi cos psi`` (``docs/paper-deviations.md`` P1).
    """
    _check_last("Theta", Theta, 3, "thrust_direction")
    phi, theta, psi = Theta.unbind(-1)
    sf, cf = torch.sin(phi), torch.cos(phi)
    st, ct = torch.sin(theta), torch.cos(theta)
    ss, cs = torch.sin(psi), torch.cos(psi)
    return torch.stack((cs * st * cf + ss * sf, ss * st * cf - cs * sf, ct * cf), dim=-1)


def skew(a: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``S(a)`` with ``S(a) b = a x b``; (..., 3) -> (..., 3, 3)."""
    _check_last("a", a, 3, "skew")
    x, y, z = a.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        (torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)),
        dim=-2,
    )


def coriolis_matrix(Theta: torch.Tensor, Theta_dot: torch.Tensor, J: torch.Tensor) -> torch.Tensor:
    """Coriolis/gyroscopic matrix ``C(Theta, Theta_dot) = S(Theta_dot) J``.

    The form is Euler's gyroscopic term ``omega x (J omega)`` with the Euler-angle rates
    taken as body rates, i.e. the near-hover quadrotor model of S. Bouabdallah and
    R. Siegwart, "Full control of a quadrotor", IROS 2007 (reference [17]-style models,
    consistent with the paper's constant diagonal ``J``). So
    ``C Theta_dot = Theta_dot x (J Theta_dot)`` and ``Theta_dot^T C Theta_dot = 0``: the
    term does no work and rotational kinetic energy is conserved without torques.
    In this form ``C`` does not depend on ``Theta``; the argument is kept for the paper's
    signature ``C(Theta, Theta_dot)``.

    Parameters
    ----------
    Theta, Theta_dot : torch.Tensor, shape (..., 3)
        Euler angles [rad] and their rates [rad/s].
    J : torch.Tensor, shape (..., 3)
        Diagonal inertia [kg m^2].

    Returns
    -------
    torch.Tensor, shape (..., 3, 3)
        ``C`` [kg m^2 / s].
    """
    _check_last("Theta", Theta, 3, "coriolis_matrix")
    _check_last("Theta_dot", Theta_dot, 3, "coriolis_matrix")
    _check_last("J", J, 3, "coriolis_matrix")
    # S(w) diag(J): scale column k by J_k.
    return skew(Theta_dot) * J.unsqueeze(-2)


# ---------------------------------------------------------------------- rotor map
def commands_to_rotor_speeds_sq(u: torch.Tensor) -> torch.Tensor:
    """``w2 = ALLOCATION^-1 u`` (no clamping; entries may be negative), (..., 4) -> (..., 4)."""
    _check_last("u", u, 4, "commands_to_rotor_speeds_sq")
    return _w2_from_u(*u.unbind(-1))


def rotor_speeds_sq_to_commands(w2: torch.Tensor) -> torch.Tensor:
    """``u = ALLOCATION w2``, (..., 4) -> (..., 4)."""
    _check_last("w2", w2, 4, "rotor_speeds_sq_to_commands")
    return _u_from_w2(*w2.unbind(-1))


def _w2_from_u(uz, uphi, uth, upsi):
    # Closed form of ALLOCATION_INV: w1 + w3 = (u_z + u_psi)/2, w1 - w3 = u_theta, etc.
    a = 0.25 * (uz + upsi)
    b = 0.25 * (uz - upsi)
    return torch.stack((a + 0.5 * uth, b + 0.5 * uphi, a - 0.5 * uth, b - 0.5 * uphi), dim=-1)


def _u_from_w2(w1, w2, w3, w4):
    return torch.stack((w1 + w2 + w3 + w4, w2 - w4, w1 - w3, w1 - w2 + w3 - w4), dim=-1)


def apply_rotor_limits(u: torch.Tensor, w2_max: float | torch.Tensor | None = None):
    """Commands the rotors can actually produce, and whether they had to be limited.

    The commanded ``u`` is mapped to squared rotor speeds, clamped to ``[0, w2_max]``
    (rotor speeds squared are non-negative; ``w2_max=None`` means no upper limit), and
    mapped back, so ``u_applied`` is what acts on the vehicle (for a vehicle with no rotor
    limited it is ``u`` itself, bit for bit). Nothing is silently
    clipped: ``saturated`` says, per vehicle, whether any rotor was limited.

    Parameters
    ----------
    u : torch.Tensor, shape (..., 4)
        Commanded ``[u_z, u_phi, u_theta, u_psi]`` [(rad/s)^2].
    w2_max : float or torch.Tensor broadcastable to ``u.shape[:-1]``, optional
        Largest squared rotor speed [(rad/s)^2], per vehicle.

    Returns
    -------
    u_applied : torch.Tensor, shape (..., 4)
    saturated : torch.Tensor of bool, shape (...)
    """
    _check_last("u", u, 4, "apply_rotor_limits")
    w2 = _w2_from_u(*u.unbind(-1))
    if w2_max is None:
        w2c = torch.clamp(w2, min=0.0)
        saturated = (w2 < 0).any(-1)
    else:
        hi = torch.as_tensor(w2_max, dtype=u.dtype, device=u.device)
        if hi.ndim:
            hi = hi.unsqueeze(-1)
        w2c = torch.minimum(torch.clamp(w2, min=0.0), hi)
        saturated = ((w2 < 0) | (w2 > hi)).any(-1)
    # Unsaturated vehicles get their commands back bit for bit (no round trip rounding).
    return torch.where(saturated.unsqueeze(-1), _u_from_w2(*w2c.unbind(-1)), u), saturated


# ---------------------------------------------------------------------- vehicle RHS
class FollowerCoefficients(NamedTuple):
    """Per-vehicle constants of :func:`follower_rhs_components`, precomputed once.

    Each field broadcasts against the batch shape of the states: ``b_p`` and ``inv_m``
    are (...), the rest are 3-tuples of (...) tensors (x, y, z axes).
    """

    b_p: torch.Tensor  # k_omega / m
    inv_m: torch.Tensor  # 1 / m
    gyro: tuple  # ((J_y - J_z)/J_x, (J_z - J_x)/J_y, (J_x - J_y)/J_z)
    b_over_J: tuple  # b_Theta / J
    inv_J: tuple  # 1 / J


def follower_coefficients(params: QuadrotorParams) -> FollowerCoefficients:
    """Constants of the vehicle RHS from ``params`` (batch shape of ``params``)."""
    if not isinstance(params, QuadrotorParams):
        raise TypeError(f"params must be a QuadrotorParams, got {type(params).__name__}")
    Jx, Jy, Jz = params.J.unbind(-1)
    b = params.b_theta.unbind(-1)
    J = (Jx, Jy, Jz)
    return FollowerCoefficients(
        b_p=params.b_p,
        inv_m=1.0 / params.m,
        gyro=((Jy - Jz) / Jx, (Jz - Jx) / Jy, (Jx - Jy) / Jz),
        b_over_J=tuple(bi / Ji for bi, Ji in zip(b, J, strict=True)),
        inv_J=tuple(1.0 / Ji for Ji in J),
    )


def attitude_trig(x: Sequence[torch.Tensor]) -> tuple:
    """``(sin phi, cos phi, sin theta, cos theta, sin psi, cos psi)`` of the 12 unbound state
    components ``x``: what :func:`thrust_acceleration` and :func:`follower_rhs_components` read
    of the attitude, computed once where both are evaluated at one state."""
    phi, theta, psi = x[6], x[7], x[8]
    return (
        torch.sin(phi), torch.cos(phi), torch.sin(theta), torch.cos(theta),
        torch.sin(psi), torch.cos(psi),
    )  # fmt: skip


def thrust_acceleration(
    trig: Sequence[torch.Tensor],
    uz: torch.Tensor,
    d_p: Sequence[torch.Tensor] | None,
    coeffs: FollowerCoefficients,
) -> tuple:
    """``(a_x, a_y, a_z)`` [m/s^2] of eq. (1): thrust ``b_p u_z`` along the body axis, gravity and
    ``d_p / m``, for the attitude's :func:`attitude_trig` ``trig``, the collective command
    ``uz`` (the units of :func:`follower_rhs`'s ``u_applied``; ``b_p uz`` in m/s^2) and the
    disturbance force components ``d_p`` [N] (or None)."""
    sf, cf, st, ct, ss, cs = trig
    a = coeffs.b_p * uz  # thrust acceleration [m/s^2]
    ax = a * (cs * st * cf + ss * sf)
    ay = a * (ss * st * cf - cs * sf)
    az = a * (ct * cf) - GRAVITY
    if d_p is not None:
        im = coeffs.inv_m
        ax, ay, az = ax + im * d_p[0], ay + im * d_p[1], az + im * d_p[2]
    return ax, ay, az


def follower_rhs_components(
    x: Sequence[torch.Tensor],
    u: Sequence[torch.Tensor],
    d_p: Sequence[torch.Tensor] | None,
    d_theta: Sequence[torch.Tensor] | None,
    coeffs: FollowerCoefficients,
    trig: Sequence[torch.Tensor] | None = None,
) -> tuple:
    """:func:`follower_rhs` on unbound components: the fused hot path.

    ``x`` is a sequence of 12 tensors, ``u`` of 4, ``d_p``/``d_theta`` of 3 (or None for
    zero), all broadcastable with each other and with ``coeffs`` -- whatever their memory
    layout; ``trig``: :func:`attitude_trig` of ``x`` where already computed. Returns the 12
    components of ``x_dot``.
    """
    _, _, _, vx, vy, vz, _, _, _, wp, wq, wr = x
    uz, uphi, uth, upsi = u
    ax, ay, az = thrust_acceleration(attitude_trig(x) if trig is None else trig, uz, d_p, coeffs)
    gx, gy, gz = coeffs.gyro
    cx, cy, cz = coeffs.b_over_J
    # J^-1 (-w x Jw): (J_y - J_z) q r / J_x etc. (sign: -(w x Jw)_x = (J_y - J_z) q r).
    alx = gx * wq * wr + cx * uphi
    aly = gy * wr * wp + cy * uth
    alz = gz * wp * wq + cz * upsi
    if d_theta is not None:
        ix, iy, iz = coeffs.inv_J
        alx, aly, alz = alx + ix * d_theta[0], aly + iy * d_theta[1], alz + iz * d_theta[2]
    return (vx, vy, vz, ax, ay, az, wp, wq, wr, alx, aly, alz)


def _check_rhs_inputs(x, u_applied, d_p, d_theta, params, fn):
    _check_last("x", x, 12, fn)
    _check_last("u_applied", u_applied, 4, fn)
    for name, d in (("d_p", d_p), ("d_theta", d_theta)):
        if d is not None:
            _check_last(name, d, 3, fn)
    if not isinstance(params, QuadrotorParams):
        raise TypeError(f"{fn}: params must be a QuadrotorParams, got {type(params).__name__}")
    shapes = [x.shape[:-1], u_applied.shape[:-1], params.batch_shape]
    shapes += [d.shape[:-1] for d in (d_p, d_theta) if d is not None]
    try:
        torch.broadcast_shapes(*shapes)
    except RuntimeError:
        raise ValueError(
            f"{fn}: batch shapes do not broadcast: x {tuple(x.shape)}, u_applied "
            f"{tuple(u_applied.shape)}, params batch {tuple(params.batch_shape)}"
            + "".join(
                f", {n} {tuple(d.shape)}"
                for n, d in (("d_p", d_p), ("d_theta", d_theta))
                if d is not None
            )
        ) from None


def follower_rhs(
    x: torch.Tensor,
    u_applied: torch.Tensor,
    d_p: torch.Tensor | None,
    d_theta: torch.Tensor | None,
    params: QuadrotorParams,
) -> torch.Tensor:
    """Time derivative of the follower state, eq. (1).

    Parameters
    ----------
    x : torch.Tensor, shape (..., 12)
        ``[p (m), v (m/s), Theta (rad), Theta_dot (rad/s)]``.
    u_applied : torch.Tensor, shape (..., 4)
        Commands acting on the vehicle (after :func:`apply_rotor_limits`) [(rad/s)^2].
    d_p : torch.Tensor, shape (..., 3), or None
        Disturbance force, inertial frame [N].
    d_theta : torch.Tensor, shape (..., 3), or None
        Disturbance torque [N m].
    params : QuadrotorParams
        Batch shape broadcastable with ``x.shape[:-1]``.

    Returns
    -------
    torch.Tensor, shape (..., 12)
        ``[v, p_ddot, Theta_dot, Theta_ddot]``.
    """
    _check_rhs_inputs(x, u_applied, d_p, d_theta, params, "follower_rhs")
    out = follower_rhs_components(
        x.unbind(-1),
        u_applied.unbind(-1),
        None if d_p is None else d_p.unbind(-1),
        None if d_theta is None else d_theta.unbind(-1),
        follower_coefficients(params),
    )
    return torch.stack(torch.broadcast_tensors(*out), dim=-1)


def follower_accelerations(
    x: torch.Tensor,
    u_applied: torch.Tensor,
    d_p: torch.Tensor | None,
    d_theta: torch.Tensor | None,
    params: QuadrotorParams,
):
    """``(p_ddot [m/s^2], Theta_ddot [rad/s^2])``, each (..., 3); see :func:`follower_rhs`."""
    xd = follower_rhs(x, u_applied, d_p, d_theta, params)
    return xd[..., 3:6], xd[..., 9:12]


def follower_rk4_step(
    x: torch.Tensor,
    u_applied: torch.Tensor,
    d_p: torch.Tensor | None,
    d_theta: torch.Tensor | None,
    params: QuadrotorParams | FollowerCoefficients,
    h: float,
) -> torch.Tensor:
    """One classical RK4 step of size ``h`` [s] of isolated followers under held inputs.

    ``u_applied``, ``d_p`` and ``d_theta`` are held constant over the step (zero-order
    hold). Shapes as in :func:`follower_rhs`; ``params`` may also be precomputed
    :func:`follower_coefficients`.

    All four stages run on the 12 state components separately and the result is written
    *component-major*: a contiguous ``(12, ...)`` buffer returned as a ``(..., 12)`` view.
    Feeding that back in (e.g. starting from ``torch.empty(12, N).T``) keeps every load
    and store unit-stride over vehicles, which is what lets ``torch.compile`` vectorise
    the step (this layout is ~2x faster than vehicle-major at 65536 vehicles); call
    ``.contiguous()`` on the result for the vehicle-major layout.
    """
    coeffs = params if isinstance(params, FollowerCoefficients) else follower_coefficients(params)
    if not isinstance(params, FollowerCoefficients):
        _check_rhs_inputs(x, u_applied, d_p, d_theta, params, "follower_rk4_step")
    u = u_applied.unbind(-1)
    dp = None if d_p is None else d_p.unbind(-1)
    dt = None if d_theta is None else d_theta.unbind(-1)
    x0 = x.unbind(-1)
    f = lambda c: follower_rhs_components(c, u, dp, dt, coeffs)
    k1 = f(x0)
    k2 = f(tuple(a + (0.5 * h) * b for a, b in zip(x0, k1, strict=True)))
    k3 = f(tuple(a + (0.5 * h) * b for a, b in zip(x0, k2, strict=True)))
    k4 = f(tuple(a + h * b for a, b in zip(x0, k3, strict=True)))
    out = [
        a + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        for a, b1, b2, b3, b4 in zip(x0, k1, k2, k3, k4, strict=True)
    ]
    return torch.stack(torch.broadcast_tensors(*out), dim=0).movedim(0, -1)
