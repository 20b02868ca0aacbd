"""Vehicle model, rotor map, parameters, leaders, disturbances and observers (float64)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcontain.sim import integrators
from torchcontain.sim.disturbances import (
    CallableDisturbance,
    PaperDisturbance,
    SinusoidDisturbance,
    SumDisturbance,
    ZeroDisturbance,
    check_disturbance_output,
)
from torchcontain.sim.dynamics import (
    ALLOCATION,
    ALLOCATION_INV,
    apply_rotor_limits,
    commands_to_rotor_speeds_sq,
    coriolis_matrix,
    follower_accelerations,
    follower_coefficients,
    follower_rhs,
    follower_rk4_step,
    rotation_matrix,
    rotor_speeds_sq_to_commands,
    skew,
    thrust_direction,
)
from torchcontain.sim.leaders import LIPSCHITZ_PAPER, paper_leader_dynamics
from torchcontain.sim.observer import coupling_matrix, observer_error, observer_rhs
from torchcontain.sim.params import GRAVITY, QuadrotorParams
from torchcontain.sim.signals import SumOfSinusoids

D64 = torch.float64


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def random_params(batch=(5,), seed=0):
    g = gen(seed)
    r = lambda *s: 0.5 + torch.rand(*batch, *s, generator=g, dtype=D64)
    return QuadrotorParams(m=r(), J=1e-3 * r(3), k_omega=r(), l_t=r(2), k_tau=r())


# ---------------------------------------------------------------------- parameters
def test_paper_params_reproduce_the_printed_gains():
    P = QuadrotorParams.paper()
    assert P.batch_shape == (4,) and P.dtype == D64
    torch.testing.assert_close(P.b_p, torch.ones(4, dtype=D64), rtol=0, atol=0)
    torch.testing.assert_close(
        P.b_theta, torch.tensor([43.65, 44.18, 118.54], dtype=D64).expand(4, 3), rtol=0, atol=0
    )
    torch.testing.assert_close(
        P.J[0], torch.tensor([0.013e-3, 0.015e-3, 0.0076e-3], dtype=D64), rtol=0, atol=0
    )
    u = P.hover_command()
    assert u.shape == (4, 4) and torch.all(u[:, 0] == GRAVITY) and torch.all(u[:, 1:] == 0)
    P32 = P.to(dtype=torch.float32)
    assert P32.dtype == torch.float32 and P32.J.dtype == torch.float32


def test_params_broadcast_to_world_batch():
    P = QuadrotorParams(
        m=torch.ones(3, 4, dtype=D64),
        J=torch.full((4, 3), 1e-3, dtype=D64),
        k_omega=1.0,
        l_t=[0.2, 0.3],
        k_tau=0.05,
    )
    assert P.batch_shape == (3, 4) and P.J.shape == (3, 4, 3) and P.l_t.shape == (3, 4, 2)
    assert P.b_theta.shape == (3, 4, 3)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("m", [1.0, -2.0, 1.0], r"QuadrotorParams\.m.*m = -2\.0 for follower 1"),
        ("m", [1.0, 1.0, 0.0], r"QuadrotorParams\.m.*follower 2"),
        ("k_omega", [1.0, float("nan"), 1.0], r"k_omega.*follower 1"),
        (
            "J",
            [[1e-3, 1e-3, 1e-3], [1e-3, 0.0, 1e-3], [1e-3, 1e-3, 1e-3]],
            r"QuadrotorParams\.J.*J\[1\].*follower 1",
        ),
        ("J", [[1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3]], r"J: expected shape \(\.\.\., 3\)"),
        ("l_t", [[1.0, float("inf")]] * 3, r"l_t.*follower 0"),
    ],
)
def test_params_validation_names_field_and_follower(field, value, match):
    kw = {
        "m": [1.0] * 3,
        "J": [[1e-3] * 3] * 3,
        "k_omega": [1.0] * 3,
        "l_t": [[0.2, 0.2]] * 3,
        "k_tau": [0.1] * 3,
    }
    kw[field] = value
    with pytest.raises(ValueError, match=match):
        QuadrotorParams(**kw)


def test_params_type_errors():
    with pytest.raises(TypeError, match="share dtype"):
        QuadrotorParams(
            m=torch.ones(2, dtype=D64),
            J=torch.ones(2, 3, dtype=torch.float32),
            k_omega=1.0,
            l_t=[1.0, 1.0],
            k_tau=1.0,
        )
    with pytest.raises(TypeError, match="floating-point"):
        QuadrotorParams(
            m=torch.ones(2, dtype=torch.int64), J=[1.0] * 3, k_omega=1.0, l_t=[1.0, 1.0], k_tau=1.0
        )
    with pytest.raises(ValueError, match="do not broadcast"):
        QuadrotorParams(
            m=torch.ones(2, dtype=D64),
            J=torch.ones(3, 3, dtype=D64),
            k_omega=1.0,
            l_t=[1.0, 1.0],
            k_tau=1.0,
        )
    with pytest.raises(ValueError, match=r"batch shape \(n_f,\) or \(W, n_f\)"):
        QuadrotorParams(m=1.0, J=[1.0] * 3, k_omega=1.0, l_t=[1.0, 1.0], k_tau=1.0)
    # An empty team once passed, and a simulator of it flew nothing without a word.
    for m in (torch.ones(0, dtype=D64), torch.ones(0, 4, dtype=D64)):
        with pytest.raises(ValueError, match=r"at least one follower and one world, got batch"):
            QuadrotorParams(m=m, J=[1.0] * 3, k_omega=1.0, l_t=[1.0, 1.0], k_tau=1.0)


# ---------------------------------------------------------------------- kinematics
def test_rotation_matrix_matches_scipy_zyx():
    Theta = (torch.rand(200, 3, generator=gen(1), dtype=D64) - 0.5) * torch.tensor(
        [6.0, 3.0, 6.0], dtype=D64
    )
    R = rotation_matrix(Theta)
    phi, theta, psi = Theta.numpy().T
    R_ref = Rotation.from_euler("ZYX", np.stack([psi, theta, phi], 1)).as_matrix()
    np.testing.assert_allclose(R.numpy(), R_ref, rtol=0, atol=1e-14)
    torch.testing.assert_close(thrust_direction(Theta), R[..., :, 2], rtol=0, atol=1e-15)
    # The corrected second row of eq. (2) (docs/paper-deviations.md P1; the paper prints
    # cos phi sin psi sin theta - cos psi sin psi).
    sf, cf, st, ss, cs = (
        torch.sin(Theta[:, 0]),
        torch.cos(Theta[:, 0]),
        torch.sin(Theta[:, 1]),
        torch.sin(Theta[:, 2]),
        torch.cos(Theta[:, 2]),
    )
    torch.testing.assert_close(
        thrust_direction(Theta)[:, 1], cf * st * ss - sf * cs, rtol=0, atol=1e-15
    )


def test_coriolis_is_the_gyroscopic_cross_product():
    g = gen(2)
    w = torch.randn(100, 3, generator=g, dtype=D64)
    J = 1e-3 * (0.5 + torch.rand(100, 3, generator=g, dtype=D64))
    Theta = torch.randn(100, 3, generator=g, dtype=D64)
    C = coriolis_matrix(Theta, w, J)
    Cw = (C @ w.unsqueeze(-1)).squeeze(-1)
    np.testing.assert_allclose(
        Cw.numpy(), np.cross(w.numpy(), (J * w).numpy()), rtol=1e-13, atol=1e-20
    )
    # The gyroscopic term does no work: w^T C w = 0 (to rounding).
    assert (w * Cw).sum(-1).abs().max() <= 1e-15 * (
        w.norm(dim=-1) ** 2 * J.norm(dim=-1) * w.norm(dim=-1)
    ).max()
    S = skew(w)
    torch.testing.assert_close(S, -S.transpose(-1, -2), rtol=0, atol=0)
    b = torch.randn(100, 3, generator=g, dtype=D64)
    np.testing.assert_allclose(
        (S @ b.unsqueeze(-1)).squeeze(-1).numpy(),
        np.cross(w.numpy(), b.numpy()),
        rtol=1e-14,
        atol=1e-15,
    )


# ---------------------------------------------------------------------- rotor map
def test_allocation_matrix_and_round_trip():
    torch.testing.assert_close(ALLOCATION @ ALLOCATION_INV, torch.eye(4, dtype=D64), rtol=0, atol=0)
    u = torch.randn(50, 4, generator=gen(3), dtype=D64)
    w2 = commands_to_rotor_speeds_sq(u)
    torch.testing.assert_close(w2, u @ ALLOCATION_INV.T, rtol=1e-15, atol=1e-15)
    torch.testing.assert_close(rotor_speeds_sq_to_commands(w2), u, rtol=1e-15, atol=1e-15)
    # The paper's command definitions.
    w = torch.tensor([1.0, 2.0, 3.0, 5.0], dtype=D64)
    torch.testing.assert_close(
        rotor_speeds_sq_to_commands(w), torch.tensor([11.0, -3.0, -2.0, -3.0], dtype=D64)
    )


def test_rotor_limits_report_saturation_and_keep_w2_nonnegative():
    hover = torch.tensor([9.81, 0.0, 0.0, 0.0], dtype=D64)
    ok = hover + torch.tensor([0.0, 0.5, -0.3, 0.2], dtype=D64)
    bad = torch.tensor([1.0, 3.0, 0.0, 0.0], dtype=D64)  # w4 = 0.25 - 1.5 < 0
    u = torch.stack([ok, bad])
    u_app, sat = apply_rotor_limits(u)
    assert sat.tolist() == [False, True]
    torch.testing.assert_close(u_app[0], ok, rtol=0, atol=0)
    w2 = commands_to_rotor_speeds_sq(u_app)
    assert torch.all(w2 >= 0)
    torch.testing.assert_close(
        commands_to_rotor_speeds_sq(bad).clamp_min(0), w2[1], rtol=0, atol=1e-15
    )
    # Upper limit, per vehicle.
    u_app, sat = apply_rotor_limits(u, w2_max=torch.tensor([2.5, 100.0], dtype=D64))
    assert sat.tolist() == [True, True]
    assert commands_to_rotor_speeds_sq(u_app)[0].max() <= 2.5 + 1e-15
    u_app, sat = apply_rotor_limits(hover.expand(3, 4), w2_max=10.0)
    assert not sat.any()


# ---------------------------------------------------------------------- vehicle RHS
def numpy_rhs(x, u, d_p, d_t, m, J, k_omega, l_t, k_tau):
    """Independent reference: rotation matrix, cross product, explicit torques."""
    v, Th, w = x[3:6], x[6:9], x[9:]
    R = Rotation.from_euler("ZYX", [Th[2], Th[1], Th[0]]).as_matrix()
    F = k_omega * u[0] * R @ np.array([0, 0, 1.0]) - m * GRAVITY * np.array([0, 0, 1.0]) + d_p
    tau = np.array([l_t[0] * k_omega * u[1], l_t[1] * k_omega * u[2], k_tau * k_omega * u[3]])
    Jw = J * w
    alpha = (-np.cross(w, Jw) + tau + d_t) / J
    return np.concatenate([v, F / m, w, alpha])


def test_follower_rhs_matches_independent_reference():
    P = random_params((6,), seed=4)
    g = gen(5)
    x = torch.randn(6, 12, generator=g, dtype=D64)
    u = torch.randn(6, 4, generator=g, dtype=D64) + torch.tensor([9.81, 0, 0, 0], dtype=D64)
    d_p = torch.randn(6, 3, generator=g, dtype=D64)
    d_t = 1e-3 * torch.randn(6, 3, generator=g, dtype=D64)
    out = follower_rhs(x, u, d_p, d_t, P)
    for i in range(6):
        ref = numpy_rhs(
            x[i].numpy(),
            u[i].numpy(),
            d_p[i].numpy(),
            d_t[i].numpy(),
            P.m[i].item(),
            P.J[i].numpy(),
            P.k_omega[i].item(),
            P.l_t[i].numpy(),
            P.k_tau[i].item(),
        )
        # Measured 1.8e-16 of the largest rate (the same formulas in numpy).
        np.testing.assert_allclose(out[i].numpy(), ref, rtol=0, atol=2e-15 * np.abs(ref).max())
    pdd, tdd = follower_accelerations(x, u, d_p, d_t, P)
    torch.testing.assert_close(pdd, out[:, 3:6], rtol=0, atol=0)
    torch.testing.assert_close(tdd, out[:, 9:], rtol=0, atol=0)


def test_hover_is_an_equilibrium_of_the_vehicle():
    P = random_params((7,), seed=6)
    x = torch.zeros(7, 12, dtype=D64)
    x[:, :3] = torch.randn(7, 3, generator=gen(7), dtype=D64)
    x[:, 8] = torch.randn(7, generator=gen(8), dtype=D64)  # any yaw
    xd = follower_rhs(x, P.hover_command(), None, None, P)
    assert xd.abs().max() <= 4 * torch.finfo(D64).eps * GRAVITY


def test_torque_free_rotation_conserves_kinetic_energy():
    """Euler's equations without torque keep 0.5 w^T J w; RK4 at a small step to ~1e-12."""
    P = random_params((1,), seed=9)
    x = torch.zeros(1, 12, dtype=D64)
    x[0, 9:] = torch.tensor([3.0, -2.0, 1.0], dtype=D64)
    u = torch.zeros(1, 4, dtype=D64)
    E0 = 0.5 * (P.J * x[:, 9:] ** 2).sum()
    for _ in range(2000):
        x = follower_rk4_step(x, u, None, None, P, 1e-4)
    E1 = 0.5 * (P.J * x[:, 9:] ** 2).sum()
    assert abs(E1 / E0 - 1) < 3e-14  # RK4 at 1e-4 s over 0.2 s: measured 2.6e-15
    assert (
        x[:, 9:] - torch.tensor([3.0, -2.0, 1.0], dtype=D64)
    ).abs().max() > 1e-3  # it did precess


