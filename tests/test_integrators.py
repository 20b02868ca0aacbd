"""RK4 and the L-stable Rosenbrock scheme ROS2, alone and inside the simulator (float64).

The stiff test problem is the paper's attitude channel (J, b_Theta of Section IV) closed by
the discounted game-ARE gains for Q = 90 I6, R = I3, gamma^2 = 6, alpha = 0.04: the
eigenvalues of A + B K (attitude_game_gains below, measured with numpy) are -3.2e7, -2.8e7
and -1.5e8 (roll, pitch and yaw rates) and -0.980 (the three angles); see
docs/paper-deviations.md D3.
"""

import numpy as np
import pytest
import scipy.linalg as sla
import torch
from scipy.integrate import solve_ivp

from torchcontain import paper
from torchcontain.sim import integrators
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.simulator import NonFiniteStateError, TeamSimulator, TeamState

D64 = torch.float64
J_PAPER = np.array(paper.INERTIA)
B_PAPER = np.array(paper.B_THETA)


def attitude_game_gains(alpha=0.04, gamma2=6.0):
    """K (3, 6) with u = K [e; e_dot] from the discounted game ARE of the attitude channel."""
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 3)), np.zeros((3, 3))]])
    B = np.vstack([np.zeros((3, 3)), np.diag(B_PAPER / J_PAPER)])
    D = np.vstack([np.zeros((3, 3)), np.eye(3)])
    Ad = A - 0.5 * alpha * np.eye(6)
    P = sla.solve_continuous_are(
        Ad, np.hstack([B, D]), 90.0 * np.eye(6), sla.block_diag(np.eye(3), -gamma2 * np.eye(3))
    )
    K = -B.T @ P
    return A, B, K


def test_attitude_closed_loop_is_stiff():
    A, B, K = attitude_game_gains()
    ev = np.linalg.eigvals(A + B @ K).real
    assert ev.min() < -2e7 and np.sort(ev)[-1] == pytest.approx(-0.9802, abs=1e-3)


def test_ros2_stable_and_accurate_where_rk4_diverges_on_the_linear_loop():
    A, B, K = attitude_game_gains()
    Acl = A + B @ K
    Acl_t = torch.tensor(Acl, dtype=D64)
    f = lambda t, x: x @ Acl_t.T
    x0 = torch.tensor([[0.1, -0.2, 0.3, 0.0, 0.0, 0.0]], dtype=D64)
    h, T = 1e-3, 2.0
    x = x0
    for _ in range(round(T / h)):
        x = integrators.ros2_step(f, 0.0, x, h)
    ref = solve_ivp(
        lambda t, y: Acl @ y,
        (0.0, T),
        x0[0].numpy(),
        method="Radau",
        rtol=1e-10,
        atol=1e-14,
        jac=lambda t, y: Acl,
    ).y[:, -1]
    exact = sla.expm(Acl * T) @ x0[0].numpy()
    assert np.abs(ref - exact).max() <= 1e-8 * np.abs(exact).max()  # the reference is right
    assert np.abs(x[0].numpy() - ref).max() <= 1e-4 * np.abs(ref).max()
    # RK4 at the same step leaves its stability region (|h lambda| ~ 1e5) and blows up.
    y = x0
    for _ in range(20):
        y = integrators.rk4_step(f, 0.0, y, h)
    assert not torch.isfinite(y).all() or y.abs().max() > 1e30


class AttitudeHold:
    """Hover thrust plus the stiff game-ARE attitude feedback around Theta = 0."""

    def __init__(self, params, K):
        self.hover = params.hover_command()
        self.K = torch.tensor(K, dtype=D64)

    def __call__(self, t, s: TeamState):
        f = s.followers
        u_att = torch.cat([f[..., 6:9], f[..., 9:12]], -1) @ self.K.T
        return torch.cat([self.hover.expand(f.shape[0], -1, -1)[..., :1], u_att], -1)


def stiff_team(integrator, dt=1e-3):
    P = QuadrotorParams.paper(n_followers=2)
    A = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=D64)
    sim = TeamSimulator(P, A, torch.ones(2, 1, dtype=D64), integrator=integrator, dt=dt)
    fol = torch.zeros(2, 12, dtype=D64)
    fol[:, 6:9] = torch.tensor([[0.2, -0.1, 0.3], [-0.15, 0.25, 0.05]], dtype=D64)
    fol[:, 9:] = torch.tensor(
        [[-0.1, 0.2, -0.35], [0.3, 0.1, -0.4]], dtype=D64
    )  # no rotor saturates
    lead = torch.tensor([[0.0, 0.0, 1.0, 0.5, 0.0, 0.0]], dtype=D64)
    return sim, sim.initial_state(lead, fol), AttitudeHold(P, attitude_game_gains()[2])


