"""Integral action (docs/paper-deviations.md, D38): the channels' state [e; e_dot; eta] with
eta = int e dt, learned by the same off-policy IRL, flown with conditional integration."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain import experiments as tr
from torchcontain.control.cascade import HoverAttitudeController
from torchcontain.control.policies import LinearPolicy, WorldPolicies
from torchcontain.experiments.scenarios import paper_scenario, scenario_from_config
from torchcontain.workflow.config import ExperimentConfig, load_config
from torchcontain.workflow.schema import ConfigError

#: The integral action of the default design (configs/paper.yaml), spelled out.
INTEGRAL = [
    "learner.position.integral_weight=17",
    "learner.attitude.integral_weight=900",
    "learner.position.n_intervals=200",
    "learner.position.episodes=4",
    "learner.attitude.n_intervals=192",
]


def _cfg(*overrides):
    return load_config(ExperimentConfig, None, [*INTEGRAL, *overrides])


def _paper_cfg():
    """The paper's channels [e; e_dot] (configs/paper_faithful.yaml)."""
    root = Path(__file__).resolve().parents[1] / "configs"
    return load_config(ExperimentConfig, root / "paper_faithful.yaml", [])


def _gains(sc, cfg):
    return tr.model_based_gains(sc, cfg.learner)


def _fly_nominal_design(world, cfg, duration, dt, integrator="radau5", **kw):
    """World 0 of ``world`` flown by the game-ARE design of the paper's nominal plant
    (``b_p_hat`` the nominal one): what an engineer without the world's numbers flies."""
    nominal = paper_scenario()
    K = _gains(nominal, cfg)
    pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
    return tr.fly(world, pp, pa, cfg.control, nominal.params.b_p, duration, dt, integrator, **kw)[0]


def test_integral_channels_have_nine_states_and_their_block_weight():
    cfg = _cfg()
    Q = cfg.learner.position.Q_matrix()
    assert Q.shape == (9, 9) and torch.equal(Q[6:, 6:], 17.0 * torch.eye(3, dtype=Q.dtype))
    assert torch.equal(Q[:6, :6], 17.0 * torch.eye(6, dtype=Q.dtype)) and not Q[:6, 6:].any()
    K0 = tr.initial_gain(cfg.learner.position, 4)
    assert K0.shape == (4, 3, 9) and not K0[..., 6:].any()  # k0_int = 0: eta mode at 0
    # The game-ARE gain of the augmented channel: its closed loop is Hurwitz with an integral
    # gain (a marginal eta mode would leave the mass offset in place).
    sc = paper_scenario()
    K = _gains(sc, cfg)
    A, B, _ = tr.channel_matrices(sc, "position", integral=True)
    eig = torch.linalg.eigvals(A[0] + B[0] @ K["position"][0])
    # Per axis: the LQ poles -5.735 and -0.677 +- 0.480j (scipy's care on the same matrices).
    slow = eig[eig.real > -1.0]
    assert slow.numel() == 6
    torch.testing.assert_close(
        slow.real, torch.full((6,), -0.677, dtype=slow.real.dtype), atol=1e-3, rtol=0
    )
    torch.testing.assert_close(
        slow.imag.abs(), torch.full((6,), 0.480, dtype=slow.real.dtype), atol=1e-3, rtol=0
    )
    assert K["position"][0, :, 6:].abs().min() < 1e-9 < K["position"][0, :, 6:].abs().max()


def test_integral_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="learner.position.integral_weight"):
        load_config(ExperimentConfig, None, ["learner.position.integral_weight=-1"])
    with pytest.raises(ConfigError, match="learner.attitude.k0_int"):
        load_config(
            ExperimentConfig,
            None,
            ["learner.attitude.integral_weight=null", "learner.attitude.k0_int=0.1"],
        )
    with pytest.raises(ConfigError, match="control.integral_band_m"):
        load_config(ExperimentConfig, None, ["control.integral_band_m=0"])


def _no_acceleration(u_z):
    return torch.zeros(u_z.shape[:-1] + (3,), dtype=u_z.dtype)


