"""Fixed-step integrators for batched ODEs ``dx/dt = f(t, x)``.

Two schemes, one calling convention:

* :func:`rk4_step` -- classical explicit Runge-Kutta of order 4. Works on a state of any
  shape; ``f`` returns a tensor of the same shape.
* :func:`ros2_step` -- the two-stage L-stable Rosenbrock method ROS2 of Verwer, Spee,
  Blom and Hundsdorfer (SIAM J. Sci. Comput. 20(4), 1999), order 2, with the exact
  Jacobian of ``f`` from :mod:`torch.func`. It is linearly implicit: each step solves two
  linear systems with ``I - gamma*h*J`` and needs no Newton iteration. It is meant for
  the learned attitude loop, whose optimal closed loop has eigenvalues near
  -3e7 1/s (``docs/paper-deviations.md``, D25): explicit schemes would need
  ``h < 1e-7 s`` there, ROS2 is stable at any step and damps the fast modes (L-stable).

Batch convention for :func:`ros2_step`: ``x`` has shape ``(B, n)`` (B independent
systems, e.g. worlds) and ``f(t, x)`` maps ``(B, n) -> (B, n)`` row by row: row ``b`` of
the output may depend on row ``b`` of the input only. The Jacobian is formed per row with
``torch.func.vmap(torch.func.jacfwd(...))``, so ``f`` must be composable with
``torch.func`` (no in-place writes into its input, no ``.item()``, no data-dependent
Python control flow). Time ``t`` is a 0-dim tensor or a float, in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch.func import jacfwd, jvp, vmap

Rhs = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

#: ROS2 parameter gamma = 1 + 1/sqrt(2): the value that makes the method L-stable.
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


def rk4_step(f: Rhs, t: torch.Tensor | float, x: torch.Tensor, h: float) -> torch.Tensor:
    """One classical RK4 step of size ``h`` seconds from ``(t, x)``; returns ``x(t + h)``."""
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, x + (0.5 * h) * k1)
    k3 = f(t + 0.5 * h, x + (0.5 * h) * k2)
    k4 = f(t + h, x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def batched_jacobian(f: Rhs, t: torch.Tensor | float, x: torch.Tensor):
    """Jacobians of a row-wise batched ``f`` at ``(t, x)``.

    Returns ``(J, f_t)``: ``J`` of shape ``(B, n, n)`` with ``J[b] = df_b/dx_b`` and the
    explicit time derivative ``f_t`` of shape ``(B, n)``, both by forward-mode autodiff.
    """
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)

    def row(xb: torch.Tensor) -> torch.Tensor:
        return f(t, xb.unsqueeze(0)).squeeze(0)

    J = vmap(jacfwd(row))(x)
    # df/dt along t with x frozen; one JVP for the whole batch.
    _, f_t = jvp(lambda tt: f(tt, x), (t,), (torch.ones_like(t),))
    return J, f_t


def ros2_step(
    f: Rhs,
    t: torch.Tensor | float,
    x: torch.Tensor,
    h: float,
    jac: tuple[torch.Tensor, torch.Tensor] | None = None,
    solve: Callable[[torch.Tensor], torch.Tensor] | None = None,
    stage: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """One step of the L-stable Rosenbrock method ROS2 (order 2).

    Parameters
    ----------
    f : callable
        Right-hand side ``f(t, x) -> dx/dt`` for ``x`` of shape ``(B, n)``, row-wise.
    t : float or 0-dim tensor
        Current time [s].
    x : torch.Tensor, shape (B, n)
        Current state.
    h : float
        Step size [s].
    jac : (J, f_t), optional
        Precomputed Jacobians as returned by :func:`batched_jacobian`; pass them to reuse
        one Jacobian over several steps.
    solve : callable, optional
        ``solve(r)`` returning ``(I - gamma*h*W)^-1 r`` for some matrix ``W`` of the caller's
        choice (e.g. a block-diagonal part of the Jacobian); then ``jac`` is ignored and
        ``f_t`` is taken as 0. ROS2 keeps order 2 for *any* ``W`` (it is a W-method: with
        ``W = 0`` it is Heun's method), and it is stable for stiff modes that ``W`` contains.
    stage : callable, optional
        Applied to the second stage's state ``x + h k1`` before ``f`` is evaluated there, e.g.
        to put in components that another scheme advances more accurately (the simulator's
        leaders and observers, D26).

    Returns
    -------
    torch.Tensor, shape (B, n)
        State at ``t + h``.
    """
    if x.ndim != 2:
        raise ValueError(f"ros2_step: x must have shape (B, n), got {tuple(x.shape)}")
    gh = ROS2_GAMMA * h
    if solve is None:
        J, f_t = batched_jacobian(f, t, x) if jac is None else jac
        eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
        lu, piv = torch.linalg.lu_factor(eye - gh * J)

        def solve(rhs: torch.Tensor) -> torch.Tensor:
            return torch.linalg.lu_solve(lu, piv, rhs.unsqueeze(-1)).squeeze(-1)
    else:
        f_t = torch.zeros_like(x)

    # Autonomised form (t' = 1): the time column of the Jacobian adds +-gamma*h*f_t.
    k1 = solve(f(t, x) + gh * f_t)
    x2 = x + h * k1
    k2 = solve(f(t + h, x2 if stage is None else stage(x2)) - 2.0 * k1 - gh * f_t)
    return x + (1.5 * h) * k1 + (0.5 * h) * k2


#: Radau IIA of order 5 (Hairer & Wanner, Solving ODEs II, Table IV.5.6): nodes ``c`` and the
#: coefficient matrix ``A`` (its last row is the weights: the method is stiffly accurate).
_S6 = math.sqrt(6.0)
RADAU_C = ((4.0 - _S6) / 10.0, (4.0 + _S6) / 10.0, 1.0)
RADAU_A = (
    ((88.0 - 7.0 * _S6) / 360.0, (296.0 - 169.0 * _S6) / 1800.0, (-2.0 + 3.0 * _S6) / 225.0),
    ((296.0 + 169.0 * _S6) / 1800.0, (88.0 + 7.0 * _S6) / 360.0, (-2.0 - 3.0 * _S6) / 225.0),
    ((16.0 - _S6) / 36.0, (16.0 + _S6) / 36.0, 1.0 / 9.0),
)


def _radau_extrapolation():
    """``E (3, 3)``: a step's stage increments ``Z`` extrapolated to the next step of the same
    size. The collocation polynomial ``u`` of a step (``u(0) = 0``, ``u(c_j) = Z_j`` in units of
    the step, relative to its start) continued to the next step's nodes ``1 + c_i``, relative to
    that step's start ``u(1) = Z_3``: ``Z'_i = sum_j E_ij Z_j - Z_3`` (Hairer & Wanner IV.8,
    the starting values of RADAU5; D47)."""
    nodes = np.array((0.0, *RADAU_C))
    E = np.zeros((3, 3))
    for i, s in enumerate(1.0 + np.array(RADAU_C)):
        for j in range(1, 4):
            others = np.delete(nodes, j)
            E[i, j - 1] = np.prod((s - others) / (nodes[j] - others))
    return tuple(map(tuple, E))


RADAU_EXTRAPOLATION = _radau_extrapolation()


def _radau_transform():
    """``T, T^-1 A^-1, gamma, sigma`` with ``T^-1 A^-1 T = [[gamma, 0, 0], [0, a, q], [0, -q, a]]``
    and ``sigma = a - i q``: ``A^-1`` has one real eigenvalue ``gamma`` and a complex pair;
    ``T`` holds the real eigenvector and the real and imaginary parts of a complex one
    (used by :func:`radau_newton_solver`)."""
    A_inv = np.linalg.inv(np.array(RADAU_A))
    lam, vec = np.linalg.eig(A_inv)
    real, cplx = int(np.argmin(np.abs(lam.imag))), int(np.argmax(lam.imag))
    T = np.stack([vec[:, real].real, vec[:, cplx].real, vec[:, cplx].imag], 1)
    T_inv_A_inv = np.linalg.solve(T, A_inv)
    block = T_inv_A_inv @ T
    a, q = block[1, 1], block[1, 2]
    expected = np.array([[lam[real].real, 0, 0], [0, a, q], [0, -q, a]])
    if np.abs(block - expected).max() > 1e-12:
        raise RuntimeError(f"Radau IIA: T^-1 A^-1 T is not block diagonal: {block}")

    def as_tuple(M):  # plain floats, like RADAU_A (a traced step reads them as constants)
        return tuple(map(tuple, M.tolist()))

    return as_tuple(T), as_tuple(T_inv_A_inv), float(lam[real].real), complex(a, -q)


RADAU_T, RADAU_T_INV_A_INV, RADAU_GAMMA, RADAU_SIGMA = _radau_transform()
#: Weights of RADAU5's error estimate on the stage increments ``Z_i`` (Hairer & Wanner, Solving
#: ODEs II, Sec. IV.8; ``radau5.f``'s ``DD1 .. DD3``, which multiply ``Z_i / h``).
RADAU_E = (-(13.0 + 7.0 * _S6) / 3.0, (-13.0 + 7.0 * _S6) / 3.0, -1.0 / 3.0)


class RadauNewtonSolver(NamedTuple):
    """What :func:`radau_newton_solver` returns: ``solve(G) -> dZ`` and
    ``error_estimate(hf0, Z) -> err``."""

    solve: Callable[[torch.Tensor], torch.Tensor]
    error_estimate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def radau_newton_solver(hJ: torch.Tensor) -> RadauNewtonSolver:
    """Radau IIA's simplified-Newton system ``(I - A (x) hJ) dZ = G``, factored, and the
    method's error estimate on the same factors.

    Parameters
    ----------
    hJ : Tensor, shape (..., m, m)
        The step times the Jacobian of each independent system (a batch of them).

    Returns
    -------
    RadauNewtonSolver
        ``solve``: ``G (..., 3, m) -> dZ (..., 3, m)``, stage index before state index.
        ``error_estimate``: ``(h f(y0) (..., m), Z (..., 3, m)) -> err (..., m)``, RADAU5's
        estimate of the step's local error, ``(gamma I - hJ)^-1 (h f(y0) + sum_i e_i Z_i)``:
        the difference to an embedded order-3 solution, filtered by the real factor so that
        stiff components count only by their distance from their quasi-steady state (it tends
        to ``-(y0 - y_qss)`` for them; Hairer & Wanner IV.8).

    Notes
    -----
    In the eigenbasis of ``A^-1`` (Hairer & Wanner, Solving ODEs II, Sec. IV.8): with
    ``R = (T^-1 A^-1 (x) I) G`` the system is ``(gamma I - hJ) dW_0 = R_0`` and
    ``(sigma I - hJ) (dW_1 + i dW_2) = R_1 + i R_2``, and ``dZ = (T (x) I) dW``. One real and
    one complex ``m``-square LU, factored here once, instead of one ``3m``-square: the same
    iterates in exact arithmetic, ~5x fewer flops per factorisation.
    """
    m = hJ.shape[-1]
    kw = dict(dtype=hJ.dtype, device=hJ.device)
    eye = torch.eye(m, **kw)
    T = torch.tensor(RADAU_T, **kw)
    T_inv_A_inv = torch.tensor(RADAU_T_INV_A_INV, **kw)
    lu_r, piv_r = torch.linalg.lu_factor(RADAU_GAMMA * eye - hJ)
    lu_c, piv_c = torch.linalg.lu_factor(RADAU_SIGMA * eye - hJ)  # complex of hJ's precision

    def solve(G: torch.Tensor) -> torch.Tensor:
        R = torch.einsum("ij,...jb->...ib", T_inv_A_inv, G).unsqueeze(-1)  # (..., 3, m, 1)
        dW0 = torch.linalg.lu_solve(lu_r, piv_r, R[..., 0, :, :])
        dW12 = torch.linalg.lu_solve(lu_c, piv_c, torch.complex(R[..., 1, :, :], R[..., 2, :, :]))
        dW = torch.stack([dW0, dW12.real, dW12.imag], -3).squeeze(-1)
        return torch.einsum("ij,...jb->...ib", T, dW)

    def error_estimate(hf0: torch.Tensor, Z: torch.Tensor) -> torch.Tensor:
        r = hf0 + torch.einsum("i,...ib->...b", torch.tensor(RADAU_E, **kw), Z)
        return torch.linalg.lu_solve(lu_r, piv_r, r.unsqueeze(-1)).squeeze(-1)

    return RadauNewtonSolver(solve, error_estimate)


#: Names accepted by the simulator: explicit RK4, ROS2 with the full Jacobian, ROS2 as a
#: W-method with each follower's own Jacobian block ("ros2w"), the exponential
#: Rosenbrock-Euler method on the same blocks ("exp2") and Radau IIA on them ("radau5");
#: see ``TeamSimulator``.
INTEGRATORS = ("rk4", "ros2", "ros2w", "exp2", "radau5")
