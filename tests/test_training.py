"""The paper scenario, the exact reference derivatives, the W-method integrator and the
data-collection pipeline of torchcontain.training."""

from __future__ import annotations

import warnings

import pytest
import torch

from torchcontain.config import ExperimentConfig
from torchcontain.control import LinearPolicy
from torchcontain.graph import ObserverGainWarning
from torchcontain.observer import observer_error
from torchcontain.scenario import PAPER_OBSERVER_GAIN, paper_scenario
from torchcontain import training as tr


@pytest.fixture(scope="module")
def setup():
    cfg = ExperimentConfig()
    sc = paper_scenario()
    return cfg, sc, tr.model_based_gains(sc, cfg.learner)


def test_paper_graph_meets_the_observer_bound_and_gives_distinct_targets(setup):
    _, sc, _ = setup
    bound = sc.graph.observer_gain_lower_bound(sc.leader_lipschitz)
    assert 0 < bound < PAPER_OBSERVER_GAIN
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObserverGainWarning)
        sc.graph.check_observer_gain(PAPER_OBSERVER_GAIN, sc.leader_lipschitz)
    with pytest.warns(ObserverGainWarning):
        sc.graph.check_observer_gain(0.5 * bound, sc.leader_lipschitz)
    # Containment targets: rows of M^-1 W are convex weights, all positive, pairwise distinct.
    Wt = torch.linalg.solve(sc.graph.M, sc.graph.pinning)
    torch.testing.assert_close(Wt.sum(1), torch.ones(4, dtype=torch.float64), rtol=0, atol=1e-12)
    assert (Wt > 0).all()
    assert torch.cdist(Wt, Wt)[~torch.eye(4, dtype=torch.bool)].min() > 0.05


def test_target_initialisation_starts_the_observers_at_their_fixed_point(setup):
    _, sc, _ = setup
    eps = observer_error(sc.observers0, sc.leaders0, sc.graph.A, sc.graph.pinning)
    torch.testing.assert_close(eps, torch.zeros_like(eps), rtol=0, atol=1e-12)
    assert not torch.allclose(paper_scenario(observer_init="follower").observers0, sc.observers0)


def test_model_based_gains_match_notes(setup):
    _, _, K = setup
    # NOTES.md: position K = -[4.0090 I, 5.7078 I].
    torch.testing.assert_close(K["position"][:, :, :3], -4.0090 * torch.eye(3, dtype=torch.float64).expand(4, 3, 3),
                               rtol=0, atol=1e-4)
    torch.testing.assert_close(K["position"][:, :, 3:], -5.7078 * torch.eye(3, dtype=torch.float64).expand(4, 3, 3),
                               rtol=0, atol=1e-4)


def _cascade_sim(sc, K, integrator, dt):
    cfg = ExperimentConfig()
    sim = tr.make_simulator(sc, dt, integrator)
    ctrl = tr.make_cascade(sim, sc, LinearPolicy(K["position"]), LinearPolicy(K["attitude"]), cfg.control)
    return sim, ctrl, tr._initial_state(sim, sc, ctrl)


def test_reference_rates_are_the_time_derivatives_of_the_reference(setup):
    """r_dot and r_ddot of ObserverReference equal central differences of the recorded r, r_dot."""
    _, sc, K = setup
    sim, ctrl, s0 = _cascade_sim(sc, K, "ros2w", 1e-3)
    traj = sim.rollout(s0, ctrl, 0.2, record_every=1)
    h = 1e-3
    r, rd, rdd = (traj.signals[k][:, 0] for k in ("r", "r_dot", "r_ddot"))
    fd_rd = (r[2:] - r[:-2]) / (2 * h)
    fd_rdd = (rd[2:] - rd[:-2]) / (2 * h)
    assert ((fd_rd - rd[1:-1]).abs().max() / rd.abs().max()) < 1e-4
    assert ((fd_rdd - rdd[1:-1]).abs().max() / rdd.abs().max()) < 1e-3
    # The naive reference velocity v_hat differs from r_dot by rho * eps_p: the distinction matters.
    assert (traj.observers[:, 0, :, 3:] - rd).abs().max() > 1e-3


def test_ros2w_agrees_with_full_jacobian_ros2_and_is_stable_where_rk4_is_not(setup):
    _, sc, K = setup
    finals = {}
    for integ in ("ros2w", "ros2"):
        sim, ctrl, s0 = _cascade_sim(sc, K, integ, 2e-3)
        finals[integ] = sim.rollout(s0, ctrl, 0.1).followers[-1]
    # Both are order-2 schemes with different W: they agree to their discretisation error
    # (components below 1e-2 in size, e.g. the yaw that stays ~1e-5 rad, are compared absolutely).
    scale = finals["ros2"].abs().amax(dim=(0, 1)).clamp_min(1e-2)
    assert ((finals["ros2w"] - finals["ros2"]).abs().amax(dim=(0, 1)) / scale).max() < 2e-3
    # The learned-size attitude loop (eigenvalues ~ -3e7 1/s) cannot be integrated explicitly.
    sim, ctrl, s0 = _cascade_sim(sc, K, "rk4", 2e-3)
    from torchcontain.simulator import NonFiniteStateError
    with pytest.raises(NonFiniteStateError):
        sim.rollout(s0, ctrl, 0.1)


@pytest.mark.slow
def test_position_data_satisfy_the_channel_dynamics(setup):
    """delta(t+dT) - delta(t) = int (A delta + B nu + D Delta) on the recorded intervals: the
    identity the learner relies on, up to the integrator's error at sim.position_dt."""
    cfg, sc, K = setup
    c = cfg.learner.position
    c.n_intervals = 10
    buf, _ = tr.collect_position_data(sc, c, cfg.control, LinearPolicy(K["attitude"]), cfg.sim.position_dt,
                                      cfg.sim.integrator, torch.Generator().manual_seed(0))
    d = buf.data()
    A, B, D = tr.channel_matrices(sc, "position")
    rhs = (d.Z @ A.transpose(-1, -2).unsqueeze(1) + d.u @ B.transpose(-1, -2).unsqueeze(1)
           + d.Delta @ D.transpose(-1, -2).unsqueeze(1))
    w = torch.ones(d.Z.shape[2], dtype=torch.float64)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    integral = (rhs * (w * d.dt / 3)[None, None, :, None]).sum(2)
    increment = d.Z[:, :, -1] - d.Z[:, :, 0]
    assert (increment - integral).norm() / increment.norm() < 2e-4


@pytest.mark.slow
def test_attitude_channel_learned_from_data_matches_the_game_are(setup):
    """The hover experiment plus Algorithm 1 recovers the game-ARE attitude gain of the true model."""
    cfg, sc, K = setup
    buf, traj = tr.collect_attitude_data(sc, cfg.learner.attitude, cfg.sim.attitude_dt, torch.Generator().manual_seed(0))
    assert not traj.saturated.any()
    pi = tr.make_learner(buf, cfg.learner.attitude, seed=0)
    res = pi.run(cfg.learner.attitude.max_iterations)
    assert res.converged
    rel = (pi.actor.gain() - K["attitude"]).flatten(1).norm(dim=1) / K["attitude"].flatten(1).norm(dim=1)
    assert rel.max() < 1e-3
