"""Number checks across the public API: any real number type passes (numpy's float32 and
int64 included), bools do not (``True`` would read as 1), and a string names its argument."""

import numpy as np
import pytest
import torch

from torchcontain.checks import is_real
from torchcontain.control.game import solve_game_are
from torchcontain.control.prefilter import PositionReferenceFilter
from torchcontain.irl.buffer import IntervalBuffer
from torchcontain.sim.disturbances import PaperDisturbance
from torchcontain.sim.links import LinkLoss
from torchcontain.sim.sensors import Sensors


def test_is_real_takes_every_real_type_and_refuses_bools_strings_and_tensors():
    for v in (1, 0.5, np.float32(0.5), np.float64(0.5), np.int64(3), np.int32(-2)):
        assert is_real(v), v
    for v in (True, np.bool_(True), "0.5", None, torch.tensor(0.5), 1j, [0.5]):
        assert not is_real(v), v


def test_numpy_float32_scalars_are_read_as_their_value():
    # `isinstance(v, (int, float))` refused these: numpy's float32 is not a Python float.
    # A value float32 cannot hold is read as the float64 of what it holds, before any
    # arithmetic (numpy 2 keeps float32 * float in float32): 0.01 is 0.009999999776...
    inexact = IntervalBuffer(np.float32(0.01), np.float32(0.02))  # exactly 2 steps
    assert inexact.dt == float(np.float32(0.01)) and type(inexact.dt) is float
    with pytest.raises(ValueError, match=r"^delta_T: expected an integer multiple"):
        IntervalBuffer(np.float32(0.01), 0.06)  # 6.0000001 steps, as float64 reads them
    assert LinkLoss(0.1, period=np.float32(0.01)).period == float(np.float32(0.01))
    with pytest.raises(ValueError, match=r"packet_period: 0\.00999"):
        LinkLoss(0.1, period=np.float32(0.01)).period_steps(0.005)  # not a whole 2 steps
    f32 = np.float32
    assert IntervalBuffer(f32(0.5), f32(1.0)).n_samples == IntervalBuffer(0.5, 1.0).n_samples
    assert LinkLoss(f32(0.25), period=f32(0.5)).p == 0.25
    s = Sensors(position_std=f32(0.5), delay=np.int64(0))
    assert (s.position_std, s.delay) == (0.5, 0.0) and type(s.position_std) is float
    a = PositionReferenceFilter(omega=f32(2.0), start_omega=f32(4.0), start_time=f32(0.5))
    b = PositionReferenceFilter(omega=2.0, start_omega=4.0, start_time=0.5)
    assert (a.omega, a.start_omega, a.start_time) == (b.omega, b.start_omega, b.start_time)
    d = PaperDisturbance(force_scale=f32(0.5), torque_scale=np.int64(2))
    assert (d.force_scale, d.torque_scale) == (0.5, 2)
    A, B, D = [[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[0.0], [1.0]]
    K = solve_game_are(A, B, D, np.eye(2), np.eye(1), gamma2=10.0, rtol=f32(1e-8)).K
    assert torch.equal(K, solve_game_are(A, B, D, np.eye(2), np.eye(1), gamma2=10.0).K)


@pytest.mark.parametrize("bad", [True, "0.5"])
def test_a_bool_or_a_string_is_refused_by_name(bad):
    with pytest.raises(TypeError, match=r"^dt: expected a finite number > 0 \[s\], got"):
        IntervalBuffer(bad, 1.0)
    with pytest.raises(TypeError, match=r"^packet_loss: expected a finite number >= 0 and <= 1"):
        LinkLoss(bad)
    with pytest.raises(TypeError, match=r"^packet_period: expected a finite number > 0 \[s\]"):
        LinkLoss(0.1, period=bad)
    with pytest.raises(TypeError, match=r"^position_noise_std: expected a finite number >= 0"):
        Sensors(position_std=bad)
    with pytest.raises(TypeError, match=r"^PositionReferenceFilter: omega must be a float"):
        PositionReferenceFilter(omega=bad)
