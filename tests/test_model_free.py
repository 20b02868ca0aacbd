"""The learner and the learned cascade are model-free (docs/paper-deviations.md, D1).

(a) A plant whose true numbers differ from the paper's is learned from its own data: the
    learned gains are that plant's game-ARE gains, and they (and the attitude value matrix P,
    whose rate entries scale with 1/B) differ measurably from the paper plant's. One team of
    8 followers holds both plants (one training, each follower from its own data).
(b) The pipeline run with the paper's vehicle numbers, and again with wrong numbers put
    wherever they could leak (``scenario.params``, which only the simulator may read), learns
    bit-identical weights.
(c) Learning quality for the paper's vehicle, both channels, against the game ARE (the
    paper's own world: tests/test_released_checkpoint.py and README's train.paper run).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from torchcontain import experiments as tr
from torchcontain.experiments import builders
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.sim.params import QuadrotorParams
from torchcontain.workflow.config import ExperimentConfig, load_config

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("model_free")]


def _train(cfg, scenario):
    trainer = tr.CascadeTrainer(cfg, scenario)
    trainer.run()
    return trainer


def _rel(K, K_ref):
    """Largest entry error relative to the largest entry, per follower, max over followers."""
    return float(((K - K_ref).abs().amax(dim=(-2, -1)) / K_ref.abs().amax(dim=(-2, -1))).max())


# A plant that is not the paper's: b_Theta x2 (l_t, k_tau x2), J x4 (so the attitude input
# gain b_Theta/J halves: the behaviour attitude loop stays within RK4's stability region at
# sim.position_dt), m x1.3 (b_p = 1/1.3, D_p = I/1.3).
PAPER_VEHICLE = dict(m=1.0, J=[0.013e-3, 0.015e-3, 0.0076e-3], l_t=[43.65, 44.18], k_tau=118.54)
OTHER_VEHICLE = dict(m=1.3, J=[0.052e-3, 0.060e-3, 0.0304e-3], l_t=[87.3, 88.36], k_tau=237.08)
#: The paper's channels [e; e_dot] (6 states, 57 unknowns), and configs/paper_faithful.yaml's
#: data sets for them.
PAPER_CHANNELS = ["learner.position.integral_weight=null", "learner.attitude.integral_weight=null"]
PAPER_DATA = [
    "learner.position.n_intervals=80",
    "learner.position.episodes=1",
    "learner.attitude.n_intervals=96",
]
#: One team of 8 followers: 0-3 fly the paper's vehicle, 4-7 the other plant (one training
#: learns both, each follower from its own data; the paper's channels, weights and learner).
MIXED = ["scenario.preset=random", "scenario.n_followers=8", "scenario.n_leaders=5"]
MIXED += (
    PAPER_CHANNELS
    + PAPER_DATA
    + [
        f"scenario.vehicle.{k}={[PAPER_VEHICLE[k]] * 4 + [OTHER_VEHICLE[k]] * 4}"
        for k in PAPER_VEHICLE
    ]
)
PAPER_F, OTHER_F = slice(0, 4), slice(4, 8)


@pytest.fixture(scope="module")
def mixed_run():
    from torchcontain.experiments.scenarios import scenario_from_config

    cfg = load_config(ExperimentConfig, None, MIXED)
    sc = scenario_from_config(cfg.scenario)
    return cfg, sc, _train(cfg, sc)


def test_paper_vehicles_learn_their_game_are_gains(mixed_run):
    """Measured (seed 0): position <= 7.4e-5, attitude <= 1.9e-4 (entry-wise, relative)."""
    cfg, sc, trainer = mixed_run
    K_mb = tr.model_based_gains(sc, cfg.learner)
    assert _rel(trainer.position_policy().K[PAPER_F], K_mb["position"][PAPER_F]) < 3e-4
    assert _rel(trainer.attitude_policy().K[PAPER_F], K_mb["attitude"][PAPER_F]) < 1e-3
    # b_p from the hover experiment's velocities, without the model (measured ~7e-15).
    torch.testing.assert_close(trainer.b_p_hat(), sc.params.b_p, rtol=1e-9, atol=0)


def test_another_plant_is_learned_from_its_own_data(mixed_run):
    """Measured (seed 0): position <= 3.6e-5, attitude <= 1.6e-4 from the other plant's own
    game-ARE gains."""
    cfg, sc, run = mixed_run
    K = tr.model_based_gains(sc, cfg.learner)
    learned = {"position": run.position_policy().K, "attitude": run.attitude_policy().K}
    for c, tol in (("position", 3e-4), ("attitude", 1e-3)):
        assert _rel(learned[c][OTHER_F], K[c][OTHER_F]) < tol, c
    # The position gain follows the plant: the two plants' game gains differ by ~10 %, far
    # more than the learning error.
    K_o, K_p = K["position"][OTHER_F], K["position"][PAPER_F]
    assert _rel(K_o, K_p) > 0.05
    assert _rel(learned["position"][OTHER_F], K_p) > 0.05
    # The attitude gain hardly depends on B for these weights, but P does (rate entries ~1/B).
    P_learned = run.learners["attitude"].value.kernel()
    P_true = tr.model_based_solutions(sc, cfg.learner)["attitude"][0]
    rate = (slice(None), slice(3, 6), slice(3, 6))
    assert _rel(P_learned[OTHER_F][rate], P_true[OTHER_F][rate]) < 1e-2
    assert _rel(P_learned[OTHER_F][rate], P_true[PAPER_F][rate]) > 0.5


#: The default's integral-action channels (D38): 99 unknowns per learner, so >= 99 intervals.
INTEGRAL = [
    "learner.position.integral_weight=17",
    "learner.attitude.integral_weight=900",
    "learner.attitude.n_intervals=112",
    "learner.position.n_intervals=104",
]


#: The harsher plant (configs/harsh.yaml, D40): rotors with a lag and a speed limit (built from
#: the hover speed, so from m and k_omega), Dryden wind through its drag, sensor noise, packet
#: loss, the filtered reference, low-passed position data and angles rebuilt from the rate;
#: with small learners, as above (~90 s for both runs alone on this CPU).
HARSH = [
    "learner.attitude.n_intervals=64",
    "learner.attitude.episodes=16",
    "learner.attitude.max_iterations=2",
    "learner.position.n_intervals=64",
    "learner.position.episodes=8",
    "learner.position.max_iterations=2",
    "learner.position.warmup_s=1.2",
]


@pytest.mark.parametrize("channels", ["paper", "integral", "harsh"])
def test_vehicle_numbers_do_not_leak(monkeypatch, channels):
    """Bit-equal weights, buffers, b_p estimate and flight whether or not the code could read
    the true vehicle numbers (a small configuration: bit-equality does not need accuracy,
    >= 57 intervals per learner do), for the paper's channels, the integral-action ones (whose
    integrals are controller states, not vehicle numbers) and the harsher plant's design on
    its plant (whose rotors and their limit are numbers of the world too, so both world
    builders keep the truth, and every other reader sees rotors 25x slower with a limit 4.5x
    higher)."""
    small = [
        "learner.attitude.n_intervals=64",
        "learner.attitude.episodes=16",
        "learner.attitude.max_iterations=3",
        "sim.position_dt=0.004",
        "learner.position.delta_T=0.064",
        "learner.position.n_intervals=60",
        "learner.position.episodes=4",
        "learner.position.warmup_s=0.2",
        "learner.position.max_iterations=3",
    ]
    if channels == "harsh":
        cfg = load_config(ExperimentConfig, ROOT / "configs" / "harsh.yaml", HARSH)
    else:
        cfg = load_config(
            ExperimentConfig, None, small + (INTEGRAL if channels == "integral" else PAPER_CHANNELS)
        )
    sc = scenario_from_config(cfg.scenario, plant=cfg.plant)
    truth = sc.params
    wrong = QuadrotorParams(
        m=truth.m * 3.0,
        J=truth.J * 7.0,
        k_omega=truth.k_omega * 0.5,
        l_t=truth.l_t * 5.0,
        k_tau=truth.k_tau * 11.0,
    )
    world = dict(params=truth, rotor_tau=sc.rotor_tau, w2_max_ratio=sc.w2_max_ratio)
    leaky_sc = dataclasses.replace(sc, params=wrong)
    if sc.rotor_tau is not None:
        leaky_sc = dataclasses.replace(
            leaky_sc, rotor_tau=25.0 * sc.rotor_tau, w2_max_ratio=4.5 * sc.w2_max_ratio
        )

    def flight(trainer, scenario):
        return tr.fly(
            scenario,
            trainer.position_policy(),
            trainer.attitude_policy(),
            cfg.control,
            trainer.b_p_hat(),
            0.3,
            cfg.sim.dt,
            cfg.sim.integrator,
            record_dt=cfg.sim.dt * cfg.sim.record_every,
        )[0]

    base_run = _train(cfg, sc)
    base, base_flight = base_run.payload(include_replay=True), flight(base_run, sc)
    real_sim, real_rotors = builders.make_simulator, builders.plant_controller

    def environment(scenario, *a, **k):
        # The dynamics keep the true plant (the simulator precomputes its coefficients);
        # the scenario and the simulator's own `params` show wrong numbers to any reader.
        sim = real_sim(dataclasses.replace(scenario, **world), *a, **k)
        sim.params = wrong
        return sim

    def rotors(scenario, controller):  # the world's rotors are built from its hover speed
        return real_rotors(dataclasses.replace(scenario, **world), controller)

    # Every environment is built by these two.
    monkeypatch.setattr(builders, "make_simulator", environment)
    monkeypatch.setattr(builders, "plant_controller", rotors)
    leaky_run = _train(cfg, leaky_sc)
    leaky, leaky_flight = leaky_run.payload(include_replay=True), flight(leaky_run, leaky_sc)
    for c in ("attitude", "position"):
        for part in ("value", "actor", "disturbance"):
            for key, v in base["policies"][c][part].items():
                assert torch.equal(v, leaky["policies"][c][part][key]), (c, part, key)
        assert base["replay"][c].keys() == leaky["replay"][c].keys()
        for key, v in base["replay"][c].items():
            w = leaky["replay"][c][key]
            assert torch.equal(v, w) if torch.is_tensor(v) else v == w, (c, "replay", key)
    assert torch.equal(base["estimates"]["b_p_hat"], leaky["estimates"]["b_p_hat"])
    for key, v in base_flight.items():
        assert (v == leaky_flight[key]).all(), key
    n = base["policies"]["position"]["actor"]["weight"].shape[-1]
    assert n == (9 if channels == "integral" else 6)