def test_follower_rk4_step_equals_generic_rk4_and_is_component_major():
    P = random_params((8,), seed=10)
    g = gen(11)
    x = 0.3 * torch.randn(8, 12, generator=g, dtype=D64)
    u = P.hover_command() + 0.1 * torch.randn(8, 4, generator=g, dtype=D64)
    d_p, d_t = (
        torch.randn(8, 3, generator=g, dtype=D64),
        1e-4 * torch.randn(8, 3, generator=g, dtype=D64),
    )
    ref = integrators.rk4_step(lambda t, y: follower_rhs(y, u, d_p, d_t, P), 0.0, x, 1e-3)
    out = follower_rk4_step(x, u, d_p, d_t, P, 1e-3)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    assert out.stride() == (1, 8)  # a (12, n) buffer viewed as (n, 12)
    out2 = follower_rk4_step(out, u, d_p, d_t, follower_coefficients(P), 1e-3)
    assert out2.stride() == (1, 8)


def test_follower_rhs_bad_inputs():
    P = QuadrotorParams.paper()
    x = torch.zeros(4, 12, dtype=D64)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 12\), got \(4, 11\)"):
        follower_rhs(x[:, :11], P.hover_command(), None, None, P)
    with pytest.raises(ValueError, match="u_applied must have shape"):
        follower_rhs(x, torch.zeros(4, 3, dtype=D64), None, None, P)
    with pytest.raises(ValueError, match="do not broadcast"):
        follower_rhs(torch.zeros(5, 12, dtype=D64), torch.zeros(5, 4, dtype=D64), None, None, P)
    with pytest.raises(TypeError, match="QuadrotorParams"):
        follower_rhs(x, P.hover_command(), None, None, "paper")