def test_the_cascade_reads_the_accelerometer_at_the_collective_it_returns():
    """The exact reference's rate reads the plant's acceleration at the command the cascade
    applies (D3, D36): the collective it hands the accelerometer, once a call, is the u_z it
    returns, also where the limits cut the demand (the team's start, far from its targets)."""
    cfg = _cfg()
    sc = paper_scenario()
    K = _gains(sc, cfg)
    sim = tr.make_simulator(sc, 5e-3, "radau5")
    ctrl = tr.make_cascade(sim, LinearPolicy(K["position"]), LinearPolicy(K["attitude"]),
                           cfg.control, sc.params.b_p)  # fmt: skip
    s0 = tr.initial_state(sim, sc, ctrl)
    seen = []

    def accelerometer(u_z):
        seen.append(u_z.clone())
        return _no_acceleration(u_z)

    for t, limited in ((0.0, False), (0.5, True)):  # hover at t = 0; far off, the demand limited
        seen.clear()
        u, _, sig = ctrl(t, s0, accelerometer=accelerometer)
        assert bool(sig["thrust_limited"].any() | sig["tilt_limited"].any()) == limited, t
        assert len(seen) == 1 and torch.equal(seen[0][..., 0], u[..., 0]), t


def test_the_integrals_are_the_controller_states_and_their_rates_the_errors():
    """eta_p_dot = e (data collection) or e / (1 + |e|^2 / band^2) (flight), eta_Theta_dot =
    Theta - Theta_ref; both integrals enter the channels' states last."""
    cfg = _cfg()
    sc = paper_scenario()
    K = _gains(sc, cfg)
    sim = tr.make_simulator(sc, 5e-3, "radau5")
    pols = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
    prefilter = dataclasses.replace(cfg.control, attitude_reference="prefilter")
    cases = (
        (cfg.control, False, None),
        (cfg.control, True, cfg.control.integral_band_m),
        (prefilter, True, cfg.control.integral_band_m),  # states [prefilter 6 | eta_p | eta_Theta]
    )
    for control, anti_windup, band in cases:
        ctrl = tr.make_cascade(sim, *pols, control, sc.params.b_p, anti_windup=anti_windup)
        off = 6 if control is prefilter else 0
        assert ctrl.n_states == off + 6 and ctrl.integral_band == band
        s0 = tr.initial_state(sim, sc, ctrl)
        eta = torch.randn(
            s0.ctrl.shape, generator=torch.Generator().manual_seed(0), dtype=s0.ctrl.dtype
        )
        s = s0._replace(ctrl=eta)
        _, ctrl_dot, sig = ctrl(0.5, s, accelerometer=_no_acceleration)
        e = s.followers[..., :3] - sig["r"]
        expect = e if band is None else e / (1 + e.pow(2).sum(-1, keepdim=True) / band**2)
        torch.testing.assert_close(ctrl_dot[..., off : off + 3], expect, rtol=1e-15, atol=0)
        dth = s.followers[..., 6:9] - sig["theta_ref"]
        torch.testing.assert_close(ctrl_dot[..., off + 3 :], dth, rtol=1e-15, atol=0)
        assert torch.equal(sig["delta_p"][..., 6:], eta[..., off : off + 3])
        assert torch.equal(sig["delta_theta"][..., 6:], eta[..., off + 3 :])
    hover = HoverAttitudeController(pols[1], 10.0, integral=True)
    x = s0.followers.clone()
    x[..., 6:9] = 0.01
    u, ctrl_dot, sig = hover(0.0, s0._replace(followers=x, ctrl=eta[..., -3:]))
    assert hover.n_states == 3 and torch.equal(ctrl_dot, x[..., 6:9])
    assert torch.equal(sig["delta_theta"][..., 6:], eta[..., -3:])


