"""Radau's Jacobian blocks serve several steps of a rollout or advance (D46)."""

from __future__ import annotations

import pytest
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
        sim = _radau(K, max_halvings=0)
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
    for K, (m, rad) in {4: (1e-13, 2e-12), 16: (1e-12, 2e-11)}.items():
        d = (ends[K] - ends[1]).abs()
        assert d[..., 0:3].max() <= m and d[..., 6:9].max() <= rad, K
        assert d[..., 0:3].max() > 0, K  # the blocks were reused


def test_a_replay_reuses_the_blocks_the_flight_had(one_thread):
    # The first bad step is found by replaying from the last record with that record's
    # blocks, so it is found where it was (t = 0.011 s: the step after the NaN command
    # from 0.0105 s), not at a step the replay would fly otherwise.
    for K in (1, 4):
        sim = _radau(K, max_halvings=0)  # NaNAfter knows no world subsets
        traj = sim.rollout(paper_state(sim, 3), NaNAfter(sim), 0.03, record_every=4, strict=False)
        (e,) = traj.nonfinite
        assert (e.world, e.kind, e.vehicle) == (2, "follower", 1), K
        assert e.time == pytest.approx(0.015, abs=1e-12), K
        assert "did not reproduce" not in str(e), K
        assert sim._jacobians is None  # nothing is kept after the rollout


def test_jacobian_reuse_is_checked():
    with pytest.raises(ValueError, match="jacobian_reuse"):
        _radau(0)
    with pytest.raises(ConfigError, match=r"sim\.jacobian_reuse"):
        load_config(ExperimentConfig, None, ["sim.jacobian_reuse=0"]).validate()
