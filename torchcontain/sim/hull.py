"""Distance to the convex hull of a finite point set (the containment metric).

The containment objective of the paper is ``dist(p_fi, Co({p_lv}))``, the Euclidean
distance of each follower to the convex hull of the leaders' positions (Section II-A).
This module computes it exactly and batched.

Algorithm (exact enumeration of simplicial faces)
-------------------------------------------------
Let ``x`` be a point and ``y*`` its projection onto ``Co(V)``. By Caratheodory's theorem
``y*`` lies in the relative interior of a simplex ``conv(S)`` spanned by an affinely
independent subset ``S`` of at most ``d + 1`` vertices (at most ``d`` when ``x`` is
outside). Because ``y*`` is interior to ``conv(S)`` relative to ``aff(S)``, it is also
the orthogonal projection of ``x`` onto the affine hull ``aff(S)``. Hence:

1. for every vertex subset ``S`` with ``1 <= |S| <= min(n_v, d + 1)`` project ``x`` onto
   ``aff(S)`` and express the projection in barycentric coordinates ``lambda``;
2. clamp ``lambda`` at 0 and renormalise, which turns every candidate into a genuine
   point of ``Co(V)``, so every candidate distance is an upper bound of the true one
   (no feasibility tolerance is needed);
3. the true projection is among the candidates (for the subset ``S`` above the clamp is
   a no-op up to rounding), so the minimum over candidates is the exact distance.

Subsets of size ``d + 1`` span the whole space: their "projection" is ``x`` itself and the
candidate distance is 0 exactly when ``x`` is inside that simplex. Affinely dependent
subsets (repeated, collinear or coplanar vertices) are handled by a rank-revealing
modified Gram-Schmidt with re-orthogonalisation: a dependent edge vector is dropped (its
barycentric coordinate set to 0), which still yields a valid point of ``aff(S)``; the
optimum is then provided by an affinely independent sub-subset anyway.

Everything is elementwise torch arithmetic over index tensors of the subsets (built once
per ``(n_v, size)`` with :func:`itertools.combinations`), with Python loops only over the
subset size and the ``<= d`` Gram-Schmidt columns, never over batch elements. Batched
LAPACK calls (``torch.linalg.pinv``/``qr``) on thousands of 3x3 matrices were measured
several times slower on CPU, hence the hand-written orthogonalisation.

Cost: ``sum_{s=1}^{min(n_v, d+1)} C(n_v, s)`` candidates per point -- 30 for the paper's
5 leaders in 3-D, 162 for 8, 793 for 12 vertices. The method is meant for small vertex
sets (a team's leaders); it grows like ``n_v^(d+1)``. A batched active-set NNLS would
scale better in ``n_v`` but needs data-dependent iteration counts per element (host
synchronisation or a fixed iteration cap that breaks exactness).
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import torch

from torchcontain.checks import check_batches_broadcast, check_same_dtype_device

__all__ = ["HullProjection", "hull_distance", "hull_projection"]


class HullProjection(NamedTuple):
    """Result of :func:`hull_projection`.

    Attributes
    ----------
    distance : torch.Tensor, shape (..., n_p)
        Euclidean distance of each point to the convex hull (units of the inputs, m for
        positions).
    closest : torch.Tensor, shape (..., n_p, d)
        The closest point of the hull to each point (equal to the point when inside).
    weights : torch.Tensor, shape (..., n_p, n_v)
        Barycentric weights of ``closest``: ``weights >= 0``, ``weights.sum(-1) == 1`` and
        ``closest == weights @ vertices``. Non-zero on at most ``d + 1`` vertices.
    """

    distance: torch.Tensor
    closest: torch.Tensor
    weights: torch.Tensor


@functools.lru_cache(maxsize=256)
def _combinations(n_v: int, size: int) -> tuple[tuple[int, ...], ...]:
    return tuple(itertools.combinations(range(n_v), size))


def _validate(points: torch.Tensor, vertices: torch.Tensor, check_finite: bool) -> None:
    for name, t in (("points", points), ("vertices", vertices)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
        if t.ndim < 2:
            raise ValueError(
                f"{name}: expected shape (..., n, d) with at least 2 dimensions, "
                f"got shape {tuple(t.shape)}"
            )
    check_same_dtype_device("points, vertices", points, vertices)
    if points.shape[-1] != vertices.shape[-1]:
        raise ValueError(
            f"points, vertices: expected the same last dimension d, got points "
            f"{tuple(points.shape)} and vertices {tuple(vertices.shape)}"
        )
    if points.shape[-1] < 1:
        raise ValueError(f"points: expected d >= 1, got shape {tuple(points.shape)}")
    if vertices.shape[-2] < 1:
        raise ValueError(
            f"vertices: expected at least one vertex (n_v >= 1), got shape {tuple(vertices.shape)}"
        )
    check_batches_broadcast("points, vertices", points, vertices)
    if check_finite:
        for name, t in (("points", points), ("vertices", vertices)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: expected finite values, found NaN or Inf")


def _affine_solver(E: torch.Tensor) -> torch.Tensor:
    """Least-squares operator of the edge matrix ``E``.

    ``E`` has shape ``(..., k, d)`` (k edge vectors ``v_s - v_0`` as rows). Returns ``P`` of
    shape ``(..., k, d)`` such that ``mu = P @ r`` gives coefficients with ``E^T mu`` the
    orthogonal projection of ``r`` onto ``span(E)``. Built by modified Gram-Schmidt,
    applied twice ("twice is enough", Giraud et al. 2005) for orthogonality at rounding
    level; edges whose remainder is negligible (dependent edges, repeated vertices) get a
    zero row in ``P`` (coefficient 0), which keeps the projection exact.
    """
    k = E.shape[-2]
    eps = torch.finfo(E.dtype).eps
    rtol = 64.0 * eps
    qs: list[torch.Tensor] = []  # orthonormal directions, (..., d) each (or zeros)
    R = E.new_zeros(E.shape[:-2] + (k, k))
    for j in range(k):
        w = E[..., j, :]
        scale = torch.linalg.vector_norm(w, dim=-1)
        for _ in range(2):  # re-orthogonalisation pass
            for i, q in enumerate(qs):
                c = (q * w).sum(-1)
                R[..., i, j] = R[..., i, j] + c
                w = w - c.unsqueeze(-1) * q
        nrm = torch.linalg.vector_norm(w, dim=-1)
        keep = nrm > rtol * scale
        safe = torch.where(keep, nrm, torch.ones_like(nrm))
        qs.append(torch.where(keep.unsqueeze(-1), w / safe.unsqueeze(-1), torch.zeros_like(w)))
        # Dropped column: R_jj = 1 and (Q^T r)_j = 0 give coefficient 0 below.
        R[..., j, j] = safe
    Qt = torch.stack(qs, dim=-2)  # (..., k, d)
    # Back substitution R P = Q^T, row by row from the bottom (k <= d is tiny).
    rows: list[torch.Tensor] = [None] * k  # type: ignore[list-item]
    for j in range(k - 1, -1, -1):
        acc = Qt[..., j, :]
        for l in range(j + 1, k):
            acc = acc - R[..., j, l].unsqueeze(-1) * rows[l]
        rows[j] = acc / R[..., j, j].unsqueeze(-1)
    return torch.stack(rows, dim=-2)


def _candidates(points: torch.Tensor, vertices: torch.Tensor):
    """Yield ``(dist, lam, idx)`` per subset size: candidate distances ``(..., n_p, C)``,
    clamped barycentric weights ``(..., n_p, C, s)`` and subset indices ``(C, s)``."""
    n_v, d = vertices.shape[-2], vertices.shape[-1]
    batch = torch.broadcast_shapes(points.shape[:-2], vertices.shape[:-2])
    x = points.unsqueeze(-2)  # (..., n_p, 1, d)
    for size in range(1, min(n_v, d + 1) + 1):
        idx = torch.tensor(_combinations(n_v, size), dtype=torch.long, device=vertices.device)
        VS = vertices[..., idx, :]  # (..., C, s, d)
        if size == 1:
            lam = x.new_ones(batch + (points.shape[-2], idx.shape[0], 1))
            y = VS[..., 0, :].unsqueeze(-3)  # (..., 1, C, d)
        else:
            C, k = idx.shape[0], size - 1
            v0 = VS[..., 0, :]  # (..., C, d)
            E = VS[..., 1:, :] - v0.unsqueeze(-2)  # (..., C, k, d)
            P = _affine_solver(E)  # (..., C, k, d)
            # mu = P (x - v0) for all subsets at once: one matmul over the stacked P rows.
            b = (P @ v0.unsqueeze(-1)).squeeze(-1)  # (..., C, k)
            Pf = P.reshape(P.shape[:-3] + (C * k, d))
            mu = (points @ Pf.mT).reshape(batch + (points.shape[-2], C, k)) - b.unsqueeze(-3)
            lam = torch.cat((1.0 - mu.sum(-1, keepdim=True), mu), dim=-1)
            # Clamp + renormalise: the candidate becomes a true hull point (sum >= 1 > 0).
            lam = lam.clamp_min(0.0)
            lam = lam / lam.sum(-1, keepdim=True)
            # y[p, c] = sum_s lam[p, c, s] VS[c, s]: batched over c as (c, p, s) @ (c, s, d).
            y = (lam.movedim(-2, -3) @ VS).movedim(-3, -2)
        dist = torch.linalg.vector_norm(x - y, dim=-1)
        yield dist, lam, idx


def hull_distance(
    points: torch.Tensor, vertices: torch.Tensor, *, check_finite: bool = True
) -> torch.Tensor:
    """Euclidean distance from each point to the convex hull of a vertex set.

    Parameters
    ----------
    points : torch.Tensor, shape (..., n_p, d)
        Query points (e.g. follower positions, m).
    vertices : torch.Tensor, shape (..., n_v, d)
        Vertex set whose convex hull is measured (e.g. leader positions, m). Any
        configuration is allowed: repeated, collinear or coplanar vertices, ``n_v = 1``.
    check_finite : bool, default True
        Raise on NaN/Inf in the inputs (costs one device synchronisation).

    Returns
    -------
    torch.Tensor, shape (..., n_p)
        ``dist(points[..., p, :], Co(vertices))``, 0 inside the hull (up to rounding,
        ~1e-15 in float64). The leading dimensions of ``points`` and ``vertices``
        broadcast. Same dtype and device as the inputs.

    Notes
    -----
    Exact enumeration of simplicial faces (module docstring): every candidate is a point
    of the hull, so the result never underestimates beyond rounding, and the true
    projection is always a candidate. Cost grows like ``n_v^(d+1)``; intended for small
    vertex sets. Differentiable almost everywhere (autograd through the selected
    candidate); outside the hull the gradient w.r.t. a point is the unit vector
    ``(x - closest) / distance``.
    """
    _validate(points, vertices, check_finite)
    best = None
    for dist, _, _ in _candidates(points, vertices):
        m = dist.amin(-1)
        best = m if best is None else torch.minimum(best, m)
    return best


def hull_projection(
    points: torch.Tensor, vertices: torch.Tensor, *, check_finite: bool = True
) -> HullProjection:
    """Closest point of the convex hull, its barycentric weights, and the distance.

    Parameters
    ----------
    points : torch.Tensor, shape (..., n_p, d)
        Query points.
    vertices : torch.Tensor, shape (..., n_v, d)
        Vertex set.
    check_finite : bool, default True
        Raise on NaN/Inf in the inputs.

    Returns
    -------
    HullProjection
        ``(distance (..., n_p), closest (..., n_p, d), weights (..., n_p, n_v))``. The
        projection onto a convex set is unique; the barycentric weights are one valid
        representation (unique only for affinely independent support).
    """
    _validate(points, vertices, check_finite)
    n_v = vertices.shape[-2]
    batch = torch.broadcast_shapes(points.shape[:-2], vertices.shape[:-2])
    n_p = points.shape[-2]
    best_d = None
    best_w = None
    for dist, lam, idx in _candidates(points, vertices):
        m, arg = dist.min(-1)  # (..., n_p)
        lam = lam.expand(batch + (n_p,) + lam.shape[-2:])
        sel = torch.gather(
            lam, -2, arg.unsqueeze(-1).unsqueeze(-1).expand(batch + (n_p, 1, lam.shape[-1]))
        ).squeeze(-2)  # (..., n_p, s)
        w = torch.zeros(batch + (n_p, n_v), dtype=points.dtype, device=points.device)
        w = w.scatter_add(-1, idx[arg], sel)  # idx[arg]: (..., n_p, s)
        if best_d is None:
            best_d, best_w = m, w
        else:
            better = m < best_d
            best_d = torch.where(better, m, best_d)
            best_w = torch.where(better.unsqueeze(-1), w, best_w)
    closest = best_w @ vertices.expand(batch + vertices.shape[-2:])
    return HullProjection(best_d, closest, best_w)
