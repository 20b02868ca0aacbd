"""The paper scenario, the exact reference derivatives, the W-method integrator and the
data-collection pipeline of torchcontain.experiments."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain import experiments as tr
from torchcontain import paper
from torchcontain.control.policies import LinearPolicy, WorldPolicies
from torchcontain.experiments.scenarios import paper_scenario
from torchcontain.sim.graph import ObserverGainWarning
from torchcontain.sim.observer import observer_error
from torchcontain.workflow.config import ExperimentConfig, load_config

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "paper.pt"


def test_paper_graph_meets_the_observer_bound_and_gives_distinct_targets(paper_setup):
    _, sc, _ = paper_setup
    bound = sc.graph.observer_gain_lower_bound(sc.leader_lipschitz)
    assert 0 < bound < paper.OBSERVER_GAIN
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObserverGainWarning)
        sc.graph.check_observer_gain(paper.OBSERVER_GAIN, sc.leader_lipschitz)
    with pytest.warns(ObserverGainWarning):
        sc.graph.check_observer_gain(0.5 * bound, sc.leader_lipschitz)
    # Containment targets: rows of M^-1 W are convex weights, all positive, pairwise distinct.
    Wt = torch.linalg.solve(sc.graph.M, sc.graph.pinning)
    torch.testing.assert_close(Wt.sum(1), torch.ones(4, dtype=torch.float64), rtol=0, atol=1e-12)
    assert (Wt > 0).all()
    assert torch.cdist(Wt, Wt)[~torch.eye(4, dtype=torch.bool)].min() > 0.05


def test_observer_initialisations(paper_setup):
    _, sc, _ = paper_setup
    # Default, distributed: each observer at its own follower (D4).
    torch.testing.assert_close(sc.observers0, sc.followers0[:, :6], rtol=0, atol=0)
    # Centralised option: at the fixed point of eq. (7) for the initial leader states.
    tgt = paper_scenario(observer_init="target")
    eps = observer_error(tgt.observers0, tgt.leaders0, tgt.graph.A, tgt.graph.pinning)
    torch.testing.assert_close(eps, torch.zeros_like(eps), rtol=0, atol=1e-12)
    assert not torch.allclose(tgt.observers0, sc.observers0)


def test_model_based_gains_of_the_paper_plant(paper_setup):
    _, _, K = paper_setup
    # m = 1, so D_p = [0; I]: the LQ special case, K = -[4.0090 I, 5.7078 I] (tests/test_game.py).
    torch.testing.assert_close(
        K["position"][:, :, :3],
        -4.0090 * torch.eye(3, dtype=torch.float64).expand(4, 3, 3),
        rtol=0,
        atol=1e-4,
    )
    torch.testing.assert_close(
        K["position"][:, :, 3:],
        -5.7078 * torch.eye(3, dtype=torch.float64).expand(4, 3, 3),
        rtol=0,
        atol=1e-4,
    )


def _cascade_sim(sc, K, integrator, dt):
    cfg = ExperimentConfig()
    sim = tr.make_simulator(sc, dt, integrator)
    ctrl = tr.make_cascade(
        sim, LinearPolicy(K["position"]), LinearPolicy(K["attitude"]), cfg.control, sc.params.b_p
    )
    return sim, ctrl, tr.initial_state(sim, sc, ctrl)


def test_reference_rates_are_the_time_derivatives_of_the_reference(paper_setup):
    """r_dot, r_ddot, r_dddot of ObserverReference equal central differences of the recorded
    r, r_dot, r_ddot (target start: smooth references; h = 5e-4 s: a central difference's
    error is h^2/6 times the third derivative)."""
    _, _, K = paper_setup
    sc = paper_scenario(observer_init="target")
    sim, ctrl, s0 = _cascade_sim(sc, K, "ros2w", 5e-4)
    with torch.no_grad():
        traj = sim.rollout(s0, ctrl, 0.2, record_every=1)
    ref = ctrl.reference
    h = 5e-4
    r, rd, rdd = (traj.signals[k][:, 0] for k in ("r", "r_dot", "r_ddot"))
    rddd = torch.stack([ref(traj.state(k))[3][0] for k in range(len(traj))])
    for a, da, tol in ((r, rd, 1e-4), (rd, rdd, 1e-3), (rdd, rddd, 1e-3)):
        fd = (a[2:] - a[:-2]) / (2 * h)
        assert ((fd - da[1:-1]).abs().max() / da.abs().max()) < tol
    # The naive reference velocity v_hat differs from r_dot by rho * eps_p: the distinction matters.
    assert (traj.observers[:, 0, :, 3:] - rd).abs().max() > 1e-3


@pytest.mark.parametrize("integral", [False, True])
def test_exact_reference_rate_is_the_time_derivative_of_theta_r(paper_setup, integral):
    """In a flight (accelerometer, observers, soft start, smooth limits, exploration on the
    position command) the exact rate equals central differences of the recorded Theta_r
    (h = 1e-4 s: error ~h^2), and the attitude follows Theta_r itself. With integral action
    (D38, eta_dot = e: the observers start 10 m off, so eta_dot is large) the rate's direction
    includes eta_dot: measured 3.9e-6 relative over 0.03 s, 4.6e-3 without it."""
    cfg, sc, K = paper_setup
    from torchcontain.sim.signals import SumOfSinusoids

    if integral:
        over = ["learner.position.integral_weight=17", "learner.attitude.integral_weight=900"]
        cfg = load_config(ExperimentConfig, None, over)
        K = tr.model_based_gains(sc, cfg.learner)
    sc = paper_scenario(observer_init="target")
    sim = tr.make_simulator(sc, 1e-4, "ros2w")
    e_p = SumOfSinusoids.random(
        (1, 4, 3), 3, 0.5, 0.5, 5.0, generator=torch.Generator().manual_seed(0)
    )
    ctrl = tr.make_cascade(
        sim,
        LinearPolicy(K["position"]),
        LinearPolicy(K["attitude"]),
        cfg.control,
        sc.params.b_p,
        exploration_position=e_p,
        anti_windup=False,
    )
    assert ctrl.uses_accelerometer and ctrl.soft_start == 1.0
    with torch.no_grad():
        traj = sim.rollout(tr.initial_state(sim, sc, ctrl), ctrl, 0.03 if integral else 0.1)
    th, rate = traj.signals["theta_ref_raw"][:, 0], traj.signals["theta_ref_dot"][:, 0]
    fd = (th[2:] - th[:-2]) / 2e-4
    assert rate.abs().max() > 0.1
    assert (fd - rate[1:-1]).abs().max() / rate.abs().max() < (4e-5 if integral else 1e-4)
    if not integral:  # 30 ms are too short for this check (2 % there)
        assert (traj.followers[:, 0, :, 6:9] - th).abs().max() < 1e-2 * th.abs().max()


def test_ros2w_agrees_with_full_jacobian_ros2_and_is_stable_where_rk4_is_not(paper_setup):
    _, _, K = paper_setup
    sc = paper_scenario(observer_init="target")
    finals = {}
    for integ in ("ros2w", "ros2"):
        sim, ctrl, s0 = _cascade_sim(sc, K, integ, 2e-3)
        with torch.no_grad():
            finals[integ] = sim.rollout(s0, ctrl, 0.1).followers[-1]
    # Both are order-2 schemes with different W: they agree to their discretisation error
    # (components below 1e-2 in size, e.g. the yaw that stays ~1e-5 rad, are compared absolutely).
    # The rates (components 9-11) are the stiff components (eigenvalues ~ -3e7 1/s): after a
    # step each scheme leaves its own O(h) error there, so positions, velocities and angles
    # are compared (measured: 2.2e-3 relative on the largest, a velocity).
    scale = finals["ros2"][..., :9].abs().amax(dim=(0, 1)).clamp_min(1e-2)
    assert ((finals["ros2w"] - finals["ros2"])[..., :9].abs().amax(dim=(0, 1)) / scale).max() < 5e-3
    # The learned-size attitude loop (eigenvalues ~ -3e7 1/s) cannot be integrated explicitly.
    sim, ctrl, s0 = _cascade_sim(sc, K, "rk4", 2e-3)
    from torchcontain.sim.simulator import NonFiniteStateError

    with pytest.raises(NonFiniteStateError):
        sim.rollout(s0, ctrl, 0.1)


@pytest.mark.slow
def test_position_data_satisfy_the_channel_dynamics(paper_setup):
    """delta(t+dT) - delta(t) = int (A delta + B nu_a + D d_p) on the recorded intervals, with
    the recorded nu_a and d_p [N] and the plant's B, D (unknown to the learner): the identity
    the learner relies on, up to RK4's error at sim.position_dt (measured ~1e-8)."""
    cfg, sc, K = paper_setup
    c = cfg.learner.position
    c.n_intervals = 10
    behaviour = LinearPolicy(tr.initial_gain(cfg.learner.attitude, 4))
    buf, traj = tr.collect_position_data(
        sc,
        c,
        cfg.control,
        behaviour,
        sc.params.b_p,
        cfg.sim.position_dt,
        "rk4",
        torch.Generator().manual_seed(0),
    )
    # The same flight identifies b_p and, its force being excited, 1/m (both 1 for the paper).
    b_hat, report = tr.estimate_thrust_gain(traj, c.delta_T)
    torch.testing.assert_close(b_hat, torch.ones(4, dtype=torch.float64), rtol=1e-6, atol=0)
    torch.testing.assert_close(
        torch.tensor(report["inv_m_hat"], dtype=torch.float64),
        torch.ones(4, dtype=torch.float64),
        rtol=1e-6,
        atol=0,
    )
    d = buf.data()
    A, B, D = tr.channel_matrices(sc, "position")
    rhs = (
        d.Z @ A.transpose(-1, -2).unsqueeze(1)
        + d.u @ B.transpose(-1, -2).unsqueeze(1)
        + d.Delta @ D.transpose(-1, -2).unsqueeze(1)
    )
    w = torch.ones(d.Z.shape[2], dtype=torch.float64)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    integral = (rhs * (w * d.dt / 3)[None, None, :, None]).sum(2)
    increment = d.Z[:, :, -1] - d.Z[:, :, 0]
    assert (increment - integral).norm() / increment.norm() < 1e-6


