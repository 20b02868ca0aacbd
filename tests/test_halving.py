"""Radau's step halving (D29) takes only the worlds that need it, each on its own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain.control.policies import LinearPolicy, WorldPolicies
from torchcontain.experiments.evaluation import fly
from torchcontain.experiments.gains import model_based_gains
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.sim.simulator import TeamSimulator
from torchcontain.sim.state import batch_worlds, tile_worlds, world_subset
from torchcontain.workflow.config import apply_overrides, load_config
from torchcontain.workflow.experiment import ExperimentConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_world_subset_reads_per_world_tensors_at_its_rows_and_nests():
    v = torch.arange(6.0).reshape(6, 1)  # six worlds
    with world_subset(torch.tensor([1, 4, 5]), 6):
        # Two copies of the three worlds (an integrator's batch of 2 x 3 rows).
        assert tile_worlds(v, 6).flatten().tolist() == [1, 4, 5, 1, 4, 5]
        assert batch_worlds(6).tolist() == [1, 4, 5, 1, 4, 5]
        with world_subset(torch.tensor([2]), 3):  # row 2 of the subset: world 5
            assert tile_worlds(v, 3).flatten().tolist() == [5]  # one world: broadcast
            assert batch_worlds(1).tolist() == [5]
    assert batch_worlds(6) is None and tile_worlds(v, 6) is v
    # WorldPolicies picks each row's policy by its world, not by its row in the subset.
    pol = WorldPolicies([LinearPolicy(torch.zeros(1, 1, 1)), LinearPolicy(torch.ones(1, 1, 1))])
    with world_subset(torch.tensor([1, 3]), 4):  # both odd worlds: the second policy
        assert pol(torch.ones(2, 1, 1)).flatten().tolist() == [1.0, 1.0]
    with world_subset(torch.tensor([2]), 4):  # one world, 13 rows (a Jacobian's batch)
        assert pol(torch.ones(13, 1, 1)).flatten().tolist() == [0.0] * 13


@pytest.mark.slow
def test_halved_worlds_fly_as_they_fly_alone(monkeypatch):
    """Worlds 20-23 of the Monte Carlo ranges (seed 0; each its own mass, inertia, start,
    disturbance amplitude and phase, Dryden stream and sensor noise) under the model-based
    cascade of the paper's channels (configs/paper_faithful.yaml) for 0.3 s: half steps up to
    2 deep, 46 world-steps in 30 of them on one CPU, where the whole batch would take 120
    (before D29's further Newton iterations and error estimate: 5 deep, 246 in 182).
    Each world flies as it does alone to the integrator's accuracy (D32), not to the bit: the
    batched and the single evaluations round differently, and a Newton check near its
    threshold may then decide otherwise. Measured 6.5e-9 m and 3.0e-8 rad (positions, Euler
    angles) on that CPU; 8.7e-9 m and 3.2e-7 rad on an AMD EPYC, whose batch took 224
    world-steps of half steps against 276 for the four worlds alone (without the wind and
    the noise, world 20's states 5.7e-12 apart at 25 ms put a finite difference across a
    limiter's kink: one Jacobian entry -1.1e4 alone, 1.2e-4 in a batch). A flipped check is
    one 5 ms step against two 2.5 ms ones, whose flights differ by 4.0e-7 m and 4.4e-7 rad
    (test_training's half-step test): the scale of the tolerances below."""
    cfg = apply_overrides(
        load_config(ExperimentConfig, CONFIGS / "paper_faithful.yaml"),
        ["plant.wind=dryden", "plant.attitude_noise_std=1e-5"],
        path=CONFIGS / "montecarlo.yaml",
    )
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    K = model_based_gains(nominal, cfg.learner)
    sizes = []
    step = TeamSimulator._radau5_step

    def counted(self, t, x, controller, n_c, h=None, depth=0, chain=None):
        sizes.append((depth, x.shape[0]))
        return step(self, t, x, controller, n_c, h, depth, chain)

    monkeypatch.setattr(TeamSimulator, "_radau5_step", counted)

    def flights(start, n):
        worlds = draw_worlds(nominal, cfg.scenario.ranges, n, seed=0, start=start)
        pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
        return fly(worlds, pp, pa, cfg.control, nominal.params.b_p, 0.3, cfg.sim.dt,
                   "radau5", n_worlds=n, strict=False)  # fmt: skip

    batch = flights(20, 4)
    halved = [n for depth, n in sizes if depth > 0]
    assert [n for depth, n in sizes if depth == 0] == [4] * 60  # 0.3 s of 5 ms steps
    assert max(depth for depth, _ in sizes) >= 2 and 1 in halved  # some worlds on their own
    assert sum(halved) < 0.5 * 4 * len(halved)  # measured 46 world-steps in 30 half steps
    for w in range(4):
        alone = flights(20 + w, 1)[0]
        for key in ("follower_pos", "follower_att"):
            assert np.isfinite(batch[w][key]).all()
            atol = {"follower_pos": 2e-7, "follower_att": 1e-6}[key]  # m, rad
            np.testing.assert_allclose(batch[w][key], alone[key], rtol=0, atol=atol)


def test_radau_shortcuts_change_no_number(monkeypatch):
    """The Radau step's shortcuts change no number: the observer reference computed on one of
    the Jacobian's copies and once for the Newton iterations, and a world subset's tiles kept
    for its block, give the flight of the plain evaluations bit for bit, through the halvings
    of world subsets, in the stacked-stage and the stage-by-stage path. Three worlds of the
    Monte Carlo ranges (each its own vehicle, start, disturbance amplitude and phase) under
    the model-based cascade of the paper's channels for 0.05 s, with the Newton check at 1e-8
    and the error estimate's at 1e-6 (both 1e-5 by default) so that single worlds iterate on
    and halve on their own."""
    import torchcontain.control.reference as reference
    import torchcontain.experiments.builders as builders
    import torchcontain.sim.team_dynamics as team_dynamics
    from torchcontain.control.reference import ObserverReference

    cfg = apply_overrides(
        load_config(ExperimentConfig, CONFIGS / "paper_faithful.yaml"),
        [],
        path=CONFIGS / "montecarlo.yaml",
    )
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    K = model_based_gains(nominal, cfg.learner)
    worlds = draw_worlds(nominal, cfg.scenario.ranges, 3, seed=0, start=20)
    monkeypatch.setattr(TeamSimulator, "RADAU_NEWTON_TOL", 1e-8)
    sizes, rows = [], []
    step, rates = TeamSimulator._radau5_step, ObserverReference._rates

    def counted(self, t, x, controller, n_c, h=None, depth=0, chain=None):
        sizes.append(x.shape[0] if depth else 0)
        return step(self, t, x, controller, n_c, h, depth, chain)

    def counted_rates(self, xi, zeta):
        rows.append(xi.shape[0])
        return rates(self, xi, zeta)

    monkeypatch.setattr(TeamSimulator, "_radau5_step", counted)
    monkeypatch.setattr(ObserverReference, "_rates", counted_rates)

    def flight():
        rows.clear()
        pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
        out = fly(worlds, pp, pa, cfg.control, nominal.params.b_p, 0.05, cfg.sim.dt,
                  "radau5", n_worlds=3, strict=False,
                  sim_options={"local_tol": 1e-6})  # fmt: skip
        return out, sum(rows)

    plant = builders.plant_controller
    for stacked in (True, False):
        with monkeypatch.context() as m:
            if not stacked:  # the stage-by-stage path of controllers without world times

                def by_stage(scenario, controller):
                    controller.accepts_world_time = False
                    return plant(scenario, controller)

                m.setattr(builders, "plant_controller", by_stage)
            sizes.clear()
            fast, fast_rows = flight()
            assert 1 in sizes and 3 in sizes  # single worlds and the whole batch halved
            m.setattr(reference, "exogenous_sharing", lambda W: (1, None))
            m.setattr(team_dynamics, "subset_cache", lambda: {})
            plain, plain_rows = flight()
        assert fast_rows < 0.3 * plain_rows, (stacked, fast_rows, plain_rows)
        for a, b in zip(fast, plain, strict=True):
            for key in ("follower_pos", "follower_att", "observer_error", "accel_measured"):
                assert np.array_equal(a[key], b[key]), (stacked, key)


@pytest.mark.slow
def test_error_estimate_keeps_a_randomised_start_up_accurate():
    """World 4 of the Monte Carlo ranges (seed 0) under the released policy
    (`checkpoints/paper.pt`, learned cascade) for its first 0.6 s, the default 5 ms step
    against 1.25 ms, at every 10 ms sample (the bench's ``startup`` section on one world). The
    Newton iterations that go on instead of halving (D29) converge on steps too long where the
    solution turns fast; RADAU5's error estimate halves those. Measured with the estimate
    5.9e-7 m and 6.0e-5 deg (the same digits with D46's blocks reused over 16 steps, as over 4,
    and with fresh blocks at every step); without it (``local_tol=None``) 3.8e-4 m and 3.2e-2 deg; with the
    convergence check alone (before both) 1.1e-5 m and 8.8e-4 deg (in a batch of 16 worlds,
    which this world alone flies to 4.4e-9 m; over 1.5 s the three are 2.6e-6, 2.1e-3 and
    5.8e-5 m apart from 1.25 ms)."""
    from torchcontain.experiments import load_trained
    from torchcontain.experiments.startup_accuracy import STARTUP_VARIANTS, startup_accuracy

    root = Path(__file__).resolve().parents[1]
    cfg, policies, b_hat, _ = load_trained(root / "checkpoints" / "paper.pt")
    default = [v for v in STARTUP_VARIANTS if v[0] == "default"]
    got = startup_accuracy(cfg, policies, b_hat, 1, 0.6, default, first=4)
    assert got["reference"]["dt"] == 1.25e-3 and got["first"] == 4
    (v,) = got["variants"]
    assert v["dt"] == 5e-3 and v["worst_world_position"] == 4
    assert v["position_diff_max_m"] <= 6e-6
    assert v["attitude_diff_max_deg"] <= 6e-4


def test_halving_stops_where_the_error_estimate_stops_falling(monkeypatch):
    """Two randomised worlds behind a 20 ms rotor lag with w^2 <= 2x hover, model-based
    cascade of the default channels, 0.1 s: the lag adds a ringing pair near 3.9e4 rad/s
    (period 0.16 ms, D33) that a step near 5 ms does not resolve, so the error estimate
    rejects the first step and grows as it is halved (0.026, 0.054, 0.098 relative). Two
    halvings that have not reduced a chain's estimate by RADAU_ESTIMATE_GAIN each stop it;
    where it falls (the ringing resolved at 20-40 us), the chain goes on. Measured 226
    half-step calls, 8 deep, all in the first 4 steps. Halving on (before) took every step to
    the 10th halving, ~2^11 calls a step (0.01 s cost 91 s on one CPU)."""
    import torchcontain.experiments.builders as builders

    cfg = load_config(
        ExperimentConfig,
        None,
        ["scenario.ranges.mass_scale=[0.8, 1.2]", "plant.rotor_tau=0.02", "plant.w2_max_ratio=2.0"],
    )
    sc = scenario_from_config(cfg.scenario, plant=cfg.plant)
    worlds = draw_worlds(sc, cfg.scenario.ranges, 2, seed=0)
    K = model_based_gains(sc, cfg.learner)
    sim = builders.make_simulator(worlds, cfg.sim.dt, cfg.sim.integrator)
    cascade = builders.make_cascade(
        sim, LinearPolicy(K["position"]), LinearPolicy(K["attitude"]), cfg.control, sc.params.b_p
    )
    ctrl = builders.plant_controller(worlds, cascade)
    depths = []
    step = TeamSimulator._radau5_step

    def counted(self, t, x, controller, n_c, h=None, depth=0, chain=None):
        depths.append(depth)
        return step(self, t, x, controller, n_c, h, depth, chain)

    monkeypatch.setattr(TeamSimulator, "_radau5_step", counted)
    traj = sim.rollout(builders.initial_state(sim, worlds, ctrl, n_worlds=2), ctrl, 0.1)
    assert bool(torch.isfinite(traj.followers).all())
    assert depths.count(0) == 20
    assert len(depths) - 20 <= 460 and max(depths) < TeamSimulator.RADAU_MAX_HALVINGS
