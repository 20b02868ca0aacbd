"""The model-based reference: discounted game ARE, its verification, and gamma_min."""

import math

import numpy as np
import pytest
import torch

from torchcontain import paper
from torchcontain.control.game import (
    GameSolution,
    GammaTooSmallError,
    minimum_gamma2,
    solve_game_are,
)
from torchcontain.control.linear import attitude_channel, f16_short_period, position_channel

SYSTEMS = [position_channel(), attitude_channel(), f16_short_period()]


def _residual(A, B, D, Q, R, g2, alpha, P):
    """The game ARE's left-hand side evaluated by hand, and the sum of its terms' norms."""
    As = A - 0.5 * alpha * np.eye(A.shape[0])
    terms = (As.T @ P, P @ As, Q, -P @ B @ np.linalg.solve(R, B.T) @ P, P @ D @ D.T @ P / g2)
    return sum(terms), sum(np.linalg.norm(T) for T in terms)


def _per_axis_game_are(b, d, q, r, g2, alpha):
    """Stabilizing solution ``[[p1, p2], [p2, p3]]`` of one axis of a double-integrator channel.

    ``x = [e, e_dot]``, ``A = [[0, 1], [0, 0]]``, ``B = [0; b]``, ``D = [0; d]``, ``Q = q I2``,
    ``R = r``. With ``a = alpha/2`` and ``c = b^2/r - d^2/gamma2 > 0`` the three entries of the
    game ARE ``(A - a I)^T P + P (A - a I) + Q - c P e2 e2^T P = 0`` read

        (1,1)  q - 2 a p1 - c p2^2 = 0
        (1,2)  p1 - 2 a p2 - c p2 p3 = 0
        (2,2)  q + 2 p2 - 2 a p3 - c p3^2 = 0.

    (2,2) gives ``p3 = (q + 2 p2) / (a + sqrt(a^2 + c (q + 2 p2)))`` (its positive root), (1,2)
    gives ``p1 = 2 a p2 + c p2 p3``; (1,1) is then one scalar equation ``g(p2) = 0`` with
    ``g(0) = q > 0`` and ``g(sqrt(q/c)) < 0``, decreasing in between, solved by bisection to
    the last bit. (For ``alpha = 0`` this is the closed form ``p2 = sqrt(q/c)``,
    ``p3 = sqrt((q + 2 p2)/c)``, ``p1 = c p2 p3``.) Pure float64 scalar arithmetic, no Riccati
    solver; checked against 50-digit mpmath roots when written (error <= 1e-16 relative).
    """
    c = b * b / r - d * d / g2
    a = 0.5 * alpha

    def p3_of(p2):
        s = q + 2 * p2
        return s / (a + math.sqrt(a * a + c * s))

    def g(p2):
        return q - c * p2 * p2 - 2 * a * p2 * (2 * a + c * p3_of(p2))

    lo, hi = 0.0, math.sqrt(q / c)
    assert g(lo) > 0 >= g(hi)
    while True:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if g(mid) > 0 else (lo, mid)
    p2 = lo if abs(g(lo)) <= abs(g(hi)) else hi
    p3 = p3_of(p2)
    return 2 * a * p2 + c * p2 * p3, p2, p3


# Largest relative game-ARE residual accepted per system, about 10x what solve_game_are
# achieves (measured: position 2.7e-16, attitude 5.5e-11, F-16 8.6e-16; the attitude channel's
# input gain b_Theta / J ~ 3.4e6 makes its ARE badly scaled).
RESIDUAL_TOL = {"position": 3e-15, "attitude": 5e-10, "f16": 1e-14}


@pytest.mark.parametrize("S", SYSTEMS, ids=lambda s: s.name)
def test_solution_is_the_stabilizing_solution_of_the_game_are(S):
    """Independent of the solver: a symmetric P with zero residual whose game closed loop
    ``A - alpha/2 I + (D D^T / gamma2 - B R^-1 B^T) P`` is Hurwitz is *the* stabilizing solution
    (it is unique); it must be positive definite here since Q > 0."""
    sol = solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)
    assert isinstance(sol, GameSolution)
    A, B, D, Q, R = (M.numpy() for M in (S.A, S.B, S.D, S.Q, S.R))
    n, tol = A.shape[0], RESIDUAL_TOL[S.name]
    P = sol.P.numpy()
    np.testing.assert_allclose(P, P.T, rtol=0, atol=0)
    assert np.linalg.eigvalsh(P).min() > 0
    res, scale = _residual(A, B, D, Q, R, S.gamma2, S.alpha, P)
    assert np.linalg.norm(res) <= tol * scale
    assert np.linalg.norm(res) <= 1e-8 * (np.linalg.norm(Q) + np.linalg.norm(A.T @ P))
    assert sol.residual <= tol
    np.testing.assert_allclose(sol.K.numpy(), -np.linalg.solve(R, B.T @ P), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sol.L.numpy(), D.T @ P / S.gamma2, rtol=1e-12, atol=1e-18)
    # The stabilizing solution of the discounted game: A + BK + DL - alpha/2 I is Hurwitz.
    S_game = D @ D.T / S.gamma2 - B @ np.linalg.solve(R, B.T)
    game_loop = A - 0.5 * S.alpha * np.eye(n) + S_game @ P
    assert np.linalg.eigvals(game_loop).real.max() < 0
    eig = np.linalg.eigvals(A + B @ sol.K.numpy() + D @ sol.L.numpy())
    np.testing.assert_allclose(
        np.sort_complex(sol.closed_loop_eigs.numpy()), np.sort_complex(eig), rtol=1e-8
    )
    assert eig.real.max() < 0.5 * S.alpha
    np.testing.assert_allclose(
        np.sort_complex(sol.control_loop_eigs.numpy()),
        np.sort_complex(np.linalg.eigvals(A + B @ sol.K.numpy())),
        rtol=1e-8,
    )
    assert sol.control_loop_eigs.real.max() < 0