@pytest.mark.slow
def test_attitude_channel_learned_from_data_matches_the_game_are(paper_setup):
    """The hover experiment plus Algorithm 1 recovers the game-ARE attitude gain of the true model
    (measured 1.7e-4 relative, seed 0); Delta is the torque as applied [N m], D = [0; 1/J]."""
    cfg, sc, K = paper_setup
    buf, traj = tr.collect_attitude_data(
        sc, cfg.learner.attitude, cfg.sim.attitude_dt, torch.Generator().manual_seed(0)
    )
    assert not traj.saturated.any()
    pi = tr.make_learner(buf, cfg.learner.attitude, seed=0)
    res = pi.run(cfg.learner.attitude.max_iterations)
    assert res.converged
    rel = (pi.actor.gain() - K["attitude"]).flatten(1).norm(dim=1) / K["attitude"].flatten(1).norm(
        dim=1
    )
    assert rel.max() < 1e-3


def test_world_policies_fly_each_world_as_alone(paper_setup):
    """Two cascades as two worlds of one batch (exact reference rate) equal each flown alone: the
    per-world dispatch survives the controller's batch copies and the Jacobian's tangents (ROS2
    with the exact Jacobian: equal to 2.0e-12 relative, measured; ROS2-W's finite-difference blocks depend on the
    batch's rounding and move the result by ~1e-6 relative, with or without WorldPolicies)."""
    cfg, sc, K = paper_setup
    other = {c: 0.9 * K[c] for c in K}
    alone = [
        tr.fly(
            sc,
            LinearPolicy(k["position"]),
            LinearPolicy(k["attitude"]),
            cfg.control,
            sc.params.b_p,
            0.2,
            5e-3,
            "ros2",
        )[0]
        for k in (K, other)
    ]
    both = tr.fly(
        sc,
        WorldPolicies([LinearPolicy(K["position"]), LinearPolicy(other["position"])]),
        WorldPolicies([LinearPolicy(K["attitude"]), LinearPolicy(other["attitude"])]),
        cfg.control,
        sc.params.b_p,
        0.2,
        5e-3,
        "ros2",
        n_worlds=2,
    )
    for a, b in zip(alone, both, strict=True):
        for key in ("follower_pos", "follower_att", "follower_att_ref"):
            # Measured 2.0e-12 (follower_att).
            assert abs(a[key] - b[key]).max() <= 2e-11 * max(1.0, abs(a[key]).max()), key
    assert abs(both[0]["follower_att"] - both[1]["follower_att"]).max() > 1e-6


