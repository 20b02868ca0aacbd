"""Worlds as data: graph generators, team presets, vehicle presets, config checks."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from torchcontain import paper
from torchcontain.experiments.scenarios import (
    paper_scenario,
    random_scenario,
    random_team,
    scenario_from_config,
    team_scenario,
)
from torchcontain.sim.graph import ObserverGainWarning, _reachability
from torchcontain.sim.leaders import LinearLeaderDynamics
from torchcontain.sim.params import GRAVITY, QuadrotorParams
from torchcontain.sim.topology import follower_adjacency, make_graph, pinning_pattern
from torchcontain.sim.vehicles import W2_MAX_RATIO
from torchcontain.workflow.config import ConfigError, ExperimentConfig, load_config


def _scenario(*overrides):
    return scenario_from_config(load_config(ExperimentConfig, None, list(overrides)).scenario)


# ---------------------------------------------------------------------- graph generators
def test_ring_sparse_is_the_papers_graph():
    g = make_graph("ring", "sparse", 4, 5)
    assert torch.equal(g.A, torch.tensor(paper.ADJACENCY, dtype=torch.float64))
    assert torch.equal(g.pinning, torch.tensor(paper.PINNING, dtype=torch.float64))


@pytest.mark.parametrize("n_f", [2, 3, 8, 16, 40])
@pytest.mark.parametrize("mean_degree", [1.0, 1.5, 3.0])
def test_random_graph_is_strongly_connected_with_the_mean_degree(n_f, mean_degree):
    mean_degree = min(mean_degree, n_f - 1)
    for seed in range(5):
        A = follower_adjacency(
            "random", n_f, mean_degree=mean_degree, generator=torch.Generator().manual_seed(seed)
        )
        assert bool(_reachability(A > 0).all())
        assert torch.diagonal(A).abs().sum() == 0 and set(A.unique().tolist()) <= {0.0, 1.0}
        assert int(A.sum()) == round(mean_degree * n_f)


def test_random_graph_depends_on_the_seed_only():
    draw = lambda s: follower_adjacency(  # noqa: E731
        "random", 16, mean_degree=2.0, generator=torch.Generator().manual_seed(s)
    )
    assert torch.equal(draw(3), draw(3)) and not torch.equal(draw(3), draw(4))


def test_complete_and_ring_topologies():
    assert torch.equal(follower_adjacency("complete", 5), 1.0 - torch.eye(5, dtype=torch.float64))
    ring = follower_adjacency("ring", 6)
    assert all(ring[i, (i - 1) % 6] == 1 for i in range(6)) and int(ring.sum()) == 6
    assert follower_adjacency("random", 1).sum() == 0  # one follower has no edges


@pytest.mark.parametrize("kind", ["sparse", "single", "random"])
@pytest.mark.parametrize("n_f, n_l", [(1, 3), (4, 5), (8, 4), (16, 6), (3, 9)])
def test_every_leader_is_heard(kind, n_f, n_l):
    P = pinning_pattern(kind, n_f, n_l, generator=torch.Generator().manual_seed(1))
    assert P.shape == (n_f, n_l) and bool((P.sum(0) > 0).all())
    if kind == "single":
        assert P[0].sum() == n_l and P[1:].sum() == 0


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: follower_adjacency("star", 4), r"^graph: expected one of"),
        (lambda: follower_adjacency("random", 4, mean_degree=3.5), r"^mean_degree: .*\[1, 3\]"),
        (lambda: follower_adjacency("ring", 0), r"^n_f: expected an integer >= 1"),
        (lambda: pinning_pattern("sparse", 4, 0), r"^n_l: expected an integer >= 1"),
        (lambda: pinning_pattern("all", 4, 2), r"^pinning: expected one of"),
        # These were read by float() and int(): "2" as 2, a seed of 1.5 as 1.
        (lambda: follower_adjacency("random", 4, mean_degree="2"), r"^mean_degree: .*got '2'"),
        (lambda: random_team(4, 5, seed=1.5), r"^seed: expected an integer in \[0, 2\*\*64 - 1\]"),
    ],
)
def test_generator_errors_name_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("key, bound", [("observer_gain", "> 0"), ("leader_lipschitz", ">= 0")])
def test_a_string_gain_is_refused_by_name(key, bound):
    # observer_gain="50" once failed comparing it with 0 ("'<' not supported"), and a string
    # Lipschitz constant was read by float().
    sc = paper_scenario()
    with pytest.raises(
        TypeError, match=rf"^{key}: expected a finite number {bound} \[1/s\], got str"
    ):
        team_scenario(sc.graph, sc.leaders0, sc.followers0[:, :3], **{key: "50"})


# ---------------------------------------------------------------------- scenarios
def test_default_config_builds_the_papers_world():
    a, b = _scenario(), paper_scenario()
    for k in ("leaders0", "followers0", "observers0"):
        assert torch.equal(getattr(a, k), getattr(b, k))
    assert torch.equal(a.graph.A, b.graph.A) and torch.equal(a.graph.pinning, b.graph.pinning)
    assert torch.equal(a.params.J, b.params.J) and a.observer_gain == b.observer_gain


def test_random_preset_builds_any_team_from_its_seed():
    sc = _scenario("scenario.preset=random", "scenario.n_followers=16", "scenario.n_leaders=6")
    assert (sc.n_followers, sc.n_leaders) == (16, 6)
    assert tuple(sc.params.batch_shape) == (16,) and sc.graph.A.shape == (16, 16)
    p = sc.followers0[:, :3]
    assert bool((p.abs() <= 10.0).all()) and bool((sc.followers0[:, 3:] == 0).all())
    again = random_scenario(16, 6, seed=0)
    assert torch.equal(again.leaders0, sc.leaders0) and torch.equal(again.graph.A, sc.graph.A)
    other = _scenario(
        "scenario.preset=random",
        "scenario.n_followers=16",
        "scenario.n_leaders=6",
        "scenario.seed=1",
    )
    assert not torch.equal(other.leaders0, sc.leaders0)


def test_observer_gain_below_the_bound_is_an_error_unless_accepted():
    args = [
        "scenario.preset=random",
        "scenario.n_followers=16",
        "scenario.n_leaders=6",
        "scenario.pinning=single",
    ]
    with pytest.raises(
        ConfigError, match=r"^scenario\.observer_gain: .* below the sufficient bound"
    ):
        _scenario(*args)
    with pytest.warns(ObserverGainWarning):
        sc = _scenario(*args, "scenario.observer_gain_check=warn")
    assert sc.notes["observer_gain_bound"] > sc.observer_gain


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["scenario.preset=random", "scenario.n_followers=0"], r"^scenario\.n_followers: "),
        (["scenario.n_followers=8"], r"^scenario\.n_followers, scenario\.n_leaders: the paper"),
        (["scenario.preset=random", "scenario.mean_degree=9"], r"^scenario\.mean_degree: "),
        (["scenario.graph=star"], r"^scenario\.graph: expected one of"),
        (["scenario.follower_positions=[[0, 0, 0]]"], r"^scenario\.follower_positions: expected 4"),
        (["scenario.vehicle.m=[1, 2]"], r"^scenario\.vehicle\.m: expected one value or one per"),
        (["scenario.vehicle.m=-1"], r"^scenario\.vehicle\.m: expected finite positive"),
        (["scenario.leader_matrix=[[0]]"], r"^scenario\.leader_matrix: only used with"),
        (
            ["scenario.leader_dynamics=linear", "scenario.leader_matrix=[[0, 1]]"],
            r"^scenario\.leader_matrix F: expected shape \(6, 6\)",
        ),
    ],
)
def test_bad_scenarios_fail_before_any_flight_naming_the_field(overrides, match):
    with pytest.raises(ConfigError, match=match):
        _scenario(*overrides)


def test_linear_leaders_and_their_lipschitz_constant():
    f = LinearLeaderDynamics()
    zeta = torch.tensor([[1.0, 2.0, 3.0, 0.5, -1.0, 2.0]], dtype=torch.float64)
    assert torch.equal(
        f(zeta), torch.tensor([[0.5, -1.0, 2.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    )
    assert f.lipschitz == pytest.approx(1.0, abs=1e-12)  # ||[[0, I], [0, 0]]||_2 = 1
    sc = _scenario("scenario.leader_dynamics=linear")
    assert sc.leader_lipschitz == pytest.approx(1.0, abs=1e-12)
    # (chi + 1/2) max(v) / lambda_min(Pi) with the paper graph's 4.5 -> 2.25 at chi = 4: 1.5 / 4.5.
    assert sc.notes["observer_gain_bound"] == pytest.approx(2.25 * 1.5 / 4.5, rel=1e-12)


def test_crazyflie_preset():
    p = QuadrotorParams.preset("crazyflie", 3)
    assert p.m.tolist() == [0.03] * 3 and p.J[0].tolist() == [1.43e-5, 1.43e-5, 2.89e-5]
    # Hover: 4 rotors at omega^2 = m g / (4 k_eta) = 3.199e6 (rad/s)^2; top speed 2500 rad/s.
    w2_hover = float(p.hover_command()[0, 0]) / 4
    assert w2_hover == pytest.approx(0.03 * GRAVITY / (4 * 2.3e-8), rel=1e-12)
    assert W2_MAX_RATIO["crazyflie"] == pytest.approx(2500.0**2 / w2_hover, rel=1e-12)
    assert float(p.k_tau[0]) == pytest.approx(7.8e-10 / 2.3e-8, rel=1e-12)
    sc = _scenario("scenario.vehicle.preset=crazyflie", "scenario.vehicle.m=0.032")
    assert sc.params.m.tolist() == [0.032] * 4 and sc.params.J[0, 2] == 2.89e-5
    assert math.isclose(float(sc.params.b_p[0]), 2.3e-8 / 0.032)


@pytest.mark.slow
def test_a_random_team_of_16_flies_into_the_hull_under_the_model_based_cascade():
    """16 followers, 6 leaders, a random strongly connected graph: the model-based cascade
    brings every follower into the leaders' hull (the last one enters at 3.81 s)."""
    from torchcontain.control.policies import LinearPolicy
    from torchcontain.experiments.evaluation import fly
    from torchcontain.experiments.gains import model_based_gains

    cfg = load_config(ExperimentConfig, Path(__file__).parents[1] / "configs" / "team_16x6.yaml")
    sc = scenario_from_config(cfg.scenario)
    assert bool(_reachability(sc.graph.A > 0).all())
    K = model_based_gains(sc, cfg.learner)
    tr = fly(
        sc,
        LinearPolicy(K["position"]),
        LinearPolicy(K["attitude"]),
        cfg.control,
        sc.params.b_p,
        5.0,
        cfg.sim.dt,
        cfg.sim.integrator,
    )[0]
    assert tr["hull_distance"][-1].max() < 1e-12  # inside: zero up to the QP's rounding
    assert tr["hull_distance"][0].max() > 1.0  # some follower started outside


