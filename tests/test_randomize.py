"""Randomised worlds: per-world draws from ranges, one batched rollout."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain.experiments.randomize import DRAWN, draw_worlds, world_draws
from torchcontain.experiments.scenarios import paper_scenario, scenario_from_config
from torchcontain.sim.disturbances import ZeroDisturbance
from torchcontain.workflow.config import ConfigError, ExperimentConfig, RangesConfig, load_config

#: The ranges of the Monte Carlo acceptance (README "Monte Carlo": mass +-20 %, inertia
#: +-30 %, starts in a 20 m cube around the paper's, disturbance amplitudes x[0, 3] with
#: random phases).
RANGES = [
    "scenario.ranges.mass_scale=[0.8, 1.2]",
    "scenario.ranges.inertia_scale=[0.7, 1.3]",
    "scenario.ranges.follower_offset=[-10, 10]",
    "scenario.ranges.disturbance_scale=[0, 3]",
    f"scenario.ranges.disturbance_phase=[0, {2 * math.pi}]",
]


#: The paper's channels: these tests check that a world flies the same alone or in a batch, not
#: the design, and the default's integral action (D38) makes a randomised world's start-up
#: several times dearer in Radau halvings (tests/test_montecarlo.py).
PAPER_CHANNELS = Path(__file__).resolve().parents[1] / "configs" / "paper_faithful.yaml"


def _ranges(*overrides) -> RangesConfig:
    return load_config(ExperimentConfig, None, list(overrides)).scenario.ranges


def test_a_world_is_the_same_alone_or_in_a_batch_of_1000():
    r = _ranges(*RANGES, "scenario.ranges.leader_velocity=[-1, 1]")
    batch = world_draws(r, 4, 5, range(1000), seed=3)
    for k in (0, 1, 517, 999):
        alone = world_draws(r, 4, 5, [k], seed=3)
        for name, _ in DRAWN:
            assert torch.equal(alone[name][0], batch[name][k]), (k, name)
    chunk = world_draws(r, 4, 5, range(500, 1000), seed=3)  # another chunk, same worlds
    assert all(torch.equal(chunk[n], batch[n][500:]) for n, _ in DRAWN)
    other = world_draws(r, 4, 5, [0], seed=4)
    assert not torch.equal(other["mass_scale"][0], batch["mass_scale"][0])


def test_draws_lie_in_their_ranges_and_unset_ones_are_neutral():
    d = world_draws(_ranges(*RANGES), 4, 5, range(2000), seed=0)
    assert d["mass_scale"].shape == (2000, 4) and d["inertia_scale"].shape == (2000, 4, 3)
    assert 0.8 <= float(d["mass_scale"].min()) and float(d["mass_scale"].max()) <= 1.2
    assert float(d["follower_offset"].abs().max()) <= 10.0
    # Uniform on [0.8, 1.2]: mean 1, std 0.4/sqrt(12) = 0.1155; 8000 samples.
    assert abs(float(d["mass_scale"].mean()) - 1.0) < 4 * 0.1155 / math.sqrt(8000)
    assert torch.equal(d["k_omega_scale"], torch.ones(2000, 4, dtype=torch.float64))
    assert torch.equal(d["leader_velocity"], torch.zeros(2000, 5, 3, dtype=torch.float64))


def test_normal_draws_are_truncated_at_two_sigma():
    r = _ranges("scenario.ranges.mass_scale=[0.8, 1.2]", "scenario.ranges.normal=[mass_scale]")
    m = world_draws(r, 4, 5, range(4000), seed=0)["mass_scale"]
    assert 0.8 <= float(m.min()) and float(m.max()) <= 1.2
    # sigma = 0.1, clamped at +-2 sigma: std 0.9594 sigma (numerical integral of the clamped
    # normal), 2.275 % of the draws on each bound; tolerances ~3-4 standard errors (16000 draws).
    assert abs(float(m.mean()) - 1.0) < 4 * 0.0959 / math.sqrt(16000)
    assert abs(float(m.std()) - 0.0959) < 0.002
    assert abs(float((m == 0.8).double().mean()) - 0.02275) < 0.0045


def test_draw_worlds_scales_the_plant_and_offsets_the_starts():
    sc = paper_scenario()
    r = _ranges(*RANGES, "scenario.ranges.leader_offset=[-1, 1]")
    b = draw_worlds(sc, r, 6, seed=1)
    d = world_draws(r, 4, 5, range(6), seed=1)
    assert b.n_worlds == 6 and tuple(b.params.batch_shape) == (6, 4)
    torch.testing.assert_close(b.params.m, sc.params.m * d["mass_scale"], rtol=0, atol=0)
    torch.testing.assert_close(b.params.J, sc.params.J * d["inertia_scale"], rtol=0, atol=0)
    torch.testing.assert_close(
        b.followers0[..., :3], sc.followers0[:, :3] + d["follower_offset"], rtol=0, atol=0
    )
    assert torch.equal(b.observers0, b.followers0[..., :6])  # the distributed start
    d_p, d_t = b.disturbance(torch.tensor(0.7, dtype=torch.float64), 6, 4, torch.float64, "cpu")
    one_p, _ = sc.disturbance(torch.tensor(0.7, dtype=torch.float64), 1, 4, torch.float64, "cpu")
    assert d_p.shape == (6, 4, 3) and not torch.allclose(d_p[0], one_p[0])
    # Tiled for an integrator's k copies of the batch: copy j of world w is world w.
    d_p2, _ = b.disturbance(torch.tensor(0.7, dtype=torch.float64), 12, 4, torch.float64, "cpu")
    assert torch.equal(d_p2[6:], d_p)


@pytest.mark.parametrize(
    "override, match",
    [
        ("scenario.ranges.mass_scale=[1.2, 0.8]", r"^scenario\.ranges\.mass_scale: expected lo <= hi"),
        ("scenario.ranges.inertia_scale=[-0.1, 1]", r"^scenario\.ranges\.inertia_scale: expected lo > 0"),
        ("scenario.ranges.disturbance_scale=[-1, 1]", r"^scenario\.ranges\.disturbance_scale: .*>= 0"),
        ("scenario.ranges.follower_offset=[1, 2, 3]", r"^scenario\.ranges\.follower_offset: expected \[lo, hi\]"),
        ("scenario.ranges.normal=[mass]", r"^scenario\.ranges\.normal: unknown names \['mass'\]"),
        ("scenario.ranges.normal=[mass_scale]", r"^scenario\.ranges\.normal: \['mass_scale'\] have no"),
    ],
)  # fmt: skip
def test_bad_ranges_are_errors_naming_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        _ranges(override)


def test_draw_worlds_rejects_what_it_cannot_draw():
    sc = paper_scenario(disturbance="zero")
    assert isinstance(sc.disturbance, ZeroDisturbance)
    with pytest.raises(ValueError, match=r"^ranges\.disturbance_scale"):
        draw_worlds(sc, _ranges(*RANGES), 2)
    with pytest.raises(ValueError, match=r"^n_worlds: expected an integer >= 1"):
        draw_worlds(paper_scenario(), _ranges(*RANGES), 0)
    for seed in (-1, 1.5, True):
        with pytest.raises(
            ValueError, match=rf"^seed: expected an integer in \[0, 2\*\*64 - 1\], got {seed!r}"
        ):
            draw_worlds(paper_scenario(), _ranges(*RANGES), 1, seed=seed)
    with pytest.raises(ValueError, match=r"^start: expected an integer >= 0, got -1"):
        draw_worlds(paper_scenario(), _ranges(*RANGES), 2, start=-1)


@pytest.mark.slow
def test_a_batch_of_randomised_worlds_flies_as_each_world_alone():
    """Two randomised paper worlds in one Radau rollout against each flown alone, 0.6 s
    (the soft start, the observers' start-up and Radau's step halvings, D29). Measured: up to
    8.0e-7 m / deg. Batched kernels round differently (1e-11 after 0.05 s) and the stiff
    attitude loop amplifies it until a halving decision near its threshold flips, so the
    agreement is the integrator's accuracy, not bits."""
    from torchcontain.control.policies import LinearPolicy
    from torchcontain.experiments.evaluation import fly
    from torchcontain.experiments.gains import model_based_gains

    cfg = load_config(ExperimentConfig, PAPER_CHANNELS, RANGES)
    sc = scenario_from_config(cfg.scenario)
    K = model_based_gains(sc, cfg.learner)

    def flight(s):
        pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
        W = s.n_worlds
        return fly(s, pp, pa, cfg.control, sc.params.b_p, 0.6, cfg.sim.dt, cfg.sim.integrator,
                   n_worlds=W)  # fmt: skip

    batch = flight(draw_worlds(sc, cfg.scenario.ranges, 2, seed=5))
    for k in range(2):
        alone = flight(draw_worlds(sc, cfg.scenario.ranges, 1, seed=5, start=k))[0]
        for key in ("follower_pos", "follower_att"):
            assert np.abs(alone[key] - batch[k][key]).max() < 1e-5, (k, key)
    assert np.abs(batch[0]["follower_pos"] - batch[1]["follower_pos"]).max() > 0.1


