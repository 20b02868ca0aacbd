"""Linear test systems ``x_dot = A x + B u + D Delta``: batched simulation with RK4.

Used to generate learning data with known ground truth (the game ARE of
:mod:`torchcontain.control.game`). The behaviour input and the disturbance are arbitrary callables of
``(t, x)``; :func:`feedback_plus_signal` builds the usual ``u = K x + e(t)`` (admissible policy
plus a sum-of-sinusoids exploration, Algorithm 1, step 1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from torchcontain import paper
from torchcontain.checks import check_count
from torchcontain.sim.integrators import rk4_step
from torchcontain.sim.signals import SumOfSinusoids

__all__ = [
    "LQSystem",
    "LinearTrajectory",
    "attitude_channel",
    "f16_short_period",
    "feedback_plus_signal",
    "position_channel",
    "record",
    "simulate_linear",
]

Input = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class LinearTrajectory:
    """Samples of a simulated linear system on the uniform grid ``t_k = t0 + k dt``.

    Attributes
    ----------
    t : torch.Tensor, shape (T,)
        Sample times [s].
    x : torch.Tensor, shape (..., T, n)
        States.
    u : torch.Tensor, shape (..., T, m)
        Applied inputs at the sample times.
    Delta : torch.Tensor, shape (..., T, q)
        Applied disturbances at the sample times.
    """

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    Delta: torch.Tensor


def feedback_plus_signal(
    K: torch.Tensor | None, signal: Callable[[torch.Tensor], torch.Tensor] | None
) -> Input:
    """``(t, x) -> K x + signal(t)``; either part may be ``None`` (then it is zero).

    ``K`` has shape ``(m, n)`` or ``(..., m, n)`` broadcasting against ``x`` of shape ``(..., n)``;
    ``signal(t)`` returns ``(..., m)`` (e.g. a :class:`~torchcontain.signals.SumOfSinusoids`).
    """
    if K is None and signal is None:
        raise ValueError("feedback_plus_signal: K and signal cannot both be None")

    def fn(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        out = 0.0
        if K is not None:
            out = (K @ x.unsqueeze(-1)).squeeze(-1)
        if signal is not None:
            out = out + signal(t)
        return out

    return fn


def simulate_linear(
    A: torch.Tensor,
    B: torch.Tensor,
    D: torch.Tensor,
    x0: torch.Tensor,
    dt: float,
    n_steps: int,
    u: Input,
    Delta: Input | None = None,
    t0: float = 0.0,
) -> LinearTrajectory:
    """Integrate ``x_dot = A x + B u(t, x) + D Delta(t, x)`` with RK4 and record the samples.

    Parameters
    ----------
    A, B, D : torch.Tensor, shapes (..., n, n), (..., n, m), (..., n, q)
        System matrices (broadcast against the batch shape of ``x0``).
    x0 : torch.Tensor, shape (..., n)
        Initial states (any batch shape, e.g. ``(B_learners, episodes)``).
    dt : float
        Step [s]; the samples are recorded every step.
    n_steps : int
        Number of steps; ``T = n_steps + 1`` samples are returned.
    u, Delta : callable ``(t, x) -> (..., m)`` / ``(..., q)``
        Input and disturbance, evaluated inside the RK4 stages (continuous-time feedback);
        ``Delta=None`` means no disturbance.
    t0 : float
        Initial time [s].
    """
    if x0.shape[-1] != A.shape[-1] or A.shape[-1] != A.shape[-2]:
        raise ValueError(
            f"A: expected shape (..., {x0.shape[-1]}, {x0.shape[-1]}) to match x0, got "
            f"{tuple(A.shape)}"
        )
    if B.shape[-2] != A.shape[-1]:
        raise ValueError(f"B: expected shape (..., {A.shape[-1]}, m), got {tuple(B.shape)}")
    if D.shape[-2] != A.shape[-1]:
        raise ValueError(f"D: expected shape (..., {A.shape[-1]}, q), got {tuple(D.shape)}")
    if not (dt > 0):
        raise ValueError(f"dt: expected a step > 0 [s], got {dt}")
    check_count("n_steps", n_steps)

    def mv(M, v):
        return (M @ v.unsqueeze(-1)).squeeze(-1)

    def inputs(t, x):
        uu = u(t, x)
        dd = (
            Delta(t, x)
            if Delta is not None
            else torch.zeros((*x.shape[:-1], D.shape[-1]), dtype=x.dtype, device=x.device)
        )
        return torch.broadcast_to(uu, (*x.shape[:-1], B.shape[-1])), torch.broadcast_to(
            dd, (*x.shape[:-1], D.shape[-1])
        )

    def f(t, x):
        uu, dd = inputs(t, x)
        return mv(A, x) + mv(B, uu) + mv(D, dd)

    xs, us, ds = [], [], []
    x = x0
    for k in range(n_steps + 1):
        t = t0 + k * dt
        uu, dd = inputs(torch.as_tensor(t, dtype=x.dtype, device=x.device), x)
        xs.append(x)
        us.append(uu)
        ds.append(dd)
        if k < n_steps:
            x = rk4_step(f, torch.as_tensor(t, dtype=x.dtype, device=x.device), x, dt)
    tt = t0 + dt * torch.arange(n_steps + 1, dtype=x0.dtype, device=x0.device)
    return LinearTrajectory(
        t=tt, x=torch.stack(xs, -2), u=torch.stack(us, -2), Delta=torch.stack(ds, -2)
    )


# ---------------------------------------------------------------------------- LQ test systems


@dataclass
class LQSystem:
    """A linear channel ``x_dot = A x + B u + D Delta`` with the game weights, plus a data recipe.

    The recipe (how learning data are recorded) is part of the test system because what a
    learner can recover depends on it: the behaviour input ``u = K_b x + e(t)`` and the
    exploratory disturbance ``Delta = d(t)`` (sums of sinusoids), the sample step and the
    initial-state spread.

    Attributes
    ----------
    name : str
    A, B, D, Q, R : torch.Tensor
        System and weights (float64, CPU; move/cast as needed).
    gamma2, alpha : float
        Attenuation level and discount rate [1/s].
    behaviour_gain : torch.Tensor, shape (m, n)
        ``K_b`` of the behaviour policy (admissible). Also a natural model-free ``u^0``.
    u_amplitude : torch.Tensor, shape (m,)
        RMS * sqrt(2) of each exploration input (units of ``u``).
    delta_amplitude : torch.Tensor, shape (q,)
        Same for the exploratory disturbance (units of ``Delta``).
    w_band : (float, float)
        Exploration frequency band [rad/s].
    dt : float
        Sample (and RK4) step [s].
    x0_scale : torch.Tensor, shape (n,)
        Standard deviation of the random initial states.
    """

    name: str
    A: torch.Tensor
    B: torch.Tensor
    D: torch.Tensor
    Q: torch.Tensor
    R: torch.Tensor
    gamma2: float
    alpha: float
    behaviour_gain: torch.Tensor
    u_amplitude: torch.Tensor
    delta_amplitude: torch.Tensor
    w_band: tuple[float, float]
    dt: float
    x0_scale: torch.Tensor

    @property
    def dims(self) -> tuple[int, int, int]:
        """``(n, m, q)``."""
        return self.A.shape[0], self.B.shape[1], self.D.shape[1]


def double_integrator(
    gain: torch.Tensor, dist: torch.Tensor | None = None, integral: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(A, B, D)`` of a per-axis double-integrator error channel ``[e; e_dot]``.

    ``A = [[0, I], [0, 0]]``, ``B = [0; diag(gain)]``, ``D = [0; diag(dist)]`` (``dist``
    default ones: ``D = [0; I]``); ``gain`` of shape ``(..., 3)`` gives batched matrices
    ``(..., 6, 6)``, ``(..., 6, 3)``, ``(..., 6, 3)`` on its dtype and device (both learned
    channels of the quadrotor have this form). ``integral=True`` appends ``eta = int e dt``:
    the state ``[e; e_dot; eta]`` (9) with ``eta_dot = e`` (integral action, D38).
    """
    batch, kw = gain.shape[:-1], dict(dtype=gain.dtype, device=gain.device)
    n = 9 if integral else 6
    eye = torch.eye(3, **kw)
    A = torch.zeros(*batch, n, n, **kw)
    A[..., :3, 3:6] = eye
    if integral:
        A[..., 6:, :3] = eye
    B = torch.zeros(*batch, n, 3, **kw)
    B[..., 3:6, :] = torch.diag_embed(gain)
    D = torch.zeros(*batch, n, 3, **kw)
    D[..., 3:6, :] = eye if dist is None else torch.diag_embed(dist.expand_as(gain))
    return A, B, D


