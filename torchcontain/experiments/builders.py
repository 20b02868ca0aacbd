"""Builders shared by data collection and evaluation: the environment, the cascade, the
initial state, and the behaviour policies of Algorithm 1."""

from __future__ import annotations

import math

import torch

from torchcontain.control.cascade import DEFAULT_SOFT_START_S, CascadeController
from torchcontain.control.policies import CHANNEL_STATE_SIZES
from torchcontain.control.prefilter import PositionReferenceFilter, ReferencePrefilter
from torchcontain.control.reference import ObserverReference
from torchcontain.experiments.scenarios import Scenario
from torchcontain.sim.actuators import RotorLag
from torchcontain.sim.noise import bind_worlds
from torchcontain.sim.params import GRAVITY
from torchcontain.sim.signals import SumOfSinusoids
from torchcontain.sim.simulator import TeamSimulator
from torchcontain.sim.state import TeamState
from torchcontain.workflow.config import ChannelLearnerConfig, ControlConfig

#: Channel error dimension and input dimension (both channels).
N_DELTA, N_INPUT = 6, 3


def initial_gain(
    cfg: ChannelLearnerConfig, n_f: int, dtype=torch.float64, device=None
) -> torch.Tensor:
    """Initial admissible policy ``u = -(k0_pos e + k0_vel e_dot [+ k0_int eta])`` as gains
    (n_f, 3, cfg.n_state)."""
    eye = torch.eye(3, dtype=dtype, device=device)
    k = (cfg.k0_pos, cfg.k0_vel) + ((cfg.k0_int,) if cfg.integral_weight is not None else ())
    K = -torch.cat([ki * eye for ki in k], dim=1)
    return K.expand(n_f, 3, cfg.n_state).clone()


def hover_w2(scenario: Scenario) -> torch.Tensor:
    """Each rotor's squared speed in hover, ``m g / (4 k_omega)`` [(rad/s)^2], batch of the params."""
    p = scenario.params
    return p.m * GRAVITY / (4.0 * p.k_omega)


def make_simulator(
    scenario: Scenario, dt: float, integrator: str, disturbance=None, **options
) -> TeamSimulator:
    """The environment: with :func:`plant_controller` the world's side of the plant's readers
    (the comparison's and the reports' are listed in D1; the learner is none of them).

    ``dt`` is the simulator step [s]; ``integrator`` one of ``"radau5"`` (the evaluation
    default, D27), ``"rk4"``, ``"ros2"``, ``"ros2w"``, ``"exp2"``; ``disturbance`` replaces
    the scenario's (forces [N], torques [N m]). ``options`` go to
    :class:`~torchcontain.sim.simulator.TeamSimulator` (e.g. ``exogenous_substeps``,
    ``compile``). The rotor limit is ``scenario.w2_max_ratio`` times
    the hover value, per rotor.
    """
    if scenario.w2_max_ratio is not None:
        options.setdefault("w2_max", scenario.w2_max_ratio * hover_w2(scenario))
    # Each simulator samples its own copies of the world's random processes (bind_worlds).
    options.setdefault("links", bind_worlds(scenario.links))
    options.setdefault("sensors", bind_worlds(scenario.sensors))
    return TeamSimulator(
        scenario.params,
        scenario.graph,
        leader_dynamics=scenario.leader_dynamics,
        disturbance=bind_worlds(scenario.disturbance if disturbance is None else disturbance),
        observer_gain=scenario.observer_gain,
        integrator=integrator,
        dt=dt,
        **options,
    )


