"""The attitude error rebuilt from its noise-free measured rate (D44): exact for clean data up
to the trapezoidal rule, and under white angle noise left with one constant per channel whose
size is the noise's standard deviation over sqrt(T)."""

from __future__ import annotations

import math

import pytest
import torch

from torchcontain.experiments.collection import error_from_rate
from torchcontain.workflow.config import ExperimentConfig, load_config
from torchcontain.workflow.schema import ConfigError

DT = 2.5e-4  # the hover experiment's step (sim.attitude_dt)
T = 1441  # samples of one of configs/harsh.yaml's 0.36 s episodes
W, N_F = 16, 4


def _episodes(seed=0):
    """``e = e0 + a sin(w t)`` per world, follower and axis, its rate and integral (analytic)."""
    g = torch.Generator().manual_seed(seed)
    shape = (W, N_F, 3)
    e0 = 1e-4 * torch.randn(shape, generator=g, dtype=torch.float64)
    a = 1e-4 * torch.rand(shape, generator=g, dtype=torch.float64)
    w = 1 + 19 * torch.rand(shape, generator=g, dtype=torch.float64)  # 1 .. 20 rad/s
    eta0 = 1e-5 * torch.randn(shape, generator=g, dtype=torch.float64)
    t = (torch.arange(T, dtype=torch.float64) * DT).view(-1, 1, 1, 1)
    e = e0 + a * torch.sin(w * t)
    e_dot = a * w * torch.cos(w * t)
    eta = eta0 + e0 * t + a * (1 - torch.cos(w * t)) / w
    return e, e_dot, eta


def test_clean_data_are_rebuilt_to_the_trapezoidal_rule():
    # The trapezoidal rule's cumulative error on int a w cos(w t) is dt^2 a w^2 sin(w t) / 12,
    # at most 2.1e-10 rad (w = 20 rad/s, a = 1e-4); the fitted constant shifts it by its mean,
    # so up to twice that on e, and its integral over the 0.36 s up to 1.5e-10 rad s on eta.
    # Measured: 2.07e-10 rad and 3.9e-11 rad s.
    e, e_dot, eta = _episodes()
    got = error_from_rate(torch.cat((e, e_dot, eta), -1), DT)
    assert (got[..., 0:3] - e).abs().max() < 4.2e-10
    assert torch.equal(got[..., 3:6], e_dot)
    assert (got[..., 6:9] - eta).abs().max() < 1.5e-10
    assert torch.equal(error_from_rate(torch.cat((e, e_dot), -1), DT), got[..., 0:6])


def test_white_angle_noise_leaves_one_constant_per_channel():
    e, e_dot, _ = _episodes()
    sigma = 1e-3  # configs/harsh.yaml's plant.attitude_noise_std
    noise = sigma * torch.randn(e.shape, generator=torch.Generator().manual_seed(1), dtype=e.dtype)
    err = error_from_rate(torch.cat((e + noise, e_dot), -1), DT)[..., 0:3] - e
    const = err.mean(dim=0)
    # The constant is the mean of T noise samples: N(0, sigma^2 / T) per channel; over the 192
    # channels its RMS estimates sigma / sqrt(T) to ~5 % (one standard deviation; measured
    # 0.991 of it).
    assert abs(float(const.pow(2).mean().sqrt()) / (sigma / math.sqrt(T)) - 1) < 0.2
    # What varies in time is the trapezoidal rule's error only (first test), not the noise.
    assert (err - const).abs().max() < 4.2e-10


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"delta must have shape .*got \(10, 4, 6\)"):
        error_from_rate(torch.zeros(10, 4, 6), DT)
    with pytest.raises(ValueError, match=r"T >= 2.*got \(1, 2, 4, 6\)"):
        error_from_rate(torch.zeros(1, 2, 4, 6), DT)
    with pytest.raises(ConfigError, match="position.data_error_from_rate: only the attitude"):
        load_config(ExperimentConfig, None, ["learner.position.data_error_from_rate=true"])
    with pytest.raises(ConfigError, match="data_error_from_rate"):
        load_config(ExperimentConfig, None, ["learner.attitude.data_error_from_rate=1"])
    with pytest.raises(ConfigError, match=r"needs undelayed.*plant.delay = 0.01 s"):
        load_config(
            ExperimentConfig,
            None,
            ["learner.attitude.data_error_from_rate=true", "plant.delay=0.01"],
        )
