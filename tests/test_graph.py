"""Communication graph: checks, Laplacian, eqs. (5)-(6), Psi_f / Pi_f and the gain bound."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg
import torch

from torchcontain.sim.graph import CommunicationGraph, ObserverGainWarning, lipschitz_estimate
from torchcontain.sim.hull import hull_distance

F64 = torch.float64


def paper_f_l(z: torch.Tensor) -> torch.Tensor:
    return torch.stack(
        [
            z[..., 3],
            z[..., 4],
            z[..., 5],
            5 * torch.sin(0.8 * z[..., 1]),
            0.5 * torch.cos(0.8 * z[..., 0]),
            0 * z[..., 0],
        ],
        -1,
    )


def random_graph(rng: np.random.Generator, n_f: int, n_l: int, strongly_connected=True):
    """Random weighted digraph (a directed ring plus random edges when strongly connected)
    and sparse random pinning with at least one pinned follower."""
    A = rng.uniform(0.1, 3.0, (n_f, n_f)) * (rng.uniform(size=(n_f, n_f)) < 0.4)
    if strongly_connected and n_f > 1:
        i = np.arange(n_f)
        A[i, (i - 1) % n_f] = rng.uniform(0.1, 3.0, n_f)
    np.fill_diagonal(A, 0.0)
    pin = rng.uniform(0.1, 2.0, (n_f, n_l)) * (rng.uniform(size=(n_f, n_l)) < 0.35)
    pin[rng.integers(n_f), rng.integers(n_l)] = 1.0
    if not strongly_connected:  # make sure every follower hears a leader directly
        pin[:, 0] = np.maximum(pin[:, 0], 0.5)
    return torch.from_numpy(A), torch.from_numpy(pin)


def test_laplacian_W_bar_M_against_definitions():
    rng = np.random.default_rng(0)
    A, pin = random_graph(rng, 6, 3)
    g = CommunicationGraph(A, pin)
    L = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            L[i, j] = -A[i, j].item() if i != j else A[i].sum().item()
    np.testing.assert_allclose(g.laplacian.numpy(), L, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.laplacian.sum(1).numpy(), 0.0, atol=1e-14)
    np.testing.assert_allclose(g.W_bar.numpy(), np.diag(pin.sum(1).numpy()), rtol=0, atol=0)
    np.testing.assert_allclose(g.W.sum(0).numpy(), g.W_bar.numpy(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.M.numpy(), L + np.diag(pin.sum(1).numpy()), rtol=0, atol=1e-15)


def test_containment_error_matches_eq5_loops():
    rng = np.random.default_rng(1)
    A, pin = random_graph(rng, 4, 5)
    g = CommunicationGraph(A, pin)
    p_f = torch.from_numpy(rng.normal(size=(4, 3)))
    p_l = torch.from_numpy(rng.normal(size=(5, 3)))
    e = np.zeros((4, 3))
    for i in range(4):
        for j in range(4):
            e[i] += A[i, j].item() * (p_f[j] - p_f[i]).numpy()
        for v in range(5):
            e[i] += pin[i, v].item() * (p_l[v] - p_f[i]).numpy()
    np.testing.assert_allclose(g.containment_error(p_f, p_l).numpy(), e, rtol=0, atol=1e-13)


@pytest.mark.parametrize("seed", range(8))
def test_eq5_equals_compact_eq6(seed):
    rng = np.random.default_rng(10 + seed)
    n_f, n_l = int(rng.integers(1, 8)), int(rng.integers(1, 7))
    A, pin = random_graph(rng, n_f, n_l, strongly_connected=bool(seed % 2))
    g = CommunicationGraph(A, pin, require_strongly_connected=False)
    p_f = torch.from_numpy(rng.normal(size=(2, 3, n_f, 3)))
    p_l = torch.from_numpy(rng.normal(size=(2, 3, n_l, 3)))
    e5 = g.containment_error(p_f, p_l)
    e6 = g.containment_error_compact(p_f, p_l)
    assert e5.shape == e6.shape == (2, 3, n_f, 3)
    torch.testing.assert_close(e6, e5, rtol=0, atol=1e-12)


def test_printed_phi_factor_is_wrong_unless_n_f_equals_n_l():
    rng = np.random.default_rng(3)
    for n_f, n_l, equal in ((4, 5, False), (3, 3, True)):
        A, pin = random_graph(rng, n_f, n_l)
        g = CommunicationGraph(A, pin)
        p_f = torch.from_numpy(rng.normal(size=(n_f, 3)))
        p_l = torch.from_numpy(rng.normal(size=(n_l, 3)))
        printed = g._compact(p_f, p_l, 1.0 / n_f)  # Phi_v = (1/n_f) L_f + W_v as printed
        diff = (printed - g.containment_error(p_f, p_l)).abs().max().item()
        assert (diff < 1e-12) == equal, diff


def test_equilibrium_is_inside_leader_hull():
    # e_p = 0  <=>  p_f = M^-1 pinning p_l, a row-stochastic nonnegative combination.
    rng = np.random.default_rng(4)
    A, pin = random_graph(rng, 4, 5)
    g = CommunicationGraph(A, pin)
    Gam = torch.linalg.solve(g.M, g.pinning)
    assert (Gam >= -1e-15).all()
    torch.testing.assert_close(Gam.sum(1), torch.ones(4, dtype=F64), rtol=0, atol=1e-14)
    p_l = torch.from_numpy(rng.normal(size=(7, 5, 3)))
    p_f = Gam @ p_l
    e = g.containment_error(p_f, p_l)
    torch.testing.assert_close(e, torch.zeros_like(p_f), rtol=0, atol=1e-13)
    assert hull_distance(p_f, p_l).max() < 1e-12
    # Batches that do not broadcast once failed inside the matmul with torch's wording.
    for f in (g.containment_error, g.containment_error_compact):
        with pytest.raises(
            ValueError, match=r"^p_f, p_l: leading \(batch\) dimensions do not broadcast: p_f \(2,"
        ):
            f(p_f[:2], p_l[:3])


@pytest.mark.parametrize("seed", range(10))
def test_Psi_Pi_positive_definite_and_bound(seed):
    rng = np.random.default_rng(20 + seed)
    n_f, n_l = int(rng.integers(1, 9)), int(rng.integers(1, 6))
    A, pin = random_graph(rng, n_f, n_l, strongly_connected=bool(seed % 2))
    g = CommunicationGraph(A, pin, require_strongly_connected=False)
    psi = g.psi.numpy()
    assert np.all(psi > 0) and psi.max() == 1.0
    M = g.M.numpy()
    Pi = 0.5 * (np.diag(psi) @ M + M.T @ np.diag(psi))
    np.testing.assert_allclose(g.Pi_f.numpy(), Pi, rtol=0, atol=1e-14)
    lam = scipy.linalg.eigh(Pi, eigvals_only=True)
    assert lam[0] > 0
    chi = 4.0
    np.testing.assert_allclose(
        g.observer_gain_lower_bound(chi), (chi + 0.5) * psi.max() / lam[0], rtol=1e-12
    )
    # The bound is invariant to scaling Psi.
    np.testing.assert_allclose(
        g.observer_gain_lower_bound(chi, Psi=7.0 * g.Psi_f),
        g.observer_gain_lower_bound(chi),
        rtol=1e-12,
    )


def test_identity_Psi_can_fail_where_construction_works():
    # Heavy edge 0 -> 1, only follower 0 pinned: M + M^T is indefinite.
    A = torch.tensor([[0.0, 1.0], [10.0, 0.0]], dtype=F64)
    pin = torch.tensor([[1.0], [0.0]], dtype=F64)
    g = CommunicationGraph(A, pin)
    assert torch.linalg.eigvalsh(g.M + g.M.T)[0] < 0
    with pytest.raises(ValueError, match="Psi: expected Psi M \\+ M\\^T Psi > 0"):
        g.observer_gain_lower_bound(4.0, Psi=torch.eye(2, dtype=F64))
    assert torch.linalg.eigvalsh(g.Pi_f)[0] > 0
    with pytest.raises(ValueError, match="Psi: expected a diagonal matrix"):
        g.Pi_of(torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=F64))


def test_check_observer_gain_warns_below_bound():
    pin = torch.eye(4, 5, dtype=F64) + torch.eye(5, dtype=F64)[1:]  # follower i hears i, i+1
    g = CommunicationGraph.ring(4, pin)
    bound = g.observer_gain_lower_bound(4.0)
    with pytest.warns(ObserverGainWarning, match="below the sufficient bound"):
        assert g.check_observer_gain(0.5 * bound, 4.0) == bound
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g.check_observer_gain(1.01 * bound, 4.0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"^gain: expected a finite number > 0 \[1/s\]"):
            g.check_observer_gain(bad, 4.0)
    # float() once read "50" as 50 and True as 1.
    for bad in ("50", True):
        with pytest.raises(TypeError, match=r"^gain: expected a finite number > 0 \[1/s\], got"):
            g.check_observer_gain(bad, 4.0)
        with pytest.raises(TypeError, match=r"^lipschitz: expected a finite number >= 0"):
            g.observer_gain_lower_bound(bad)
    with pytest.raises(ValueError, match=r"^lipschitz: expected a finite number >= 0 \[1/s\]"):
        g.observer_gain_lower_bound(-1.0)
    assert g.check_observer_gain(np.float32(1.01 * bound), torch.tensor(4.0)) == bound


def test_lipschitz_estimate_paper_f_l():
    # Jacobian = [[0, I], [D, 0]], D = [[0, 4 cos(0.8 y), 0], [-0.4 sin(0.8 x), 0, 0], 0]:
    # singular values {1, 1, 1, |4 cos(0.8 y)|, |0.4 sin(0.8 x)|, 0}; sup = 4 at y = 0.
    g = torch.Generator().manual_seed(0)
    samples = 10.0 * torch.randn(2000, 6, dtype=F64, generator=g)
    est = lipschitz_estimate(paper_f_l, samples)
    exact_at_samples = max(1.0, (4 * torch.cos(0.8 * samples[:, 1])).abs().max().item())
    assert abs(est - exact_at_samples) < 1e-12
    assert 3.99 < est <= 4.0
    samples[0, 1] = 0.0  # attains the sup
    assert abs(lipschitz_estimate(paper_f_l, samples) - 4.0) < 1e-14
    with pytest.raises(ValueError, match="samples: expected shape"):
        lipschitz_estimate(paper_f_l, samples[0])


def test_ring_and_complete():
    pin = torch.zeros(4, 2, dtype=torch.float32)
    pin[0, 0] = pin[2, 1] = 1.0
    g = CommunicationGraph.ring(4, pin, weight=2.0)
    assert g.dtype == torch.float32
    expected = torch.zeros(4, 4)
    for i in range(4):
        expected[i, (i - 1) % 4] = 2.0
    torch.testing.assert_close(g.A, expected, rtol=0, atol=0)
    gb = CommunicationGraph.ring(4, pin, bidirectional=True)
    torch.testing.assert_close(gb.A, gb.A.T, rtol=0, atol=0)
    gc = CommunicationGraph.complete(3, torch.ones(3, 1, dtype=F64))
    torch.testing.assert_close(gc.A, torch.ones(3, 3, dtype=F64) - torch.eye(3, dtype=F64))
    g1 = CommunicationGraph.ring(1, torch.ones(1, 2, dtype=F64))
    assert g1.A.shape == (1, 1) and g1.A.item() == 0.0
    with pytest.raises(ValueError, match="n_f: expected an integer >= 1"):
        CommunicationGraph.ring(0, torch.ones(1, 1))


def test_dtype_device_preserved_and_to():
    rng = np.random.default_rng(5)
    A, pin = random_graph(rng, 4, 5)
    g = CommunicationGraph(A, pin)
    g32 = g.to(dtype=torch.float32)
    assert g32.A.dtype == g32.pinning.dtype == g32.M.dtype == g32.Pi_f.dtype == torch.float32
    p_f = torch.randn(3, 4, 3)
    p_l = torch.randn(3, 5, 3)
    e = g32.containment_error(p_f, p_l)
    assert e.dtype == torch.float32
    torch.testing.assert_close(
        e.double(), g.containment_error(p_f.double(), p_l.double()), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(TypeError, match="p_f: expected dtype torch.float64"):
        g.containment_error(p_f, p_l.double())
    if torch.cuda.is_available():
        gc = g.to("cuda")
        assert gc.containment_error(p_f.double().cuda(), p_l.double().cuda()).is_cuda


@pytest.mark.parametrize(
    "A, pin, exc, match",
    [
        (torch.zeros(3, 2), torch.ones(3, 1), ValueError, r"A: expected a square \(n_f, n_f\)"),
        (
            torch.zeros(3, 3),
            torch.ones(2, 1),
            ValueError,
            r"pinning: expected shape \(n_f, n_l\) = \(3, n_l\)",
        ),
        (torch.zeros(3, 3), torch.ones(3, 0), ValueError, r"pinning: expected shape"),
        (
            torch.tensor([[0.0, float("nan")], [1.0, 0.0]]),
            torch.ones(2, 1),
            ValueError,
            r"A: expected finite weights, found A\[0, 1\] = nan",
        ),
        (
            torch.zeros(2, 2),
            torch.tensor([[1.0], [float("inf")]]),
            ValueError,
            r"pinning: expected finite weights, found pinning\[1, 0\] = inf",
        ),
        (
            torch.tensor([[0.0, 1.0], [-0.5, 0.0]]),
            torch.ones(2, 1),
            ValueError,
            r"A: expected weights >= 0, found A\[1, 0\] = -0.5",
        ),
        (
            torch.tensor([[0.0, 1.0], [1.0, 0.0]]),
            torch.tensor([[1.0], [-2.0]]),
            ValueError,
            r"pinning: expected weights >= 0, found pinning\[1, 0\] = -2",
        ),
        (
            torch.tensor([[0.0, 1.0], [1.0, 0.3]]),
            torch.ones(2, 1),
            ValueError,
            r"A: expected a zero diagonal \(no self-loops\), found A\[1, 1\] = 0.3",
        ),
        (
            torch.tensor([[0.0, 1.0], [1.0, 0.0]]),
            torch.zeros(2, 1),
            ValueError,
            r"follower\(s\) \[0, 1\] \(0-based\) are reached by no leader",
        ),
        (
            torch.zeros(2, 2, dtype=torch.int64),
            torch.ones(2, 1),
            TypeError,
            r"A: expected a floating-point tensor",
        ),
        (
            torch.zeros(2, 2, dtype=F64),
            torch.ones(2, 1),
            TypeError,
            r"A, pinning: expected the same dtype",
        ),
    ],
)
def test_bad_graphs(A, pin, exc, match):
    with pytest.raises(exc, match=match):
        CommunicationGraph(A, pin, require_strongly_connected=False)


def test_unreached_through_edges_and_strong_connectivity():
    # 0 -> 1 -> 2 chain (i receives from i-1); leader pins follower 0: all reached, not SC.
    A = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]], dtype=F64)
    pin = torch.tensor([[1.0], [0.0], [0.0]], dtype=F64)
    with pytest.raises(ValueError, match="A: expected a strongly connected follower graph"):
        CommunicationGraph(A, pin)
    g = CommunicationGraph(A, pin, require_strongly_connected=False)
    assert torch.linalg.eigvalsh(g.Pi_f)[0] > 0
    # Pinning the tail instead: followers 0 and 1 hear nobody.
    with pytest.raises(ValueError, match=r"follower\(s\) \[0, 1\] \(0-based\)"):
        CommunicationGraph(
            A, torch.tensor([[0.0], [0.0], [1.0]], dtype=F64), require_strongly_connected=False
        )
    # Array-likes are converted to float64.
    g2 = CommunicationGraph([[0, 1], [1, 0]], [[1, 0], [0, 1]])
    assert g2.dtype == F64 and g2.n_f == 2 and g2.n_l == 2
