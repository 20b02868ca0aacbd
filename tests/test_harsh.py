"""Learning the slow attitude game of configs/harsh.yaml behind its rotor lag (D40) and under
its angle noise (D44), and the position channel's equation under its packet loss (D37, D42).

The harsher plant's attitude game (``R_Θ``, ``γ_Θ²`` scaled by 1e12) has modes near 1 s⁻¹. The
gyroscopic drift ``Θ̇ × JΘ̇``, which the linear channel does not contain (D2), couples the
roll and pitch rates through the yaw rate with a coefficient of the order of the rates in the
data: against a ~1 s⁻¹ game the paper's excitation biases the learned gain completely, so the
preset excites the hover experiment 1000 times more weakly.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain import experiments as tr
from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments import builders
from torchcontain.experiments.collection import attitude_signals, position_signals
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.irl import IntervalBuffer, PolicyIterationWarning
from torchcontain.workflow.config import ExperimentConfig, load_config

HARSH = Path(__file__).resolve().parents[1] / "configs" / "harsh.yaml"
#: The plant learned on: lag, omega^2 limit and Dryden wind, without noise and packet loss.
CLEAN = ["plant.position_noise_std=0", "plant.attitude_noise_std=0", "plant.packet_loss=null"]
#: The paper's hover-experiment excitation (configs/paper_faithful.yaml), 1000x the preset's.
PAPER_EXCITATION = [
    "learner.attitude.exploration_amplitude=1e-5",
    "learner.attitude.disturbance_exploration_amplitude=1e-5",
    "learner.attitude.initial_offset=2e-3",
    "learner.attitude.initial_rate=5e-3",
]


def _attitude_data(*overrides, plant=CLEAN):
    """The preset's hover experiment on ``plant``: config, nominal game-ARE gain, buffer, flight."""
    cfg = load_config(ExperimentConfig, HARSH, [*plant, *overrides])
    sc = scenario_from_config(cfg.scenario, dtype=cfg.sim.torch_dtype, plant=cfg.plant)
    assert sc.rotor_tau == 0.02  # the lag is in the data
    K = tr.model_based_gains(sc, cfg.learner)["attitude"]  # nominal game ARE, no lag
    buf, traj = tr.collect_attitude_data(
        sc, cfg.learner.attitude, cfg.sim.attitude_dt, torch.Generator().manual_seed(0)
    )
    assert not traj.saturated.any()
    return cfg, K, buf, traj


def _learn(cfg, K, buf):
    pi = tr.make_learner(buf, cfg.learner.attitude, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PolicyIterationWarning)  # the cap, checked below
        res = pi.run(cfg.learner.attitude.max_iterations)
    rel = (pi.actor.gain() - K).flatten(1).norm(dim=1) / K.flatten(1).norm(dim=1)
    rate_rms = float(buf.data().Z[..., 3:6].pow(2).mean().sqrt())
    return res, rel, rate_rms


def _learn_attitude(*overrides, plant=CLEAN):
    cfg, K, buf, _ = _attitude_data(*overrides, plant=plant)
    return _learn(cfg, K, buf)


@pytest.mark.slow
def test_the_slow_attitude_game_learns_behind_the_lag_best_when_weakly_excited():
    # Measured (seed 0): the preset's excitation converges in 3 iterations to a gain 6.3e-5
    # (relative, worst follower) from the nominal game ARE; the paper's 1000x larger one to
    # 2.77e-2 (3 iterations), with rates in the data 1000.02 times larger (RMS). (With the
    # earlier behaviour angle gain, 1e-3 instead of D44's 1e-6: 6.8e-4, and 2.47 at the cap.)
    res, rel, rate = _learn_attitude()
    assert res.converged and res.iterations <= 4
    assert rel.max() < 6e-4
    res_p, rel_p, rate_p = _learn_attitude(*PAPER_EXCITATION)
    assert rel_p.max() > 1e-2
    assert abs(rate_p / rate / 1000 - 1) < 1e-3


#: The attitude noise stays (the hover experiment has no link and measures no position).
NOISY = ["plant.position_noise_std=0", "plant.packet_loss=null"]


@pytest.mark.slow
def test_the_attitude_channel_learns_under_the_noise_from_rebuilt_angles_and_a_weak_angle_gain():
    # Measured (seed 0, 1e-3 rad of angle noise, D44): the preset converges in 3 iterations to
    # 1.6e-3 from the nominal game ARE; the same flight's measured angles hit the 40-iteration
    # cap 1.18 off; the earlier behaviour angle gain (1e-3), through which the noise drives
    # the vehicle with white torque, hits it 15.5 off, with rates 33.2 times the preset's.
    cfg, K, buf, traj = _attitude_data(plant=NOISY)
    res, rel, rate = _learn(cfg, K, buf)
    assert res.converged and res.iterations <= 4
    assert rel.max() < 1e-2
    measured = IntervalBuffer(cfg.sim.attitude_dt, cfg.learner.attitude.delta_T)
    measured.append(*(builders.learner_layout(v) for v in attitude_signals(traj)))
    res_m, rel_m, _ = _learn(cfg, K, measured)
    assert res_m.hit_iteration_cap and rel_m.max() > 0.5
    res_k, rel_k, rate_k = _learn_attitude("learner.attitude.k0_pos=1e-3", plant=NOISY)
    assert res_k.hit_iteration_cap and rel_k.max() > 1.0
    assert rate_k / rate > 10


