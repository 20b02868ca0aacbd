"""Distributed containment observers, eq. (7).

Each follower ``i`` runs ``xi_i = [p_hat_r (3), v_hat_r (3)]`` with::

    eps_i  = sum_j A[i, j] (xi_j - xi_i) + sum_v pinning[i, v] (zeta_v - xi_i)
    xi_dot_i = f_l(xi_i) + gain * eps_i

``A[i, j] > 0`` means follower ``i`` receives follower ``j``'s observer state;
``pinning[i, v] > 0`` means it receives leader ``v``'s state. The paper writes the leader
term with the path indicators ``rho_i^v``; we use direct pinning weights (with every
``rho`` equal to 1 all observers would converge to the same point;
``docs/paper-deviations.md``, D13). Graph validation (connectivity, gain bound) is in
:mod:`torchcontain.sim.graph`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchcontain.checks import is_real

__all__ = ["OBSERVER_INITS", "coupling_matrix", "graph_tensors", "observer_error", "observer_rhs"]


#: How a scenario may start the observers (D4): at their own follower (distributed, the
#: default), at their containment target (centralised), or at the origin.
OBSERVER_INITS = ("follower", "target", "zero")


def graph_tensors(
    A, pinning=None, n_f: int | None = None, n_l: int | None = None, fn: str = "observer"
):
    """``(A, pinning)`` as tensors from tensors or from a graph object.

    ``A`` may be a tensor (then ``pinning`` is required) or any object with ``.A`` and
    ``.pinning`` attributes (e.g. :class:`torchcontain.sim.graph.CommunicationGraph`), in which
    case ``pinning`` must be None. Checks shapes ``(..., n_f, n_f)`` and ``(..., n_f, n_l)``
    and, if given, the expected ``n_f`` and ``n_l``.
    """
    if not torch.is_tensor(A) and hasattr(A, "A") and hasattr(A, "pinning"):
        if pinning is not None:
            raise ValueError(
                f"{fn}: pass either a graph object or the tensors (A, pinning), not both"
            )
        A, pinning = A.A, A.pinning
    for name, v in (("A", A), ("pinning", pinning)):
        if not torch.is_tensor(v):
            raise TypeError(
                f"{fn}: {name} must be a torch.Tensor (or pass a graph with .A and .pinning), "
                f"got {type(v).__name__}"
            )
        if v.ndim < 2:
            raise ValueError(f"{fn}: {name} must be a matrix, got shape {tuple(v.shape)}")
    if A.shape[-1] != A.shape[-2]:
        raise ValueError(f"{fn}: A must have shape (n_f, n_f), got {tuple(A.shape)}")
    if pinning.shape[-2] != A.shape[-1]:
        raise ValueError(
            f"{fn}: pinning must have shape (n_f, n_l) with n_f = {A.shape[-1]} (from A), "
            f"got {tuple(pinning.shape)}"
        )
    if n_f is not None and A.shape[-1] != n_f:
        raise ValueError(
            f"{fn}: A must be ({n_f}, {n_f}) for {n_f} followers, got {tuple(A.shape)}"
        )
    if n_l is not None and pinning.shape[-1] != n_l:
        raise ValueError(
            f"{fn}: pinning must be ({A.shape[-1]}, {n_l}) for {n_l} leaders, got {tuple(pinning.shape)}"
        )
    return A, pinning


def _error(xi, zeta, A, pinning, degree=None):
    # sum_j a_ij (xi_j - xi_i) = (A xi)_i - deg_i xi_i, same for the leader term. ``degree``
    # (W, n_f, 1): the full in-degree where A, pinning hold only the links that are up
    # (packet loss, :class:`~torchcontain.sim.links.LinkLoss`).
    deg = (A.sum(-1) + pinning.sum(-1)).unsqueeze(-1) if degree is None else degree
    return torch.matmul(A, xi) + torch.matmul(pinning, zeta) - deg * xi


def coupling_matrix(A, pinning=None, gain=1.0, degree=None) -> torch.Tensor:
    """``L (..., n_f, n_l + n_f)``: the observers' errors of eq. (7) as one product.

    For ``z = [zeta; xi] (W, n_l + n_f, 6)`` (the leaders first, as in the flat state),
    ``L z = gain eps`` ``(W, n_f, 6)``, so the leaders' and observers' rates are
    ``f_l(z)`` plus ``L z`` on the observers' rows: one evaluation of ``f_l`` and one product
    for the whole exogenous part (``L = gain [pinning, A - diag(degree)]``). The same sums as
    :func:`observer_error` in another order (equal up to rounding).

    Parameters
    ----------
    A, pinning
        As in :func:`observer_error` (``pinning`` None when ``A`` is a graph object); per-world
        ``(W, ., .)`` batches broadcast.
    gain : float
        Observer gain ``varrho_l`` [1/s].
    degree : torch.Tensor (..., n_f, 1), optional
        In-degree where ``A``, ``pinning`` hold only the links that are up (packet loss;
        default their row sums). The values held from lost packets are not in ``L``: add
        ``gain * held`` (:meth:`~torchcontain.sim.team_dynamics.TeamDynamics.observer_coupling`).
    """
    A, pinning = graph_tensors(A, pinning, fn="coupling_matrix")
    n_f, n_l = pinning.shape[-2:]
    if degree is None:
        deg = A.sum(-1) + pinning.sum(-1)
    elif degree.ndim < 2 or tuple(degree.shape[-2:]) != (n_f, 1):
        raise ValueError(
            f"coupling_matrix: degree must have shape (..., {n_f}, 1), got {tuple(degree.shape)}"
        )
    else:
        deg = degree.squeeze(-1)
    batch = torch.broadcast_shapes(A.shape[:-2], pinning.shape[:-2], deg.shape[:-1])
    own = A - torch.diag_embed(deg)
    return gain * torch.cat((pinning.expand(*batch, n_f, n_l), own.expand(*batch, n_f, n_f)), -1)


def _check_states(xi, zeta, fn):
    for name, v, rows in (("xi", xi, "n_f"), ("zeta", zeta, "n_l")):
        if not torch.is_tensor(v):
            raise TypeError(f"{fn}: {name} must be a torch.Tensor, got {type(v).__name__}")
        if v.ndim < 2 or v.shape[-1] != 6:
            raise ValueError(f"{fn}: {name} must have shape (W, {rows}, 6), got {tuple(v.shape)}")


def observer_error(
    xi: torch.Tensor, zeta: torch.Tensor, A, pinning=None, degree=None
) -> torch.Tensor:
    """Local estimation errors ``eps_i`` of eq. (7).

    Parameters
    ----------
    xi : torch.Tensor, shape (W, n_f, 6)
        Observer states ``[p_hat_r (m), v_hat_r (m/s)]``.
    zeta : torch.Tensor, shape (W, n_l, 6)
        Leader states ``[p (m), v (m/s)]``.
    A : torch.Tensor (n_f, n_f) or graph object
        Follower adjacency weights (or a graph with ``.A`` and ``.pinning``).
    pinning : torch.Tensor (n_f, n_l), optional
        Leader-to-follower weights (omit when ``A`` is a graph object).
    degree : torch.Tensor (W, n_f, 1), optional
        In-degree ``sum_j a_ij + sum_k w_ik`` when ``A``, ``pinning`` hold only the links that
        are up (default: their row sums).

    Returns
    -------
    torch.Tensor, shape (W, n_f, 6)
    """
    _check_states(xi, zeta, "observer_error")
    A, pinning = graph_tensors(A, pinning, xi.shape[-2], zeta.shape[-2], "observer_error")
    return _error(xi, zeta, A, pinning, degree)


def observer_rhs(
    xi: torch.Tensor,
    zeta: torch.Tensor,
    A,
    pinning,
    f_l: Callable[[torch.Tensor], torch.Tensor],
    gain: float | torch.Tensor,
) -> torch.Tensor:
    """Observer dynamics ``xi_dot = f_l(xi) + gain * eps``, eq. (7).

    Parameters
    ----------
    xi, zeta, A, pinning
        As in :func:`observer_error` (``pinning`` may be None when ``A`` is a graph).
    f_l : callable
        Leader dynamics ``(..., 6) -> (..., 6)``.
    gain : float or tensor broadcastable to (W, n_f, 1)
        Observer gain ``varrho_l`` [1/s], positive.

    Returns
    -------
    torch.Tensor, shape (W, n_f, 6)
        ``[v_hat_r, a_hat_r]`` rate of the observer states.
    """
    _check_states(xi, zeta, "observer_rhs")
    A, pinning = graph_tensors(A, pinning, xi.shape[-2], zeta.shape[-2], "observer_rhs")
    if not (is_real(gain) or isinstance(gain, torch.Tensor)):
        raise TypeError(
            f"observer_rhs: gain must be a number or a tensor, got {type(gain).__name__} {gain!r}"
        )
    if is_real(gain) and not (gain > 0 and gain != float("inf")):
        raise ValueError(f"observer_rhs: gain must be a finite positive number, got {gain!r}")
    return f_l(xi) + gain * _error(xi, zeta, A, pinning)
