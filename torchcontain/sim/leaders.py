"""Leader dynamics ``zeta_dot = f_l(zeta)``, eq. (4), with ``zeta = [p (3), v (3)]``.

Any batched torch function ``(..., 6) -> (..., 6)`` can serve as ``f_l`` in the simulator
and the observers; it must be composable with ``torch.func`` (pure tensor code) if the
Rosenbrock integrator is used.
"""

from __future__ import annotations

import torch

__all__ = ["LEADER_DYNAMICS", "LIPSCHITZ_PAPER", "LinearLeaderDynamics", "paper_leader_dynamics"]

#: Named leader dynamics a scenario may use: the paper's, or linear ``zeta_dot = F zeta``.
LEADER_DYNAMICS = ("paper", "linear")

#: Global Lipschitz constant (Euclidean norm) of :func:`paper_leader_dynamics`.
#:
#: Derivation. With ``zeta = (p, v)``, ``f_l(zeta) = (v, g(p))`` where
#: ``g(p) = (5 sin(0.8 p_y), 0.5 cos(0.8 p_x), 0)``. For two states,
#: ``|f_l(a) - f_l(b)|^2 = |v_a - v_b|^2 + |g(p_a) - g(p_b)|^2``. The Jacobian of ``g`` has
#: the two entries ``4 cos(0.8 p_y)`` and ``-0.4 sin(0.8 p_x)`` in different rows and
#: columns, so its spectral norm is ``max(4|cos|, 0.4|sin|) <= 4``, attained at
#: ``p_y = 0``; by the mean-value inequality ``|g(p_a) - g(p_b)| <= 4 |p_a - p_b|``. Hence
#: ``|f_l(a) - f_l(b)|^2 <= |dv|^2 + 16 |dp|^2 <= 16 |dzeta|^2``: ``chi_l = 4``, and it is
#: tight (``sup_zeta ||D f_l(zeta)||_2 = max(1, 4) = 4``). Adding the kinematic part (1) to
#: the bound, ``1 + 4 = 5``, is valid but not tight: in the Euclidean norm the two parts act on
#: different coordinates, so the constant is their maximum, not their sum.
LIPSCHITZ_PAPER = 4.0


def paper_leader_dynamics(zeta: torch.Tensor) -> torch.Tensor:
    """The leaders' dynamics of Section IV.

    ``f_l(zeta) = [v_x, v_y, v_z, 5 sin(0.8 p_y), 0.5 cos(0.8 p_x), 0]`` (the paper's
    ``zeta(2) = p_y`` and ``zeta(1) = p_x``, 1-based). Note ``f_l(0) != 0`` although the
    paper assumes it (``docs/paper-deviations.md``, D12); the observers do not need it:
    their bound uses only the Lipschitz constant :data:`LIPSCHITZ_PAPER`.

    Parameters
    ----------
    zeta : torch.Tensor, shape (..., 6)
        ``[p (m), v (m/s)]``.

    Returns
    -------
    torch.Tensor, shape (..., 6)
        ``[v (m/s), a (m/s^2)]``.
    """
    if not torch.is_tensor(zeta) or zeta.ndim < 1 or zeta.shape[-1] != 6:
        got = tuple(zeta.shape) if torch.is_tensor(zeta) else type(zeta).__name__
        raise ValueError(f"paper_leader_dynamics: zeta must have shape (..., 6), got {got}")
    px, py, _, vx, vy, vz = zeta.unbind(-1)
    return torch.stack(
        (vx, vy, vz, 5.0 * torch.sin(0.8 * py), 0.5 * torch.cos(0.8 * px), torch.zeros_like(vz)),
        dim=-1,
    )


class LinearLeaderDynamics:
    """Linear leaders ``zeta_dot = F zeta``; default ``F = [[0, I], [0, 0]]`` (constant velocity).

    Parameters
    ----------
    F : array-like, shape (6, 6), optional
        System matrix [1/s] acting on ``zeta = [p (m), v (m/s)]``.

    Attributes
    ----------
    lipschitz : float
        Its Lipschitz constant, the spectral norm ``||F||_2`` [1/s] (exact for a linear map).
    """

    def __init__(self, F=None):
        if F is None:
            F = torch.zeros(6, 6, dtype=torch.float64)
            F[:3, 3:] = torch.eye(3, dtype=torch.float64)
        F = torch.as_tensor(F, dtype=torch.float64)
        if tuple(F.shape) != (6, 6):
            raise ValueError(f"leader_matrix F: expected shape (6, 6), got {tuple(F.shape)}")
        if not torch.isfinite(F).all():
            raise ValueError("leader_matrix F: contains NaN or Inf")
        self.F = F
        self.lipschitz = float(torch.linalg.matrix_norm(F, ord=2))

    def __call__(self, zeta: torch.Tensor) -> torch.Tensor:
        return zeta @ self.F.to(zeta).T