def _position_data(*overrides):
    """The harsher plant's position data flight, short: four 1.62 s episodes (the 1.5 s warm-up
    and two 0.06 s intervals). Returns the config, scenario, buffer and trajectory."""
    short = [
        "learner.position.n_intervals=8",
        "learner.position.episodes=4",
        "learner.position.delta_T=0.06",
    ]
    cfg = load_config(ExperimentConfig, HARSH, [*CLEAN, *short, *overrides])
    sc = scenario_from_config(cfg.scenario, dtype=cfg.sim.torch_dtype, plant=cfg.plant)
    behaviour = LinearPolicy(tr.initial_gain(cfg.learner.attitude, sc.n_followers))
    buf, traj = tr.collect_position_data(
        sc, cfg.learner.position, cfg.control, behaviour, sc.params.b_p,
        cfg.sim.position_dt, "rk4", torch.Generator().manual_seed(0),
    )  # fmt: skip
    return cfg, sc, buf, traj


def _channel_misses(Z, u, Delta, A, B, D, dt):
    """Per sample step and entry, the miss of ``delta(t+h) - delta(t) = int (A delta + B u +
    D Delta)`` (trapezoidal) along the sample axis (-2) of signals whose first axis is the
    follower's; ``A, B, D`` per follower."""
    rate = (
        torch.einsum("fij,f...j->f...i", A, Z)
        + torch.einsum("fij,f...j->f...i", B, u)
        + torch.einsum("fij,f...j->f...i", D, Delta)
    )
    return (Z.diff(dim=-2) - 0.5 * dt * (rate[..., 1:, :] + rate[..., :-1, :])).abs()


def _channel_equation_error(*overrides):
    """Per sample step of the learner's position data (after the warm-up), the worst miss of
    ``delta(t+h) - delta(t) = int (A delta + B nu_a + D d_p)`` (trapezoidal, with the plant's
    true ``A, B, D`` of :func:`channel_matrices`: a check, not the learner; ``test_training``
    checks the same identity per interval), and the step end times."""
    cfg, sc, _, traj = _position_data(*overrides)
    A, B, D = tr.channel_matrices(sc, "position")
    raw = [builders.learner_layout(v) for v in position_signals(traj)]  # (n_f, W, T, k)
    miss = _channel_misses(*raw, A, B, D, cfg.sim.position_dt).amax(dim=(0, 1, 3))
    data = traj.t[1:] > cfg.learner.position.warmup_s + 1e-9
    return miss[data], traj.t[1:][data]


def _on_packet_boundary(t_end):
    return ((t_end / 0.01) - (t_end / 0.01).round()).abs() < 1e-6


@pytest.mark.slow
def test_packet_loss_breaks_the_position_channel_equation_at_link_changes_only():
    # D37/D42: the observer's rate r_dot = v_hat + rho eps[:3] steps when a link comes back,
    # so delta_v jumps outside the channel model, at packet boundaries only. Measured on the
    # learner's data (four 0.12 s episodes after the warm-up, in m/s): without loss the worst
    # sample step misses by 1.28e-6; with 10 % loss the steps ending on a 10 ms boundary by up
    # to 1.34, no other step by more than 7.4e-5.
    own_rate = "control.position_reference=observer"  # the preset tracks the filter (D42)
    free, _ = _channel_equation_error(own_rate)
    assert free.max() < 1.3e-5
    lossy, t_end = _channel_equation_error(own_rate, "plant.packet_loss=0.1")
    on_boundary = _on_packet_boundary(t_end)
    assert lossy[~on_boundary].max() < 7.4e-4
    assert lossy[on_boundary].max() > 0.13


@pytest.mark.slow
def test_the_filtered_position_reference_keeps_the_channel_equation_under_packet_loss():
    # D42: the filter's state (r, r_dot, r_ddot, r_dddot) is continuous where the observer's
    # rate steps. Measured as above under 10 % loss: every step within 2.4e-6 m/s, packet
    # boundaries included (against 1.34 with the observer's own rate).
    lossy, t_end = _channel_equation_error("plant.packet_loss=0.1")  # the preset's filter
    assert _on_packet_boundary(t_end).any()
    assert lossy.max() < 2.4e-5


