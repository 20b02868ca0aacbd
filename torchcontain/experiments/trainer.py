"""Learning and flying the cascade containment controller on a scenario.

The library side of ``train.paper`` and ``train.evaluate`` (the scripts only parse
arguments, log and write files). The steps follow Algorithm 1 for each channel:

1. :func:`collect_attitude_data` -- hover experiment: constant thrust, attitude loop under a
   weak admissible policy plus exploration on ``u_Theta`` and on the disturbance torque.
2. :func:`make_learner` on that buffer -> learned attitude actor.
3. :func:`collect_position_data` -- the scenario flown by the cascade with the attitude
   channel's behaviour policy and a behaviour position policy plus exploration on ``u_p``
   and on the disturbance force (D7).
4. :func:`make_learner` on that buffer -> learned position actor.
5. :func:`fly` -- the scenario under the learned cascade (or a model-based one, for
   comparison), returning the arrays of ``trajectories.npz``.

Model-free (docs/paper-deviations.md, D1): data collection, the learner and the learned
cascade see only recorded signals -- states, the commands as applied, and the exogenous
disturbance as the environment applies it (force [N], torque [N m]: the scenario's plus the
exploratory injection). No vehicle number is passed to them; the one number the cascade
needs, the translational input gain ``b_p`` of the feedforward and hover command, is
*estimated* from the hover experiment's recorded velocities (:func:`estimate_thrust_gain`).
Only :func:`make_simulator` (the environment), :func:`model_based_gains` (the comparison) and
the metrics of :func:`evaluate_cascades` (the true ``b_p`` beside its estimate) read
``scenario.params``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from torch import nn

from torchcontain.workflow.config import ChannelLearnerConfig, ControlConfig, LearnerConfig
from torchcontain.control.cascade import CascadeController, HoverAttitudeController, LinearPolicy, ObserverReference, ReferencePrefilter
from torchcontain.sim.disturbances import CallableDisturbance, SumDisturbance
from torchcontain.sim.dynamics import thrust_direction
from torchcontain.control.game import solve_game_are
from torchcontain.sim.hull import hull_distance
from torchcontain.irl import Adam, IntervalBuffer, LeastSquares, LinearApproximator, PolicyIteration, PolynomialFeatures
from torchcontain.irl.buffer import simpson_discount_weights
from torchcontain.irl.initial import initial_gain_from_data
from torchcontain.control.linear import double_integrator
from torchcontain.sim.observer import observer_error
from torchcontain.sim.params import GRAVITY
from torchcontain.experiments.scenarios import Scenario
from torchcontain.sim.signals import SumOfSinusoids
from torchcontain.sim.simulator import TeamSimulator, TeamState, Trajectory

#: Channel error dimension and input dimension (both channels).
N_DELTA, N_INPUT = 6, 3


# --------------------------------------------------------------------------- models (comparison only)
def channel_matrices(scenario: Scenario, channel: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """True ``(A, B, D)`` of a channel's error dynamics per follower, shapes (n_f, 6, 6), (n_f, 6, 3), (n_f, 6, 3).

    ``delta_dot = A delta + B u + D Delta`` with ``A = [[0, I], [0, 0]]`` and, for ``Delta`` in
    the physical units the learner records it in (D1), ``B = [0; b_p I]``, ``D = [0; I / m]``
    (position, ``Delta = d_p`` [N]) or ``B = [0; diag(b_Theta / J)]``, ``D = [0; diag(1 / J)]``
    (attitude, ``Delta = d_Theta`` [N m]). Used only by the model-based comparison and the
    tests, never by the learner.
    """
    p = scenario.params
    if channel == "position":
        gain = p.b_p.unsqueeze(-1).expand(p.n_followers, 3)
        dist = (1.0 / p.m).unsqueeze(-1).expand(p.n_followers, 3)
    elif channel == "attitude":
        gain, dist = p.b_theta / p.J, 1.0 / p.J
    else:
        raise ValueError(f"channel: expected 'position' or 'attitude', got {channel!r}")
    return double_integrator(gain, dist)


def model_based_solutions(scenario: Scenario, learner: LearnerConfig) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Game-ARE ``(P (n_f, 6, 6), K (n_f, 3, 6))`` of both channels from the true model (eq. (14))."""
    out = {}
    for channel in ("position", "attitude"):
        cfg: ChannelLearnerConfig = getattr(learner, channel)
        A, B, D = channel_matrices(scenario, channel)
        sols = [solve_game_are(A[i], B[i], D[i], cfg.Q_matrix(), cfg.R_matrix(), cfg.gamma2, cfg.alpha)
                for i in range(A.shape[0])]
        out[channel] = tuple(torch.stack([torch.as_tensor(getattr(s, name), dtype=A.dtype, device=A.device)
                                          for s in sols]) for name in ("P", "K"))
    return out


