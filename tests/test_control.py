"""Tests of torchcontain.control: attitude reference, prefilter, policies, cascade controller."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from torch.func import jacfwd

from torchcontain import paper
from torchcontain.control import (
    CascadeController,
    HoverAttitudeController,
    LinearPolicy,
    ObserverReference,
    ReferencePrefilter,
    attitude_reference,
)
from torchcontain.control.reference import DEFAULT_TILT_MAX
from torchcontain.sim.dynamics import thrust_direction as thrust_dir
from torchcontain.sim.integrators import batched_jacobian, rk4_step, ros2_step
from torchcontain.sim.params import GRAVITY as G
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.signals import SumOfSinusoids
from torchcontain.sim.simulator import TeamSimulator, TeamState

J_PAPER = torch.tensor(paper.INERTIA, dtype=torch.float64)
B_THETA = torch.tensor(paper.B_THETA, dtype=torch.float64)


def rotation_zyx(phi, th, psi) -> np.ndarray:
    """Rz(psi) Ry(theta) Rx(phi) as explicit matrix products (numpy, for a second check)."""
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    Ry = np.array([[c(th), 0, s(th)], [0, 1, 0], [-s(th), 0, c(th)]])
    Rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def game_gain(b: np.ndarray, Q: float, R: float, gamma2: float, alpha: float) -> np.ndarray:
    """Model-based game-ARE gain (3, 6) of the double integrator with input gain diag(b), via scipy."""
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 3)), np.zeros((3, 3))]])
    B = np.vstack((np.zeros((3, 3)), np.diag(b)))
    D = np.vstack((np.zeros((3, 3)), np.eye(3)))
    BB = np.hstack((B, D))
    RR = scipy.linalg.block_diag(R * np.eye(3), -gamma2 * np.eye(3))
    P = scipy.linalg.solve_continuous_are(A - 0.5 * alpha * np.eye(6), BB, Q * np.eye(6), RR)
    return -(B.T @ P) / R


def random_u_p(n, gen, tilt_max=DEFAULT_TILT_MAX, min_thrust=0.1 * G, dtype=torch.float64):
    """Random virtual inputs strictly inside the limits (tilt < tilt_max, u_z >= min_thrust)."""
    tilt = 0.999 * tilt_max * torch.rand(n, generator=gen, dtype=dtype)
    az = 2 * math.pi * torch.rand(n, generator=gen, dtype=dtype)
    uz = min_thrust + 30.0 * torch.rand(n, generator=gen, dtype=dtype)
    h = uz * torch.tan(tilt)
    return torch.stack((h * torch.cos(az), h * torch.sin(az), uz), -1)


# --------------------------------------------------------------------------------------
# attitude_reference
# --------------------------------------------------------------------------------------


def test_attitude_reference_round_trip_inside_limits():
    gen = torch.Generator().manual_seed(0)
    u_p = random_u_p(4000, gen)
    psi = (2 * torch.rand(4000, generator=gen, dtype=torch.float64) - 1) * math.pi
    ref = attitude_reference(u_p, psi)
    assert (
        ref.theta_r.shape == (4000, 3)
        and ref.u_z.shape == (4000,)
        and ref.saturated.shape == (4000, 2)
    )
    torch.testing.assert_close(
        ref.u_z.unsqueeze(-1) * thrust_dir(ref.theta_r), u_p, rtol=0, atol=1e-12
    )
    torch.testing.assert_close(ref.theta_r[:, 2], psi, rtol=0, atol=0)
    torch.testing.assert_close(ref.u_p, u_p, rtol=0, atol=0)
    assert (ref.saturated == 0).all()
    # Independent check with explicit rotation matrices for a few samples.
    for k in range(5):
        phi, th, ps = ref.theta_r[k].tolist()
        np.testing.assert_allclose(
            ref.u_z[k].item() * rotation_zyx(phi, th, ps)[:, 2], u_p[k].numpy(), rtol=0, atol=1e-12
        )


def test_attitude_reference_is_the_fixed_point_of_corrected_eq20():
    """Eq. (20) evaluated with 'current' angles = the reference returns the reference (|psi| < 90 deg)."""
    gen = torch.Generator().manual_seed(1)
    u_p = random_u_p(500, gen)
    psi = (2 * torch.rand(500, generator=gen, dtype=torch.float64) - 1) * 1.3
    ref = attitude_reference(u_p, psi)
    phi, th, ps = ref.theta_r.unbind(-1)
    u_z = u_p[:, 2] / (torch.cos(th) * torch.cos(phi))
    phi20 = torch.asin(
        (torch.sin(th) * torch.sin(ps) * torch.cos(phi) - u_p[:, 1] / u_z) / torch.cos(ps)
    )
    th20 = torch.asin(
        (u_p[:, 0] / u_z - torch.sin(phi) * torch.sin(ps)) / (torch.cos(ps) * torch.cos(phi))
    )
    torch.testing.assert_close(u_z, ref.u_z, rtol=1e-13, atol=0)
    torch.testing.assert_close(phi20, phi, rtol=0, atol=4e-15)  # measured 3.3e-16
    torch.testing.assert_close(th20, th, rtol=0, atol=8e-15)  # measured 7.9e-16


def test_attitude_reference_hover_and_yaw_only():
    u_p = torch.tensor([[0.0, 0.0, G]], dtype=torch.float64)
    ref = attitude_reference(u_p, 0.7)
    torch.testing.assert_close(
        ref.theta_r, torch.tensor([[0.0, 0.0, 0.7]], dtype=torch.float64), rtol=0, atol=0
    )
    torch.testing.assert_close(ref.u_z, torch.tensor([G], dtype=torch.float64), rtol=0, atol=0)


def test_tilt_limit_scales_horizontal_keeps_vertical():
    gen = torch.Generator().manual_seed(2)
    n = 1000
    tilt_max = math.radians(35.0)
    az = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
    uz = 1.0 + 20 * torch.rand(n, generator=gen, dtype=torch.float64)
    tilt = tilt_max + (math.pi / 2 - tilt_max) * (
        0.001 + 0.998 * torch.rand(n, generator=gen, dtype=torch.float64)
    )
    h = uz * torch.tan(tilt)
    u_p = torch.stack((h * torch.cos(az), h * torch.sin(az), uz), -1)
    psi = (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1) * math.pi
    ref = attitude_reference(u_p, psi, tilt_max=tilt_max, min_thrust=0.5)
    # Vertical part kept, horizontal direction kept, tilt exactly at the limit.
    torch.testing.assert_close(ref.u_p[:, 2], uz, rtol=0, atol=0)
    torch.testing.assert_close(
        torch.atan2(ref.u_p[:, 1], ref.u_p[:, 0]),
        torch.atan2(u_p[:, 1], u_p[:, 0]),
        rtol=0,
        atol=1e-12,
    )
    tilt_out = torch.acos(ref.u_p[:, 2] / torch.linalg.vector_norm(ref.u_p, dim=-1))
    torch.testing.assert_close(tilt_out, torch.full_like(tilt_out, tilt_max), rtol=0, atol=4e-15)
    # The attitude reference realises the limited vector and its tilt.
    torch.testing.assert_close(
        ref.u_z.unsqueeze(-1) * thrust_dir(ref.theta_r), ref.u_p, rtol=0, atol=1e-12
    )
    tilt_att = torch.acos(torch.cos(ref.theta_r[:, 0]) * torch.cos(ref.theta_r[:, 1]))
    torch.testing.assert_close(tilt_att, torch.full_like(tilt_att, tilt_max), rtol=0, atol=4e-15)
    assert (ref.saturated[:, 1] == 1).all() and (ref.saturated[:, 0] == 0).all()


def test_thrust_positivity_then_tilt():
    u_p = torch.tensor(
        [
            [0.0, 0.0, -5.0],  # pure downward: thrust-limited only
            [3.0, -4.0, -2.0],  # downward and sideways: both limits
            [0.1, 0.0, 0.5],
        ],  # tiny vertical, small horizontal: thrust only
        dtype=torch.float64,
    )
    tilt_max, m = math.radians(45.0), 1.0
    ref = attitude_reference(u_p, 0.0, tilt_max=tilt_max, min_thrust=m)
    expected = torch.tensor(
        [[0.0, 0.0, 1.0], [0.6, -0.8, 1.0], [0.1, 0.0, 1.0]], dtype=torch.float64
    )
    torch.testing.assert_close(ref.u_p, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(
        ref.saturated,
        torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 0.0]], dtype=torch.float64),
        rtol=0,
        atol=0,
    )
    assert (thrust_dir(ref.theta_r)[:, 2] > 0).all()


def test_limits_disabled_is_paper_literal():
    """Without limits a downward u_p is realised by |theta_r| > 90 deg: the flip that three of the
    four followers make within 0.5 s at the paper's initial conditions without limits."""
    u_p = torch.tensor([[1.0, 0.5, -3.0], [-2.0, 1.0, 4.0]], dtype=torch.float64)
    ref = attitude_reference(u_p, 0.3, tilt_max=None, min_thrust=None)
    torch.testing.assert_close(ref.u_p, u_p, rtol=0, atol=0)
    torch.testing.assert_close(
        ref.u_z.unsqueeze(-1) * thrust_dir(ref.theta_r), u_p, rtol=0, atol=1e-14
    )
    assert ref.theta_r[0, 1].abs() > math.pi / 2
    assert (ref.saturated == 0).all()