def test_ros2_simulator_matches_radau_on_the_stiff_nonlinear_team():
    """The full nonlinear team (gyroscopic coupling, observers, leaders) under the stiff
    attitude loop: ROS2 and ROS2-W at dt = 1e-3, and Radau IIA on the followers (simplified
    Newton, finite-difference blocks) at 5e-3, vs scipy's Radau (rtol 1e-12, exact Jacobian).
    Measured over 0.25 s: Radau IIA 6.5e-10 relative, ROS2-W 5.8e-7, ROS2 4.8e-5."""
    sim, s0, ctrl = stiff_team("ros2")
    T = 0.25
    traj = sim.rollout(s0, ctrl, T, record_every=125)
    x0 = s0.pack()[0].numpy()
    rhs = lambda t, y: sim.rhs(t, torch.from_numpy(y).unsqueeze(0), ctrl)[0].numpy()
    jac = lambda t, y: sim.jacobian(t, torch.from_numpy(y).unsqueeze(0), ctrl)[0][0].numpy()
    ref = solve_ivp(
        rhs, (0.0, T), x0, method="Radau", rtol=1e-12, atol=1e-14, jac=jac, t_eval=traj.t.numpy()
    )
    assert ref.success
    X = torch.stack([traj.state(k).pack()[0] for k in range(len(traj))]).numpy()
    err = np.abs(X - ref.y.T).max(axis=1) / np.abs(ref.y.T).max(axis=1)
    assert err.max() <= 1e-4, err
    assert not traj.saturated.any()  # the loop stayed linear in the commands (no clamped rotor)
    # The attitude error decayed along the slow mode (-0.98 1/s): e^(-0.98 T) = 0.783 (measured).
    Th = traj.followers[..., 6:9].abs().amax(dim=(1, 2, 3))
    assert 0.77 * Th[0] < Th[-1] < 0.80 * Th[0]
    # The W-method variant (per-follower finite-difference blocks) is just as accurate here.
    sim_w, _, _ = stiff_team("ros2w")
    traj_w = sim_w.rollout(s0, ctrl, T, record_every=125)
    Xw = torch.stack([traj_w.state(k).pack()[0] for k in range(len(traj_w))]).numpy()
    err_w = np.abs(Xw - ref.y.T).max(axis=1) / np.abs(ref.y.T).max(axis=1)
    assert err_w.max() <= 6e-6, err_w
    # Radau IIA at a 5x larger step, same record times.
    sim5, _, _ = stiff_team("radau5", dt=5e-3)
    traj5 = sim5.rollout(s0, ctrl, T, record_every=25)
    X5 = torch.stack([traj5.state(k).pack()[0] for k in range(len(traj5))]).numpy()
    err5 = np.abs(X5 - ref.y.T).max(axis=1) / np.abs(ref.y.T).max(axis=1)
    assert err5.max() <= 5e-9, err5
    # RK4 in the same simulator, same step: the state blows up and the error says where.
    sim_rk4, s0, ctrl = stiff_team("rk4")
    with pytest.raises(NonFiniteStateError) as info:
        sim_rk4.rollout(s0, ctrl, 0.05, record_every=10)
    assert info.value.kind == "follower" and info.value.time <= 0.05


def _smooth_team(integrator, dt):
    P = QuadrotorParams.paper(n_followers=2)
    sim = TeamSimulator(
        P,
        torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=D64),
        torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=D64),
        integrator=integrator,
        dt=dt,
        observer_gain=2.0,
    )
    g = torch.Generator().manual_seed(3)
    fol = 0.1 * torch.randn(2, 12, generator=g, dtype=D64)
    lead = torch.randn(2, 6, generator=g, dtype=D64)
    hover = P.hover_command()

    def ctrl(t, s):
        f = s.followers
        # Gentle, smooth, time-varying attitude feedback (non-stiff): |lambda| ~ 10.
        u = hover.expand(f.shape[0], -1, -1) + torch.cat(
            [
                0.5 * torch.sin(3 * t) * torch.ones_like(f[..., :1]),
                (-3e-5 * f[..., 6:9] - 6e-6 * f[..., 9:12])
                / torch.tensor(paper.B_THETA, dtype=D64)
                * 1e1,
            ],
            -1,
        )
        return u

    return sim, sim.initial_state(lead, fol), ctrl