@pytest.mark.slow
def test_low_passed_position_data_keep_the_channel_equation():
    # D43: the filter runs from t = 0 over the whole flight and settles in the 1.5 s warm-up
    # (4 Hz * 1.5 s = 6 >= 4.5). Measured: every sample step of the learner's intervals (the
    # preset's 4 Hz) within 1.06e-6 m/s, the same signals unfiltered within 1.28e-6; the
    # filter moves episode 0's first recorded state by up to 0.311.
    cfg, sc, buf, traj = _position_data()
    A, B, D = tr.channel_matrices(sc, "position")
    h = cfg.sim.position_dt
    d = buf.data()  # (n_f, N, S, k): what the learner reads
    filtered = _channel_misses(d.Z, d.u, d.Delta, A, B, D, h).max()
    n_skip = round(cfg.learner.position.warmup_s / h)
    raw = [
        builders.learner_layout(v[n_skip:])  # (n_f, W, T, k)
        for v in position_signals(traj)
    ]
    assert filtered < 1.1e-5
    assert _channel_misses(*raw, A, B, D, h).max() < 1.3e-5
    assert (d.Z[:, 0, 0] - raw[0][:, 0, 0]).abs().max() > 0.1  # episode 0's first sample


@pytest.mark.slow
def test_the_learner_reads_the_measured_states_not_the_true_ones():
    # D36: the learner gets what the controller measured (the ``measured`` signal), as a
    # flight log would hold it. Under the preset's 1e-3 rad angle noise the measured attitude
    # differs from the true one; with every true follower state replaced by NaN after the
    # flight, the position channel's signals and the thrust-gain estimate are unchanged bit
    # for bit. Measured (seed 0): the attitude's noise 1.0e-3 rad (RMS) in the position data;
    # under the hover experiment's noise b_p is estimated 1.0e-6 (relative) from the true one
    # (the noise biases the regressor's cos(phi) cos(theta) by about -sigma^2 = -1e-6; the
    # true states gave 3.6e-13).
    noisy = "plant.attitude_noise_std=0.001"
    cfg, sc, _, traj = _position_data(noisy)
    noise = traj.signals["measured"][..., 6:9] - traj.followers[..., 6:9]
    assert 5e-4 < float(noise.pow(2).mean().sqrt()) < 2e-3
    blind = dataclasses.replace(traj, followers=torch.full_like(traj.followers, float("nan")))
    for seen, blind_seen in zip(position_signals(traj), position_signals(blind), strict=True):
        assert torch.equal(seen, blind_seen)
    cfg_a, _, _, hover = _attitude_data(plant=NOISY)
    b_hat, _ = tr.estimate_thrust_gain(hover, cfg_a.learner.attitude.delta_T)
    blind_hover = dataclasses.replace(
        hover, followers=torch.full_like(hover.followers, float("nan"))
    )
    assert torch.equal(
        b_hat, tr.estimate_thrust_gain(blind_hover, cfg_a.learner.attitude.delta_T)[0]
    )
    b_true = torch.as_tensor(sc.params.b_p, dtype=b_hat.dtype).expand_as(b_hat)
    assert float(((b_hat - b_true) / b_true).abs().max()) < 1e-5


def _fly_lossy(*overrides, duration=2.1):
    """The nominal game-ARE cascade (what an engineer without the plant's numbers flies) on the
    harsher plant with its 10 % packet loss, without the noise; world 0's arrays."""
    cfg = load_config(ExperimentConfig, HARSH, [*CLEAN, "plant.packet_loss=0.1", *overrides])
    sc = scenario_from_config(cfg.scenario, dtype=cfg.sim.torch_dtype, plant=cfg.plant)
    K = tr.model_based_gains(sc, cfg.learner)
    pp, pa = LinearPolicy(K["position"]), LinearPolicy(K["attitude"])
    return tr.fly(
        sc, pp, pa, cfg.control, sc.params.b_p, duration, cfg.sim.dt, cfg.sim.integrator,
        strict=False,
    )[0]  # fmt: skip


@pytest.mark.slow
def test_the_filtered_position_reference_flies_the_packet_loss():
    # D42 in flight. Measured over 1.5-2.1 s: with the observer's own rate the tilt limit acts
    # in 86 % of the samples and a follower's tilt reaches 182 deg (it flips); with the
    # preset's filter the limit never acts and the largest tilt is 22.4 deg (the limit is 45).
    def late(traj, key):
        return traj[key][traj["t"] >= 1.5]

    own = _fly_lossy("control.position_reference=observer")
    filt = _fly_lossy()
    tilt = lambda tr_: np.degrees(np.abs(late(tr_, "follower_att")[..., :2])).max()  # noqa: E731
    assert late(own, "tilt_limited").mean() > 0.45
    assert tilt(own) > 90.0
    assert late(filt, "tilt_limited").mean() < 0.05
    assert tilt(filt) < 45.0