def test_attitude_reference_gradient_finite_and_correct():
    def f(u):
        r = attitude_reference(u, 0.4)
        return torch.cat((r.theta_r, r.u_z.unsqueeze(-1)))

    points = [
        torch.tensor([0.0, 0.0, G]),  # hover: |h| = 0
        torch.tensor([0.0, 0.0, -3.0]),  # thrust-limited with |h| = 0
        torch.tensor([30.0, -20.0, 5.0]),  # tilt-limited
        torch.tensor([1.0, -2.0, 8.0]),
    ]  # inside the limits
    for u in points:
        Jf = jacfwd(f)(u.double())
        assert torch.isfinite(Jf).all(), u
    # Inside the limits: forward-mode Jacobian equals central finite differences.
    u0 = points[-1].double()
    eps = 1e-6
    fd = torch.stack(
        [
            (f(u0 + eps * e) - f(u0 - eps * e)) / (2 * eps)
            for e in torch.eye(3, dtype=torch.float64)
        ],
        -1,
    )
    torch.testing.assert_close(jacfwd(f)(u0), fd, rtol=0, atol=1e-8)
    # Tilt-limited point: also matches finite differences (the limited map is smooth there).
    u1 = points[2].double()
    fd = torch.stack(
        [
            (f(u1 + eps * e) - f(u1 - eps * e)) / (2 * eps)
            for e in torch.eye(3, dtype=torch.float64)
        ],
        -1,
    )
    torch.testing.assert_close(jacfwd(f)(u1), fd, rtol=0, atol=1e-8)


def test_attitude_reference_float32_and_batch_shape():
    gen = torch.Generator().manual_seed(3)
    u_p = random_u_p(24, gen).reshape(2, 3, 4, 3).float()
    ref = attitude_reference(u_p, torch.zeros(2, 3, 4))
    assert ref.theta_r.dtype == torch.float32 and ref.theta_r.shape == (2, 3, 4, 3)
    torch.testing.assert_close(
        ref.u_z.unsqueeze(-1) * thrust_dir(ref.theta_r), u_p, rtol=0, atol=2e-5
    )