def make_cascade(
    sim: TeamSimulator,
    position_policy,
    attitude_policy,
    control: ControlConfig,
    b_p_hat,
    exploration_position=None,
    anti_windup: bool = True,
) -> CascadeController:
    """The cascade controller of the paper with the documented limits and reference scheme.

    ``b_p_hat`` (n_f,) is the estimated translational input gain (:func:`estimate_thrust_gain`);
    no vehicle number of ``sim`` is read. A channel whose policy takes 9 states flies with
    integral action (D38); the position integral is conditional (``control.integral_band_m``)
    unless ``anti_windup=False`` (data collection, where ``eta_dot = e`` must hold exactly).
    """
    integral = [
        _takes_integral(name, pol)
        for name, pol in (
            ("position_policy", position_policy),
            ("attitude_policy", attitude_policy),
        )
    ]
    prefilter = (
        ReferencePrefilter(control.prefilter_omega, control.prefilter_zeta)
        if control.attitude_reference == "prefilter"
        else None
    )
    b = torch.as_tensor(b_p_hat, dtype=sim.dtype, device=sim.device)
    bound = lambda frac: None if frac is None else frac * GRAVITY / b  # noqa: E731
    return CascadeController(
        position_policy,
        attitude_policy,
        ObserverReference(sim),
        b,
        yaw_ref=control.yaw_ref,
        tilt_max=None if control.tilt_max_deg is None else math.radians(control.tilt_max_deg),
        min_thrust=bound(control.min_thrust_fraction),
        max_thrust=bound(control.max_thrust_fraction),
        attitude_reference=control.attitude_reference,
        prefilter=prefilter,
        position_reference=control.position_reference,
        position_filter=(
            PositionReferenceFilter(
                control.position_filter_omega,
                control.position_filter_start_omega,
                control.soft_start_s or DEFAULT_SOFT_START_S,
            )
            if control.position_reference == "filtered"
            else None
        ),
        soft_start=control.soft_start_s,
        limit_knee=control.limit_knee,
        exploration_position=exploration_position,
        position_integral=integral[0],
        attitude_integral=integral[1],
        integral_band=control.integral_band_m if integral[0] and anti_windup else None,
    )


def _takes_integral(name: str, policy) -> bool:
    n = getattr(policy, "n", None)
    if n is None:
        raise ValueError(
            f"make_cascade: {name} must say the size of the state it takes (an attribute n, "
            f"as LinearPolicy and WorldPolicies have)"
        )
    paper, integral = CHANNEL_STATE_SIZES
    if n not in CHANNEL_STATE_SIZES:
        raise ValueError(
            f"make_cascade: {name} takes {n} states, expected {paper} ([e; e_dot]) or "
            f"{integral} ([e; e_dot; eta], integral action)"
        )
    return n == integral


def plant_controller(scenario: Scenario, controller):
    """``controller`` as the world flies it: through the scenario's rotor dynamics
    (:class:`~torchcontain.sim.actuators.RotorLag`, starting at hover) when it has them."""
    if scenario.rotor_tau is None:
        return controller
    hover = hover_w2(scenario)
    w2_max = None if scenario.w2_max_ratio is None else scenario.w2_max_ratio * hover.unsqueeze(-1)
    return RotorLag(controller, scenario.rotor_tau, hover, w2_max)


def initial_state(
    sim: TeamSimulator, scenario: Scenario, controller, n_worlds: int | None = None
) -> TeamState:
    """The scenario's start (leaders, followers, observers; positions [m], velocities [m/s],
    angles [rad], rates [rad/s]) for ``sim``, in ``n_worlds`` copies (default: the scenario's
    worlds), with the controller's own states from its ``initial_state`` where it has any
    (``controller.n_states``: the reference prefilter, the integral of the position error)."""
    n_c = getattr(controller, "n_states", 0)
    s0 = sim.initial_state(
        scenario.leaders0, scenario.followers0, scenario.observers0, n_c=n_c, n_worlds=n_worlds
    )
    return s0._replace(ctrl=controller.initial_state(s0)) if n_c else s0


def exploration_signal(
    shape, cfg: ChannelLearnerConfig, amplitude: float, generator: torch.Generator, dtype, device
):
    """A random sum of ``cfg.exploration_terms`` sinusoids of ``shape``, frequencies in
    ``[cfg.exploration_w_min, cfg.exploration_w_max]`` [rad/s], each of ``amplitude`` (the
    channel input's units: (rad/s)^2 for the commands ``u_p`` and ``u_Theta``, N or N m for a
    disturbance injection), drawn
    from ``generator``: the off-policy behaviour's excitation (D18, D22)."""
    return SumOfSinusoids.random(
        shape,
        cfg.exploration_terms,
        amplitude,
        cfg.exploration_w_min,
        cfg.exploration_w_max,
        generator=generator,
        dtype=dtype,
    ).to(device)


def learner_layout(x: torch.Tensor) -> torch.Tensor:
    """(T, W, n_f, k) -> (n_f, W, T, k): one learner per follower, one episode per world."""
    return x.permute(2, 1, 0, 3).contiguous()
