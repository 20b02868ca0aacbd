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


def test_the_error_estimates_start_rates_ride_on_the_first_newton_call(monkeypatch):
    """On a step that reuses its blocks the error estimate's rates at the step's start are the
    fourth block of the first Newton call (4 W rows, then 3 W), not a call of W rows of their
    own, and the error estimate reads the same from them as from a call of their own: three
    Monte Carlo worlds (their own vehicles, disturbance amplitudes and phases) under the
    released cascade after 0.1 s.
    A controller evaluated stage by stage gets a call of its own for them."""
    from pathlib import Path

    from torchcontain.experiments import builders, load_trained
    from torchcontain.experiments.montecarlo import MONTE_CARLO_RANGES
    from torchcontain.experiments.randomize import draw_worlds
    from torchcontain.experiments.scenarios import scenario_from_config
    from torchcontain.sim import integrators
    from torchcontain.workflow.config import apply_overrides

    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"
    cfg, pol, b_hat, _ = load_trained(ckpt)
    cfg = apply_overrides(cfg, [], path=MONTE_CARLO_RANGES)
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    W = 3
    worlds = draw_worlds(nominal, cfg.scenario.ranges, W, seed=0)
    sim = builders.make_simulator(worlds, cfg.sim.dt, cfg.sim.integrator)
    cascade = builders.make_cascade(sim, pol["position"], pol["attitude"], cfg.control, b_hat)
    ctrl = builders.plant_controller(worlds, cascade)
    n_c = cascade.n_states
    with torch.no_grad():
        s = sim.advance(0.0, builders.initial_state(sim, worlds, ctrl, n_worlds=W), ctrl, 20)
    t, x, h = torch.tensor(0.1, dtype=torch.float64), s.pack(), sim.dt
    o2 = 6 * (sim.n_l + sim.n_f)
    exo = [sim._exogenous_rk4(x[:, :o2], c * h) for c in integrators.RADAU_C]
    n_f, m = sim._vehicle_index(n_c, x.device).shape
    Z = 1e-4 * torch.randn(W, n_f, 3, m, generator=torch.Generator().manual_seed(0), dtype=x.dtype)
    y0 = x[:, sim._vehicle_index(n_c, x.device).reshape(-1)].reshape(W, n_f, 1, m)
    rows, derivative = [], sim._derivative
    monkeypatch.setattr(
        sim,
        "_derivative",
        lambda t, X, *a, **k: rows.append(X.shape[0]) or derivative(t, X, *a, **k),
    )
    with torch.no_grad():
        got = {}
        for start in (True, False):
            rows.clear()
            rates, start_rates = sim._radau_stage_rates(t, x, exo, ctrl, n_c, h, start)
            F = [rates(y0 + Z), rates(y0 + 2 * Z)]
            got[start] = (F, start_rates(), list(rows))
        ctrl.accepts_world_time = False
        rows.clear()
        by_stage = sim._radau_stage_rates(t, x, exo, ctrl, n_c, h, True)
        by_stage[0](y0 + Z), by_stage[1]()
    assert got[True][2] == [4 * W, 3 * W] and got[False][2] == [3 * W, 3 * W, W]
    assert rows == [W, W, W, W]  # three stages, then the start in a call of its own
    # The stages' rates: the same rows in a batch of another shape, equal to its rounding
    # (at this state 7 of 648 entries differ, by at most 1.2e-14 of their size; at the state
    # of D46's blocks over 4 steps they were equal bit for bit).
    for a, b in zip(got[True][0], got[False][0], strict=True):
        assert ((a - b).abs() <= 1e-13 * a.abs()).all()
    # The start's rates: those of a call of their own to rounding (1-ulp differences of the
    # attitude reference between batch shapes, which the stiff attitude gains amplify in the
    # angular accelerations: measured 5.3e-3 of entries up to 176, in rad/s^2); through the
    # error estimate's filter (gamma I - hJ)^-1 the same estimate, measured 8.4e-11 apart
    # relative to 1 + |y0| (the estimate here 1.0e-2: Z is not a converged step's; the step
    # compares it with local_tol = 1e-5).
    assert got[True][1].abs().max() > 1.0
    solver = sim._fresh_radau_jacobians(t, x, ctrl, n_c, h)[1]
    est = {k: solver.error_estimate(h * got[k][1], Z) for k in (True, False)}
    scale = 1.0 + y0[:, :, 0].abs()
    assert ((est[True] - est[False]).abs() / scale).max() < 1e-9