def test_ros2_is_second_order_on_a_smooth_problem():
    T = 0.24
    ref_sim, s0, ctrl = _smooth_team("rk4", 2e-4)
    ref = ref_sim.rollout(s0, ctrl, T, record_every=1200).state().pack()
    errs = []
    for dt in (8e-3, 4e-3, 2e-3):
        sim, s0, ctrl = _smooth_team("ros2", dt)
        x = sim.rollout(s0, ctrl, T, record_every=1000).state().pack()
        errs.append((x - ref).abs().max().item())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    print("ROS2 errors", errs, "orders", orders)
    assert np.all((orders > 1.8) & (orders < 2.3)), (errs, orders)


def test_jacobian_matches_per_world_jacfwd():
    sim, s0, ctrl = stiff_team("ros2")
    x = torch.cat([s0.pack(), 1.1 * s0.pack()], 0)
    J, f_t = sim.jacobian(0.3, x, ctrl)
    for w in range(2):
        Jw = torch.func.jacfwd(lambda y: sim.rhs(0.3, y.unsqueeze(0), ctrl)[0])(x[w])
        torch.testing.assert_close(J[w], Jw, rtol=1e-12, atol=1e-9)
    assert f_t.abs().max() == 0  # nothing depends on t explicitly here


def test_radau_tableau_has_order_five_and_stage_order_three():
    """Radau IIA with s = 3: B(5) (weights = last row), C(3), and c = row sums of A."""
    A = np.array(integrators.RADAU_A)
    c = np.array(integrators.RADAU_C)
    b = A[-1]
    np.testing.assert_allclose(A.sum(1), c, rtol=0, atol=1e-15)
    for k in range(1, 6):
        assert abs(b @ c ** (k - 1) - 1.0 / k) < 1e-15, k
    for k in range(1, 4):
        np.testing.assert_allclose(A @ c ** (k - 1), c**k / k, rtol=0, atol=1e-15)
    # The right Radau nodes: the roots of the Radau polynomial of degree 3 on [0, 1].
    np.testing.assert_allclose(c[:2], [(4 - 6**0.5) / 10, (4 + 6**0.5) / 10], rtol=1e-15)


def test_newton_iterations_are_checked():
    P = QuadrotorParams.paper(n_followers=2)
    A = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=D64)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="newton_iterations: expected an integer >= 1"):
            TeamSimulator(P, A, torch.ones(2, 1, dtype=D64), newton_iterations=bad)
        with pytest.raises(ValueError, match="max_newton_iterations: expected an integer >= 1"):
            TeamSimulator(P, A, torch.ones(2, 1, dtype=D64), max_newton_iterations=bad)
    for bad, err in (
        (0.0, ValueError),
        (-1e-5, ValueError),
        (True, TypeError),
        ("1e-5", TypeError),
    ):
        with pytest.raises(err, match=r"^TeamSimulator: local_tol: expected a finite number > 0"):
            TeamSimulator(P, A, torch.ones(2, 1, dtype=D64), local_tol=bad)


