"""The filtered position reference (D42): a fourth-order tracking filter of the observer's
position whose state ``(r, r_dot, r_ddot, r_dddot)`` stays continuous when packet loss makes
the observer's rate step."""

from __future__ import annotations

import math

import pytest
import torch

from torchcontain.control import CascadeController, LinearPolicy, ObserverReference
from torchcontain.control.prefilter import PositionReferenceFilter
from torchcontain.sim.integrators import rk4_step
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.simulator import TeamSimulator
from torchcontain.workflow.config import ExperimentConfig, load_config
from torchcontain.workflow.schema import ConfigError

F64 = dict(dtype=torch.float64)


def _run(pf, raw_of_t, c0, T, h=1e-3):
    """RK4 of the filter driven by ``raw_of_t(t) -> (p, p_dot, p_ddot, p_dddot)``; returns the
    times and the states."""
    c, ts, cs = c0, [0.0], [c0]
    for k in range(round(T / h)):
        c = rk4_step(lambda t, y: pf.derivative(t, y, raw_of_t(t)), k * h, c, h)
        ts.append((k + 1) * h)
        cs.append(c)
    return torch.tensor(ts, **F64), torch.stack(cs)


def test_the_filter_answers_a_rate_step_with_four_poles_at_minus_omega():
    # The observer's position starts a ramp p_hat = D t at t = 0 (a step of its rate) with the
    # filter at rest: e = r - p_hat solves (s + w)^4 E = -D (s^2 + 4 w s + 6 w^2), whose
    # inverse Laplace transform, with u = s + w, s^2 + 4 w s + 6 w^2 = u^2 + 2 w u + 3 w^2, is
    # e(t) = -D exp(-w t) (t + w t^2 + w^2 t^3 / 2): continuous, and back to 0 (the filter
    # tracks a ramp without lag).
    w = 10.0
    pf = PositionReferenceFilter(omega=w, start_omega=w)
    D = torch.tensor([1.0, -2.0, 0.5], **F64)
    zero = torch.zeros(3, **F64)
    ramp = lambda t: (D * t, D, zero, zero)  # noqa: E731
    t, c = _run(pf, ramp, torch.zeros(12, **F64), 1.5)
    e = c[:, :3] - t[:, None] * D
    tt = t[:, None]
    expected = -D * torch.exp(-w * tt) * (tt + w * tt**2 + w**2 * tt**3 / 2)
    err = (e - expected).abs().max().item()
    assert err < 1e-9  # RK4 at w h = 0.01 reaches 1.3e-11 here
    assert expected.abs().max().item() > 0.1  # the transient is not negligible


