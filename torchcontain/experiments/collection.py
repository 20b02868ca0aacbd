"""Data of Algorithm 1, step 1, for both channels, and the thrust-gain estimate (D1, D2, D7).

1. :func:`collect_attitude_data` -- hover experiment: constant thrust, attitude loop under a
   weak admissible policy plus exploration on ``u_Theta`` and on the disturbance torque.
2. :func:`collect_position_data` -- the scenario flown by the cascade with the attitude
   channel's behaviour policy and a behaviour position policy plus exploration on ``u_p``
   and on the disturbance force (D7).

Model-free (D1): what is recorded are the states as the controller measured them (the
``measured`` signal: with the sensors' noise and delay, D36), the commands as applied and the
exogenous disturbance as the environment applies it (force [N], torque [N m]); the true
states (``Trajectory.followers``) are the world's and are not read here. The one number the
cascade needs, ``b_p``, is estimated from the hover experiment (:func:`estimate_thrust_gain`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

import torchcontain.experiments.builders as builders
from torchcontain.checks import check_step
from torchcontain.control.cascade import HoverAttitudeController
from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments.scenarios import Scenario
from torchcontain.irl import IntervalBuffer
from torchcontain.irl.buffer import simpson_discount_weights
from torchcontain.sim.disturbances import CallableDisturbance, SumDisturbance
from torchcontain.sim.dynamics import thrust_direction
from torchcontain.sim.params import GRAVITY
from torchcontain.sim.state import Trajectory
from torchcontain.workflow.config import ChannelLearnerConfig, ControlConfig


def _explorations(scenario: Scenario, cfg: ChannelLearnerConfig, generator: torch.Generator):
    """The exploratory input and disturbance signals, one per episode, follower and axis."""
    kw = dict(dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    shape = (cfg.episodes, scenario.n_followers, 3)
    e_u = builders.exploration_signal(shape, cfg, cfg.exploration_amplitude, generator, **kw)
    e_d = builders.exploration_signal(
        shape, cfg, cfg.disturbance_exploration_amplitude, generator, **kw
    )
    return e_u, e_d


def measured_states(traj: Trajectory) -> torch.Tensor:
    """The followers' states as their controllers received them, ``(T, W, n_f, 12)``: the
    recorded ``measured`` signal (D36), which the learner reads instead of the true states."""
    if "measured" not in traj.signals:
        raise ValueError(
            "the learner reads the controller's measured states (the 'measured' signal of "
            "CascadeController and HoverAttitudeController), and this flight did not record "
            f"them; it recorded {sorted(traj.signals)}"
        )
    return traj.signals["measured"]


def estimate_thrust_gain(traj: Trajectory, delta_T: float) -> tuple[torch.Tensor, dict]:
    """Estimate ``b_p = k_omega / m`` of every follower from a recorded flight.

    Over every interval of length ``delta_T`` (Simpson's rule on the recorded samples) the
    translational dynamics of eq. (1) integrate to::

        v(t + dT) - v(t) + g e3 dT = b_p int u_z R(Theta) e3 dtau + (1 / m) int d_p dtau

    with ``u_z`` the collective command as applied, ``v`` and ``Theta`` as measured
    (:func:`measured_states`) and ``d_p`` the recorded disturbance force. Least squares over
    all intervals, axes and worlds gives ``b_p`` (and ``1 / m`` where the force was excited). Only recorded signals and the
    kinematics ``R(Theta) e3`` enter; no acceleration is needed.

    Returns
    -------
    b_p_hat : torch.Tensor, shape (n_f,)
    report : dict
        ``inv_m_hat`` (list, NaN where ``d_p`` was not excited), ``residual_rms`` [m/s].
    """
    x = measured_states(traj)
    v, th = x[..., 3:6], x[..., 6:9]  # (T, W, n_f, 3)
    dt = float(traj.t[1] - traj.t[0])
    n_per = round(delta_T / dt)
    n_int = (len(traj) - 1) // n_per
    if n_int < 1 or n_per % 2:
        raise ValueError(
            f"estimate_thrust_gain: need >= 1 interval of an even number of samples, got "
            f"{len(traj)} samples at dt = {dt:g} s for delta_T = {delta_T:g} s"
        )
    w = simpson_discount_weights(n_per + 1, dt, 0.0, dtype=v.dtype, device=v.device)
    thrust = traj.u_applied[..., :1] * thrust_direction(th)  # (T, W, n_f, 3)
    idx = torch.arange(n_int, device=v.device).unsqueeze(1) * n_per + torch.arange(
        n_per + 1, device=v.device
    )

    def integral(x):  # (n_int, W, n_f, 3)
        return torch.einsum("s,ks...->k...", w, x[idx])

    g = torch.tensor((0.0, 0.0, GRAVITY), dtype=v.dtype, device=v.device)
    y = v[idx[:, -1]] - v[idx[:, 0]] + g * (n_per * dt)
    cols = [integral(thrust)]
    excited = bool((traj.d_p.abs() > 0).any())
    if excited:
        cols.append(integral(traj.d_p))
    # Rows: intervals x worlds x axes, per follower.
    X = torch.stack([c.permute(2, 0, 1, 3).reshape(c.shape[2], -1) for c in cols], dim=-1)
    Y = y.permute(2, 0, 1, 3).reshape(y.shape[2], -1, 1)
    sol = torch.linalg.lstsq(X, Y, driver="gelsd" if X.device.type == "cpu" else None).solution
    res = (X @ sol - Y).pow(2).mean(dim=(1, 2)).sqrt()
    inv_m = sol[:, 1, 0].tolist() if excited else [math.nan] * X.shape[0]
    return sol[:, 0, 0], {"inv_m_hat": inv_m, "residual_rms": res.tolist()}


# --------------------------------------------------------------------------- data collection
def collect_attitude_data(
    scenario: Scenario,
    cfg: ChannelLearnerConfig,
    dt: float,
    generator: torch.Generator,
    progress: Callable[[float], None] | None = None,
) -> tuple[IntervalBuffer, Trajectory]:
    """Algorithm 1 step 1 for the attitude channel: a hover experiment (RK4, step ``dt``).

    ``cfg.episodes`` episodes are flown at once as parallel worlds, each from a random
    initial attitude (uniform in +-``cfg.initial_offset`` rad) and rate (+-``cfg.initial_rate``
    rad/s) with its own exploration phases, for ``cfg.n_intervals / cfg.episodes`` intervals each: the simulation cost is
    per step, not per world, on a CPU at this size. Behaviour input
    ``u_Theta = K0 delta_Theta + e(t)`` (``K0`` from ``cfg.k0_*``, ``e`` a sum of sinusoids of
    amplitude ``cfg.exploration_amplitude``), an exploratory disturbance torque ``e_d(t)``
    [N m] (amplitude ``cfg.disturbance_exploration_amplitude``), and the constant collective
    command ``cfg.test_collective`` (a test-stand setting: the rotational dynamics do not
    depend on it, and the vertical motion it causes identifies ``b_p``). The only torque is
    the exploratory one (a test stand; the scenario's torque would tumble a vehicle under the
    weak behaviour gains). Returns the buffer (``Z = delta_Theta``, ``u = u_Theta`` as
    applied, ``Delta = d_Theta`` as applied [N m], one learner per follower) and the trajectory.
    """
    n_f, E = scenario.n_followers, cfg.episodes
    kw = dict(dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    e_u, e_d = _explorations(scenario, cfg, generator)
    torque = CallableDisturbance(lambda t: (0.0, e_d(t)))
    sim = builders.make_simulator(scenario, dt, "rk4", disturbance=torque)
    ctrl = builders.plant_controller(
        scenario,
        HoverAttitudeController(
            LinearPolicy(builders.initial_gain(cfg, n_f, **kw)),
            cfg.test_collective,
            exploration_attitude=e_u,
            integral=cfg.integral_weight is not None,
        ),
    )
    s0 = builders.initial_state(sim, scenario, ctrl, n_worlds=E)
    x0 = s0.followers.clone()
    x0[..., 6:9] = cfg.initial_offset * (
        2 * torch.rand((E, n_f, 3), generator=generator, dtype=kw["dtype"]) - 1
    ).to(kw["device"])
    x0[..., 9:12] = cfg.initial_rate * (
        2 * torch.rand((E, n_f, 3), generator=generator, dtype=kw["dtype"]) - 1
    ).to(kw["device"])
    with torch.no_grad():
        traj = sim.rollout(
            s0._replace(followers=x0), ctrl, cfg.n_intervals // E * cfg.delta_T, progress=progress
        )
    delta, u, d = attitude_signals(traj)
    if cfg.data_error_from_rate:
        delta = error_from_rate(delta, dt)
    buf = IntervalBuffer(dt, cfg.delta_T)
    buf.append(*(builders.learner_layout(v) for v in (delta, u, d)))
    return buf, traj


def attitude_signals(traj: Trajectory) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the attitude channel's learner records of a hover experiment, before any rebuild
    of the error (D44): the measured ``delta_Theta``, ``u_Theta`` as applied and ``d_Theta``
    as applied [N m], each ``(T, W, n_f, k)``."""
    return traj.signals["delta_theta"], traj.u_applied[..., 1:], traj.d_theta


def _cumulative_trapezoid(x: torch.Tensor, dt: float) -> torch.Tensor:
    """``int_0^t x dt`` at every sample of ``x`` (T, ...), zero at the first."""
    return torch.cat((torch.zeros_like(x[:1]), torch.cumulative_trapezoid(x, dx=dt, dim=0)))


def error_from_rate(delta: torch.Tensor, dt: float) -> torch.Tensor:
    """The recorded error state ``delta = [e; e_dot]`` or ``[e; e_dot; eta]`` (T, W, n_f, 6|9),
    sampled every ``dt`` [s], with ``e`` rebuilt from its rate (D44).

    The attitude is measured with noise, its rate without (D36), and ``e_dot`` is the
    derivative of ``e`` (a constant reference). So ``e(t) = c + int_0^t e_dot``, exactly up
    to the trapezoidal rule; the one unknown per episode (world), follower and axis, ``c``, is
    the least-squares fit to the measured ``e``: the mean of ``e - int e_dot`` over the
    episode, whose error is the noise's standard deviation over ``sqrt(T)`` instead of the
    noise itself. With integral action ``eta`` is rebuilt as ``eta(0) + int e``, the integral
    of the rebuilt error (the controller integrated the measured one).
    """
    if not isinstance(delta, torch.Tensor):
        raise TypeError(
            f"error_from_rate: delta: expected a torch.Tensor, got {type(delta).__name__}"
        )
    if delta.ndim != 4 or delta.shape[-1] not in (6, 9) or delta.shape[0] < 2:
        raise ValueError(
            f"error_from_rate: delta must have shape (T >= 2, W, n_f, 6 or 9), "
            f"got {tuple(delta.shape)}"
        )
    check_step("error_from_rate: dt", dt)
    e, e_dot = delta[..., 0:3], delta[..., 3:6]
    integral = _cumulative_trapezoid(e_dot, dt)
    e_hat = (e - integral).mean(dim=0, keepdim=True) + integral
    parts = [e_hat, e_dot]
    if delta.shape[-1] == 9:
        parts.append(delta[:1, ..., 6:9] + _cumulative_trapezoid(e_hat, dt))
    return torch.cat(parts, dim=-1)


def achieved_virtual_input(traj: Trajectory) -> torch.Tensor:
    """``nu_a = u_z R(Theta) e3 - u_ff`` (T, W, n_f, 3): the position channel's input as applied.

    ``u_z`` is the collective command after the rotor limits and ``Theta`` the measured
    attitude (:func:`measured_states`), so ``nu_a`` includes the attitude loop's tracking
    error and every limit: the recorded intervals then satisfy
    ``delta_p_dot = A delta_p + B nu_a + D d_p`` exactly (for ``b_p_hat = b_p``), whatever the
    attitude loop does, up to the attitude sensor's noise in ``R(Theta)`` (D36).
    """
    th = measured_states(traj)[..., 6:9]
    return traj.u_applied[..., :1] * thrust_direction(th) - traj.signals["u_ff"]


def position_signals(traj: Trajectory) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the position channel's learner records of a flight, before any warm-up cut or
    low-pass: ``delta_p``, ``nu_a`` (:func:`achieved_virtual_input`) and ``d_p`` as applied
    [N], each ``(T, W, n_f, k)``."""
    return traj.signals["delta_p"], achieved_virtual_input(traj), traj.d_p


def common_lowpass(signals, dt: float, cutoff_hz: float) -> list[torch.Tensor]:
    """The same 2nd-order Butterworth low-pass (cut-off ``cutoff_hz`` [Hz]) applied along time
    to each signal ``(T, ...)`` sampled every ``dt`` [s], starting at rest (D43).

    A linear time-invariant filter commutes with a linear channel: if ``(delta, u, Delta)``
    obey ``delta_dot = A delta + B u + D Delta``, so do the filtered signals, once the
    filter's start transient has decayed, and in discrete time to the accuracy of the
    sampled equation. White measurement noise on ``delta`` passes only in the filter's band.
    """
    nyquist = 0.5 / dt
    if not (0.0 < cutoff_hz < nyquist):
        raise ValueError(
            f"learner.position.data_filter_hz: expected a cut-off in (0, {nyquist:g}) Hz (the "
            f"Nyquist frequency of the {dt:g} s samples), got {cutoff_hz!r}"
        )
    import scipy.signal  # here: its import costs every process ~0.7 s, filtered or not

    sos = scipy.signal.butter(2, cutoff_hz, fs=1.0 / dt, output="sos")
    out = []
    for v in signals:
        y = scipy.signal.sosfilt(sos, v.detach().cpu().numpy().astype(np.float64), axis=0)
        out.append(torch.from_numpy(y).to(dtype=v.dtype, device=v.device))
    return out


def collect_position_data(
    scenario: Scenario,
    cfg: ChannelLearnerConfig,
    control: ControlConfig,
    attitude_policy,
    b_p_hat,
    dt: float,
    integrator: str,
    generator: torch.Generator,
    progress: Callable[[float], None] | None = None,
) -> tuple[IntervalBuffer, Trajectory]:
    """Algorithm 1 step 1 for the position channel: the scenario flown by the cascade.

    ``attitude_policy`` flies the attitude loop (the trainer passes the attitude channel's
    behaviour policy, D7); the position input is ``nu = K0 delta_p + e(t)``;
    the disturbance is the scenario's plus an exploratory force ``e_d(t)`` [N]. ``cfg.episodes``
    worlds are flown at once; world ``k > 0`` starts with its followers displaced by a random
    offset (uniform in +-``cfg.initial_offset`` m and +-``cfg.initial_rate`` m/s per axis;
    observers at the followers as in the scenario, when it starts them there) and its own exploration phases. Returns the buffer
    (``Z = delta_p``, ``u = nu_a`` of :func:`achieved_virtual_input`, ``Delta = d_p`` as
    applied [N]; recorded after the first ``cfg.warmup_s`` s, which hold the observers'
    start-up transient; with ``cfg.data_filter_hz`` all three low-passed alike from t = 0,
    :func:`common_lowpass`) and the raw trajectory.
    """
    n_f, E = scenario.n_followers, cfg.episodes
    kw = dict(dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    e_u, e_d = _explorations(scenario, cfg, generator)
    force = CallableDisturbance(lambda t: (e_d(t), 0.0))
    sim = builders.make_simulator(
        scenario, dt, integrator, disturbance=SumDisturbance(scenario.disturbance, force)
    )
    ctrl = builders.plant_controller(
        scenario,
        builders.make_cascade(
            sim,
            LinearPolicy(builders.initial_gain(cfg, n_f, **kw)),
            attitude_policy,
            control,
            b_p_hat,
            exploration_position=e_u,
            anti_windup=False,  # the recorded eta must obey eta_dot = e exactly (D38)
        ),
    )
    s0 = builders.initial_state(sim, scenario, ctrl, n_worlds=E)
    offset = torch.cat(
        [
            a * (2 * torch.rand((E, n_f, 3), generator=generator, dtype=kw["dtype"]) - 1)
            for a in (cfg.initial_offset, cfg.initial_rate)
        ],
        dim=-1,
    )
    offset[0] = 0.0
    offset = offset.to(kw["device"])
    obs_at_followers = bool(torch.equal(scenario.observers0, scenario.followers0[:, :6]))
    fol = s0.followers.clone()
    fol[..., :6] += offset
    obs = s0.observers.clone()
    if obs_at_followers:
        obs += offset
    s0 = s0._replace(followers=fol, observers=obs)
    n_skip = round(cfg.warmup_s / dt)
    with torch.no_grad():
        traj = sim.rollout(
            s0, ctrl, n_skip * dt + cfg.n_intervals // E * cfg.delta_T, progress=progress
        )
    signals = position_signals(traj)
    if cfg.data_filter_hz is not None:
        signals = common_lowpass(signals, dt, cfg.data_filter_hz)
    signals = [v[n_skip:] for v in signals]
    buf = IntervalBuffer(dt, cfg.delta_T)
    buf.append(*(builders.learner_layout(v) for v in signals))
    return buf, traj