def test_world_policies_need_a_multiple_of_their_worlds(paper_setup):
    cfg, sc, K = paper_setup
    pp = WorldPolicies([LinearPolicy(K["position"])] * 2)
    pa = WorldPolicies([LinearPolicy(K["attitude"])] * 2)
    with pytest.raises(ValueError, match="multiple"):
        tr.fly(sc, pp, pa, cfg.control, sc.params.b_p, 0.1, 5e-3, "ros2w", n_worlds=3)
    with pytest.raises(ValueError, match="multiple"):
        pp(torch.zeros(3, 4, 6, dtype=torch.float64))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "tol_m", "tol_deg"),
    [("paper_faithful.pt", 2e-6, 1e-4), ("paper.pt", 5e-6, 6e-4)],
)
def test_radau5_cascade_flight_agrees_with_a_half_step_flight_at_every_sample(name, tol_m, tol_deg):
    """A released cascade's first 1.2 s (soft start, observer start-up, follower 1's tilt
    limit entered at 0.29 s and left at 0.96 s) under Radau IIA at the evaluation step 5 ms
    against 2.5 ms, at every 10 ms sample. Measured, the paper's channels: 3.0e-7 m and
    1.5e-5 deg (with D29's further Newton iterations and error estimate; 4.0e-7 m and
    2.5e-5 deg with its convergence check alone); the 2.5 ms flight is itself ~18x closer to
    a 1.25 ms one (1.7e-8 m, 8.6e-7 deg), so the difference is the 5 ms flight's error. The
    default's integral action: 1.5e-6 m and 6.6e-5 deg (9.4e-7 m and 1.2e-4 deg before; its
    stiffer position loop and the attitude integral; 2.5 ms is 4.9e-8 m and 8.4e-6 deg from
    1.25 ms). The whole 20 s flight: python -m train.bench --sections accuracy (D27)."""
    from torchcontain.workflow.checkpoint import load_checkpoint

    payload = load_checkpoint(CHECKPOINT.parent / name, expected_keys=tr.CHECKPOINT_KEYS)
    pol = tr.load_policies(payload)
    b_hat = tr.estimates_b_p_hat(payload["estimates"])
    cfg, sc = ExperimentConfig(), paper_scenario()
    assert cfg.sim.integrator == "radau5" and cfg.sim.dt == 5e-3

    def flight(dt):
        pp, pa = pol["position"], pol["attitude"]
        return tr.fly(sc, pp, pa, cfg.control, b_hat, 1.2, dt, "radau5")[0]

    f, ref = flight(5e-3), flight(2.5e-3)
    dp = np.abs(f["follower_pos"] - ref["follower_pos"]).max()
    da = np.degrees(np.abs(f["follower_att"] - ref["follower_att"]).max())
    assert f["tilt_limited"].any()  # the window holds the knee crossings
    assert dp <= tol_m and da <= tol_deg, (dp, da)