def test_a_policy_of_the_wrong_size_is_refused():
    sc = paper_scenario()
    sim = tr.make_simulator(sc, 5e-3, "radau5")
    bad = LinearPolicy(torch.zeros(4, 3, 7, dtype=torch.float64))
    good = LinearPolicy(torch.zeros(4, 3, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="position_policy takes 7 states"):
        tr.make_cascade(sim, bad, good, ExperimentConfig().control, sc.params.b_p)
    with pytest.raises(ValueError, match="different sizes"):
        WorldPolicies([good, LinearPolicy(torch.zeros(4, 3, 9, dtype=torch.float64))])


def _static_team(mass: float):
    """The paper's team with leaders at rest (F = 0) and every follower at its containment
    target, no disturbance: a world in equilibrium but for the vehicle being ``mass`` kg, not the 1 kg the
    cascade is designed for."""
    cfg = load_config(
        ExperimentConfig,
        None,
        [
            "scenario.leader_dynamics=linear",
            f"scenario.leader_matrix={[[0.0] * 6] * 6}",
            "scenario.observer_init=target",
            "scenario.disturbance=zero",
        ],
    )
    sc = scenario_from_config(cfg.scenario)
    target = sc.observers0
    fol = sc.followers0.clone()
    fol[:, :6] = target
    return dataclasses.replace(
        sc,
        followers0=fol,
        params=dataclasses.replace(sc.params, m=torch.full_like(sc.params.m, mass)),
    )


@pytest.mark.slow
def test_integral_action_removes_the_offset_of_a_lighter_vehicle():
    """A 20 % lighter vehicle under the nominal design (b_p_hat = 1, the paper's gains) holds
    its hover with a feedback nu = g (1 / b_p - 1 / b_p_hat) = -0.2 g, so it hovers above its
    target by 0.2 g / k_p = 0.489 m (the paper's k_p = 4.009). Integral action
    drives it to zero (integral poles -0.68 +- 0.48j; conditional integration slows them
    for errors near its 1 m band). Measured at 10 s: 0.48938 m (paper, 3e-5 from the
    prediction) and 4.0e-4 m (integral). An equilibrium does not depend on the step, so Radau
    at 20 ms resolves it."""
    sc = _static_team(0.8)
    out = {}
    for name, cfg in (("paper", _paper_cfg()), ("integral", _cfg())):
        fl = _fly_nominal_design(sc, cfg, 10.0, 0.02, record_dt=0.02)
        out[name] = np.linalg.norm(fl["follower_pos"][-1] - fl["follower_ref_pos"][-1], axis=-1)
    np.testing.assert_allclose(out["paper"], 0.2 * 9.81 / 4.009, rtol=3e-4)
    assert out["integral"].max() < 4e-3


@pytest.mark.slow
def test_integral_channels_are_learned_from_data_and_reload_from_the_checkpoint():
    """Algorithm 1 on the 9-state channels (eta recorded as the controller's state) learns the
    game-ARE gains of the augmented plant; measured (seed 0): position 2.7e-5, attitude
    1.2e-4, entry-wise relative. The checkpoint's actors reload as 9-state policies."""
    cfg = _cfg()
    sc = paper_scenario()
    trainer = tr.CascadeTrainer(cfg, sc)
    trainer.run()
    K = _gains(sc, cfg)
    for c, pol, tol in (
        ("position", trainer.position_policy(), 3e-4),
        ("attitude", trainer.attitude_policy(), 1e-3),
    ):
        err = (pol.K - K[c]).abs().amax(dim=(-2, -1)) / K[c].abs().amax(dim=(-2, -1))
        assert pol.K.shape == (4, 3, 9) and float(err.max()) < tol, c
    loaded = tr.load_policies(trainer.payload(include_replay=False))
    for c in ("position", "attitude"):
        assert torch.equal(loaded[c].K, getattr(trainer, f"{c}_policy")().K)


@pytest.mark.slow
def test_monte_carlo_world_22_flies_through_its_rotor_chatter():
    """World 22 of the Monte Carlo ranges (seed 0) under the default design: a follower's
    rotors chatter at their w^2 >= 0 limit from 0.19 s, where no Radau step of 5 ms / 64
    converges. With 6 halvings (the earlier limit) the accepted steps diverge and the follower
    flips at 0.26 s (measured: |roll| 5e9 deg at 0.3 s); with the default 10 (D29) it keeps
    within its 45 deg tilt limit."""
    from torchcontain.experiments.randomize import draw_worlds

    root = Path(__file__).resolve().parents[1] / "configs"
    cfg = load_config(ExperimentConfig, root / "paper.yaml", [])
    ranges = load_config(ExperimentConfig, root / "montecarlo.yaml", []).scenario.ranges
    world = draw_worlds(paper_scenario(), ranges, 1, seed=0, start=22)
    fl = _fly_nominal_design(world, cfg, 0.28, cfg.sim.dt, cfg.sim.integrator, strict=False)
    assert "nonfinite" not in fl
    assert np.degrees(np.abs(fl["follower_att"][..., :2]).max()) < 46


def test_a_checkpoint_whose_channels_differ_from_the_config_is_refused():
    """paper.pt's 9-state policies with a config of the paper's 6-state channels: the
    model-based comparison would be designed for other states, so evaluation refuses it."""
    from torchcontain.experiments.evaluation import check_team

    root = Path(__file__).resolve().parents[1]
    payload = torch.load(root / "checkpoints" / "paper.pt", weights_only=True)
    policies = tr.load_policies(payload)
    check_team(policies, paper_scenario(), _cfg().learner)
    with pytest.raises(ConfigError, match=r"learner\.attitude\.integral_weight: .* takes 9 states"):
        check_team(policies, paper_scenario(), _paper_cfg().learner)
