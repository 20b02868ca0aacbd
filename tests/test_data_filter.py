"""Learning from low-passed data (D43): one linear filter applied to every recorded signal of
a linear channel keeps its equation and averages white measurement noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchcontain.experiments.collection import common_lowpass
from torchcontain.workflow.config import ExperimentConfig, load_config
from torchcontain.workflow.schema import ConfigError

DT = 2e-3


def _double_integrator(T: float):
    """A position-like channel ``e_dot = v, v_dot = u + d`` per axis, sampled every DT, with
    sinusoidal input and disturbance (exact solution of the ODE: the signals are analytic)."""
    t = torch.arange(round(T / DT) + 1, dtype=torch.float64) * DT
    w = torch.tensor([1.3, 2.9, 7.1], dtype=torch.float64)
    # u = sin(w t), d = 0.5 cos(2 w t); v and e by integrating twice from v(0) = 1, e(0) = -2.
    u = torch.sin(w * t[:, None])
    d = 0.5 * torch.cos(2 * w * t[:, None])
    v = 1.0 + (1 - torch.cos(w * t[:, None])) / w + 0.5 * torch.sin(2 * w * t[:, None]) / (2 * w)
    e = (
        -2.0
        + t[:, None]
        + (t[:, None] - torch.sin(w * t[:, None]) / w) / w
        + 0.5 * (1 - torch.cos(2 * w * t[:, None])) / (2 * w) ** 2
    )
    return t, torch.cat((e, v), -1), u, d


def _miss(Z, u, d):
    """Worst trapezoidal miss of ``Z(t+h) - Z(t) = int (A Z + B u + D d)`` per sample step."""
    rate = torch.cat((Z[:, 3:], u + d), -1)
    return (Z.diff(dim=0) - 0.5 * DT * (rate[1:] + rate[:-1])).abs().amax(dim=1)


def test_a_common_lowpass_keeps_the_channel_equation_once_settled():
    t, Z, u, d = _double_integrator(6.0)
    raw = _miss(Z, u, d)
    Zf, uf, df = common_lowpass((Z, u, d), DT, 4.0)
    filt = _miss(Zf, uf, df)
    settled = t[1:] >= 1.5  # 4 Hz * 1.5 s = 6 >= the settle bound 4.5 (D43)
    # Measured: the trapezoid's own error, 1.0e-7 raw and 9.8e-8 filtered once settled;
    # before that the filter's start from rest misses by up to 4.6e-2.
    assert raw.max() < 1e-6
    assert filt[settled].max() < 1e-6
    assert filt[~settled].max() > 4e-3
    assert (Zf - Z)[t >= 1.5].abs().max() > 0.1  # the filter does change the signals (0.147)


def test_a_common_lowpass_passes_white_noise_in_its_band_only():
    # A 2nd-order Butterworth's noise-equivalent bandwidth is (pi / 4) / sin(pi / 4) f_c
    # = 1.1107 f_c, so white noise sampled every DT keeps 1.1107 f_c / (1 / (2 DT)) of its
    # variance: 1.777e-2 at 4 Hz and 2 ms (a std 0.133 of the unfiltered one).
    n = torch.randn(200_000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    (nf,) = common_lowpass((n,), DT, 4.0)
    ratio = float(nf[1000:].var() / n.var())
    expected = math.pi / 4 / math.sin(math.pi / 4) * 4.0 * 2 * DT
    # Measured 1.7754e-2. The estimate's own spread is ~2.4 % (about 3500 independent
    # samples pass the band), so 10 % is four of its standard deviations.
    assert ratio == pytest.approx(expected, rel=0.1)


def test_bad_data_filter_input_is_named():
    with pytest.raises(ValueError, match="data_filter_hz: expected a cut-off in"):
        common_lowpass((torch.zeros(10, 1),), DT, 300.0)
    with pytest.raises(ConfigError, match="learner.position.data_filter_hz: the filter must"):
        load_config(
            ExperimentConfig,
            None,
            ["learner.position.data_filter_hz=2", "learner.position.warmup_s=1.5"],
        )
    with pytest.raises(ConfigError, match="learner.attitude.data_filter_hz"):
        load_config(ExperimentConfig, None, ["learner.attitude.data_filter_hz=4"])
    with pytest.raises(ConfigError, match="learner.position.data_filter_hz"):
        load_config(ExperimentConfig, None, ["learner.position.data_filter_hz=-1"])
    cfg = load_config(
        ExperimentConfig,
        None,
        ["learner.position.data_filter_hz=4", "learner.position.warmup_s=1.5"],
    )
    assert cfg.learner.position.data_filter_hz == 4.0
    assert np.isclose(cfg.learner.position.data_filter_hz * cfg.learner.position.warmup_s, 6.0)