# ---------------------------------------------------------------------- leaders
def test_paper_leader_dynamics_and_lipschitz_constant():
    z = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]], dtype=D64)
    ref = torch.tensor([[4.0, 5.0, 6.0, 5 * math.sin(1.6), 0.5 * math.cos(0.8), 0.0]], dtype=D64)
    torch.testing.assert_close(paper_leader_dynamics(z), ref, rtol=1e-15, atol=1e-15)
    g = gen(12)
    a, b = (
        5 * torch.randn(20000, 6, generator=g, dtype=D64),
        5 * torch.randn(20000, 6, generator=g, dtype=D64),
    )
    ratio = (paper_leader_dynamics(a) - paper_leader_dynamics(b)).norm(dim=-1) / (a - b).norm(
        dim=-1
    )
    assert ratio.max() <= LIPSCHITZ_PAPER
    # Tight: the Jacobian's spectral norm reaches 4 at p_y = 0.
    Jac = torch.func.jacfwd(paper_leader_dynamics)(torch.zeros(6, dtype=D64))
    assert abs(torch.linalg.matrix_norm(Jac, ord=2).item() - LIPSCHITZ_PAPER) < 1e-14
    with pytest.raises(ValueError, match=r"zeta must have shape \(\.\.\., 6\)"):
        paper_leader_dynamics(torch.zeros(3, 5, dtype=D64))


