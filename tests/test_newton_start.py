"""Radau's simplified-Newton iteration starts from the last step's collocation polynomial (D47)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_simulator import HoverPD, paper_sim, paper_state

from torchcontain.sim import integrators
from torchcontain.sim.simulator import TeamSimulator
from torchcontain.sim.state import TeamState
from torchcontain.workflow.config import load_config
from torchcontain.workflow.experiment import ConfigError, ExperimentConfig

DT = 5e-3


def _radau(**kw) -> TeamSimulator:
    return paper_sim(integrator="radau5", dt=DT, **kw)


def test_extrapolation_continues_the_collocation_cubic():
    # Any cubic through u(0) = 0, known at the nodes c, is continued exactly to 1 + c.
    E = np.array(integrators.RADAU_EXTRAPOLATION)
    c = np.array(integrators.RADAU_C)
    rng = np.random.default_rng(0)
    for _ in range(5):
        u = np.polynomial.Polynomial(np.r_[0.0, rng.normal(size=3)])
        assert np.abs(E @ u(c) - u(1.0) - (u(1.0 + c) - u(1.0))).max() <= 1e-12


@pytest.fixture
def iterations(monkeypatch):
    """Per full step ``k`` (``t = k dt``): the Newton iterations on both worlds of the batch
    (the fixed ones, and iterate-on where both go on), each recorded as which world's
    increments started at 0."""
    counts, step = {}, TeamSimulator._radau5_step
    newton = TeamSimulator._radau_newton
    current = []

    def stepped(self, t, x, *args, **kwargs):
        if not kwargs.get("depth", args[3] if len(args) > 3 else 0):
            current.append(round(float(t) / self.dt))
        return step(self, t, x, *args, **kwargs)

    def counted(stages, solve, y0, Z, h):
        if Z.shape[0] == 2:  # the whole batch's iterations, not a one-world subset's
            counts.setdefault(current[-1], []).append((Z == 0).flatten(1).all(1).tolist())
        return newton(stages, solve, y0, Z, h)

    monkeypatch.setattr(TeamSimulator, "_radau5_step", stepped)
    monkeypatch.setattr(TeamSimulator, "_radau_newton", staticmethod(counted))
    return counts


def test_a_flight_iterates_twice_from_the_extrapolation(iterations, one_thread):
    # The hover flight's first 6 steps are halved for the error estimate (they start off the
    # quasi-steady state, D29); from step 8 on both worlds continue their last full step.
    no, both = [False, False], [True, True]
    for extrapolated, fixed, zero in [(2, 2, no), (0, 3, both)]:
        sim = _radau(extrapolated_iterations=extrapolated)
        with sim._radau_flight():
            s = sim.advance(0.0, paper_state(sim, 2), HoverPD(sim), 8)
            iterations.clear()
            sim.advance(8 * DT, s, HoverPD(sim), 6)
        expected = [zero] + [no] * (fixed - 1)
        assert iterations == {k: expected for k in range(8, 14)}, extrapolated
    sim = _radau()
    s = sim.advance(0.0, paper_state(sim, 2), HoverPD(sim), 8)
    iterations.clear()
    sim.advance(8 * DT, s, HoverPD(sim), 1)  # a new flight: nothing to continue, from 0
    assert iterations[8][:2] == [both, no]
    iterations.clear()
    sim.step(8 * DT, s, HoverPD(sim))  # a lone step: 3 from zero, as ever
    assert iterations == {8: [both, no, no]}


def test_the_extrapolated_iteration_ends_at_the_converged_stages(one_thread):
    # Twelve steps of the smooth hover flight against the stages iterated to convergence
    # (7 fixed iterations from zero at every step, fresh blocks). Both the default and 3 from
    # zero stop where the increment is below RADAU_NEWTON_TOL; what that leaves is the
    # iteration's remainder, measured 3.0e-12 m and 1.2e-11 rad from the extrapolation (2
    # fixed iterations) and 6.7e-16 m and 5.3e-15 rad from 3 fixed from zero, far below the
    # 5 ms step's own error (~1e-5 m in the Monte Carlo start-ups, D29).
    def end(**kw):
        sim = _radau(jacobian_reuse=1, **kw)
        return sim.advance(0.0, paper_state(sim, 2), HoverPD(sim), 12).followers

    ref = end(newton_iterations=7, extrapolated_iterations=0)
    d = (end() - ref).abs()
    assert d[..., 0:3].max() <= 3e-11 and d[..., 6:9].max() <= 1.2e-10
    assert d[..., 0:3].max() > 0  # the extrapolated flight is not the reference's


def test_only_a_world_that_continues_the_last_step_is_extrapolated(one_thread):
    sim = _radau()
    ctrl = HoverPD(sim)
    with sim._radau_flight():
        s = sim.advance(0.0, paper_state(sim, 2), ctrl, 10)  # past the halved start (above)
        x = s.pack()
        n_f, m = sim.n_f, 12
        Z = sim._radau_start(10, x, n_f, m)
        assert (Z.abs().amax(dim=(1, 2, 3)) > 0).all()
        moved = x.clone()
        moved[1, -1] += 1e-3  # world 1 does not continue its last step
        Z = sim._radau_start(10, moved, n_f, m)
        assert Z[0].abs().max() > 0 and Z[1].abs().max() == 0
        assert sim._radau_start(11, x, n_f, m).abs().max() == 0  # not the next step
        sim.advance(0.0, paper_state(sim, 2), ctrl, 2)  # steps 0, 1: halved, not continued
        Z = sim._radau_start(2, sim._flight["Z_x"], n_f, m)
        assert Z.abs().max() == 0
    assert sim._flight is None


def test_a_flight_resumed_from_its_snapshot_flies_on_bit_for_bit(one_thread):
    # What a rollout keeps at a record for the replay of a non-finite world: the carried dict.
    # Resumed from it, the flight is the unbroken one; resumed without it (from 0 at its first
    # step) it is not. Fresh blocks at every step, so only the starting values carry over.
    sim = _radau(jacobian_reuse=1)
    ctrl = HoverPD(sim)
    with sim._radau_flight():
        s = sim.advance(0.0, paper_state(sim, 2), ctrl, 10)
        snapshot, x10 = sim._flight, s.pack().clone()
        unbroken = sim.advance(10 * DT, s, ctrl, 6).pack()
    with sim._holding_flight(snapshot):
        resumed = sim.advance(
            10 * DT, TeamState.unpack(x10.clone(), sim.n_l, sim.n_f), ctrl, 6
        ).pack()
    anew = sim.advance(10 * DT, TeamState.unpack(x10.clone(), sim.n_l, sim.n_f), ctrl, 6).pack()
    assert torch.equal(resumed, unbroken)
    assert not torch.equal(anew, unbroken)


def test_extrapolated_iterations_is_checked():
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="extrapolated_iterations"):
            _radau(extrapolated_iterations=bad)
    with pytest.raises(ConfigError, match=r"sim\.extrapolated_iterations"):
        load_config(ExperimentConfig, None, ["sim.extrapolated_iterations=-1"]).validate()
