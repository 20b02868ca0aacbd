"""Model-based reference: the Riccati equation of the discounted LQ zero-sum (H-infinity) game.

For a channel ``x_dot = A x + B u + D Delta`` with the discounted performance index of
eqs. (10)-(12) of the paper,

    J(x0) = int_0^inf exp(-alpha t) (x^T Q x + u^T R u - gamma2 Delta^T Delta) dt,

the value of the game is ``J*(x) = x^T P x`` where ``P`` is the stabilizing solution of the
game algebraic Riccati equation (GARE)

    (A - alpha/2 I)^T P + P (A - alpha/2 I) + Q - P B R^-1 B^T P + P D D^T P / gamma2 = 0,

i.e. the ordinary continuous ARE with ``A - alpha/2 I``, input matrix ``[B D]`` and the
*indefinite* weight ``blkdiag(R, -gamma2 I)``. The saddle-point policies (eq. (14) with
``grad J = 2 P x``) are

    u = K x,       K = -R^-1 B^T P,
    Delta = L x,   L = D^T P / gamma2.

Which closed loop must be Hurwitz
---------------------------------
The *stabilizing* GARE solution is the one for which ``A + B K + D L - alpha/2 I`` is Hurwitz,
i.e. ``Re eig(A + B K + D L) < alpha/2``: the discounted game only controls the state
weighted by ``exp(-alpha t / 2)``. That is the condition checked here (together with the
residual and ``P >= 0``). (The learner's initial policy ``u^0 = K0 x``, with ``Delta^0 = 0``,
is admissible when ``A + B K0 - alpha/2 I`` is Hurwitz.) With ``alpha > 0`` the condition
does *not* imply that the loop actually flown, ``A + B K`` (or ``A + B K + D L``), is Hurwitz;
both spectra are returned so callers can check it.

Below the achievable attenuation level ``gamma2_min`` the GARE has no stabilizing
positive-semidefinite solution. ``scipy.linalg.solve_continuous_are`` does not always notice:
it can return a wrong ``P`` without raising. :func:`solve_game_are` therefore verifies the
result and raises :class:`GammaTooSmallError` instead of returning garbage;
:func:`minimum_gamma2` finds ``gamma2_min`` by bisection on the same test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch

from torchcontain.checks import check_real, check_symmetric

__all__ = [
    "GameSolution",
    "GammaTooSmallError",
    "check_weights",
    "minimum_gamma2",
    "solve_game_are",
]


class GammaTooSmallError(ValueError):
    """The game ARE has no stabilizing P >= 0 for this gamma2 (below the achievable minimum)."""


@dataclass(frozen=True)
class GameSolution:
    """Saddle-point solution of the discounted LQ game.

    Attributes
    ----------
    P : torch.Tensor, shape (n, n)
        Value kernel, ``J*(x) = x^T P x`` (units of the cost per unit state squared).
    K : torch.Tensor, shape (m, n)
        Control gain, ``u = K x = -R^-1 B^T P x``.
    L : torch.Tensor, shape (q, n)
        Worst-case disturbance gain, ``Delta = L x = D^T P x / gamma2``.
    closed_loop_eigs : torch.Tensor, complex, shape (n,)
        Eigenvalues of ``A + B K + D L`` [1/s] (undiscounted game closed loop). The verified
        condition is ``max Re < alpha/2``.
    control_loop_eigs : torch.Tensor, complex, shape (n,)
        Eigenvalues of ``A + B K`` [1/s]: the loop flown without the worst-case disturbance.
    residual : float
        Relative Frobenius residual of the GARE (see :func:`solve_game_are`).
    gamma2 : float
        The attenuation level used.
    alpha : float
        The discount rate used [1/s].
    """

    P: torch.Tensor
    K: torch.Tensor
    L: torch.Tensor
    closed_loop_eigs: torch.Tensor
    control_loop_eigs: torch.Tensor
    residual: float
    gamma2: float
    alpha: float


def _as_numpy(name: str, M, ndim: int) -> np.ndarray:
    if isinstance(M, torch.Tensor):
        M = M.detach().cpu().to(torch.float64).numpy()
    try:
        arr = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a real array-like, got {type(M).__name__}") from exc
    if arr.ndim == 0 and ndim == 2:
        arr = arr.reshape(1, 1)
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-d array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


def _check_shape(name: str, M: np.ndarray, shape: tuple[int, int], what: str = "matrix") -> None:
    if M.shape != shape:
        raise ValueError(f"{name}: expected a {what} of shape {shape}, got shape {M.shape}")


def check_weights(
    Q, R, n: int, m: int, name_Q: str = "Q", name_R: str = "R"
) -> tuple[np.ndarray, np.ndarray]:
    """Validate the cost weights: ``Q`` symmetric PSD ``(n, n)``, ``R`` symmetric PD ``(m, m)``.

    Returns float64 numpy copies. Raises ``ValueError`` naming the matrix, the expected shape
    or condition, and what was found.
    """
    Qn = check_symmetric(name_Q, Q, n, definite=False).numpy()
    Rn = check_symmetric(name_R, R, m, definite=True).numpy()
    return Qn, Rn


def _validate(A, B, D, Q, R, gamma2, alpha):
    An = _as_numpy("A", A, 2)
    n = An.shape[0]
    _check_shape("A", An, (n, n), "square matrix")
    Bn = _as_numpy("B", B, 2)
    if Bn.shape[0] != n:
        raise ValueError(
            f"B: expected shape ({n}, m) to match A of shape {An.shape}, got shape {Bn.shape}"
        )
    Dn = _as_numpy("D", D, 2)
    if Dn.shape[0] != n:
        raise ValueError(
            f"D: expected shape ({n}, q) to match A of shape {An.shape}, got shape {Dn.shape}"
        )
    Qn, Rn = check_weights(Q, R, n, Bn.shape[1])
    try:
        if isinstance(gamma2, (bool, str)) or isinstance(alpha, (bool, str)):
            raise TypeError  # float() would read "5" as 5.0 and True as 1.0
        g2 = float(gamma2)
        a = float(alpha)
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"gamma2, alpha: expected real scalars, got {type(gamma2).__name__}, "
            f"{type(alpha).__name__}"
        ) from exc
    if not (math.isfinite(g2) and g2 > 0):
        raise ValueError(
            f"gamma2: expected a finite positive attenuation level gamma^2, got {gamma2}"
        )
    if not (math.isfinite(a) and a >= 0):
        raise ValueError(f"alpha: expected a finite discount rate >= 0 [1/s], got {alpha}")
    return An, Bn, Dn, Qn, Rn, g2, a


def _try_solve(A, B, D, Q, R, g2, a, rtol):
    """Solve and verify; returns (P, K, L, eig_cl, eig_u, residual) or raises GammaTooSmallError."""
    n, q = A.shape[0], D.shape[1]
    As = A - 0.5 * a * np.eye(n)
    # The same Riccati equation in inputs scaled to unit weights (u~ = C^T u with R = C C^T,
    # Delta~ = gamma Delta): scipy's solver tests the weight matrix for singularity, and a
    # vehicle whose input is in (rad/s)^2 has weights like R = 4e-22 beside gamma^2 = 6.6
    # (a Crazyflie with the paper's design, configs/crazyflie.yaml). P does not depend on the
    # inputs' units.
    C = np.linalg.cholesky(R)
    Bt = np.hstack([np.linalg.solve(C, B.T).T, D / math.sqrt(g2)])
    Rt = scipy.linalg.block_diag(np.eye(B.shape[1]), -np.eye(q))
    try:
        with np.errstate(all="ignore"):
            P = scipy.linalg.solve_continuous_are(As, Bt, Q, Rt)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise GammaTooSmallError(f"scipy.linalg.solve_continuous_are failed: {exc}") from None
    if not np.all(np.isfinite(P)):
        raise GammaTooSmallError("scipy returned a non-finite P")
    Pn = max(np.abs(P).max(), 1e-300)
    asym = np.abs(P - P.T).max() / Pn
    if asym > 1e-6:
        raise GammaTooSmallError(
            f"scipy returned a non-symmetric P (relative asymmetry {asym:.3g})"
        )
    P = 0.5 * (P + P.T)
    Rinv_Bt = np.linalg.solve(R, B.T)
    S = B @ Rinv_Bt - D @ D.T / g2
    res = As.T @ P + P @ As + Q - P @ S @ P
    scale = (
        2 * np.linalg.norm(As.T @ P)
        + np.linalg.norm(Q)
        + np.linalg.norm(P @ B @ Rinv_Bt @ P)
        + np.linalg.norm(P @ D @ D.T @ P) / g2
    )
    residual = float(np.linalg.norm(res) / max(scale, 1e-300))
    if not residual <= rtol:
        raise GammaTooSmallError(
            f"the returned P does not solve the game ARE (relative residual {residual:.3g} > "
            f"{rtol:g})"
        )
    eigP = np.linalg.eigvalsh(P)
    if eigP.min() < -1e-9 * max(abs(eigP.max()), 1e-300):
        raise GammaTooSmallError(
            f"the stabilizing solution is not positive semidefinite (min eig(P) = {eigP.min():.6g})"
        )
    K = -Rinv_Bt @ P
    L = D.T @ P / g2
    eig_cl = np.linalg.eigvals(A + B @ K + D @ L)
    # Stabilizing for the discounted problem: Re eig(A + BK + DL) < alpha/2, with a margin
    # relative to the spectrum's size so that the boundary case (eigenvalue at alpha/2) fails.
    margin = 1e-9 * max(np.abs(eig_cl).max(), 1.0)
    if not np.all(eig_cl.real - 0.5 * a < -margin):
        raise GammaTooSmallError(
            "the returned P is not stabilizing: max Re eig(A + B K + D L) = "
            f"{eig_cl.real.max():.6g} "
            f">= alpha/2 = {0.5 * a:g}"
        )
    eig_u = np.linalg.eigvals(A + B @ K)
    return P, K, L, eig_cl, eig_u, residual


def solve_game_are(
    A,
    B,
    D,
    Q,
    R,
    gamma2: float,
    alpha: float = 0.0,
    *,
    rtol: float = 1e-8,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> GameSolution:
    """Stabilizing solution of the discounted game ARE, verified.

    Parameters
    ----------
    A : array-like or tensor, shape (n, n)
        Drift matrix [1/s].
    B : shape (n, m)
        Control input matrix.
    D : shape (n, q)
        Disturbance input matrix.
    Q : shape (n, n)
        State weight, symmetric positive semidefinite.
    R : shape (m, m)
        Control weight, symmetric positive definite.
    gamma2 : float
        Attenuation level ``gamma^2 > 0``.
    alpha : float, default 0
        Discount rate [1/s], ``>= 0``.
    rtol : float, default 1e-8
        Largest accepted relative GARE residual
        ``||res||_F / (2||A_a^T P|| + ||Q|| + ||P B R^-1 B^T P|| + ||P D D^T P|| / gamma2)``.
    dtype, device : optional
        Of the returned tensors; default: those of ``A`` if it is a tensor, else float64/CPU.
        (Computed in float64 with scipy in any case.)

    Returns
    -------
    GameSolution

    Raises
    ------
    GammaTooSmallError
        If scipy fails or returns a ``P`` that is not a symmetric PSD stabilizing solution
        with a small residual: then ``gamma2`` is below the achievable minimum (or
        ``(A - alpha/2 I, B)`` is not stabilizable). The message gives ``gamma2_min``.
    ValueError, TypeError
        On malformed inputs.
    """
    if isinstance(A, torch.Tensor):
        # An integer A gives float64 results (numpy's promotion), not truncated gains.
        dtype = (
            (A.dtype if A.dtype.is_floating_point else torch.float64) if dtype is None else dtype
        )
        device = A.device if device is None else device
    dtype = torch.float64 if dtype is None else dtype
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype: expected a floating-point torch dtype, got {dtype!r}")
    for name, M in (("A", A), ("B", B), ("D", D), ("Q", Q), ("R", R)):
        if M.is_complex() if isinstance(M, torch.Tensor) else np.iscomplexobj(M):
            raise TypeError(f"{name}: expected a real matrix, got a complex one")
    An, Bn, Dn, Qn, Rn, g2, a = _validate(A, B, D, Q, R, gamma2, alpha)
    rtol = check_real("rtol", rtol, above=0)
    try:
        P, K, L, eig_cl, eig_u, residual = _try_solve(An, Bn, Dn, Qn, Rn, g2, a, rtol)
    except GammaTooSmallError as exc:
        try:
            g2min = minimum_gamma2(An, Bn, Dn, Qn, Rn, alpha=a, rtol=1e-6)
            hint = (
                "the achievable minimum for these (A, B, D, Q, R, alpha) is "
                f"gamma2_min ~= {g2min:.8g}"
            )
        except GammaTooSmallError as exc2:
            hint = str(exc2)
        raise GammaTooSmallError(
            f"gamma2 = {g2:g}: the game ARE has no stabilizing positive-semidefinite solution "
            f"({exc}); {hint}. Choose a larger gamma2."
        ) from None

    def t(x):
        return torch.as_tensor(x, dtype=dtype, device=device)

    cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
    return GameSolution(
        P=t(P),
        K=t(K),
        L=t(L),
        closed_loop_eigs=torch.as_tensor(eig_cl, dtype=cdtype, device=device),
        control_loop_eigs=torch.as_tensor(eig_u, dtype=cdtype, device=device),
        residual=residual,
        gamma2=g2,
        alpha=a,
    )


def minimum_gamma2(
    A,
    B,
    D,
    Q,
    R,
    alpha: float = 0.0,
    *,
    rtol: float = 1e-6,
    gamma2_max: float = 1e12,
    gamma2_floor: float = 1e-200,
) -> float:
    """Smallest attenuation level ``gamma2`` for which the game ARE has a verified solution.

    Bisection in ``log(gamma2)`` on the acceptance test of :func:`solve_game_are` (the
    feasible set is an interval ``(gamma2_min, inf)``). Returns the feasible end of the final
    bracket, so ``solve_game_are(..., minimum_gamma2(...))`` succeeds and ``gamma2`` values
    below ``(1 - rtol) * result`` fail. Returns ``0.0`` if ``D = 0`` or if every tested level
    down to ``gamma2_floor`` is feasible.

    Parameters
    ----------
    A, B, D, Q, R : array-like
        As for :func:`solve_game_are`: ``(n, n)``, ``(n, m)``, ``(n, q)``, ``(n, n)``, ``(m, m)``.
    alpha : float
        Discount rate [1/s], ``>= 0``.
    rtol : float
        Relative width of the final bracket.
    gamma2_max, gamma2_floor : float
        The bracket's search limits (``gamma2``'s units: those of ``u^T R u`` over ``|Delta|^2``).

    Raises
    ------
    GammaTooSmallError
        If even ``gamma2_max`` is infeasible (then ``(A - alpha/2 I, B)`` is probably not
        stabilizable, or ``Q``/``R`` are inconsistent).
    """
    An, Bn, Dn, Qn, Rn, _, a = _validate(A, B, D, Q, R, 1.0, alpha)
    if not (rtol > 0):
        raise ValueError(f"rtol: expected > 0, got {rtol}")
    if not (0 < gamma2_floor < gamma2_max < math.inf):  # a bad bracket read as "no gamma2"
        raise ValueError(
            f"gamma2_floor, gamma2_max: expected 0 < gamma2_floor < gamma2_max < inf, got "
            f"{gamma2_floor!r}, {gamma2_max!r}"
        )
    if not np.any(Dn):
        return 0.0

    def feasible(g2: float) -> bool:
        try:
            _try_solve(An, Bn, Dn, Qn, Rn, g2, a, 1e-8)
            return True
        except GammaTooSmallError:
            return False

    hi = 1.0
    while not feasible(hi):
        hi *= 16.0
        if hi > gamma2_max:
            raise GammaTooSmallError(
                f"no gamma2 <= {gamma2_max:g} gives a stabilizing PSD solution of the game ARE: "
                "check that (A - alpha/2 I, B) is stabilizable"
            )
    lo = hi / 16.0
    while feasible(lo):
        hi = lo
        lo /= 16.0
        if lo < gamma2_floor:
            return 0.0
    while hi / lo - 1.0 > rtol:
        mid = math.sqrt(hi * lo)
        if feasible(mid):
            hi = mid
        else:
            lo = mid
    return hi