def position_channel() -> LQSystem:
    """(i) The paper's position error channel: double integrator per axis, ``b_p = I``.

    ``Q = 17 I6, R = 2 I3, gamma2 = 4, alpha = 0.04``; behaviour ``u = -[I, 2I] x + e``.
    """
    A, B, D = double_integrator(torch.ones(3, dtype=torch.float64))
    I3 = torch.eye(3, dtype=torch.float64)
    return LQSystem(
        "position",
        A,
        B,
        D,
        paper.POSITION_Q * torch.eye(6, dtype=torch.float64),
        paper.POSITION_R * I3,
        paper.POSITION_GAMMA2,
        paper.ALPHA,
        behaviour_gain=-torch.cat([I3, 2 * I3], 1),
        u_amplitude=torch.full((3,), 2.0, dtype=torch.float64),
        delta_amplitude=torch.full((3,), 1.0, dtype=torch.float64),
        w_band=(0.5, 10.0),
        dt=1e-3,
        x0_scale=torch.ones(6, dtype=torch.float64),
    )


def attitude_channel(J=paper.INERTIA, b_theta=paper.B_THETA) -> LQSystem:
    """(ii) The attitude error channel: ``delta_ddot = J^-1 b_Theta u + Delta`` per axis.

    ``Q = 90 I6, R = I3, gamma2 = 6, alpha = 0.04``; ``D = [0; I3]`` (``Delta`` in rad/s^2,
    docs/conventions.md). The input gain ``b_Theta / J`` is ~3.4e6.

    Data recipe: the behaviour loop places a double pole at -100 1/s per axis
    (``K_b = -J b^-1 [1e4 I, 200 I]``) and the exploration on ``u`` has the size of that
    feedback. Why so fast: the off-policy equations identify the actor through ``u - u^n``
    and ``u^n`` is the evaluated policy, of optimal size ``|K* x|``; if the recorded ``u`` is
    many orders smaller (a weak, slow behaviour loop) the actor columns are nearly collinear
    with known functions of ``x`` and the conditioning degrades in proportion -- no rescaling of
    coordinates changes that ratio. RK4 at ``dt = 1e-4 s`` resolves this loop accurately.
    """
    Jt = torch.as_tensor(J, dtype=torch.float64)
    bt = torch.as_tensor(b_theta, dtype=torch.float64)
    A, B, D = double_integrator(bt / Jt)
    inv = torch.diag(Jt / bt)
    Kb = -torch.cat([1e4 * inv, 200.0 * inv], 1)
    return LQSystem(
        "attitude",
        A,
        B,
        D,
        paper.ATTITUDE_Q * torch.eye(6, dtype=torch.float64),
        paper.ATTITUDE_R * torch.eye(3, dtype=torch.float64),
        paper.ATTITUDE_GAMMA2,
        paper.ALPHA,
        behaviour_gain=Kb,
        u_amplitude=1e4 * Jt / bt,
        delta_amplitude=torch.full((3,), 1.0, dtype=torch.float64),
        w_band=(1.0, 100.0),
        dt=1e-4,
        x0_scale=torch.ones(6, dtype=torch.float64),
    )