def test_a_checkpoint_flies_only_the_team_it_was_learned_for():
    from torchcontain.experiments import CHECKPOINT_KEYS, load_policies
    from torchcontain.experiments.evaluation import check_team
    from torchcontain.workflow.checkpoint import load_checkpoint

    ckpt = Path(__file__).parents[1] / "checkpoints" / "paper.pt"
    policies = load_policies(load_checkpoint(ckpt, expected_keys=CHECKPOINT_KEYS))
    check_team(policies, _scenario())
    with pytest.raises(ConfigError, match=r"^scenario\.n_followers: the \w+ policy is for 4 "):
        check_team(policies, _scenario("scenario.preset=random", "scenario.n_followers=8"))


def test_crazyflie_config_is_the_paper_design_in_acceleration_units():
    """configs/crazyflie.yaml transports the paper's weights to the Crazyflie's input units
    (D41): R scales with (b_cf / b_paper)^2 per axis and gamma^2 with (D_cf / D_paper)^2, so the
    game-ARE gains in acceleration units, b K, are the paper's: every position row, and the
    attitude y row (whose axis sets the one attitude gamma^2; the x and z rows differ by 6e-6).
    The file's numbers carry 7 digits: measured agreement 3.8e-7 (weights), 1.3e-7 (gains)."""
    from torchcontain.experiments.gains import channel_matrices, model_based_gains

    root = Path(__file__).parents[1] / "configs"
    paper = load_config(ExperimentConfig, root / "paper_faithful.yaml", [])  # its channels
    cf = load_config(ExperimentConfig, root / "crazyflie.yaml", [])
    sp, sc = (scenario_from_config(c.scenario, dtype=torch.float64) for c in (paper, cf))
    Kp, Kc = model_based_gains(sp, paper.learner), model_based_gains(sc, cf.learner)
    for ch, rows in (("position", [0, 1, 2]), ("attitude", [1])):
        _, Bp, Dp = channel_matrices(sp, ch, False)
        _, Bc, Dc = channel_matrices(sc, ch, False)
        bp, bc = torch.diagonal(Bp[0, 3:]), torch.diagonal(Bc[0, 3:])
        dp, dc = torch.diagonal(Dp[0, 3:]), torch.diagonal(Dc[0, 3:])
        lp, lc = getattr(paper.learner, ch), getattr(cf.learner, ch)
        R_want = torch.diagonal(lp.R_matrix()) * (bc / bp) ** 2
        assert torch.allclose(torch.diagonal(lc.R_matrix()), R_want, rtol=3e-6, atol=0)
        g2_want = lp.gamma2 * float((dc[rows[0]] / dp[rows[0]]) ** 2)
        assert abs(lc.gamma2 / g2_want - 1) <= 3e-6
        acc_p = bp[:, None] * Kp[ch][0]  # acceleration per unit error
        acc_c = bc[:, None] * Kc[ch][0]
        err = (acc_c[rows] - acc_p[rows]).norm() / acc_p[rows].norm()
        assert err <= 1e-6, (ch, float(err))


def test_scenario_from_config_names_a_whole_experiment_config():
    # Once "AttributeError: ... no attribute 'team_size'".
    from torchcontain.experiments.scenarios import scenario_from_config

    cfg = load_config(ExperimentConfig, None, [])
    with pytest.raises(TypeError, match=r"^cfg: expected a ScenarioConfig \(pass its \.scenario\)"):
        scenario_from_config(cfg)
    with pytest.raises(TypeError, match=r"^plant: expected a PlantConfig or None, got dict"):
        scenario_from_config(cfg.scenario, plant={})