def test_radau_newton_solver_equals_the_3m_square_solve():
    """``integrators.radau_newton_solver`` (the simulator's Radau step) solves ``(I - A (x) hJ)
    dZ = G`` in the eigenbasis of ``A^-1``. Against ``torch.linalg.solve`` of the 3m-square
    matrix, on a batch of J with the paper's stiff attitude eigenvalue (-3e7 1/s, so
    h |lambda| = 1.5e5) and slow ones: both backward stable in float64 (measured residuals
    2.8e-16 direct, 5.4e-16 here, relative to |M| |dZ|) and 3.9e-10 apart relative, within
    what the matrices' condition number, up to 1.6e8, allows (cond * u = 1.7e-8, u = 2^-53);
    in float32 (complex64 LU) the residual is 2.1e-7, 3.5 of its unit roundoff."""
    g = torch.Generator().manual_seed(0)
    m, h = 6, 5e-3
    V = torch.randn(2, 3, m, m, generator=g, dtype=D64)
    lam = torch.tensor([-3e7, -2e4, -50.0, -1.0, 0.0, 0.9], dtype=D64)
    J = V @ torch.diag_embed(lam.expand(2, 3, m)) @ torch.linalg.inv(V)
    G = torch.randn(2, 3, 3, m, generator=g, dtype=D64)
    A = torch.tensor(integrators.RADAU_A, dtype=D64)
    M = torch.eye(3 * m, dtype=D64) - torch.kron(A, h * J)  # stage-major, as G is laid out
    direct = torch.linalg.solve(M, G.reshape(2, 3, 3 * m)).reshape_as(G)
    for dtype, tol in ((D64, 2e-15), (torch.float32, 1e-6)):
        dZ = integrators.radau_newton_solver((h * J).to(dtype)).solve(G.to(dtype)).double()
        assert dZ.shape == G.shape and dZ.dtype == torch.float64
        residual = (M @ dZ.reshape(2, 3, 3 * m, 1)).squeeze(-1) - G.reshape(2, 3, 3 * m)
        scale = M.abs().amax(dim=(-2, -1)) * dZ.abs().amax(dim=(-2, -1))
        assert (residual.abs().amax(-1) / scale).max() <= tol, dtype
    dZ = integrators.radau_newton_solver(h * J).solve(G)
    assert ((dZ - direct).abs().max() / direct.abs().max()) <= 4e-9
    # The transform itself: T^-1 A^-1 T is diag(gamma) (+) [[a, q], [-q, a]], sigma = a - iq.
    T = np.array(integrators.RADAU_T)
    L = np.array(integrators.RADAU_T_INV_A_INV) @ T
    s = integrators.RADAU_SIGMA
    want = np.array([[integrators.RADAU_GAMMA, 0, 0], [0, s.real, -s.imag], [0, s.imag, s.real]])
    np.testing.assert_allclose(L, want, rtol=0, atol=1e-13)


def _radau_step_and_estimate(f, J, y0, h):
    """One Radau IIA step of ``y' = f(y)`` (Newton on the exact Jacobian ``J``, iterated to
    convergence) and its error estimate."""
    solver = integrators.radau_newton_solver(h * J)
    A = torch.tensor(integrators.RADAU_A, dtype=D64)
    Z = torch.zeros(3, y0.shape[-1], dtype=D64)
    for _ in range(8):
        Z = Z - solver.solve(Z - h * A @ torch.stack([f(y0 + Z[i]) for i in range(3)]))
    return y0 + Z[2], solver.error_estimate(h * f(y0), Z)


def test_radau_error_estimate_has_the_embedded_order_and_filters_stiff_components():
    """RADAU5's estimate (the simulator's halving check, D29) on ``y' = J y``, non-stiff: it
    is the local error of an order-3 embedded solution, so it falls as ``h^4`` (measured ratio
    15.0 from h = 0.05 to 0.025; a wrong weight in ``RADAU_E`` leaves a lower order), and it
    bounds the step's own ``h^6`` error by far (6e3 times at h = 0.025). A stiff component
    (``lambda h = -5e6``) counts only by its distance from its quasi-steady state: 0 on it,
    ``-d`` (to 2.5e-6 relative, ``(9 + z) / (gamma - z)``) at a distance ``d``."""
    J = torch.tensor([[-1.0, 2, 0, 0], [-2, -1, 0, 0], [0, 0, -0.5, 1], [0, 0, 0, -3]], dtype=D64)
    y0 = torch.tensor([1.0, -0.5, 0.3, 2.0], dtype=D64)
    est, true = [], []
    for h in (0.05, 0.025):
        y1, e = _radau_step_and_estimate(lambda y: J @ y, J, y0, h)
        est.append(e.norm())
        true.append((y1 - torch.linalg.matrix_exp(h * J) @ y0).norm())
    assert 16 / 1.1 <= est[0] / est[1] <= 16 * 1.1
    assert est[1] >= 1e3 * true[1]
    lam, q = -1e9, 0.7
    for d in (0.0, 1e-3):
        y0 = torch.tensor([q + d], dtype=D64)
        _, e = _radau_step_and_estimate(
            lambda y: lam * (y - q), torch.tensor([[lam]], dtype=D64), y0, 5e-3
        )
        assert abs(e.item() + d) <= 1e-5 * d