@pytest.mark.parametrize(
    "S, rtol",
    # About 10x the achieved entry-wise relative error (position 1.3e-15, attitude 2.1e-10).
    [(position_channel(), 1e-14), (attitude_channel(), 2e-9)],
    ids=["position", "attitude"],
)
def test_double_integrator_channels_match_the_per_axis_solution(S, rtol):
    """Both quadrotor channels decouple into three 2x2 AREs (one per axis)."""
    sol = solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)
    b, d = torch.diagonal(S.B[3:]).tolist(), torch.diagonal(S.D[3:]).tolist()
    q, r = float(S.Q[0, 0]), float(S.R[0, 0])
    assert torch.equal(S.Q, q * torch.eye(6, dtype=S.Q.dtype))
    assert torch.equal(S.R, r * torch.eye(3, dtype=S.R.dtype))
    P_ref, K_ref = np.zeros((6, 6)), np.zeros((3, 6))
    for i in range(3):
        p1, p2, p3 = _per_axis_game_are(b[i], d[i], q, r, S.gamma2, S.alpha)
        P_ref[i, i], P_ref[i, i + 3], P_ref[i + 3, i], P_ref[i + 3, i + 3] = p1, p2, p2, p3
        K_ref[i, i], K_ref[i, i + 3] = -b[i] * p2 / r, -b[i] * p3 / r
    for M, M_ref in ((sol.P.numpy(), P_ref), (sol.K.numpy(), K_ref)):
        nz = M_ref != 0
        assert (np.abs(M - M_ref)[nz] / np.abs(M_ref[nz])).max() <= rtol
        assert np.abs(M[~nz]).max() <= 1e-15 * np.abs(M_ref).max()  # the axes do not couple


def test_position_channel_numbers():
    """The position channel (Q = 17 I6, R = 2 I3, gamma^2 = 4, alpha = 0.04, B = D = [0; I]) to
    4 digits: the per-axis 2x2 ARE solution (``_per_axis_game_are(1, 1, 17, 2, 4, 0.04)`` gives
    p1 = 23.20324, p2 = 8.01795, p3 = 11.41565), K = -[p2, p3] / 2, and the control loop's
    eigenvalues are the roots of s^2 + 5.70783 s + 4.00897 = 0 per axis."""
    S = position_channel()
    sol = solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)
    I3 = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(sol.P[:3, :3], 23.2032 * I3, rtol=0, atol=1e-4)
    torch.testing.assert_close(sol.P[:3, 3:], 8.0179 * I3, rtol=0, atol=1e-4)
    torch.testing.assert_close(sol.P[3:, 3:], 11.4157 * I3, rtol=0, atol=1e-4)
    torch.testing.assert_close(sol.K, -torch.cat([4.0090 * I3, 5.7078 * I3], 1), rtol=0, atol=1e-4)
    eig = torch.sort(sol.control_loop_eigs.real).values
    torch.testing.assert_close(
        eig, torch.tensor([-4.8876] * 3 + [-0.8202] * 3, dtype=torch.float64), rtol=0, atol=1e-4
    )
    p1, p2, p3 = _per_axis_game_are(
        1.0, 1.0, paper.POSITION_Q, paper.POSITION_R, paper.POSITION_GAMMA2, paper.ALPHA
    )
    kp, kv = p2 / 2, p3 / 2
    roots = np.sort(np.roots([1.0, kv, kp]))
    np.testing.assert_allclose(roots, [-4.8876, -0.8202], rtol=0, atol=1e-4)
    np.testing.assert_allclose([p1, p2, p3], [23.2032, 8.0179, 11.4157], rtol=0, atol=1e-4)