def test_attitude_reference_bad_input():
    u = torch.zeros(4, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="u_p"):
        attitude_reference(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="u_p"):
        attitude_reference(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="tilt_max"):
        attitude_reference(u, tilt_max=math.pi / 2)
    with pytest.raises(ValueError, match="tilt_max"):
        attitude_reference(u, tilt_max=0.5, min_thrust=None)
    with pytest.raises(ValueError, match="min_thrust"):
        attitude_reference(u, min_thrust=-1.0)
    with pytest.raises(ValueError, match="psi_r"):
        attitude_reference(u, torch.zeros(5))


# --------------------------------------------------------------------------------------
# ReferencePrefilter
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.5, 1.0, 2.0])
def test_prefilter_matches_closed_form_and_rate_is_exact(zeta):
    omega = torch.tensor([25.0, 10.0, 40.0], dtype=torch.float64)
    pf = ReferencePrefilter(omega, zeta)
    theta0 = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    theta_r = torch.tensor([[0.5, 0.4, -0.1]], dtype=torch.float64)
    c = pf.initial_state(theta0)
    torch.testing.assert_close(c, torch.cat((theta0, torch.zeros_like(theta0)), -1), rtol=0, atol=0)
    h, n = 2e-4, 2000
    traj = [c]
    for _ in range(n):
        c = rk4_step(lambda t, y: pf.derivative(y, theta_r), 0.0, c, h)
        traj.append(c)
    traj = torch.cat(traj)  # (n+1, 6)
    T = n * h
    for k in range(3):  # exact solution of the per-axis linear ODE with constant input
        w = omega[k].item()
        A = np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]])
        x0 = np.array([theta0[0, k].item() - theta_r[0, k].item(), 0.0])
        xT = scipy.linalg.expm(A * T) @ x0
        np.testing.assert_allclose(
            traj[-1, [k, k + 3]].numpy(), xT + [theta_r[0, k].item(), 0.0], rtol=0, atol=3e-11
        )  # measured 2.5e-12
    # The rate state is the time derivative of the reference state (central differences, O(h^2)).
    fd = (traj[2:, :3] - traj[:-2, :3]) / (2 * h)
    err = (fd - traj[1:-1, 3:]).abs().max().item()
    # Truncation bound h^2/6 max|x'''| with x''' = -w^2 x' - 2 zeta w x'' from the ODE itself.
    w = omega.unsqueeze(0)
    acc = w * w * (theta_r - traj[:, :3]) - 2 * zeta * w * traj[:, 3:]
    jerk = -w * w * traj[:, 3:] - 2 * zeta * w * acc
    bound = jerk.abs().max().item() * h * h / 6
    assert err < 1.05 * bound + 1e-10
    assert err > 0.2 * bound  # the check is not vacuous


def test_prefilter_steady_state():
    pf = ReferencePrefilter()
    theta_r = torch.tensor([[0.3, -0.2, 0.05]], dtype=torch.float64)
    c = pf.initial_state(torch.zeros(1, 3, dtype=torch.float64))
    for _ in range(1500):
        c = rk4_step(lambda t, y: pf.derivative(y, theta_r), 0.0, c, 2e-3)
    th, rate = pf.output(c)
    torch.testing.assert_close(th, theta_r, rtol=0, atol=4e-15)  # measured 3.9e-16
    torch.testing.assert_close(rate, torch.zeros_like(rate), rtol=0, atol=5e-14)  # 4.9e-15
    d = pf.derivative(torch.cat((theta_r, torch.zeros_like(theta_r)), -1), theta_r)
    assert (d == 0).all()


def test_prefilter_bad_input():
    with pytest.raises(ValueError, match="omega"):
        ReferencePrefilter(omega=-1.0)
    with pytest.raises(ValueError, match="zeta"):
        ReferencePrefilter(zeta=torch.ones(2))


# --------------------------------------------------------------------------------------
# LinearPolicy
# --------------------------------------------------------------------------------------


