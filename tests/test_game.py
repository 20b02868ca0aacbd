"""The model-based reference: discounted game ARE, its verification, and gamma_min."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from torchcontain.game import GameSolution, GammaTooSmallError, minimum_gamma2, solve_game_are
from torchcontain.linear import attitude_channel, f16_short_period, position_channel

SYSTEMS = [position_channel(), attitude_channel(), f16_short_period()]


def _residual(A, B, D, Q, R, g2, alpha, P):
    As = A - 0.5 * alpha * np.eye(A.shape[0])
    return As.T @ P + P @ As + Q - P @ B @ np.linalg.solve(R, B.T) @ P + P @ D @ D.T @ P / g2


@pytest.mark.parametrize("S", SYSTEMS, ids=lambda s: s.name)
def test_solution_matches_scipy_and_is_verified(S):
    sol = solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)
    assert isinstance(sol, GameSolution)
    A, B, D, Q, R = (M.numpy() for M in (S.A, S.B, S.D, S.Q, S.R))
    P_ref = scipy.linalg.solve_continuous_are(
        A - 0.5 * S.alpha * np.eye(A.shape[0]),
        np.hstack([B, D]),
        Q,
        scipy.linalg.block_diag(R, -S.gamma2 * np.eye(D.shape[1])),
    )
    P = sol.P.numpy()
    np.testing.assert_allclose(P, P_ref, rtol=1e-10, atol=1e-12 * np.abs(P_ref).max())
    np.testing.assert_allclose(P, P.T, rtol=0, atol=0)
    assert np.linalg.eigvalsh(P).min() >= 0
    res = _residual(A, B, D, Q, R, S.gamma2, S.alpha, P)
    assert np.linalg.norm(res) <= 1e-8 * (np.linalg.norm(Q) + np.linalg.norm(A.T @ P))
    assert sol.residual <= 1e-8
    np.testing.assert_allclose(sol.K.numpy(), -np.linalg.solve(R, B.T @ P), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sol.L.numpy(), D.T @ P / S.gamma2, rtol=1e-12, atol=1e-18)
    # The stabilizing solution of the discounted game: A + BK + DL - alpha/2 I is Hurwitz.
    eig = np.linalg.eigvals(A + B @ sol.K.numpy() + D @ sol.L.numpy())
    np.testing.assert_allclose(
        np.sort_complex(sol.closed_loop_eigs.numpy()), np.sort_complex(eig), rtol=1e-8
    )
    assert eig.real.max() < 0.5 * S.alpha
    assert sol.control_loop_eigs.real.max() < 0


def test_position_channel_numbers_from_notes():
    """NOTES.md, measured facts: P blocks and gains of the position channel."""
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


@pytest.mark.parametrize("a", [-1.5, 0.7])
@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_scalar_game_closed_form(a, alpha):
    """x' = a x + b u + d w: p solves 2 a_s p + q - c p^2 = 0 with c = b^2/r - d^2/gamma2."""
    b, d, q, r, g2 = 2.0, 0.5, 3.0, 0.7, 1.3
    a_s = a - alpha / 2
    c = b * b / r - d * d / g2
    p = (a_s + math.sqrt(a_s * a_s + q * c)) / c
    sol = solve_game_are([[a]], [[b]], [[d]], [[q]], [[r]], g2, alpha)
    assert float(sol.P) == pytest.approx(p, rel=1e-12)
    assert float(sol.K) == pytest.approx(-b * p / r, rel=1e-12)
    assert float(sol.L) == pytest.approx(d * p / g2, rel=1e-12)


@pytest.mark.parametrize("a", [-1.5, 0.7])
@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_minimum_gamma2_scalar_closed_form(a, alpha):
    """gamma2_min = d^2 / (b^2/r + max(0, -a_s)^2 / q)-type bound of the scalar game."""
    b, d, q, r = 2.0, 0.5, 3.0, 0.7
    a_s = a - alpha / 2
    exact = d * d / (b * b / r + (a_s * a_s / q if a_s < 0 else 0.0))
    g2min = minimum_gamma2([[a]], [[b]], [[d]], [[q]], [[r]], alpha, rtol=1e-9)
    assert g2min == pytest.approx(exact, rel=1e-6)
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
    assert minimum_gamma2(S.A, S.B, S.D, S.Q, S.R, S.alpha) == pytest.approx(12.00406, rel=1e-5)
    # Attitude channel: B and D act on the same coordinates, so gamma2_min = r (J / b_Theta)^2
    # (cheap control).
    S = attitude_channel()
    J = torch.tensor([0.013, 0.015, 0.0076]) * 1e-3
    b = torch.tensor([43.65, 44.18, 118.54])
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


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(Q=np.eye(3) + 0.5 * np.triu(np.ones((3, 3)), 1)), r"Q: expected a symmetric matrix"),
        (
            dict(Q=-np.eye(3)),
            r"Q: expected a symmetric positive-semidefinite matrix, got minimum eigenvalue -1",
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
            r"R: expected a symmetric positive-definite matrix, got minimum eigenvalue 0",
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