@pytest.mark.parametrize("a", [-1.5, 0.7])
@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_scalar_game_closed_form(a, alpha):
    """x' = a x + b u + d w, cost weighted by exp(-alpha t): the game ARE is
    2 (a - alpha/2) p + q - c p^2 = 0 with c = b^2/r - d^2/gamma2 > 0, whose stabilizing root is
    p = [(a - alpha/2) + sqrt((a - alpha/2)^2 + q c)] / c; K = -b p / r, L = d p / gamma2, the
    game loop a + b K + d L = alpha/2 - sqrt((a - alpha/2)^2 + q c), the control loop
    a - b^2 p / r. Tolerance ~10x the achieved 2.2e-16."""
    b, d, q, r, g2 = 2.0, 0.5, 3.0, 0.7, 1.3
    a_s = a - alpha / 2
    c = b * b / r - d * d / g2
    root = math.sqrt(a_s * a_s + q * c)
    p = (a_s + root) / c
    sol = solve_game_are([[a]], [[b]], [[d]], [[q]], [[r]], g2, alpha)
    tol = 2e-15
    assert float(sol.P) == pytest.approx(p, rel=tol)
    assert float(sol.K) == pytest.approx(-b * p / r, rel=tol)
    assert float(sol.L) == pytest.approx(d * p / g2, rel=tol)
    assert complex(sol.closed_loop_eigs[0]) == pytest.approx(alpha / 2 - root, rel=tol)
    assert complex(sol.control_loop_eigs[0]) == pytest.approx(a - b * b * p / r, rel=tol)


@pytest.mark.parametrize("a", [-1.5, 0.7])
@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_minimum_gamma2_scalar_closed_form(a, alpha):
    """gamma2_min = d^2 / (b^2/r + max(0, -a_s)^2 / q)-type bound of the scalar game."""
    b, d, q, r = 2.0, 0.5, 3.0, 0.7
    a_s = a - alpha / 2
    exact = d * d / (b * b / r + (a_s * a_s / q if a_s < 0 else 0.0))
    g2min = minimum_gamma2([[a]], [[b]], [[d]], [[q]], [[r]], alpha, rtol=1e-9)
    assert g2min == pytest.approx(exact, rel=5e-9)  # bisected to rtol 1e-9: measured 5.7e-10
    solve_game_are([[a]], [[b]], [[d]], [[q]], [[r]], g2min * 1.001, alpha)
    with pytest.raises(GammaTooSmallError):
        solve_game_are([[a]], [[b]], [[d]], [[q]], [[r]], g2min * 0.999, alpha)


@pytest.mark.parametrize("S", [position_channel(), f16_short_period()], ids=lambda s: s.name)
def test_gamma_below_minimum_is_a_clear_error(S):
    g2min = minimum_gamma2(S.A, S.B, S.D, S.Q, S.R, S.alpha)
    assert 0 < g2min < S.gamma2
    with pytest.raises(
        GammaTooSmallError, match=r"gamma2 = .*no stabilizing positive-semidefinite.*gamma2_min"
    ) as e:
        solve_game_are(S.A, S.B, S.D, S.Q, S.R, 0.9 * g2min, S.alpha)
    assert isinstance(e.value, ValueError)
    assert f"{g2min:.4g}"[:4] in str(e.value)


def test_f16_gamma_min_and_attitude_bound():
    S = f16_short_period()
    g2min = minimum_gamma2(S.A, S.B, S.D, S.Q, S.R, S.alpha)
    # Independently: below gamma2_min the game ARE's Hamiltonian
    # [[A_a, -(B R^-1 B^T - D D^T / gamma2)], [-Q, -A_a^T]], A_a = A - alpha/2 I, has
    # eigenvalues on the imaginary axis. Bisection on that (numpy's eigenvalues) gives
    # 12.0040512; minimum_gamma2 bisects the ARE's acceptance to its rtol 1e-6 (measured
    # 4.8e-7 apart), and 12.00406 is both to the digits shown.
    A, B, D, Q, R = (np.asarray(x, dtype=float) for x in (S.A, S.B, S.D, S.Q, S.R))
    A_a = A - S.alpha / 2 * np.eye(3)

    def imaginary_axis(g2):
        G = B @ np.linalg.solve(R, B.T) - D @ D.T / g2
        H = np.block([[A_a, -G], [-Q, -A_a.T]])
        return np.abs(np.linalg.eigvals(H).real).min() < 1e-9

    lo, hi = 1.0, 100.0
    for _ in range(60):
        lo, hi = ((lo + hi) / 2, hi) if imaginary_axis((lo + hi) / 2) else (lo, (lo + hi) / 2)
    assert g2min == pytest.approx(hi, rel=2e-6)
    assert g2min == pytest.approx(12.00406, rel=1e-6)
    # A bracket that cannot hold it once read as "no gamma2 <= -1" (GammaTooSmallError).
    with pytest.raises(ValueError, match=r"^gamma2_floor, gamma2_max: expected 0 < "):
        minimum_gamma2(S.A, S.B, S.D, S.Q, S.R, S.alpha, gamma2_max=-1.0)
    # Attitude channel: B and D act on the same coordinates, so gamma2_min = r (J / b_Theta)^2
    # (cheap control).
    S = attitude_channel()
    J = torch.tensor(paper.INERTIA)
    b = torch.tensor(paper.B_THETA)
    assert minimum_gamma2(S.A, S.B, S.D, S.Q, S.R, S.alpha) == pytest.approx(
        float(((J / b) ** 2).max()), rel=1e-5
    )