def test_the_filter_lags_a_constant_acceleration_by_six_a_over_omega_squared():
    # For p_hat = A t^2 / 2 the error (s + w)^4 E = -(6 w^2 s^2 + 4 w s^3 + s^4) P tends to
    # -6 A / w^2 (the final-value theorem on s E with P = A / s^3).
    w = 10.0
    pf = PositionReferenceFilter(omega=w, start_omega=w)
    A = torch.tensor([4.0, 0.0, -1.0], **F64)
    zero = torch.zeros(3, **F64)
    parabola = lambda t: (A * t * t / 2, A * t, A, zero)  # noqa: E731
    t, c = _run(pf, parabola, pf.initial_state(parabola(0.0)), 3.0)
    lag = c[-1, :3] - A * t[-1] ** 2 / 2
    torch.testing.assert_close(lag, -6 * A / w**2, rtol=1e-6, atol=1e-9)
    # The rate and acceleration states are the position state's derivatives (the filter is
    # an integrator chain): at the end they match p_hat's up to the decayed lag transient.
    torch.testing.assert_close(c[-1, 3:6], A * t[-1], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(c[-1, 6:9], A, rtol=1e-6, atol=1e-7)


def test_the_filter_pole_moves_from_its_start_value_to_its_final_one():
    pf = PositionReferenceFilter(omega=10.0, start_omega=300.0, start_time=1.0)
    assert pf.pole(0.0) == 300.0 and pf.pole(1.0) == 10.0 and pf.pole(5.0) == 10.0
    assert pf.pole(0.5) == pytest.approx(155.0)  # the ramp's midpoint
    t = torch.linspace(-1.0, 2.0, 301, **F64)
    w = pf.pole(t)
    assert (w.diff() <= 0).all() and w[0] == 300.0 and w[-1] == 10.0


def _team():
    params = QuadrotorParams.paper(n_followers=2)
    pinning = torch.ones(2, 3, **F64)
    sim = TeamSimulator(params, torch.zeros(2, 2, **F64), pinning, integrator="rk4", dt=1e-3)
    leaders = torch.zeros(3, 6, **F64)
    leaders[:, :3] = torch.tensor([[-0.5, -0.4, -8.7], [-7.7, -4.8, -0.2], [-0.1, 0.2, 0.0]])
    leaders[:, 3] = 1.0
    followers = torch.zeros(2, 12, **F64)
    followers[:, :3] = torch.tensor([[1.0, 1.0, 0.0], [-2.0, 0.5, -1.0]])
    return sim, params, leaders, followers


def test_the_cascade_carries_the_filter_in_its_state_before_the_integrals():
    sim, params, leaders, followers = _team()
    K_p = torch.zeros(3, 9, **F64)
    K_p[:, 6:] = torch.eye(3, **F64)  # reads only eta_p: shows where the cascade takes it from
    ctl = CascadeController(
        LinearPolicy(K_p),
        LinearPolicy(torch.zeros(3, 6, **F64)),
        ObserverReference(sim),
        params.b_p,
        position_reference="filtered",
        position_integral=True,
        attitude_reference="prefilter",
    )
    assert ctl.n_states == 6 + 12 + 3
    s0 = sim.initial_state(leaders, followers, n_c=ctl.n_states)
    c0 = ctl.initial_state(s0)
    raw = ObserverReference(sim)(s0)
    torch.testing.assert_close(c0[..., 6:18], torch.cat(raw, dim=-1), rtol=0, atol=0)
    assert not c0[..., 18:].any()
    eta = torch.tensor([0.1, -0.2, 0.3], **F64)
    c = c0.clone()
    c[..., 18:] = eta
    c[..., 6:9] += 1.0  # the filter's r, one metre off the observer in each axis
    _, c_dot, sig = ctl(0.5, s0._replace(ctrl=c), accelerometer=None)
    torch.testing.assert_close(sig["delta_p"][..., 6:], eta.expand(1, 2, 3), rtol=0, atol=0)
    torch.testing.assert_close(sig["r"], c[..., 6:9], rtol=0, atol=0)
    torch.testing.assert_close(sig["delta_p"][..., :3], s0.followers[..., :3] - c[..., 6:9])
    # The filter's rate block: d r / dt = r_dot (its own state), and eta_p_dot = p - r.
    torch.testing.assert_close(c_dot[..., 6:9], c[..., 9:12], rtol=0, atol=0)
    torch.testing.assert_close(c_dot[..., 18:], s0.followers[..., :3] - c[..., 6:9])


def _start_up_gap(start_omega):
    """Max ``|r - p_hat|`` [m] over the first 0.3 s, and how far the observers move in 0.1 s."""
    sim, params, leaders, followers = _team()
    ctl = CascadeController(
        LinearPolicy(torch.zeros(3, 6, **F64)),
        LinearPolicy(torch.zeros(3, 6, **F64)),
        ObserverReference(sim),
        params.b_p,
        position_reference="filtered",
        position_filter=PositionReferenceFilter(10.0, start_omega),
        attitude_reference="raw",
    )
    s0 = sim.initial_state(leaders, followers, n_c=ctl.n_states)
    s0 = s0._replace(ctrl=ctl.initial_state(s0))
    traj = sim.rollout(s0, ctl, 0.3, record_every=1)
    gap = (traj.signals["r"] - traj.observers[..., :3]).norm(dim=-1).max().item()
    moved = (traj.observers[100, ..., :3] - traj.observers[0, ..., :3]).norm(dim=-1).max()
    return gap, moved.item()


def test_the_filters_start_pole_follows_the_observers_start_up():
    # Observers that start at the followers (the honest start) move 5.1 m in their first 0.1 s
    # here, at up to 165 m/s. Measured: with the start pole (300 rad/s) r stays within 0.206 m
    # of p_hat; at 10 rad/s from the start it is 10.8 m off.
    gap, moved = _start_up_gap(300.0)
    gap_slow, _ = _start_up_gap(10.0)
    assert moved > 5.0
    assert gap < 0.3
    assert gap_slow > 5.0


def test_bad_position_filter_input_is_named():
    with pytest.raises(ValueError, match="omega"):
        PositionReferenceFilter(omega=0.0)
    with pytest.raises(ValueError, match="start_omega"):
        PositionReferenceFilter(omega=10.0, start_omega=5.0)
    with pytest.raises(ValueError, match="start_time"):
        PositionReferenceFilter(start_time=math.inf)
    with pytest.raises(TypeError, match="omega"):
        PositionReferenceFilter(omega=torch.ones(3))
    sim, params, leaders, followers = _team()
    pol = LinearPolicy(torch.zeros(3, 6, **F64))
    with pytest.raises(ValueError, match="position_reference must be one of"):
        CascadeController(pol, pol, ObserverReference(sim), params.b_p, position_reference="x")
    with pytest.raises(ValueError, match="a position_filter was given"):
        CascadeController(
            pol, pol, ObserverReference(sim), params.b_p, position_filter=PositionReferenceFilter()
        )
    with pytest.raises(ValueError, match="needs a reference"):
        CascadeController(
            pol, pol, None, params.b_p, position_reference="filtered", attitude_reference="raw"
        )
    ctl = CascadeController(
        pol, pol, ObserverReference(sim), params.b_p, position_reference="filtered"
    )
    with pytest.raises(TypeError, match="needs the TeamState"):
        ctl.initial_state(followers.unsqueeze(0))
    three = CascadeController(
        pol,
        pol,
        lambda state: ObserverReference(sim)(state)[:3],
        params.b_p,
        position_reference="filtered",
        attitude_reference="raw",
    )
    s0 = sim.initial_state(leaders, followers, n_c=three.n_states)
    with pytest.raises(ValueError, match="position_reference='filtered' needs the reference's"):
        three.initial_state(s0)
    with pytest.raises(ConfigError, match="control.position_filter_start_omega"):
        load_config(
            ExperimentConfig,
            None,
            ["control.position_filter_omega=20", "control.position_filter_start_omega=10"],
        )
    with pytest.raises(ConfigError, match="control.position_reference"):
        load_config(ExperimentConfig, None, ["control.position_reference=smooth"])