def test_linear_policy_shared_and_per_follower():
    gen = torch.Generator().manual_seed(4)
    K = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    Kf = torch.randn(4, 3, 6, generator=gen, dtype=torch.float64)
    delta = torch.randn(5, 4, 6, generator=gen, dtype=torch.float64)
    # The product written out: one matrix-vector product a world and follower.
    shared = torch.stack([torch.stack([K @ delta[w, f] for f in range(4)]) for w in range(5)])
    own = torch.stack([torch.stack([Kf[f] @ delta[w, f] for f in range(4)]) for w in range(5)])
    torch.testing.assert_close(LinearPolicy(K)(delta), shared, rtol=0, atol=1e-14)
    torch.testing.assert_close(LinearPolicy(Kf)(delta), own, rtol=0, atol=1e-14)
    pol = LinearPolicy(Kf)
    assert "K" in pol.state_dict() and pol.m == 3 and pol.n == 6
    assert pol(delta.float()).dtype == torch.float32
    # An integer input once cast K to integers and returned truncated inputs.
    with pytest.raises(
        TypeError, match="delta must be a floating-point tensor, got dtype torch.int64"
    ):
        pol(delta.long())
    with pytest.raises(ValueError, match="delta"):
        pol(torch.zeros(5, 3, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="delta"):
        LinearPolicy(K)(torch.zeros(5, 4, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="K"):
        LinearPolicy(torch.zeros(6, dtype=torch.float64))
    with pytest.raises(TypeError, match="K"):
        LinearPolicy(np.zeros((3, 6)))


# --------------------------------------------------------------------------------------
# CascadeController
# --------------------------------------------------------------------------------------


def oscillator_rate(omega_ref: float):
    """Reference stand-in: xi follows a harmonic oscillator, (r, r_dot, r_ddot) = (p, v, -w^2 p)."""

    def rate(state):
        xi = state.observers
        return xi[..., :3], xi[..., 3:], -(omega_ref**2) * xi[..., :3]

    return rate


def make_state(W, n_f, gen, n_c=0, attitude_scale=0.2):
    x = torch.zeros(W, n_f, 12, dtype=torch.float64)
    x[..., :6] = torch.randn(W, n_f, 6, generator=gen, dtype=torch.float64)
    x[..., 6:] = attitude_scale * torch.randn(W, n_f, 6, generator=gen, dtype=torch.float64)
    xi = torch.randn(W, n_f, 6, generator=gen, dtype=torch.float64)
    return TeamState(
        torch.zeros(W, 5, 6, dtype=torch.float64),
        xi,
        x,
        torch.zeros(W, n_f, n_c, dtype=torch.float64),
    )


K_P = torch.as_tensor(
    game_gain(np.ones(3), paper.POSITION_Q, paper.POSITION_R, paper.POSITION_GAMMA2, paper.ALPHA)
)
K_TH = torch.as_tensor(
    game_gain(
        (B_THETA / J_PAPER).numpy(),
        paper.ATTITUDE_Q,
        paper.ATTITUDE_R,
        paper.ATTITUDE_GAMMA2,
        paper.ALPHA,
    )
)


def test_model_based_position_gain_is_the_lq_game_gain():
    """Sanity of the scipy helper: K = -[4.0090 I, 5.7078 I], the game-ARE gain of the LQ special
    case (B = [0; I], D = [0; I], Q = 17 I6, R = 2 I3, gamma^2 = 4, alpha = 0.04; see test_game)."""
    np.testing.assert_allclose(K_P[:, :3].numpy(), -4.0090 * np.eye(3), atol=5e-5)
    np.testing.assert_allclose(K_P[:, 3:].numpy(), -5.7078 * np.eye(3), atol=5e-5)


def cascade(prefilter=True, **kw):
    # Hard limits, no thrust bound and no soft start unless a test asks: these tests check the
    # limit maths.
    kw = {"limit_knee": None, "max_thrust": None, "soft_start": None, **kw}
    return CascadeController(
        LinearPolicy(K_P),
        LinearPolicy(K_TH),
        oscillator_rate(0.5),
        1.0,
        attitude_reference="prefilter" if prefilter else "raw",
        prefilter=ReferencePrefilter() if prefilter else None,
        **kw,
    )


def test_cascade_shapes_and_signals():
    gen = torch.Generator().manual_seed(5)
    ctl = cascade()
    state = make_state(3, 4, gen, n_c=6)
    state = state._replace(ctrl=ctl.initial_state(state))
    u, cdot, sig = ctl(0.0, state)
    assert ctl.n_states == 6
    assert u.shape == (3, 4, 4) and cdot.shape == (3, 4, 6)
    widths = {
        "u_p": 3,
        "u_p_raw": 3,
        "u_ff": 3,
        "nu": 3,
        "p_ddot": 3,
        "u_z": 1,
        "theta_ref": 3,
        "theta_ref_dot": 3,
        "theta_ref_raw": 3,
        "delta_p": 6,
        "delta_theta": 6,
        "u_theta": 3,
        "thrust_limited": 1,
        "tilt_limited": 1,
    }
    for k, w in widths.items():
        assert sig[k].shape == (3, 4, w), k
    # Initialised at the current attitude with zero rate: zero reference error in the angles.
    torch.testing.assert_close(
        sig["delta_theta"][..., :3], torch.zeros(3, 4, 3, dtype=torch.float64), rtol=0, atol=0
    )
    torch.testing.assert_close(
        sig["delta_theta"][..., 3:], state.followers[..., 9:], rtol=0, atol=0
    )
    torch.testing.assert_close(
        u[..., 0:1], torch.linalg.vector_norm(sig["u_p"], dim=-1, keepdim=True), rtol=0, atol=0
    )
    # So the attitude command is the gain's rate columns on the measured rates alone.
    torch.testing.assert_close(
        u[..., 1:], state.followers[..., 9:] @ K_TH[:, 3:].mT, rtol=0, atol=1e-13
    )
    # float32 in, float32 out.
    s32 = TeamState(*(f.float() for f in state))
    u32, _, _ = ctl(0.0, s32)
    assert u32.dtype == torch.float32


def test_cascade_without_prefilter_is_paper_literal():
    gen = torch.Generator().manual_seed(6)
    ctl = cascade(prefilter=False)
    state = make_state(2, 4, gen)
    _, cdot, sig = ctl(0.0, state)
    assert ctl.n_states == 0 and cdot is None and ctl.initial_state(state).shape == (2, 4, 0)
    torch.testing.assert_close(sig["theta_ref"], sig["theta_ref_raw"], rtol=0, atol=0)
    assert (sig["theta_ref_dot"] == 0).all()
    x = state.followers
    torch.testing.assert_close(
        sig["delta_theta"],
        torch.cat((x[..., 6:9] - sig["theta_ref_raw"], x[..., 9:]), -1),
        rtol=0,
        atol=0,
    )


@pytest.mark.parametrize("b_true", [1.0, 1.3])
def test_position_channel_is_exactly_linear_under_ideal_attitude(b_true):
    """Theta = Theta_r, no disturbance: delta_p'' = b_p nu + (b_p/b_nom - 1)(xi_dot_v + g e3)."""
    gen = torch.Generator().manual_seed(7)
    W, n_f = 4, 3
    ctl = cascade(prefilter=False, tilt_max=None, min_thrust=None)
    state = make_state(W, n_f, gen)
    # Small errors so that u_p stays near hover (no limit could have been active anyway).
    x = state.followers.clone()
    x[..., :6] = state.observers + 0.3 * torch.randn(W, n_f, 6, generator=gen, dtype=torch.float64)
    state = state._replace(followers=x)
    _, _, sig = ctl(0.0, state)
    x = x.clone()
    x[..., 6:9] = sig["theta_ref_raw"]  # ideal attitude
    state = state._replace(followers=x)
    u, _, sig = ctl(0.0, state)
    acc = b_true * u[..., :1] * thrust_dir(x[..., 6:9]) - torch.tensor(
        [0.0, 0.0, G], dtype=torch.float64
    )
    xi_dot = torch.cat(
        oscillator_rate(0.5)(state)[1:], -1
    )  # the oscillator is its own [r_dot, r_ddot]
    delta_ddot = acc - xi_dot[..., 3:]
    delta = torch.cat(
        (x[..., :3] - state.observers[..., :3], x[..., 3:6] - state.observers[..., 3:]), -1
    )
    nu = delta @ K_P.T
    Delta = (b_true - 1.0) * (xi_dot[..., 3:] + torch.tensor([0.0, 0.0, G], dtype=torch.float64))
    torch.testing.assert_close(delta_ddot, b_true * nu + Delta, rtol=0, atol=4e-14)  # 3.6e-15
    torch.testing.assert_close(sig["nu"], nu, rtol=0, atol=1e-14)
    torch.testing.assert_close(sig["u_p"] - sig["u_ff"], nu, rtol=0, atol=1e-13)
    # Hence delta_dot = A delta + B nu exactly for b_p = b_nominal.
    A = torch.zeros(6, 6, dtype=torch.float64)
    A[:3, 3:] = torch.eye(3)
    Bm = torch.cat((torch.zeros(3, 3), b_true * torch.eye(3))).double()
    delta_dot = torch.cat((x[..., 3:6] - xi_dot[..., :3], delta_ddot), -1)
    if b_true == 1.0:
        torch.testing.assert_close(
            delta_dot, delta @ A.T + nu @ Bm.T, rtol=0, atol=3e-14
        )  # 2.7e-15


def test_exploration_is_added():
    gen = torch.Generator().manual_seed(8)
    W, n_f = 2, 4
    e_p = SumOfSinusoids.random((W, n_f, 3), 3, 0.5, 0.5, 5.0, generator=gen)
    e_th = SumOfSinusoids.random((W, n_f, 3), 3, 0.01, 0.5, 5.0, generator=gen)
    state = make_state(W, n_f, gen, n_c=6)
    base = cascade(tilt_max=None, min_thrust=None)
    expl = cascade(
        tilt_max=None, min_thrust=None, exploration_position=e_p, exploration_attitude=e_th
    )
    t = torch.tensor(0.37, dtype=torch.float64)
    u0, _, s0 = base(t, state)
    u1, c1, s1 = expl(t, state)
    torch.testing.assert_close(s1["nu"] - s0["nu"], e_p(t), rtol=0, atol=1e-14)
    torch.testing.assert_close(s1["u_p_raw"] - s0["u_p_raw"], e_p(t), rtol=0, atol=1e-14)
    # The attitude policy sees the same error (prefilter state is given), so u_Theta differs by e_th.
    torch.testing.assert_close(u1[..., 1:] - u0[..., 1:], e_th(t), rtol=0, atol=5e-15)  # 4.3e-16
    torch.testing.assert_close(
        s1["u_z"], torch.linalg.vector_norm(s1["u_p"], dim=-1, keepdim=True), rtol=0, atol=0
    )
    # Position exploration changes Theta_r and hence the prefilter derivative.
    assert not torch.allclose(c1, base(t, state)[1])


def test_cascade_limits_reported():
    gen = torch.Generator().manual_seed(9)
    ctl = cascade()
    state = make_state(1, 2, gen, n_c=6)
    x = state.followers.clone()
    x[0, 0, :3] = state.observers[0, 0, :3] + torch.tensor([20.0, 0.0, 0.0], dtype=torch.float64)
    x[0, 1, :3] = state.observers[0, 1, :3] + torch.tensor([0.0, 0.0, 10.0], dtype=torch.float64)
    x[..., 3:6] = state.observers[..., 3:]
    _, _, sig = ctl(0.0, state._replace(followers=x))
    assert sig["tilt_limited"][0, 0, 0] == 1 and sig["thrust_limited"][0, 1, 0] == 1
    assert sig["thrust_limited"][0, 0, 0] == 0
    # Tilt-limited follower 1: the applied channel input is the limited one, at 45 deg tilt.
    up = sig["u_p"][0, 0]
    torch.testing.assert_close(
        up[:2].norm(), up[2] * math.tan(DEFAULT_TILT_MAX), rtol=1e-14, atol=0
    )
    assert ((up - sig["u_ff"][0, 0]) - sig["nu"][0, 0]).abs().max() > 1.0
    torch.testing.assert_close(
        sig["u_p"][0, 1, 2], torch.tensor(0.1 * G, dtype=torch.float64), rtol=1e-15, atol=0
    )


def test_cascade_bad_input():
    with pytest.raises(TypeError, match="position_policy"):
        CascadeController(None, LinearPolicy(K_TH), None, 1.0)
    with pytest.raises(ValueError, match="b_p_hat"):
        CascadeController(LinearPolicy(K_P), LinearPolicy(K_TH), None, -1.0)
    with pytest.raises(TypeError, match="prefilter"):
        CascadeController(LinearPolicy(K_P), LinearPolicy(K_TH), None, 1.0, prefilter="yes")
    ctl = cascade()
    gen = torch.Generator().manual_seed(10)
    state = make_state(2, 3, gen, n_c=6)
    with pytest.raises(ValueError, match="observers"):
        ctl(0.0, state._replace(observers=torch.zeros(2, 4, 6, dtype=torch.float64)))
    with pytest.raises(ValueError, match="ctrl"):
        ctl(0.0, state._replace(ctrl=torch.zeros(2, 3, 0, dtype=torch.float64)))
    # Per-follower settings of another team: once a broadcast error deep in the command.
    for kw, name in (
        ({"b_p_hat": torch.ones(4)}, "b_p_hat"),
        ({"yaw_ref": torch.zeros(2)}, "yaw_ref"),
    ):
        other = CascadeController(LinearPolicy(K_P), LinearPolicy(K_TH), oscillator_rate(0.5),
                                  kw.get("b_p_hat", 1.0), yaw_ref=kw.get("yaw_ref", 0.0),
                                  attitude_reference="raw", limit_knee=None, max_thrust=None,
                                  soft_start=None)  # fmt: skip
        with pytest.raises(ValueError, match=f"{name} has entries for .* followers, the team 3"):
            other(0.0, state._replace(ctrl=torch.zeros(2, 3, 0, dtype=torch.float64)))


def test_hover_attitude_controller():
    gen = torch.Generator().manual_seed(11)
    e_th = SumOfSinusoids.random((2, 4, 3), 3, 0.01, 0.5, 5.0, generator=gen)
    ref = torch.tensor([0.1, -0.1, 0.2], dtype=torch.float64)
    ctl = HoverAttitudeController(LinearPolicy(K_TH), G, e_th, attitude_ref=ref)
    state = make_state(2, 4, gen)
    u, cdot, sig = ctl(0.5, state)
    x = state.followers
    delta = torch.cat((x[..., 6:9] - ref, x[..., 9:]), -1)
    assert cdot is None and ctl.n_states == 0 and u.shape == (2, 4, 4)
    torch.testing.assert_close(
        u[..., 0], torch.full((2, 4), G, dtype=torch.float64), rtol=0, atol=0
    )
    torch.testing.assert_close(u[..., 1:], delta @ K_TH.T + e_th(0.5), rtol=1e-13, atol=1e-9)
    torch.testing.assert_close(sig["delta_theta"], delta, rtol=0, atol=0)


# --------------------------------------------------------------------------------------
# Composability with torch.func and the stiff integrator: a miniature closed loop
# --------------------------------------------------------------------------------------


def mini_closed_loop(ctl, n_f, omega_ref=0.5):
    """RHS of a one-team closed loop with the exact follower model of docs/conventions.md
    (b_p = 1, paper J and b_Theta) and oscillator 'observers', flattened to (B, n) rows."""
    n_c = ctl.n_states
    sizes = [n_f * 6, n_f * 12, n_f * n_c]

    def unpack(y):
        xi, x, c = torch.split(y, sizes, dim=-1)
        B = y.shape[0]
        return TeamState(
            y.new_zeros(B, 1, 6),
            xi.reshape(B, n_f, 6),
            x.reshape(B, n_f, 12),
            c.reshape(B, n_f, n_c),
        )

    def rhs(t, y):
        s = unpack(y)
        u, cdot, _ = ctl(t, s)
        x = s.followers
        J = J_PAPER.to(y.dtype)
        acc = u[..., :1] * thrust_dir(x[..., 6:9]) - torch.tensor([0.0, 0.0, G], dtype=y.dtype)
        w = x[..., 9:]
        wdd = (-torch.linalg.cross(w, J * w) + B_THETA.to(y.dtype) * u[..., 1:]) / J
        xi_dot = torch.cat(oscillator_rate(omega_ref)(s)[1:], -1)
        parts = [xi_dot.flatten(1), torch.cat((x[..., 3:6], acc, w, wdd), -1).flatten(1)]
        if n_c:
            parts.append(cdot.flatten(1))
        return torch.cat(parts, -1)

    return rhs, unpack


def test_jacfwd_through_controller_is_finite():
    gen = torch.Generator().manual_seed(12)
    e_p = SumOfSinusoids.random((1, 2, 3), 3, 0.3, 0.5, 5.0, generator=gen)
    ctl = cascade(exploration_position=e_p)
    rhs, _ = mini_closed_loop(ctl, 2)
    y = torch.randn(3, 2 * (6 + 12 + 6), generator=gen, dtype=torch.float64)
    y[:, 12:36] *= 0.1
    Jac, f_t = batched_jacobian(lambda t, yy: rhs(t, yy), torch.tensor(0.2, dtype=torch.float64), y)
    assert Jac.shape == (3, 48, 48) and torch.isfinite(Jac).all() and torch.isfinite(f_t).all()
    # Forward mode agrees with reverse mode on one row.
    Jr = torch.autograd.functional.jacobian(lambda yy: rhs(0.2, yy.unsqueeze(0)).squeeze(0), y[0])
    torch.testing.assert_close(Jac[0], Jr, rtol=1e-12, atol=1e-6)


def test_stiff_closed_loop_tracks_with_model_based_gains():
    """ROS2 through the controller (Jacobian by vmap(jacfwd)) flies the stiff attitude loop at h = 5 ms:
    with the prefilter the attitude error stays far below the paper's 0.2 deg and the position
    error contracts at the position loop's slow rate."""
    n_f = 2
    ctl = cascade()
    rhs, unpack = mini_closed_loop(ctl, n_f)
    xi0 = torch.tensor(
        [[2.0, 0.0, 1.0, 0.0, 1.0, 0.0], [-1.0, 1.0, 0.0, 0.5, 0.0, 0.0]], dtype=torch.float64
    )
    x0 = torch.zeros(n_f, 12, dtype=torch.float64)
    x0[:, :3] = torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    c0 = ctl.initial_state(x0.unsqueeze(0))
    y = torch.cat((xi0.flatten(), x0.flatten(), c0.flatten())).unsqueeze(0)
    h, att_err, pos_err = 5e-3, [], []
    for k in range(400):
        y = ros2_step(rhs, k * h, y, h)
        s = unpack(y)
        _, _, sig = ctl((k + 1) * h, s)
        att_err.append(sig["delta_theta"][..., :3].abs().max().item())
        pos_err.append(sig["delta_p"][..., :3].norm(dim=-1).max().item())
    assert math.isfinite(att_err[-1])
    assert max(att_err) < math.radians(0.2)
    # After 2 s the slow position mode (-0.82 1/s) has shrunk the error well below its initial value.
    assert pos_err[-1] < 0.5 * pos_err[0]


def test_cascade_in_team_simulator_ros2():
    """The controller drives torchcontain.sim.simulator's ROS2 loop (Jacobian through the controller,
    the simulator's own observer_rate as feedforward): finite, attitude error far below 0.2 deg,
    and the recorded signals have the protocol's shapes."""
    params = QuadrotorParams.paper(n_followers=2)
    assert torch.allclose(params.b_theta[0], B_THETA) and torch.allclose(params.J[0], J_PAPER)
    pinning = torch.ones(2, 3, dtype=torch.float64)
    sim = TeamSimulator(
        params, torch.zeros(2, 2, dtype=torch.float64), pinning, integrator="ros2", dt=5e-3
    )
    ctl = CascadeController(
        LinearPolicy(K_P),
        LinearPolicy(K_TH),
        ObserverReference(sim),
        params.b_p,
        attitude_reference="prefilter",
    )
    leaders = torch.zeros(3, 6, dtype=torch.float64)
    leaders[:, :3] = torch.tensor([[-0.5, -0.4, -8.7], [-7.7, -4.8, -0.2], [-0.1, 0.2, 0.0]])
    followers = torch.zeros(2, 12, dtype=torch.float64)
    followers[:, :3] = torch.tensor([[1.0, 1.0, 0.0], [-2.0, 0.5, -1.0]])
    s0 = sim.initial_state(leaders, followers, n_c=ctl.n_states)
    s0 = s0._replace(ctrl=ctl.initial_state(s0))
    traj = sim.rollout(s0, ctl, 1.0, record_every=20)
    att_err = traj.signals["delta_theta"][..., :3].abs().max().item()
    assert traj.signals["tilt_limited"].shape == (len(traj), 1, 2, 1)
    assert torch.isfinite(traj.followers).all()
    assert att_err < math.radians(0.2) * 1e-2


# --------------------------------------------------------------------------------------
# Smooth limits, thrust bound, soft start and the exact reference rate (D3, D5, D6)
# --------------------------------------------------------------------------------------


def test_knee_function_leaves_the_identity_with_six_continuous_derivatives():
    """``_knee(s) = s (1 + s^6)^(-1/6) = s - s^7 / 6 + ...``: derivatives 1, 0, ..., 0 at
    s = 0 (so the soft limit is C^6 at its knee), the seventh -7!/6 = -840 (so it is not C^7);
    increasing and below 1 beyond."""
    from torch.func import grad

    from torchcontain.control.reference import _knee

    f = lambda s: _knee(s)
    derivs = []
    for _ in range(7):
        f = grad(f)
        derivs.append(float(f(torch.tensor(0.0, dtype=torch.float64))))
    assert derivs[:6] == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert derivs[6] == pytest.approx(-840.0, rel=1e-12)
    s = torch.linspace(0.0, 50.0, 2001, dtype=torch.float64)
    y = _knee(s)
    assert (y.diff() > 0).all() and (y < 1.0).all() and y[-1] > 1.0 - 1e-10


def test_smooth_limits_are_exact_below_the_knee_and_c1_across_it():
    from torchcontain.control.reference import attitude_reference

    tilt, lo, hi, knee = math.radians(45), 0.1 * G, 2.0 * G, 0.8
    # Below every knee: identical to the hard limits (which are inactive there).
    u = torch.tensor([[1.0, -0.5, G], [0.0, 0.0, G]], dtype=torch.float64)
    hard = attitude_reference(u, 0.0, tilt, lo, hi)
    soft = attitude_reference(u, 0.0, tilt, lo, hi, knee=knee)
    torch.testing.assert_close(soft.theta_r, hard.theta_r, rtol=0, atol=0)
    # Far beyond: the tilt approaches, never exceeds, 45 deg; |u_p| stays below the bound.
    big = torch.tensor([[1e3, 0.0, G], [0.0, 0.0, 1e3], [0.0, 0.0, -1e3]], dtype=torch.float64)
    r = attitude_reference(big, 0.0, tilt, lo, hi, knee=knee)
    assert tilt - 1e-4 < r.theta_r[0, 1] <= tilt
    assert (r.u_z <= hi + 1e-12).all() and r.u_p[2, 2] >= lo - 1e-12
    # C1 across the tilt knee: the slope of theta_r(u_x) is continuous (one-sided differences).
    k = math.tan(knee * tilt) * G
    f = lambda x: attitude_reference(
        torch.tensor([[x, 0.0, G]], dtype=torch.float64), 0.0, tilt, lo, hi, knee=knee
    ).theta_r[0, 1]
    h = 1e-6
    left, right = (f(k) - f(k - h)) / h, (f(k + h) - f(k)) / h
    assert abs(float(left - right)) < 1e-5 * abs(float(left))
    # The hard limit has a kink there (slope 0 beyond the limit).
    kl = math.tan(tilt) * G
    g = lambda x: attitude_reference(
        torch.tensor([[x, 0.0, G]], dtype=torch.float64), 0.0, tilt, lo, hi
    ).theta_r[0, 1]
    assert float((g(kl + h) - g(kl)) / h) == 0.0 and float((g(kl) - g(kl - h)) / h) > 0.05


def test_thrust_bound_gives_the_vertical_part_priority():
    from torchcontain.control.reference import attitude_reference

    tilt, lo, M = math.radians(45), 0.1 * G, 2.0 * G
    u = torch.tensor(
        [[0.0, 0.0, 1.8 * G], [5.0 * G, 0.0, 1.9 * G], [0.5 * G, 0.0, 1.2 * G]],
        dtype=torch.float64,
    )
    r = attitude_reference(u, 0.0, tilt, lo, M)
    # A vertical demand up to M flies as asked (a heavy follower braking a fall needs it; the
    # earlier cap M cos(tilt_max) = 1.41 g left it 0.41 g of braking at most).
    torch.testing.assert_close(r.u_p[0], u[0], rtol=0, atol=0)
    # Beyond tan(tilt) u_z the horizontal part gets what |u_p| <= M leaves: sqrt(M^2 - u_z^2).
    torch.testing.assert_close(r.u_p[1, 2], u[1, 2], rtol=0, atol=0)
    torch.testing.assert_close(
        r.u_p[1, 0],
        torch.tensor(G * math.sqrt(4 - 1.9**2), dtype=torch.float64),
        rtol=1e-14,
        atol=0,
    )
    # Inside both limits: untouched.
    torch.testing.assert_close(r.u_p[2], u[2], rtol=0, atol=0)
    gen = torch.Generator().manual_seed(3)
    w = torch.randn(4096, 3, generator=gen, dtype=torch.float64) * 3 * G
    for knee in (None, 0.8):
        r = attitude_reference(w, 0.0, tilt, lo, M, knee=knee)
        assert torch.isfinite(r.theta_r).all(), knee
        assert (r.u_z <= M * (1 + 1e-12)).all(), knee
        tilt_of = torch.atan2(r.u_p[:, :2].norm(dim=-1), r.u_p[:, 2])
        assert (tilt_of <= tilt + 1e-12).all(), knee
    # At u_z = M (soft limit in rounding) no room is left and nothing is NaN.
    r = attitude_reference(
        torch.tensor([[1e3, 0.0, 1e12]], dtype=torch.float64), 0.0, tilt, lo, M, knee=0.8
    )
    assert torch.isfinite(r.u_p).all() and float(r.u_p[0, 0]) == 0.0


def test_thrust_bound_caps_the_demand():
    ctl = cascade(prefilter=False, max_thrust=2.0 * G)
    gen = torch.Generator().manual_seed(13)
    state = make_state(1, 2, gen)
    x = state.followers.clone()
    x[0, :, :3] = state.observers[0, :, :3] - torch.tensor([0.0, 0.0, 500.0], dtype=torch.float64)
    _, _, sig = ctl(0.0, state._replace(followers=x))
    assert (sig["u_z"] <= 2.0 * G * (1 + 1e-12)).all()
    assert (sig["u_p_raw"].norm(dim=-1) > 10 * G).all() and (sig["thrust_limited"] == 1).all()


def test_soft_start_begins_at_hover():
    ctl = cascade(prefilter=False, soft_start=1.0)
    gen = torch.Generator().manual_seed(14)
    state = make_state(2, 3, gen)
    _, _, sig = ctl(0.0, state)
    hover = torch.tensor([0.0, 0.0, G], dtype=torch.float64).expand(2, 3, 3)
    torch.testing.assert_close(sig["u_p"], hover, rtol=0, atol=1e-14)
    torch.testing.assert_close(
        sig["theta_ref_raw"][..., :2], torch.zeros(2, 3, 2, dtype=torch.float64), rtol=0, atol=1e-15
    )
    _, _, sig1 = ctl(1.0, state)
    _, _, ref = cascade(prefilter=False)(1.0, state)
    torch.testing.assert_close(sig1["u_p"], ref["u_p"], rtol=0, atol=0)


def test_world_policies_and_learned_gains_name_a_wrong_argument():
    # Once a ZeroDivisionError, an IndexError and an AttributeError from inside.
    from torchcontain.control.policies import WorldPolicies
    from torchcontain.experiments.gains import learned_gains

    with pytest.raises(ValueError, match=r"^WorldPolicies: expected at least one policy"):
        WorldPolicies([])
    pol = WorldPolicies([LinearPolicy(torch.eye(3, 6, dtype=torch.float64))] * 2)
    with pytest.raises(
        ValueError, match=r"^WorldPolicies: delta: expected shape \(W, \.\.\., n\), got \(6,\)"
    ):
        pol(torch.zeros(6, dtype=torch.float64))
    with pytest.raises(TypeError, match=r"^policies: expected linear policies .* position: Tensor"):
        learned_gains({"position": torch.zeros(4, 3, 6)})


def test_linear_policy_names_a_device_mismatch():
    pol = LinearPolicy(torch.eye(3, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^LinearPolicy: delta is on meta, the gain K on cpu"):
        pol(torch.empty(2, 6, dtype=torch.float64, device="meta"))


def test_per_vehicle_thrust_limits_of_another_size_are_named():
    # Once torch's "The size of tensor a (4) must match ... (3)" from inside the limiter.
    from torchcontain.control.reference import attitude_reference

    u_p = torch.zeros(4, 3, dtype=torch.float64)
    for name in ("min_thrust", "max_thrust"):
        kw = {"max_thrust": 30.0} if name == "min_thrust" else {}
        with pytest.raises(
            ValueError, match=rf"^attitude_reference: {name} must broadcast to \(4,\)"
        ):
            attitude_reference(u_p, **{name: torch.ones(3, dtype=torch.float64), **kw})
