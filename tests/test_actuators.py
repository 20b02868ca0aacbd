"""Rotor dynamics and limits of the plant (plant.rotor_tau, plant.w2_max_ratio; D33)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments import builders
from torchcontain.experiments.evaluation import fly
from torchcontain.experiments.gains import model_based_gains
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.sim.actuators import RotorLag
from torchcontain.sim.dynamics import ALLOCATION
from torchcontain.sim.params import GRAVITY
from torchcontain.workflow.config import ConfigError, ExperimentConfig, load_config


def _setup(*overrides):
    cfg = load_config(ExperimentConfig, None, list(overrides))
    return cfg, scenario_from_config(cfg.scenario, plant=cfg.plant)


class _Constant:
    """A controller that always commands ``u`` (W, n_f, 4)."""

    n_states = 0

    def __init__(self, u):
        self.u = u

    def __call__(self, t, state):
        return self.u.expand(*state.followers.shape[:-1], 4), None, {}


def test_rotors_follow_their_demand_with_the_time_constant_and_stay_below_the_limit():
    cfg, sc = _setup("plant.rotor_tau=0.02", "plant.w2_max_ratio=2.0", "scenario.disturbance=zero")
    sim = builders.make_simulator(sc, 1e-3, "rk4")
    hover = builders.hover_w2(sc)  # m g / (4 k_omega) = 9.81 / 4 for the paper's vehicle
    assert torch.allclose(hover, torch.full((4,), GRAVITY / 4, dtype=torch.float64))
    # Demand every rotor at 3x hover (above the 2x limit): a pure collective, no torque.
    w2_demand = torch.full((4,), 3.0, dtype=torch.float64) * hover[0]
    ctrl = builders.plant_controller(sc, _Constant(w2_demand @ ALLOCATION.T))
    assert isinstance(ctrl, RotorLag) and ctrl.n_states == 4
    s0 = builders.initial_state(sim, sc, ctrl)
    assert torch.equal(s0.ctrl, hover[0] * torch.ones(1, 4, 4, dtype=torch.float64))
    traj = sim.rollout(s0, ctrl, 0.1, record_every=1)
    # First order towards the limited demand 2 hover: w = hover (2 - exp(-t / tau)).
    expect = hover[0] * (2.0 - torch.exp(-traj.t / 0.02))
    err = (traj.ctrl[:, 0] - expect[:, None, None]).abs().max()
    assert err < 1e-7 * hover[0], err  # RK4 at h = tau / 20: measured 1.2e-8 relative
    assert bool((traj.ctrl <= 2.0 * hover[0]).all())
    # The vehicle gets the rotors' thrust, not the demand: k_omega sum(w) / m - g up.
    acc = traj.accel[:, 0, 0, 2]
    torch.testing.assert_close(
        acc, 4 * traj.ctrl[:, 0, 0].sum(-1) / 4 - GRAVITY, rtol=1e-12, atol=1e-12
    )


@pytest.mark.slow
def test_a_vanishing_rotor_lag_reproduces_the_plant_without_lag():
    """tau = 1e-7 s against no lag, the model-based cascade's first 0.5 s (soft start, tilt
    limit) under Radau at 5 ms. Measured: 4.6e-8 m and 7.7e-8 rad (the difference is O(tau):
    6.8e-7 m at tau = 1e-6 s)."""
    flights = []
    for ov in ([], ["plant.rotor_tau=1e-7"]):
        cfg, sc = _setup(*ov)
        K = model_based_gains(sc, cfg.learner)
        pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
        flights.append(
            fly(sc, pp, pa, cfg.control, sc.params.b_p, 0.5, cfg.sim.dt, cfg.sim.integrator)[0]
        )
    base, lag = flights
    assert np.abs(lag["follower_pos"] - base["follower_pos"]).max() < 5e-7
    assert np.abs(lag["follower_att"] - base["follower_att"]).max() < 1e-6
    assert base["tilt_limited"].any()


@pytest.mark.parametrize(
    "override, match",
    [
        ("plant.rotor_tau=0", r"^plant\.rotor_tau: expected a finite value > 0"),
        ("plant.w2_max_ratio=1.0", r"^plant\.w2_max_ratio: expected a value in \(1"),
    ],
)
def test_bad_plant_values_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(ExperimentConfig, None, [override])


def test_rotors_of_randomised_worlds_start_at_their_own_hover():
    from torchcontain.experiments.randomize import draw_worlds

    cfg, sc = _setup(
        "scenario.ranges.mass_scale=[0.8, 1.2]", "plant.rotor_tau=0.02", "plant.w2_max_ratio=2.0"
    )
    worlds = draw_worlds(sc, cfg.scenario.ranges, 2, seed=0)
    K = model_based_gains(sc, cfg.learner)
    sim = builders.make_simulator(worlds, cfg.sim.dt, cfg.sim.integrator)
    ctrl = builders.plant_controller(
        worlds,
        builders.make_cascade(
            sim,
            LinearPolicy(K["position"]),
            LinearPolicy(K["attitude"]),
            cfg.control,
            sc.params.b_p,
        ),
    )
    s0 = builders.initial_state(sim, worlds, ctrl, n_worlds=2)
    hover = worlds.params.m * GRAVITY / (4 * worlds.params.k_omega)  # (2, 4): per world
    assert torch.equal(s0.ctrl[..., -4:], hover.unsqueeze(-1).expand(2, 4, 4))
    # Radau evaluates 13 and 3 copies of the worlds: each copy keeps its world's limits.
    traj = sim.rollout(s0, ctrl, 0.1, record_every=10)
    assert bool(torch.isfinite(traj.followers).all())
    assert bool((traj.ctrl[..., -4:] <= 2.0 * hover[None, :, :, None] * (1 + 1e-12)).all())