def model_based_gains(scenario: Scenario, learner: LearnerConfig) -> dict[str, torch.Tensor]:
    """Game-ARE gains ``K`` (n_f, 3, 6) of both channels from the true model (eq. (14))."""
    return {c: K for c, (_, K) in model_based_solutions(scenario, learner).items()}


def initial_gain(cfg: ChannelLearnerConfig, n_f: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """Initial admissible policy ``u = -(k0_pos e + k0_vel e_dot)`` as gains (n_f, 3, 6)."""
    eye = torch.eye(3, dtype=dtype, device=device)
    K = -torch.cat([cfg.k0_pos * eye, cfg.k0_vel * eye], dim=1)
    return K.expand(n_f, 3, 6).clone()


# --------------------------------------------------------------------------- policies
class FollowerPolicy(nn.Module):
    """Adapts a learner-batched approximator (batch = followers) to the controller's ``(W, n_f, k)`` layout."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, delta: torch.Tensor) -> torch.Tensor:
        return self.module(delta.transpose(0, 1)).transpose(0, 1)


class WorldPolicies(nn.Module):
    """Different policies in different worlds of one batch: world ``w`` uses ``policies[w % W]``.

    Lets one simulation fly, e.g., the learned and the model-based cascade side by side. The
    modulo makes it correct under the batch enlargements the simulator and the controller
    make (ROS2-W's finite-difference worlds, the reference rate's two ends), which repeat the
    ``W`` worlds as whole blocks. Every policy is evaluated on the whole batch (they are cheap
    next to the simulator) and the rows are selected.
    """

    def __init__(self, policies):
        super().__init__()
        self.policies = nn.ModuleList(policies)

    def forward(self, delta: torch.Tensor) -> torch.Tensor:
        W = len(self.policies)
        if delta.shape[0] % W:
            raise ValueError(f"WorldPolicies: the batch of {delta.shape[0]} worlds is not a multiple of the "
                             f"{W} policies; fly a multiple of {W} worlds")
        which = torch.arange(delta.shape[0], device=delta.device) % W
        outs = torch.stack([p(delta) for p in self.policies])            # (W, B, n_f, m)
        return outs[which, torch.arange(delta.shape[0], device=delta.device)]


def make_approximators(n_f: int, dtype=torch.float64, device=None) -> dict[str, LinearApproximator]:
    """The approximators of eq. (19) for one channel of ``n_f`` followers.

    Value: quadratic basis in ``delta`` (21 terms, the LQ value ``delta^T P delta``); actor and
    disturbance: linear basis (``u = K delta``, ``Delta = L delta``).
    """
    quad = PolynomialFeatures(N_DELTA, quadratic=True)
    lin = lambda: PolynomialFeatures(N_DELTA, quadratic=False, linear=True)  # noqa: E731
    return {
        "value": LinearApproximator(quad, 1, n_f, dtype=dtype, device=device),
        "actor": LinearApproximator(lin(), N_INPUT, n_f, dtype=dtype, device=device),
        "disturbance": LinearApproximator(lin(), N_INPUT, n_f, dtype=dtype, device=device),
    }


def make_learner(buffer: IntervalBuffer, cfg: ChannelLearnerConfig, seed: int) -> PolicyIteration:
    """Algorithm 1 for one channel of every follower at once (batch = followers)."""
    Z = buffer.data().Z
    n_f = Z.shape[0]
    apx = make_approximators(n_f, dtype=Z.dtype, device=Z.device)
    Q, R = cfg.Q_matrix(Z.dtype, Z.device), cfg.R_matrix(Z.dtype, Z.device)
    if cfg.initial_policy == "identified":
        K0 = initial_gain_from_data(buffer, Q, R, cfg.gamma2, cfg.alpha)
    else:
        K0 = initial_gain(cfg, n_f, dtype=Z.dtype, device=Z.device)
    solver = LeastSquares(ridge=cfg.ridge) if cfg.solver == "lstsq" else Adam(
        lr=cfg.adam_lr, steps=cfg.adam_steps, freeze_rcond=cfg.adam_freeze_rcond)
    return PolicyIteration(buffer, apx["value"], apx["actor"], apx["disturbance"],
                           Q=Q, R=R,
                           gamma2=cfg.gamma2, alpha=cfg.alpha, initial_policy=K0, solver=solver,
                           eps_u=cfg.eps_u, eps_delta=cfg.eps_delta, seed=seed)


# --------------------------------------------------------------------------- simulation helpers
def make_simulator(scenario: Scenario, dt: float, integrator: str, disturbance=None) -> TeamSimulator:
    """The environment: the only place (with :func:`model_based_gains`) that reads the plant."""
    return TeamSimulator(scenario.params, scenario.graph, leader_dynamics=scenario.leader_dynamics,
                         disturbance=scenario.disturbance if disturbance is None else disturbance,
                         observer_gain=scenario.observer_gain, integrator=integrator, dt=dt)


def make_cascade(sim: TeamSimulator, position_policy, attitude_policy, control: ControlConfig, b_p_hat,
                 exploration_position=None) -> CascadeController:
    """The cascade controller of the paper with the documented limits and reference scheme.

    ``b_p_hat`` (n_f,) is the estimated translational input gain (:func:`estimate_thrust_gain`);
    no vehicle number of ``sim`` is read.
    """
    prefilter = (ReferencePrefilter(control.prefilter_omega, control.prefilter_zeta)
                 if control.attitude_reference == "prefilter" else None)
    b = torch.as_tensor(b_p_hat, dtype=sim.dtype, device=sim.device)
    bound = lambda frac: None if frac is None else frac * GRAVITY / b  # noqa: E731
    return CascadeController(
        position_policy, attitude_policy, ObserverReference(sim), b,
        yaw_ref=control.yaw_ref,
        tilt_max=None if control.tilt_max_deg is None else math.radians(control.tilt_max_deg),
        min_thrust=bound(control.min_thrust_fraction), max_thrust=bound(control.max_thrust_fraction),
        attitude_reference=control.attitude_reference, prefilter=prefilter,
        soft_start=control.soft_start_s, limit_knee=control.limit_knee,
        exploration_position=exploration_position)


def _initial_state(sim: TeamSimulator, scenario: Scenario, controller, n_worlds: int | None = None) -> TeamState:
    n_c = getattr(controller, "n_states", 0)
    s0 = sim.initial_state(scenario.leaders0, scenario.followers0, scenario.observers0, n_c=n_c, n_worlds=n_worlds)
    return s0._replace(ctrl=controller.initial_state(s0)) if n_c else s0


def _exploration(shape, cfg: ChannelLearnerConfig, amplitude: float, generator: torch.Generator, dtype, device):
    return SumOfSinusoids.random(shape, cfg.exploration_terms, amplitude, cfg.exploration_w_min,
                                 cfg.exploration_w_max, generator=generator, dtype=dtype).to(device)


def _learner_layout(x: torch.Tensor) -> torch.Tensor:
    """(T, W, n_f, k) -> (n_f, W, T, k): one learner per follower, one episode per world."""
    return x.permute(2, 1, 0, 3).contiguous()


# --------------------------------------------------------------------------- identification
def estimate_thrust_gain(traj: Trajectory, delta_T: float) -> tuple[torch.Tensor, dict]:
    """Estimate ``b_p = k_omega / m`` of every follower from a recorded flight.

    Over every interval of length ``delta_T`` (Simpson's rule on the recorded samples) the
    translational dynamics of eq. (1) integrate to::

        v(t + dT) - v(t) + g e3 dT = b_p int u_z R(Theta) e3 dtau + (1 / m) int d_p dtau

    with ``u_z`` the collective command as applied, ``Theta`` the measured attitude and
    ``d_p`` the recorded disturbance force. Least squares over all intervals, axes and worlds
    gives ``b_p`` (and ``1 / m`` where the force was excited). Only recorded signals and the
    kinematics ``R(Theta) e3`` enter; no acceleration is needed.

    Returns
    -------
    b_p_hat : torch.Tensor, shape (n_f,)
    report : dict
        ``inv_m_hat`` (list, NaN where ``d_p`` was not excited), ``residual_rms`` [m/s].
    """
    v, th = traj.followers[..., 3:6], traj.followers[..., 6:9]          # (T, W, n_f, 3)
    dt = float(traj.t[1] - traj.t[0])
    n_per = round(delta_T / dt)
    n_int = (len(traj) - 1) // n_per
    if n_int < 1 or n_per % 2:
        raise ValueError(f"estimate_thrust_gain: need >= 1 interval of an even number of samples, got "
                         f"{len(traj)} samples at dt = {dt:g} s for delta_T = {delta_T:g} s")
    w = simpson_discount_weights(n_per + 1, dt, 0.0, dtype=v.dtype, device=v.device)
    thrust = traj.u_applied[..., :1] * thrust_direction(th)              # (T, W, n_f, 3)
    idx = torch.arange(n_int, device=v.device).unsqueeze(1) * n_per + torch.arange(n_per + 1, device=v.device)

    def integral(x):                                                     # (n_int, W, n_f, 3)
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
def collect_attitude_data(scenario: Scenario, cfg: ChannelLearnerConfig, dt: float, generator: torch.Generator,
                          progress: Callable[[float], None] | None = None) -> tuple[IntervalBuffer, Trajectory]:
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
    n_f = scenario.n_followers
    kw = dict(dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    E = cfg.episodes
    e_u = _exploration((E, n_f, 3), cfg, cfg.exploration_amplitude, generator, **kw)
    e_d = _exploration((E, n_f, 3), cfg, cfg.disturbance_exploration_amplitude, generator, **kw)
    torque = CallableDisturbance(lambda t: (0.0, e_d(t)))
    sim = make_simulator(scenario, dt, "rk4", disturbance=torque)
    ctrl = HoverAttitudeController(LinearPolicy(initial_gain(cfg, n_f, **kw)), cfg.test_collective,
                                   exploration_attitude=e_u)
    s0 = sim.initial_state(scenario.leaders0, scenario.followers0, scenario.observers0, n_worlds=E)
    x0 = s0.followers.clone()
    x0[..., 6:9] = cfg.initial_offset * (2 * torch.rand((E, n_f, 3), generator=generator, dtype=kw["dtype"]) - 1).to(kw["device"])
    x0[..., 9:12] = cfg.initial_rate * (2 * torch.rand((E, n_f, 3), generator=generator, dtype=kw["dtype"]) - 1).to(kw["device"])
    with torch.no_grad():
        traj = sim.rollout(s0._replace(followers=x0), ctrl, cfg.n_intervals // E * cfg.delta_T, progress=progress)
    buf = IntervalBuffer(dt, cfg.delta_T)
    buf.append(*(_learner_layout(v) for v in (traj.signals["delta_theta"], traj.u_applied[..., 1:], traj.d_theta)))
    return buf, traj


def achieved_virtual_input(traj: Trajectory) -> torch.Tensor:
    """``nu_a = u_z R(Theta) e3 - u_ff`` (T, W, n_f, 3): the position channel's input as applied.

    ``u_z`` is the collective command after the rotor limits and ``Theta`` the measured
    attitude, so ``nu_a`` includes the attitude loop's tracking error and every limit: the
    recorded intervals then satisfy ``delta_p_dot = A delta_p + B nu_a + D d_p`` exactly
    (for ``b_p_hat = b_p``), whatever the attitude loop does.
    """
    return traj.u_applied[..., :1] * thrust_direction(traj.followers[..., 6:9]) - traj.signals["u_ff"]


def collect_position_data(scenario: Scenario, cfg: ChannelLearnerConfig, control: ControlConfig, attitude_policy,
                          b_p_hat, dt: float, integrator: str, generator: torch.Generator,
                          progress: Callable[[float], None] | None = None) -> tuple[IntervalBuffer, Trajectory]:
    """Algorithm 1 step 1 for the position channel: the scenario flown by the cascade.

    ``attitude_policy`` flies the attitude loop (the trainer passes the attitude channel's
    behaviour policy, D7); the position input is ``nu = K0 delta_p + e(t)``;
    the disturbance is the scenario's plus an exploratory force ``e_d(t)`` [N]. ``cfg.episodes``
    worlds are flown at once; world ``k > 0`` starts with its followers displaced by a random
    offset (uniform in +-``cfg.initial_offset`` m and +-``cfg.initial_rate`` m/s per axis;
    observers at the followers as in the scenario, when it starts them there) and its own exploration phases. Returns the buffer
    (``Z = delta_p``, ``u = nu_a`` of :func:`achieved_virtual_input`, ``Delta = d_p`` as
    applied [N]; recorded after the first ``cfg.warmup_s`` s, which hold the observers'
    start-up transient) and the raw trajectory.
    """
    n_f = scenario.n_followers
    kw = dict(dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    E = cfg.episodes
    e_u = _exploration((E, n_f, 3), cfg, cfg.exploration_amplitude, generator, **kw)
    e_d = _exploration((E, n_f, 3), cfg, cfg.disturbance_exploration_amplitude, generator, **kw)
    force = CallableDisturbance(lambda t: (e_d(t), 0.0))
    sim = make_simulator(scenario, dt, integrator, disturbance=SumDisturbance(scenario.disturbance, force))
    ctrl = make_cascade(sim, LinearPolicy(initial_gain(cfg, n_f, **kw)), attitude_policy, control, b_p_hat,
                        exploration_position=e_u)
    s0 = _initial_state(sim, scenario, ctrl, n_worlds=E)
    offset = torch.cat([a * (2 * torch.rand((E, n_f, 3), generator=generator, dtype=kw["dtype"]) - 1)
                        for a in (cfg.initial_offset, cfg.initial_rate)], dim=-1)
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
        traj = sim.rollout(s0, ctrl, n_skip * dt + cfg.n_intervals // E * cfg.delta_T, progress=progress)
    signals = [v[n_skip:] for v in (traj.signals["delta_p"], achieved_virtual_input(traj), traj.d_p)]
    buf = IntervalBuffer(dt, cfg.delta_T)
    buf.append(*(_learner_layout(v) for v in signals))
    return buf, traj


# --------------------------------------------------------------------------- flight
def fly(scenario: Scenario, position_policy, attitude_policy, control: ControlConfig, b_p_hat, duration: float,
        dt: float, integrator: str, record_dt: float = 0.01, progress: Callable[[float], None] | None = None,
        n_worlds: int = 1) -> list[dict[str, np.ndarray]]:
    """Fly the scenario under a cascade; returns the arrays of ``trajectories.npz``, one dict
    per world (``n_worlds`` copies of the scenario in one batch; with :class:`WorldPolicies`
    each world flies its own policies).

    Keys: ``t`` (T,), ``leader_pos`` (T, n_l, 3), ``follower_pos``, ``follower_ref_pos``
    (T, n_f, 3) [m], ``follower_att``, ``follower_att_ref`` (T, n_f, 3) [rad] (``Theta_r`` of
    eq. (20), the reference the paper's attitude claim is measured against),
    ``follower_att_ref_tracked`` (only when the attitude loop tracks a smoothed reference:
    the prefilter's output), ``observer_error`` (T, n_f) (norm of eps_oi of eq. (7)),
    ``hull_distance`` (T, n_f) [m], ``rotor_saturated``, ``tilt_limited``, ``thrust_limited``
    (T, n_f), ``accel_demand`` and ``accel_measured`` (T, n_f) [m/s^2] (norm of the
    acceleration the raw command asks for, ``b_p_hat u_p_raw - g e3``, and of the measured
    one).
    """
    for name, pol in (("position_policy", position_policy), ("attitude_policy", attitude_policy)):
        if isinstance(pol, WorldPolicies) and n_worlds % len(pol.policies):
            # The batch copies (finite-difference worlds, the rate's two ends) repeat the
            # worlds as blocks: world w keeps policies[w % P] only if P divides n_worlds.
            raise ValueError(f"fly: {name} has {len(pol.policies)} per-world policies, n_worlds = {n_worlds} "
                             f"is not a multiple of it")
    record_every = round(record_dt / dt)
    if record_every < 1 or abs(record_every * dt - record_dt) > 1e-9 * record_dt:
        raise ValueError(f"record_dt: expected a multiple of dt = {dt} s, got {record_dt} s")
    sim = make_simulator(scenario, dt, integrator)
    ctrl = make_cascade(sim, position_policy, attitude_policy, control, b_p_hat)
    with torch.no_grad():
        traj = sim.rollout(_initial_state(sim, scenario, ctrl, n_worlds=n_worlds), ctrl, duration,
                           record_every=record_every, progress=progress)
    g = torch.tensor((0.0, 0.0, GRAVITY), dtype=sim.dtype, device=sim.device)
    b = ctrl.b_p_hat.to(sim.dtype).unsqueeze(-1)
    worlds = []
    for w in range(n_worlds):
        lead, fol = traj.leaders[:, w], traj.followers[:, w]
        eps = observer_error(traj.observers[:, w], lead, sim.A, sim.pinning)
        out = {
            "t": traj.t,
            "leader_pos": lead[..., :3],
            "follower_pos": fol[..., :3],
            "follower_ref_pos": traj.observers[:, w, :, :3],
            "follower_att": fol[..., 6:9],
            "follower_att_ref": traj.signals["theta_ref_raw"][:, w],
            "observer_error": eps.norm(dim=-1),
            "hull_distance": hull_distance(fol[..., :3], lead[..., :3]),
            "rotor_saturated": traj.saturated[:, w],
            "tilt_limited": traj.signals["tilt_limited"][:, w, :, 0],
            "thrust_limited": traj.signals["thrust_limited"][:, w, :, 0],
            "accel_demand": (b * traj.signals["u_p_raw"][:, w] - g).norm(dim=-1),
            "accel_measured": traj.accel[:, w, :, :3].norm(dim=-1),
        }
        if control.attitude_reference == "prefilter":
            out["follower_att_ref_tracked"] = traj.signals["theta_ref"][:, w]
        worlds.append({k: v.detach().cpu().numpy() for k, v in out.items()})
    return worlds


# --------------------------------------------------------------------------- training with checkpoints
CHANNELS = ("attitude", "position")
#: Top-level keys of a training checkpoint (docs: README "Checkpoint format").
CHECKPOINT_KEYS = ("config", "counters", "policies", "estimates", "replay", "rng")


def _generator(seed: int, channel: str) -> torch.Generator:
    # One generator per channel, so that resuming one channel's data never depends on how
    # far the other one's random stream had advanced.
    return torch.Generator().manual_seed(int(seed) * 2 + CHANNELS.index(channel))


class CascadeTrainer:
    """Algorithm 1 for the attitude, then the position channel of every follower, resumable.

    The trainer holds the replay buffers and the policy-iteration objects; after every
    policy iteration it hands a checkpoint payload to ``save`` (so a killed run redoes at
    most that iteration). It prints nothing: ``on_report(channel, report, step)`` receives
    every :class:`~torchcontain.irl.IterationReport` with the global iteration counter and
    ``progress(desc)`` may return a ``fraction -> None`` callback for long simulations.

    Parameters
    ----------
    cfg : ExperimentConfig
    scenario : Scenario
    save : callable ``(payload, step) -> None``, optional
    on_report, progress : callables, optional
    on_data : callable ``(channel, sim_steps_per_s, step) -> None``, optional
        Called after each data collection.
    """

    def __init__(self, cfg, scenario: Scenario, save=None, on_report=None, progress=None, on_data=None):
        from torchcontain.workflow.config import to_dict
        self.cfg, self.scenario = cfg, scenario
        self._config_dict = to_dict(cfg)
        self.save_fn, self.on_report, self.progress, self.on_data = save, on_report, progress, on_data
        self.stage = CHANNELS[0]
        self.buffers: dict[str, IntervalBuffer | None] = {c: None for c in CHANNELS}
        self.learners: dict[str, PolicyIteration | None] = {c: None for c in CHANNELS}
        self._pending: dict[str, dict | None] = {c: None for c in CHANNELS}
        self.data_wall_s: dict[str, float] = {}
        self.sim_steps_per_s: dict[str, float] = {}
        #: Estimates from the recorded data: ``b_p_hat`` (n_f,) and its fit report (D1).
        self.estimates: dict | None = None

    # ---------------------------------------------------------------- persistence
    @property
    def global_step(self) -> int:
        return sum(pi.iteration for pi in self.learners.values() if pi is not None) + sum(
            int(sd["iteration"]) for c, sd in self._pending.items() if sd is not None and self.learners[c] is None)

    def payload(self, include_replay: bool = True) -> dict:
        """Checkpoint payload: config, counters, learner states, replay buffers, RNG states."""
        from torchcontain.workflow.checkpoint import rng_state
        counters = {"stage": self.stage, "global_step": self.global_step}
        policies = {}
        for c in CHANNELS:
            pi = self.learners[c]
            sd = pi.state_dict() if pi is not None else self._pending[c]
            counters[f"iterations_{c}"] = 0 if sd is None else int(sd["iteration"])
            policies[c] = sd
        replay = ({c: (b.state_dict() if b is not None else None) for c, b in self.buffers.items()}
                  if include_replay else None)
        return {"config": self._config_dict, "counters": counters, "policies": policies,
                "estimates": self.estimates, "replay": replay, "rng": rng_state()}

    def load_payload(self, payload: dict) -> None:
        """Continue from a checkpoint written by :meth:`payload` (same config)."""
        from torchcontain.workflow.checkpoint import CheckpointError, set_rng_state
        if payload["config"] != self._config_dict:
            raise CheckpointError("resume: the checkpoint was written with a different configuration; "
                                  "resume with the same config, or start a new run")
        self.stage = payload["counters"]["stage"]
        replay = payload.get("replay") or {}
        for c in CHANNELS:
            sd = replay.get(c)
            if sd is not None:
                cfg_c = getattr(self.cfg.learner, c)
                buf = IntervalBuffer(self._dt(c), cfg_c.delta_T)
                buf.load_state_dict(sd)
                self.buffers[c] = buf
            self._pending[c] = payload["policies"].get(c)
        self.estimates = payload.get("estimates")
        set_rng_state(payload["rng"])

    def _save(self) -> None:
        if self.save_fn is not None:
            self.save_fn(self.payload(), self.global_step)

    # ---------------------------------------------------------------- stages
    def _dt(self, channel: str) -> float:
        return self.cfg.sim.attitude_dt if channel == "attitude" else self.cfg.sim.position_dt

    def _collect(self, channel: str) -> IntervalBuffer:
        import time
        cfg_c = getattr(self.cfg.learner, channel)
        gen = _generator(self.cfg.learner.seed, channel)
        cb = self.progress(f"{channel} data") if self.progress else None
        t0 = time.perf_counter()
        if channel == "attitude":
            buf, traj = collect_attitude_data(self.scenario, cfg_c, self._dt(channel), gen, progress=cb)
            b_hat, report = estimate_thrust_gain(traj, cfg_c.delta_T)
            self.estimates = {"b_p_hat": b_hat.detach().cpu(), **report}
        else:
            # The behaviour attitude loop (not the learned, stiff one) flies the position data:
            # the flight is then non-stiff and RK4 gives data that satisfy the dynamics to
            # ~1e-9, and the recorded nu_a makes the data exact whatever the attitude does (D7).
            behaviour = LinearPolicy(initial_gain(self.cfg.learner.attitude, self.scenario.n_followers,
                                                  dtype=self.scenario.followers0.dtype,
                                                  device=self.scenario.followers0.device))
            buf, traj = collect_position_data(self.scenario, cfg_c, self.cfg.control, behaviour,
                                              self.b_p_hat(), self._dt(channel), "rk4", gen, progress=cb)
        wall = time.perf_counter() - t0
        self.data_wall_s[channel] = wall
        self.sim_steps_per_s[channel] = (len(traj) - 1) / wall
        if self.on_data is not None:
            self.on_data(channel, self.sim_steps_per_s[channel], self.global_step)
        return buf

    def _learner(self, channel: str) -> PolicyIteration:
        if self.learners[channel] is None:
            cfg_c = getattr(self.cfg.learner, channel)
            pi = make_learner(self.buffers[channel], cfg_c, self.cfg.learner.seed)
            if self._pending[channel] is not None:
                pi.load_state_dict(self._pending[channel])
                self._pending[channel] = None
            self.learners[channel] = pi
        return self.learners[channel]

    def run(self) -> dict:
        """Run (or finish) both channels; returns ``{channel: PIResult-like dict}``."""
        summary = {}
        for channel in CHANNELS:
            if CHANNELS.index(self.stage) > CHANNELS.index(channel) or self.stage == "done":
                pi = self._learner(channel)
                summary[channel] = {"iterations": pi.iteration, "converged": pi.converged}
                continue
            if self.buffers[channel] is None:
                self.buffers[channel] = self._collect(channel)
                self._save()
            pi = self._learner(channel)
            cfg_c = getattr(self.cfg.learner, channel)
            while not pi.converged and pi.iteration < cfg_c.max_iterations:
                report = pi.step()
                if self.on_report is not None:
                    self.on_report(channel, report, self.global_step)
                self._save()
            summary[channel] = {"iterations": pi.iteration, "converged": pi.converged,
                                "hit_iteration_cap": not pi.converged}
            self.stage = CHANNELS[CHANNELS.index(channel) + 1] if channel != CHANNELS[-1] else "done"
            self._save()
        return summary

    # ---------------------------------------------------------------- results
    def b_p_hat(self) -> torch.Tensor:
        """The estimated translational input gain (n_f,) (after the attitude data)."""
        return estimates_b_p_hat(self.estimates)

    def attitude_policy(self) -> FollowerPolicy:
        return FollowerPolicy(self._learner("attitude").actor)

    def position_policy(self) -> FollowerPolicy:
        return FollowerPolicy(self._learner("position").actor)


def load_policies(payload: dict, dtype=torch.float64, device=None) -> dict[str, FollowerPolicy]:
    """The learned actors of a checkpoint as controller policies, checked key by key and shape by shape."""
    from torchcontain.workflow.checkpoint import CheckpointError, load_state_dict_strict
    pols = payload.get("policies") or {}
    out = {}
    for c in CHANNELS:
        sd = pols.get(c)
        if sd is None or "actor" not in sd:
            raise CheckpointError(f"checkpoint: no learned {c} policy (policies.{c}.actor); was training finished?")
        n_f = sd["actor"]["weight"].shape[0]
        actor = make_approximators(n_f, dtype=dtype, device=device)["actor"]
        # Per-learner normalisation buffers get their (n_f, .) shape from a fit; the values
        # are then overwritten by the checkpoint's.
        actor.fit_normalization(torch.ones(n_f, 1, N_DELTA, dtype=dtype, device=device))
        load_state_dict_strict(actor, sd["actor"], name=f"policies.{c}.actor")
        out[c] = FollowerPolicy(actor)
    return out


def estimates_b_p_hat(estimates: dict | None, dtype=torch.float64, device=None) -> torch.Tensor:
    """``b_p_hat`` (n_f,) of a checkpoint's ``estimates`` entry, with a clear error when absent."""
    from torchcontain.workflow.checkpoint import CheckpointError
    if not estimates or "b_p_hat" not in estimates:
        raise CheckpointError("checkpoint: no estimated input gain (estimates.b_p_hat); it is written "
                              "after the attitude data collection")
    return torch.as_tensor(estimates["b_p_hat"], dtype=dtype, device=device)


def learned_gains(policies: dict[str, FollowerPolicy]) -> dict[str, torch.Tensor]:
    """``K`` (n_f, 3, 6) of each learned actor, ``u = K delta``."""
    return {c: p.module.gain().detach() for c, p in policies.items()}


# --------------------------------------------------------------------------- evaluation report
def evaluate_cascades(cfg, scenario: Scenario, policies: dict[str, FollowerPolicy], out_dir, *,
                      estimates: dict, duration: float | None = None, progress=None, logger=None,
                      step: int = 0, extra: dict | None = None) -> dict:
    """Fly the learned and the model-based cascade and write the run's outputs.

    Both cascades use the same estimated input gain ``estimates["b_p_hat"]`` (like with
    like); the model-based one has the game-ARE gains of the true plant (eq. (14)) with the
    ``D`` of the learner's ``Delta`` units (:func:`channel_matrices`).

    Writes ``metrics.json``, ``trajectories.npz`` (learned cascade; every figure is drawn from
    this file), ``trajectories_model_based.npz`` and ``figures/*.png`` into ``out_dir``; logs
    ``eval/*`` scalars and the figures when a :class:`~torchcontain.runlog.RunLogger` is given.
    Returns the metrics dict.
    """
    import json
    import time
    from pathlib import Path

    from torchcontain.workflow.metrics import flight_metrics
    from torchcontain.workflow.plotting import make_paper_figures, save_figures

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    duration = cfg.sim.duration if duration is None else float(duration)
    record_dt = cfg.sim.dt * cfg.sim.record_every
    mb = model_based_gains(scenario, cfg.learner)
    b_hat = estimates_b_p_hat(estimates, dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    # World 0 flies the learned cascade, world 1 the model-based one, in one batch.
    pp = WorldPolicies([policies["position"], LinearPolicy(mb["position"])])
    pa = WorldPolicies([policies["attitude"], LinearPolicy(mb["attitude"])])
    cb = progress("flights (learned, model-based)") if progress else None
    t0 = time.perf_counter()
    flown = fly(scenario, pp, pa, cfg.control, b_hat, duration, cfg.sim.dt, cfg.sim.integrator,
                record_dt=record_dt, progress=cb, n_worlds=2)
    wall = time.perf_counter() - t0
    trajs = {"learned": flown[0], "model_based": flown[1]}
    np.savez_compressed(out_dir / "trajectories.npz", **trajs["learned"])
    np.savez_compressed(out_dir / "trajectories_model_based.npz", **trajs["model_based"])
    with np.load(out_dir / "trajectories.npz") as f:
        learned = {k: f[k] for k in f.files}
    metrics = flight_metrics(learned)
    metrics["model_based"] = flight_metrics(trajs["model_based"])
    K = learned_gains(policies)
    for c in CHANNELS:
        rel = (K[c] - mb[c]).flatten(1).norm(dim=1) / mb[c].flatten(1).norm(dim=1)
        metrics[f"gain_rel_error_{c}_max"] = float(rel.max())
        # Entry by entry, relative to the largest entry of the follower's gain (every axis).
        ent = ((K[c] - mb[c]).abs().amax(dim=(1, 2)) / mb[c].abs().amax(dim=(1, 2)))
        metrics[f"gain_entry_rel_error_{c}_max"] = float(ent.max())
    metrics["gains"] = {"learned": {c: K[c].tolist() for c in ("position", "attitude")},
                        "model_based": {c: mb[c].tolist() for c in ("position", "attitude")}}
    b_true = scenario.params.b_p.to(b_hat)
    metrics["b_p_estimate"] = {"b_p_hat": b_hat.tolist(), "b_p_true": b_true.tolist(),
                               "rel_error_max": float(((b_hat - b_true).abs() / b_true).max())}
    metrics["eval_wall_s"] = wall
    metrics["eval_sim_steps_per_s"] = duration / cfg.sim.dt / wall
    figs = make_paper_figures(learned, label="learned cascade")
    save_figures(figs, out_dir / "figures")
    if logger is not None:
        logger.scalars({"eval/position_error_max_m": metrics["position_error_max_m_after_7s"],
                        "eval/attitude_error_max_deg": metrics["attitude_error_max_deg_after_3s"],
                        "eval/hull_distance_max_m": metrics["hull_distance_max_m_after_10s"],
                        "eval/observer_error_max_final": metrics["observer_error_max_final"],
                        "time/sim_steps_per_s": metrics["eval_sim_steps_per_s"]}, step)
        for name, fig in figs.items():
            logger.figure(f"eval/{name}", fig, step)
    metrics.update(extra or {})
    with open(out_dir / "metrics.json", "w") as f:
        json.dump(metrics, f, indent=2, sort_keys=True)
    return metrics