# ---------------------------------------------------------------------- disturbances
def test_paper_disturbance_formulas_for_four_followers():
    t = torch.tensor(0.7, dtype=D64)
    d_p, d_t = PaperDisturbance()(t, 2, 4, D64, "cpu")
    assert d_p.shape == (2, 4, 3) and d_t.shape == (2, 4, 3)
    c, s = math.cos(0.7), math.sin(0.7)
    for i in range(1, 5):
        sign = (-1) ** i
        np.testing.assert_allclose(
            d_p[1, i - 1].numpy(), [0.3 * sign * c, 0.2 * sign * s, 0.3 * sign * c], rtol=1e-15
        )
        np.testing.assert_allclose(
            d_t[0, i - 1].numpy(), [0.9 * sign * s, 0.8 * sign * c, 0.9 * sign * s], rtol=1e-15
        )
    d_p2, d_t2 = PaperDisturbance(force_scale=2.0, torque_scale=0.0)(t, 2, 4, D64, "cpu")
    torch.testing.assert_close(d_p2, 2 * d_p)
    assert not d_t2.any()
    z = ZeroDisturbance()(t, 3, 2, D64, "cpu")
    assert z[0].shape == (3, 2, 3) and not z[0].any() and ZeroDisturbance.is_zero


def test_sinusoid_callable_and_sum_disturbances():
    t = torch.tensor(1.3, dtype=D64)
    sig = SumOfSinusoids.random((2, 4, 3), 5, 1.0, 0.5, 3.0, generator=gen(13))
    dist = SinusoidDisturbance(force=sig)
    d_p, d_t = dist(t, 2, 4, D64, "cpu")
    torch.testing.assert_close(d_p, sig(t), rtol=0, atol=0)
    assert not d_t.any()
    fn = CallableDisturbance(
        lambda tt: (torch.stack([torch.sin(tt), tt, 0 * tt]), torch.zeros(3, dtype=D64))
    )
    total = PaperDisturbance() + dist + fn
    assert isinstance(total, SumDisturbance) and len(total.terms) == 3
    s_p, s_t = total(t, 2, 4, D64, "cpu")
    p1, t1 = PaperDisturbance()(t, 2, 4, D64, "cpu")
    torch.testing.assert_close(s_p, p1 + d_p + torch.tensor([math.sin(1.3), 1.3, 0.0], dtype=D64))
    torch.testing.assert_close(s_t, t1)
    check_disturbance_output((s_p, s_t), 2, 4, D64, "cpu")
    with pytest.raises(ValueError, match=r"d_p must have shape \(W, n_f, 3\)"):
        check_disturbance_output((s_p[:, :3], s_t), 2, 4, D64, "cpu")
    with pytest.raises(ValueError, match=r"not broadcastable to \(W, n_f, 3\)"):
        CallableDisturbance(lambda tt: (torch.zeros(5, 3, dtype=D64), torch.zeros(3, dtype=D64)))(
            t, 2, 4, D64, "cpu"
        )
    with pytest.raises(TypeError, match="move it with .to"):
        SinusoidDisturbance(torque=sig.to(torch.float32))(t, 2, 4, D64, "cpu")
    with pytest.raises(ValueError, match="not finite"):
        check_disturbance_output((s_p * float("nan"), s_t), 2, 4, D64, "cpu")