def test_radau5_stacked_stages_equal_stage_by_stage(paper_setup):
    """The cascade accepts per-world times, so Radau's three stages are one evaluation on 3 W
    worlds; turning that off (stage by stage, as for any other controller) gives the same
    flight up to rounding (measured 2e-11 relative after 0.2 s)."""
    cfg, sc, K = paper_setup
    out = []
    for stacked in (True, False):
        sim = tr.make_simulator(sc, 5e-3, "radau5")
        ctrl = tr.make_cascade(
            sim,
            LinearPolicy(K["position"]),
            LinearPolicy(K["attitude"]),
            cfg.control,
            sc.params.b_p,
        )
        assert ctrl.accepts_world_time
        ctrl.accepts_world_time = stacked
        s = tr.initial_state(sim, sc, ctrl, n_worlds=2)
        out.append(sim.advance(0.0, s, ctrl, 40).pack())
    assert (out[0] - out[1]).abs().max() <= 1e-9 * out[1].abs().max()


@pytest.mark.slow
def test_radau5_halves_a_step_whose_newton_iteration_does_not_converge(monkeypatch):
    """Follower 9 of configs/team_16x6.yaml starts 16 m from its target and turns at its tilt
    limit within 0.3 s: the frozen-Jacobian Newton iteration of a 5 ms step does not converge
    there. Without the halving (D29; no halving left also means no further Newton
    iterations) the flight diverges (measured |Theta| ~ 6e17 deg at 0.45 s); with it, it agrees with a 2.5 ms flight (measured 1.4e-6 m, 1.3e-4 deg; 2.5 ms
    against 1.25 ms: 8.3e-8 m, 8.3e-6 deg, so the difference is the 5 ms flight's error;
    4.3e-7 m and 4.5e-5 deg with the convergence check alone, before D29's further Newton
    iterations and error estimate, which accept some steps here that it halved)."""
    from torchcontain.experiments.gains import model_based_gains
    from torchcontain.experiments.scenarios import scenario_from_config
    from torchcontain.sim.simulator import TeamSimulator
    from torchcontain.workflow.config import load_config

    cfg = load_config(ExperimentConfig, Path(__file__).parents[1] / "configs" / "team_16x6.yaml")
    sc = scenario_from_config(cfg.scenario)
    K = model_based_gains(sc, cfg.learner)

    def flight(dt, options=None):
        pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
        return tr.fly(sc, pp, pa, cfg.control, sc.params.b_p, 0.45, dt, "radau5", strict=False,
                      sim_options=options)[0]  # fmt: skip

    f, ref = flight(5e-3), flight(2.5e-3)
    dp = np.abs(f["follower_pos"] - ref["follower_pos"]).max()
    da = np.degrees(np.abs(f["follower_att"] - ref["follower_att"]).max())
    assert dp <= 3e-6 and da <= 3e-4, (dp, da)
    monkeypatch.setattr(TeamSimulator, "RADAU_MAX_HALVINGS", 0)
    bad = flight(5e-3, {"jacobian_reuse": 1})
    assert "nonfinite" in bad or np.abs(bad["follower_att"]).max() > 1e3