def test_graphs_drawn_per_world_are_checked_and_the_same_alone_or_in_a_batch():
    topo = ("random", "random", 2.0)
    r = _ranges("scenario.ranges.graph=true")
    batch = world_draws(r, 8, 4, range(50), seed=2, topology=topo)
    alone = world_draws(r, 8, 4, [37], seed=2, topology=topo)
    assert torch.equal(alone["A"][0], batch["A"][37])
    assert torch.equal(alone["pinning"][0], batch["pinning"][37])
    assert len({tuple(a.flatten().tolist()) for a in batch["A"]}) > 40  # the graphs differ
    cfg = load_config(
        ExperimentConfig,
        None,
        ["scenario.preset=random", "scenario.n_followers=8", "scenario.n_leaders=4",
         "scenario.ranges.graph=true"],
    )  # fmt: skip
    sc = scenario_from_config(cfg.scenario)
    b = draw_worlds(sc, cfg.scenario.ranges, 5, seed=2)
    assert b.graph.A.shape == (5, 8, 8) and b.graph.pinning.shape == (5, 8, 4)
    assert not torch.equal(b.graph.A[0], b.graph.A[1])
    # Random pinning of 16 followers: the nominal graph's eq.-(7) bound is 27.6, the 64 worlds'
    # range to 79.1 (world 19): the first world above the gain is named.
    cfg = load_config(
        ExperimentConfig,
        None,
        ["scenario.preset=random", "scenario.n_followers=16", "scenario.n_leaders=6",
         "scenario.pinning=random", "scenario.ranges.graph=true", "scenario.observer_gain=30"],
    )  # fmt: skip
    sc = scenario_from_config(cfg.scenario)
    with pytest.raises(
        ValueError, match=r"^ranges\.graph: world \d+ \(seed 0\): observer gain 30 1/s is below"
    ):
        draw_worlds(sc, cfg.scenario.ranges, 64, seed=0)