# ---------------------------------------------------------------------- observers
class _Graph:
    def __init__(self, A, pinning):
        self.A, self.pinning = A, pinning


def test_coupling_matrix_is_eq7s_errors_as_one_product():
    # L [zeta; xi] is gain * eps, for one graph, per-world graphs (a batch of A beside one
    # pinning, and the reverse) and a given in-degree (packet loss).
    g = gen(15)
    n_f, n_l, W = 4, 3, 5
    A = torch.rand(W, n_f, n_f, generator=g, dtype=D64) * (1 - torch.eye(n_f, dtype=D64))
    Pn = torch.rand(W, n_f, n_l, generator=g, dtype=D64)
    xi = torch.randn(W, n_f, 6, generator=g, dtype=D64)
    zeta = torch.randn(W, n_l, 6, generator=g, dtype=D64)
    z = torch.cat((zeta, xi), 1)
    deg = 1.0 + torch.rand(W, n_f, 1, generator=g, dtype=D64)
    for AA, PP, d in ((A[0], Pn[0], None), (A, Pn[0], None), (A[0], Pn, None), (A, Pn[0], deg)):
        L = coupling_matrix(AA, PP, 10.0, d)
        batch = torch.broadcast_shapes(AA.shape[:-2], PP.shape[:-2])
        assert L.shape == batch + (n_f, n_l + n_f)
        torch.testing.assert_close(
            L @ z, 10.0 * observer_error(xi, zeta, AA, PP, d), rtol=1e-14, atol=1e-13
        )
    with pytest.raises(ValueError, match=r"degree must have shape \(\.\.\., 4, 1\), got \(5, 4\)"):
        coupling_matrix(A, Pn, 10.0, deg[..., 0])


