"""Radau's Jacobian blocks serve several steps of a rollout or advance (D46)."""

from __future__ import annotations

import pytest
import torch
from test_simulator import HoverPD, NaNAfter, paper_sim, paper_state

from torchcontain.sim.simulator import TeamSimulator
from torchcontain.workflow.config import load_config
from torchcontain.workflow.experiment import ConfigError, ExperimentConfig


def _radau(K: int, **kw) -> TeamSimulator:
    return paper_sim(integrator="radau5", dt=5e-3, jacobian_reuse=K, **kw)


@pytest.fixture
def block_times(monkeypatch):
    """The steps ``k`` (``t = k dt``) at which the simulator evaluates Jacobian blocks."""
    times = []
    blocks = TeamSimulator._follower_blocks

    def counted(self, t, xT, *args, **kwargs):
        times.append(round(float(t) / self.dt))
        return blocks(self, t, xT, *args, **kwargs)

    monkeypatch.setattr(TeamSimulator, "_follower_blocks", counted)
    return times


def test_blocks_are_renewed_at_a_calls_first_step_and_every_kth(block_times, one_thread):
    # No halvings (max_halvings=0), so every evaluation of blocks is a step's own.
    ends = {}
    for K, expected in [(1, list(range(1, 9))), (4, [1, 4, 8]), (16, [1])]:
        sim = _radau(K, max_halvings=0, extrapolated_iterations=0)
        s0 = sim.advance(0.0, paper_state(sim, 2), HoverPD(sim), 1)  # k = 0
        block_times.clear()
        ends[K] = sim.advance(5e-3, s0, HoverPD(sim), 8).followers  # k = 1 .. 8
        assert block_times == expected, K
        block_times.clear()
        sim.rollout(s0, HoverPD(sim), 0.04, record_every=3, t0=5e-3)  # its record steps too
        assert block_times == expected, K
        block_times.clear()
        for k in range(1, 4):  # a lone step has no earlier step to reuse
            sim.step(k * 5e-3, s0, HoverPD(sim))
        assert block_times == [1, 2, 3], K
    # Reused blocks change the simplified-Newton iterates, not what they converge to: 8 steps
    # of this smooth flight end, from the fresh blocks' end, 9.1e-15 m and 2.0e-13 rad apart
    # (K = 4) and 7.7e-14 m and 1.6e-12 rad (K = 16): what three iterations leave unconverged.
    for K, (m, rad) in {4: (9e-14, 2e-12), 16: (7e-13, 1.5e-11)}.items():
        d = (ends[K] - ends[1]).abs()
        assert d[..., 0:3].max() <= m and d[..., 6:9].max() <= rad, K
        assert d[..., 0:3].max() > 0, K  # the blocks were reused


class NaNFrom(NaNAfter):
    """HoverPD, but world 2, follower 1 gets NaN commands from ``t >= t_nan``."""

    def __init__(self, sim, t_nan: float):
        super().__init__(sim)
        self.t_nan = t_nan

    def __call__(self, t, s):
        u, c, sig = self.pd(t, s)
        mask = torch.zeros_like(u, dtype=torch.bool)
        mask[2, 1] = True
        return torch.where(mask & (t >= self.t_nan), torch.full_like(u, float("nan")), u), c, sig


def test_a_replay_reuses_the_blocks_the_flight_had(block_times, one_thread):
    # Records every 3 steps; the NaN command from 0.0305 s makes step k = 6 (0.030 -> 0.035 s)
    # non-finite, seen at the record after k = 8. The replay from the record at k = 6 flies
    # step 6 with the blocks the flight had there (renewed at k = 4), so it evaluates none: the
    # flight's renewals are k = 0, 4, 8 and the replay adds nothing (a replay from a fresh
    # start would renew at k = 6). No halvings: NaNFrom knows no world subsets.
    sim = _radau(4, max_halvings=0)
    traj = sim.rollout(
        paper_state(sim, 3), NaNFrom(sim, 0.0305), 0.045, record_every=3, strict=False
    )
    (e,) = traj.nonfinite
    assert (e.world, e.kind, e.vehicle) == (2, "follower", 1)
    assert e.time == pytest.approx(0.035, abs=1e-12)
    assert "did not reproduce" not in str(e)
    assert block_times == [0, 4, 8]
    assert sim._flight is None  # nothing is kept after the rollout


def test_jacobian_reuse_is_checked():
    with pytest.raises(ValueError, match="jacobian_reuse"):
        _radau(0)
    with pytest.raises(ConfigError, match=r"sim\.jacobian_reuse"):
        load_config(ExperimentConfig, None, ["sim.jacobian_reuse=0"]).validate()