@pytest.mark.slow
def test_worlds_with_their_own_graphs_fly_in_one_batch_as_each_alone():
    """Two worlds of a random 4-follower team, each with its own random graph, 0.3 s.
    Measured: 1.0e-8 m (positions) and 3.3e-7 m (observer references) apart. Without Radau's
    halvings the observers are bit-identical: batched rounding, amplified by the stiff loop,
    flips a halving decision, and the halved step integrates that world's observers too
    (D29, D32)."""
    from torchcontain.control.policies import LinearPolicy
    from torchcontain.experiments.evaluation import fly
    from torchcontain.experiments.gains import model_based_gains

    cfg = load_config(
        ExperimentConfig, PAPER_CHANNELS, ["scenario.preset=random", "scenario.ranges.graph=true"]
    )
    sc = scenario_from_config(cfg.scenario)
    K = model_based_gains(sc, cfg.learner)

    def flight(s):
        pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
        return fly(s, pp, pa, cfg.control, sc.params.b_p, 0.3, cfg.sim.dt, cfg.sim.integrator,
                   n_worlds=s.n_worlds)  # fmt: skip

    worlds = draw_worlds(sc, cfg.scenario.ranges, 2, seed=1)
    assert not torch.equal(worlds.graph.A[0], worlds.graph.A[1])
    batch = flight(worlds)
    for k in range(2):
        alone = flight(draw_worlds(sc, cfg.scenario.ranges, 1, seed=1, start=k))[0]
        for key in ("follower_pos", "follower_ref_pos"):
            assert np.abs(alone[key] - batch[k][key]).max() < 3e-6, (k, key)
    assert np.abs(batch[0]["follower_ref_pos"] - batch[1]["follower_ref_pos"]).max() > 1e-3