def test_zero_disturbance_gives_zero_gamma_min():
    S = position_channel()
    assert minimum_gamma2(S.A, S.B, torch.zeros(6, 3), S.Q, S.R, S.alpha) == 0.0


def test_unstabilizable_pair_is_reported():
    # x1' = x1 (unstable, uncontrollable), x2' = u.
    with pytest.raises(GammaTooSmallError, match="stabilizable"):
        minimum_gamma2([[1.0, 0.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0], [0.0]], np.eye(2), [[1.0]])


def test_returns_inputs_dtype_and_device():
    S = f16_short_period()
    sol = solve_game_are(S.A.float(), S.B, S.D, S.Q, S.R, S.gamma2)
    assert sol.P.dtype == torch.float32 and sol.K.dtype == torch.float32
    assert sol.closed_loop_eigs.dtype == torch.complex64
    sol = solve_game_are(S.A.numpy(), S.B.numpy(), S.D.numpy(), S.Q.numpy(), S.R.numpy(), S.gamma2)
    assert sol.P.dtype == torch.float64
    # An integer A once gave integer gains (K truncated to -1, -1); now float64, numpy's way.
    A = torch.tensor([[0, 1], [0, 0]])
    B = torch.tensor([[0.0], [1.0]])
    sol = solve_game_are(A, B, B, torch.eye(2), torch.eye(1), 10.0)
    assert sol.K.dtype == torch.float64
    torch.testing.assert_close(
        sol.K, solve_game_are(A.double(), B, B, torch.eye(2), torch.eye(1), 10.0).K, rtol=0, atol=0
    )
    with pytest.raises(TypeError, match=r"^dtype: expected a floating-point torch dtype"):
        solve_game_are(A.double(), B, B, torch.eye(2), torch.eye(1), 10.0, dtype=torch.int32)
    with pytest.raises(TypeError, match=r"^A: expected a real matrix, got a complex one"):
        solve_game_are(A.to(torch.complex128), B, B, torch.eye(2), torch.eye(1), 10.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(Q=np.eye(3) + 0.5 * np.triu(np.ones((3, 3)), 1)),
            r"Q: expected a symmetric positive-semidefinite matrix, got a non-symmetric one \(Q\[0,1\] = 0.5 != Q\[1,0\] = 0\)",
        ),
        (
            dict(Q=-np.eye(3)),
            r"Q: expected a symmetric positive-semidefinite matrix, got smallest eigenvalue -1",
        ),
        (
            dict(Q=np.eye(2)),
            (
                r"Q: expected a symmetric positive-semidefinite matrix of shape \(3, 3\), "
                r"got shape \(2, 2\)"
            ),
        ),
        (
            dict(R=np.zeros((1, 1))),
            r"R: expected a symmetric positive-definite matrix, got smallest eigenvalue 0",
        ),
        (
            dict(R=np.eye(2)),
            (
                r"R: expected a symmetric positive-definite matrix of shape \(1, 1\), "
                r"got shape \(2, 2\)"
            ),
        ),
        (dict(A=np.ones((3, 2))), r"A: expected a square matrix"),
        (dict(B=np.ones((2, 1))), r"B: expected shape \(3, m\)"),
        (dict(D=np.ones((4, 1))), r"D: expected shape \(3, q\)"),
        (dict(gamma2=0.0), r"gamma2: expected a finite positive"),
        (dict(alpha=-0.1), r"alpha: expected a finite discount rate >= 0"),
        (dict(A=np.full((3, 3), np.nan)), r"A: contains NaN"),
    ],
)
def test_input_checks_name_the_matrix(kwargs, match):
    S = f16_short_period()
    args = dict(A=S.A, B=S.B, D=S.D, Q=S.Q, R=S.R, gamma2=S.gamma2, alpha=S.alpha)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        solve_game_are(**args)


def test_a_residual_tolerance_must_be_positive():
    # rtol=0 once reached the solver and came back as "gamma2 too small", with a gamma2_min.
    S = SYSTEMS[0]
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="rtol: expected a finite number > 0"):
            solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha, rtol=bad)
