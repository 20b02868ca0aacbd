"""Convex-hull distance: against scipy references, closed forms and optimality certificates."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import nnls
from scipy.spatial import ConvexHull

from torchcontain.sim.hull import hull_distance, hull_projection

F64 = torch.float64


def scipy_hull_distance(x: np.ndarray, V: np.ndarray) -> float:
    """Careful reference: Lawson-Hanson NNLS on the augmented system, polished.

    ``min ||V^T lam - x||`` s.t. ``lam >= 0, sum lam = 1`` is solved by scipy's NNLS with
    the equality appended as a heavily weighted row; its support ``S`` is then polished
    by an exact (SVD) least-squares projection of ``x`` onto ``aff(V_S)``, and the result
    is certified by the projection's variational inequality
    ``(x - y) . (v_j - y) <= 0`` for every vertex ``v_j``.
    """
    n_v = V.shape[0]
    big = 1e4 * (1.0 + np.abs(V).max() + np.abs(x).max())
    lam, _ = nnls(np.vstack([V.T, big * np.ones(n_v)]), np.append(x, big), maxiter=50 * n_v)
    S = lam > 1e-9 * lam.max()
    VS = V[S]
    v0 = VS[0]
    if VS.shape[0] > 1:
        E = (VS[1:] - v0).T
        mu = np.linalg.lstsq(E, x - v0, rcond=None)[0]
        y = v0 + E @ mu
    else:
        y = v0
    scale = 1.0 + np.abs(V).max() + np.abs(x).max()
    cert = ((x - y) * (V - y)).sum(-1).max()
    assert cert <= 1e-10 * scale**2, f"reference not certified: {cert}"
    return float(np.linalg.norm(x - y))


def certify(points: torch.Tensor, vertices: torch.Tensor, tol: float) -> None:
    """Optimality certificate of hull_projection, independent of any reference."""
    d, y, w = hull_projection(points, vertices)
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones_like(d), rtol=0, atol=1e-14)
    torch.testing.assert_close(w @ vertices, y, rtol=0, atol=tol)
    torch.testing.assert_close(torch.linalg.vector_norm(points - y, dim=-1), d, rtol=0, atol=tol)
    # y is the projection iff (x - y) . (v_j - y) <= 0 for all vertices j.
    g = ((points - y).unsqueeze(-2) * (vertices.unsqueeze(-3) - y.unsqueeze(-2))).sum(-1)
    assert g.max() <= tol, f"variational inequality violated by {g.max()}"


def random_case(rng: np.random.Generator, n_v: int, d: int = 3, n_p: int = 12):
    V = rng.normal(size=(n_v, d))
    inside = rng.dirichlet(np.ones(n_v), size=n_p // 2) @ V
    outside = 2.5 * rng.normal(size=(n_p - n_p // 2, d))
    return np.vstack([inside, outside]), V


@pytest.mark.parametrize("n_v", range(1, 9))
def test_matches_scipy_random(n_v):
    rng = np.random.default_rng(100 + n_v)
    for _ in range(6):
        X, V = random_case(rng, n_v)
        ours = hull_distance(torch.from_numpy(X), torch.from_numpy(V)).numpy()
        ref = np.array([scipy_hull_distance(x, V) for x in X])
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
        certify(torch.from_numpy(X), torch.from_numpy(V), 1e-12)


@pytest.mark.parametrize(
    "kind", ["coplanar", "collinear", "repeated", "identical", "coplanar_square", "duplicated_hull"]
)
def test_degenerate_vertex_sets(kind):
    rng = np.random.default_rng(7)
    if kind == "coplanar":
        V = rng.normal(size=(6, 3))
        V[:, 2] = 0.3
    elif kind == "collinear":
        V = np.outer(rng.normal(size=5), [1.0, -2.0, 0.5]) + np.array([0.1, 0.2, 0.3])
    elif kind == "repeated":
        V = rng.normal(size=(4, 3))
        V = np.vstack([V, V[1], V[1], V[3]])
    elif kind == "identical":
        V = np.tile(rng.normal(size=(1, 3)), (5, 1))
    elif kind == "coplanar_square":  # four coplanar points: cospherical/cocircular ties
        V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]], float)
    else:  # a tetrahedron with its vertices listed twice
        V = rng.normal(size=(4, 3))
        V = np.vstack([V, V])
    X = np.vstack(
        [
            rng.dirichlet(np.ones(len(V)), size=6) @ V,  # inside (relative interior)
            2.0 * rng.normal(size=(10, 3)),  # anywhere
        ]
    )
    ours = hull_distance(torch.from_numpy(X), torch.from_numpy(V)).numpy()
    ref = np.array([scipy_hull_distance(x, V) for x in X])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    assert np.all(ours[:6] <= 1e-12)
    certify(torch.from_numpy(X), torch.from_numpy(V), 1e-12)


@pytest.mark.parametrize("flatten", [(2,), (1, 2)])
def test_nearly_degenerate_vertex_sets(flatten):
    # Slivers: nearly coplanar (z scaled by 1e-7) or nearly collinear (y, z by 1e-6).
    rng = np.random.default_rng(12)
    for _ in range(25):
        n_v = int(rng.integers(3, 9))
        V = rng.normal(size=(n_v, 3))
        V[:, list(flatten)] *= 1e-7 if len(flatten) == 1 else 1e-6
        X = np.vstack([rng.dirichlet(np.ones(n_v), size=3) @ V, 2 * rng.normal(size=(5, 3))])
        ours = hull_distance(torch.from_numpy(X), torch.from_numpy(V)).numpy()
        ref = np.array([scipy_hull_distance(x, V) for x in X])
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_unit_cube_closed_form():
    # Hull of the 8 cube corners is [0, 1]^3: distance = ||x - clip(x, 0, 1)||.
    V = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=F64)
    X = 3.0 * torch.randn(500, 3, dtype=F64, generator=torch.Generator().manual_seed(1)) + 0.5
    exact = torch.linalg.vector_norm(X - X.clamp(0.0, 1.0), dim=-1)
    torch.testing.assert_close(hull_distance(X, V), exact, rtol=0, atol=1e-12)
    certify(X, V, 1e-12)


def test_low_dimensions_closed_form():
    g = torch.Generator().manual_seed(2)
    # d = 1: hull of reals is [min, max].
    V1 = torch.randn(4, 6, 1, dtype=F64, generator=g)
    X1 = 3 * torch.randn(4, 9, 1, dtype=F64, generator=g)
    lo, hi = V1.amin(-2, keepdim=True), V1.amax(-2, keepdim=True)
    exact1 = (X1 - X1.clamp(lo, hi)).abs().squeeze(-1)
    torch.testing.assert_close(hull_distance(X1, V1), exact1, rtol=0, atol=1e-13)
    # d = 2: axis-aligned rectangle given by its corners plus interior points.
    V2 = torch.tensor([[-1, -2], [3, -2], [3, 1], [-1, 1], [0, 0], [2, 0.5]], dtype=F64)
    X2 = 4 * torch.randn(300, 2, dtype=F64, generator=g)
    lo2, hi2 = torch.tensor([-1.0, -2.0], dtype=F64), torch.tensor([3.0, 1.0], dtype=F64)
    exact2 = torch.linalg.vector_norm(X2 - torch.maximum(torch.minimum(X2, hi2), lo2), dim=-1)
    torch.testing.assert_close(hull_distance(X2, V2), exact2, rtol=0, atol=1e-12)


def test_single_vertex_and_two_vertices():
    g = torch.Generator().manual_seed(3)
    v = torch.randn(5, 1, 3, dtype=F64, generator=g)
    X = torch.randn(5, 7, 3, dtype=F64, generator=g)
    torch.testing.assert_close(
        hull_distance(X, v), torch.linalg.vector_norm(X - v, dim=-1), rtol=0, atol=1e-15
    )
    # Segment [a, b]: clamp the line parameter.
    ab = torch.randn(5, 2, 3, dtype=F64, generator=g)
    a, b = ab[:, :1], ab[:, 1:]
    t = ((X - a) * (b - a)).sum(-1, keepdim=True) / ((b - a) ** 2).sum(-1, keepdim=True)
    y = a + t.clamp(0, 1) * (b - a)
    torch.testing.assert_close(
        hull_distance(X, ab), torch.linalg.vector_norm(X - y, dim=-1), rtol=0, atol=1e-13
    )


def test_inside_agrees_with_qhull():
    rng = np.random.default_rng(11)
    V = rng.normal(size=(8, 3))
    X = 0.7 * rng.normal(size=(400, 3))
    hull = ConvexHull(V)
    # Qhull facet equations: n . x + c <= 0 inside. Skip points within 1e-9 of a facet.
    s = (X @ hull.equations[:, :3].T + hull.equations[:, 3]).max(-1)
    ours = hull_distance(torch.from_numpy(X), torch.from_numpy(V)).numpy()
    inside, outside = s < -1e-9, s > 1e-9
    assert inside.sum() > 20 and outside.sum() > 20
    assert np.all(ours[inside] <= 1e-12)
    # Outside a convex polytope the distance is at least the largest facet violation.
    assert np.all(ours[outside] >= s[outside] - 1e-12)


def test_batched_equals_individual_and_broadcast():
    g = torch.Generator().manual_seed(4)
    V = torch.randn(3, 4, 5, 3, dtype=F64, generator=g)
    X = 2 * torch.randn(3, 4, 6, 3, dtype=F64, generator=g)
    batched = hull_distance(X, V)
    assert batched.shape == (3, 4, 6)
    for i in range(3):
        for j in range(4):
            alone = hull_distance(X[i, j], V[i, j])
            torch.testing.assert_close(batched[i, j], alone, rtol=0, atol=1e-14)
    # One vertex set shared by a batch of point sets, and vice versa.
    shared = hull_distance(X, V[0, 0])
    torch.testing.assert_close(shared[1, 2], hull_distance(X[1, 2], V[0, 0]), rtol=0, atol=1e-14)
    proj = hull_projection(X[0, 0], V)
    assert proj.distance.shape == (3, 4, 6) and proj.weights.shape == (3, 4, 6, 5)
    torch.testing.assert_close(proj.distance, hull_distance(X[0, 0], V), rtol=0, atol=1e-14)


def test_projection_of_inside_point_is_itself():
    g = torch.Generator().manual_seed(5)
    V = torch.randn(10, 5, 3, dtype=F64, generator=g)
    lam = torch.from_numpy(np.random.default_rng(5).dirichlet(np.ones(5), size=(10, 4)))
    X = lam @ V
    d, y, _ = hull_projection(X, V)
    assert d.max() <= 1e-12
    torch.testing.assert_close(y, X, rtol=0, atol=1e-12)


def test_gradient_is_unit_direction_outside():
    # grad_x dist(x, C) = (x - P_C x) / dist for x outside a closed convex set C.
    g = torch.Generator().manual_seed(10)
    V = torch.randn(5, 3, dtype=F64, generator=g)
    X = (4.0 * torch.randn(20, 3, dtype=F64, generator=g)).requires_grad_()
    d = hull_distance(X, V)
    assert d.min() > 1e-3
    d.sum().backward()
    proj = hull_projection(X.detach(), V)
    expected = (X.detach() - proj.closest) / proj.distance.unsqueeze(-1)
    torch.testing.assert_close(X.grad, expected, rtol=0, atol=1e-12)


def test_float32_preserved_and_accurate():
    rng = np.random.default_rng(6)
    X, V = random_case(rng, 5, n_p=40)
    d32 = hull_distance(torch.from_numpy(X).float(), torch.from_numpy(V).float())
    assert d32.dtype == torch.float32
    ref = np.array([scipy_hull_distance(x, V) for x in X])
    np.testing.assert_allclose(d32.numpy(), ref, rtol=0, atol=2e-5)


def test_translation_and_scale_invariance():
    g = torch.Generator().manual_seed(8)
    V = torch.randn(6, 3, dtype=F64, generator=g)
    X = 2 * torch.randn(50, 3, dtype=F64, generator=g)
    base = hull_distance(X, V)
    shift = torch.tensor([100.0, -50.0, 20.0], dtype=F64)
    torch.testing.assert_close(hull_distance(X + shift, V + shift), base, rtol=0, atol=1e-11)
    torch.testing.assert_close(hull_distance(1e3 * X, 1e3 * V), 1e3 * base, rtol=1e-12, atol=1e-10)


def test_cuda_matches_cpu(cuda_device):
    g = torch.Generator().manual_seed(9)
    V = torch.randn(50, 5, 3, dtype=F64, generator=g)
    X = 2 * torch.randn(50, 4, 3, dtype=F64, generator=g)
    out = hull_distance(X.cuda(), V.cuda())
    assert out.device.type == "cuda"
    torch.testing.assert_close(out.cpu(), hull_distance(X, V), rtol=0, atol=1e-12)


def test_bad_input():
    V = torch.randn(5, 3, dtype=F64)
    X = torch.randn(4, 3, dtype=F64)
    with pytest.raises(ValueError, match="points, vertices: expected the same last dimension"):
        hull_distance(X[:, :2], V)
    with pytest.raises(ValueError, match="vertices: expected at least one vertex"):
        hull_distance(X, V[:0])
    with pytest.raises(ValueError, match="points: expected shape"):
        hull_distance(X[0], V)
    with pytest.raises(TypeError, match="points, vertices: expected the same dtype"):
        hull_distance(X.float(), V)
    with pytest.raises(TypeError, match="vertices: expected a floating-point tensor"):
        hull_distance(X, V.long())
    with pytest.raises(TypeError, match="points: expected a torch.Tensor"):
        hull_distance(X.numpy(), V)
    with pytest.raises(ValueError, match="leading .batch. dimensions do not broadcast"):
        hull_distance(torch.randn(2, 4, 3, dtype=F64), torch.randn(3, 5, 3, dtype=F64))
    Xn = X.clone()
    Xn[1, 2] = float("nan")
    with pytest.raises(ValueError, match="points: expected finite values"):
        hull_distance(Xn, V)
    Vi = V.clone()
    Vi[0, 0] = float("inf")
    with pytest.raises(ValueError, match="vertices: expected finite values"):
        hull_projection(X, Vi)