def test_observer_error_and_rate_match_the_sums_of_eq7():
    g = gen(14)
    n_f, n_l, W = 4, 5, 3
    A = torch.rand(n_f, n_f, generator=g, dtype=D64) * (1 - torch.eye(n_f, dtype=D64))
    Pn = torch.rand(n_f, n_l, generator=g, dtype=D64)
    xi = torch.randn(W, n_f, 6, generator=g, dtype=D64)
    zeta = torch.randn(W, n_l, 6, generator=g, dtype=D64)
    ref = torch.zeros(W, n_f, 6, dtype=D64)
    for w in range(W):
        for i in range(n_f):
            ref[w, i] = sum(A[i, j] * (xi[w, j] - xi[w, i]) for j in range(n_f)) + sum(
                Pn[i, v] * (zeta[w, v] - xi[w, i]) for v in range(n_l)
            )
    torch.testing.assert_close(observer_error(xi, zeta, A, Pn), ref, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(observer_error(xi, zeta, _Graph(A, Pn)), ref, rtol=1e-14, atol=1e-14)
    rate = observer_rhs(xi, zeta, A, Pn, paper_leader_dynamics, 10.0)
    torch.testing.assert_close(rate, paper_leader_dynamics(xi) + 10.0 * ref, rtol=1e-14, atol=1e-13)
    with pytest.raises(ValueError, match=r"pinning must be \(4, 3\) for 3 leaders"):
        observer_error(xi, zeta[:, :3], A, Pn)
    with pytest.raises(ValueError, match="either a graph object or the tensors"):
        observer_error(xi, zeta, _Graph(A, Pn), Pn)
    with pytest.raises(ValueError, match="gain must be a finite positive number"):
        observer_rhs(xi, zeta, A, Pn, paper_leader_dynamics, -1.0)
    for bad in ("5", True):  # "5" failed in the product, True flew as a gain of 1
        with pytest.raises(TypeError, match=r"^observer_rhs: gain must be a number or a tensor"):
            observer_rhs(xi, zeta, A, Pn, paper_leader_dynamics, bad)
    with pytest.raises(ValueError, match=r"xi must have shape \(W, n_f, 6\)"):
        observer_error(xi[..., :3], zeta, A, Pn)