def f16_short_period() -> LQSystem:
    """(iii) The F-16 short-period model of the off-policy H-infinity literature.

    ``A = [[-1.01887, 0.90506, -0.00215], [0.82225, -1.07741, -0.17555], [0, 0, -1]]``,
    ``B = e3``, ``D = e1``, ``Q = I``, ``R = 1``, ``gamma = 5``, ``alpha = 0``. Open-loop stable,
    so the behaviour policy is pure exploration (``K_b = 0``).
    """
    A = torch.tensor(
        [[-1.01887, 0.90506, -0.00215], [0.82225, -1.07741, -0.17555], [0.0, 0.0, -1.0]],
        dtype=torch.float64,
    )
    B = torch.tensor([[0.0], [0.0], [1.0]], dtype=torch.float64)
    D = torch.tensor([[1.0], [0.0], [0.0]], dtype=torch.float64)
    return LQSystem(
        "f16",
        A,
        B,
        D,
        torch.eye(3, dtype=torch.float64),
        torch.eye(1, dtype=torch.float64),
        25.0,
        0.0,
        behaviour_gain=torch.zeros(1, 3, dtype=torch.float64),
        u_amplitude=torch.full((1,), 2.0, dtype=torch.float64),
        delta_amplitude=torch.full((1,), 1.0, dtype=torch.float64),
        w_band=(0.5, 10.0),
        dt=1e-3,
        x0_scale=torch.ones(3, dtype=torch.float64),
    )


def record(
    system: LQSystem,
    n_learners: int = 1,
    episodes: int = 300,
    intervals_per_episode: int = 1,
    delta_T: float = 0.06,
    n_terms: int = 8,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> LinearTrajectory:
    """Record behaviour data of ``system`` for ``n_learners`` independent learners.

    Each learner gets ``episodes`` independent trajectories (random initial states, their own
    random multisines on ``u`` and ``Delta``) of ``intervals_per_episode * delta_T`` seconds,
    simulated together in one batch. Returns samples shaped ``(n_learners, episodes, T, .)``,
    ready for :meth:`torchcontain.irl.IntervalBuffer.append`.
    """
    n, m, q = system.dims
    steps = round(delta_T / system.dt)
    cast = dict(dtype=dtype, device=device)
    lo, hi = system.w_band
    shape = (n_learners, episodes)
    eu = SumOfSinusoids.random(
        (*shape, m), n_terms, 1.0, lo, hi, generator=generator, dtype=dtype, device=device
    )
    ed = SumOfSinusoids.random(
        (*shape, q), n_terms, 1.0, lo, hi, generator=generator, dtype=dtype, device=device
    )
    with torch.no_grad():
        eu.amplitude.mul_(system.u_amplitude.to(**cast)[:, None])
        ed.amplitude.mul_(system.delta_amplitude.to(**cast)[:, None])
    x0 = torch.randn(
        (*shape, n), generator=generator, dtype=dtype, device=device
    ) * system.x0_scale.to(**cast)
    K = system.behaviour_gain.to(**cast)
    return simulate_linear(
        system.A.to(**cast),
        system.B.to(**cast),
        system.D.to(**cast),
        x0,
        system.dt,
        steps * intervals_per_episode,
        feedback_plus_signal(K, eu),
        lambda t, x: ed(t),
    )
