"""Communication graph of the team and the containment error of eqs. (5)-(6).

Conventions
-----------
* ``A`` is the ``(n_f, n_f)`` weighted adjacency matrix among the followers, the paper's
  ``A_f = [a_ij]``: ``A[i, j] > 0`` means follower ``i`` *receives* from follower ``j``
  (information flows ``j -> i``), as in ``e_pi = sum_j a_ij (p_fj - p_fi)``.
* ``pinning`` is the ``(n_f, n_l)`` matrix of leader->follower weights: ``pinning[i, v]``
  is the weight with which follower ``i`` receives leader ``v``.

Deviation from the paper (``docs/paper-deviations.md``, D13): the paper's ``rho_i^v`` is
defined as a *path* indicator ("1 if a path from leader v to follower i exists") but is used
as an edge weight in (5) and (7). With "each leader has access to all followers" every
``rho`` is 1 and every follower's observer converges to the same point. We use direct
leader->follower pinning weights instead: ``W_v = diag(pinning[:, v])`` and
``W_bar = sum_v W_v = diag(pinning.sum(1))``.

Matrices: ``L_f = diag(A 1) - A`` (Laplacian, zero row sums), ``M = L_f + W_bar``. ``M``
is a nonsingular M-matrix exactly when every follower is reached by some leader,
directly or through follower edges, which the constructor checks.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable

import torch
from torch.func import jacfwd, vmap

from torchcontain.checks import (
    check_batches_broadcast,
    check_count,
    check_real,
    check_same_dtype_device,
)

__all__ = [
    "CommunicationGraph",
    "ObserverGainWarning",
    "lipschitz_estimate",
]


class ObserverGainWarning(UserWarning):
    """The observer gain ``varrho_l`` is below the sufficient bound of eq. (7).

    A warning and not an error because the bound is sufficient, not necessary: it comes
    from one Lyapunov certificate (one choice of ``Psi_f``) and a global Lipschitz
    constant, so a smaller gain may still make the observers converge.
    """


def _as_matrix(name: str, x, dtype: torch.dtype | None, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
        return x
    try:
        return torch.as_tensor(x, dtype=dtype or torch.float64, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(
            f"{name}: expected a tensor or array-like of numbers, got {type(x).__name__}"
        ) from exc


def _first_index(mask: torch.Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in torch.nonzero(mask)[0].tolist())


def _reachability(adj: torch.Tensor) -> torch.Tensor:
    """Boolean transitive-reflexive closure: ``R[i, k]`` iff ``k`` reaches ``i``.

    ``adj[i, k]`` means ``i`` receives from ``k``; repeated squaring, ``ceil(log2 n)``
    boolean matrix products.
    """
    n = adj.shape[0]
    R = adj | torch.eye(n, dtype=torch.bool, device=adj.device)
    steps = 1
    while steps < n:
        R = (R.to(torch.float32) @ R.to(torch.float32)) > 0
        steps *= 2
    return R


class CommunicationGraph:
    """Weighted directed follower graph with leader pinning weights.

    Parameters
    ----------
    A : torch.Tensor, shape (n_f, n_f)
        Follower adjacency, ``A[i, j] >= 0`` is the weight with which follower ``i``
        receives from follower ``j`` (dimensionless). Zero diagonal (no self-loops).
    pinning : torch.Tensor, shape (n_f, n_l)
        Leader pinning weights, ``pinning[i, v] >= 0`` is the weight with which follower
        ``i`` receives leader ``v`` (replaces the paper's path indicator ``rho_i^v``).
    require_strongly_connected : bool, default True
        Require the follower graph ``G_f`` to be strongly connected, as the paper
        assumes (Section II-C). The M-matrix construction of ``Psi_f`` below only needs
        every follower to be reached by a leader, so ``False`` is safe for the bound too.

    Raises
    ------
    TypeError
        Non-floating tensors, or ``A`` and ``pinning`` of different dtypes.
    ValueError
        Wrong shapes, NaN/Inf, a negative weight, a self-loop, a follower that no leader
        reaches, or (when required) a follower graph that is not strongly connected.

    Notes
    -----
    Array-likes that are not tensors are converted to float64 (on the device of the
    other argument when that one is a tensor). A leader with an all-zero pinning column
    is allowed: nobody hears it and the followers are contained in the hull of the
    other leaders (still inside the hull of all leaders).
    """

    def __init__(self, A, pinning, *, require_strongly_connected: bool = True):
        ref = A if isinstance(A, torch.Tensor) else pinning
        ref_dtype = ref.dtype if isinstance(ref, torch.Tensor) and ref.is_floating_point() else None
        ref_device = ref.device if isinstance(ref, torch.Tensor) else None
        A = _as_matrix("A", A, ref_dtype, ref_device)
        pinning = _as_matrix("pinning", pinning, ref_dtype, ref_device)
        check_same_dtype_device("A, pinning", A, pinning)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 1:
            raise ValueError(
                f"A: expected a square (n_f, n_f) matrix with n_f >= 1, got shape {tuple(A.shape)}"
            )
        n_f = A.shape[0]
        if pinning.ndim != 2 or pinning.shape[0] != n_f or pinning.shape[1] < 1:
            raise ValueError(
                f"pinning: expected shape (n_f, n_l) = ({n_f}, n_l) with n_l >= 1, got shape "
                f"{tuple(pinning.shape)}"
            )
        for name, X in (("A", A), ("pinning", pinning)):
            bad = ~torch.isfinite(X)
            if bool(bad.any()):
                i, j = _first_index(bad)
                raise ValueError(
                    f"{name}: expected finite weights, found {name}[{i}, {j}] = {X[i, j].item()}"
                )
            neg = X < 0
            if bool(neg.any()):
                i, j = _first_index(neg)
                raise ValueError(
                    f"{name}: expected weights >= 0, found {name}[{i}, {j}] = {X[i, j].item()}"
                )
        diag = torch.diagonal(A)
        if bool((diag != 0).any()):
            i = int(torch.nonzero(diag != 0)[0, 0])
            raise ValueError(
                f"A: expected a zero diagonal (no self-loops), found A[{i}, {i}] = {A[i, i].item()}"
            )
        R = _reachability(A > 0)
        pinned = pinning.sum(1) > 0
        reached = (R & pinned.unsqueeze(0)).any(1)
        if not bool(reached.all()):
            lost = torch.nonzero(~reached).flatten().tolist()
            raise ValueError(
                f"pinning, A: follower(s) {lost} (0-based) are reached by no leader, "
                f"directly or through follower edges; expected every follower to be reached "
                f"(otherwise L_f + W_bar is singular and containment cannot be achieved)"
            )
        if require_strongly_connected and not bool(R.all()):
            i, k = _first_index(~R)
            raise ValueError(
                f"A: expected a strongly connected follower graph (the paper's assumption), "
                f"but follower {i} receives nothing from follower {k}, directly or "
                f"indirectly; pass require_strongly_connected=False to allow it"
            )
        self._A = A
        self._pinning = pinning
        self._require_sc = require_strongly_connected

    # ------------------------------------------------------------------ constructors
    @classmethod
    def ring(
        cls,
        n_f: int,
        pinning,
        *,
        weight: float = 1.0,
        bidirectional: bool = False,
        require_strongly_connected: bool = True,
    ) -> CommunicationGraph:
        """Directed ring: follower ``i`` receives from follower ``i - 1 (mod n_f)``.

        With ``bidirectional=True`` also from ``i + 1``. Dtype and device follow
        ``pinning`` (float64 for array-likes).
        """
        n_f = check_count("n_f", n_f)
        pinning = _as_matrix("pinning", pinning, None, None)
        A = torch.zeros(n_f, n_f, dtype=pinning.dtype, device=pinning.device)
        if n_f > 1:
            i = torch.arange(n_f, device=pinning.device)
            A[i, (i - 1) % n_f] = weight
            if bidirectional:
                A[i, (i + 1) % n_f] = weight
        return cls(A, pinning, require_strongly_connected=require_strongly_connected)

    @classmethod
    def complete(
        cls, n_f: int, pinning, *, weight: float = 1.0, require_strongly_connected: bool = True
    ) -> CommunicationGraph:
        """Complete graph: every follower receives from every other with ``weight``."""
        n_f = check_count("n_f", n_f)
        pinning = _as_matrix("pinning", pinning, None, None)
        eye = torch.eye(n_f, dtype=pinning.dtype, device=pinning.device)
        A = weight * (torch.ones_like(eye) - eye)
        return cls(A, pinning, require_strongly_connected=require_strongly_connected)

    def to(self, device=None, dtype: torch.dtype | None = None) -> CommunicationGraph:
        """A copy on ``device`` and/or in floating ``dtype`` (re-validated)."""
        return CommunicationGraph(
            self._A.to(device=device, dtype=dtype),
            self._pinning.to(device=device, dtype=dtype),
            require_strongly_connected=self._require_sc,
        )

    # ------------------------------------------------------------------ basic data
    @property
    def A(self) -> torch.Tensor:
        """Follower adjacency ``(n_f, n_f)``; ``A[i, j]``: weight of ``j -> i``."""
        return self._A

    @property
    def pinning(self) -> torch.Tensor:
        """Leader pinning weights ``(n_f, n_l)``; ``pinning[i, v]``: weight of ``v -> i``."""
        return self._pinning

    @property
    def n_f(self) -> int:
        return self._A.shape[0]

    @property
    def n_l(self) -> int:
        return self._pinning.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self._A.dtype

    @property
    def device(self) -> torch.device:
        return self._A.device

    def __repr__(self) -> str:
        return (
            f"CommunicationGraph(n_f={self.n_f}, n_l={self.n_l}, dtype={self.dtype}, "
            f"device={self.device})"
        )

    # ------------------------------------------------------------------ matrices
    @functools.cached_property
    def laplacian(self) -> torch.Tensor:
        """``L_f = diag(A 1) - A``, shape ``(n_f, n_f)``, zero row sums."""
        return torch.diag(self._A.sum(1)) - self._A

    @functools.cached_property
    def W_bar(self) -> torch.Tensor:
        """``W_bar = sum_v W_v = diag(pinning 1)``, shape ``(n_f, n_f)``."""
        return torch.diag(self._pinning.sum(1))

    @functools.cached_property
    def W(self) -> torch.Tensor:
        """Per-leader pinning matrices ``W_v = diag(pinning[:, v])``, shape ``(n_l, n_f, n_f)``."""
        return torch.diag_embed(self._pinning.T)

    @functools.cached_property
    def M(self) -> torch.Tensor:
        """``M = L_f + W_bar``, a nonsingular M-matrix (checked at construction)."""
        return self.laplacian + self.W_bar

    @functools.cached_property
    def psi(self) -> torch.Tensor:
        """Diagonal of ``Psi_f``: positive weights ``v_fi``, shape ``(n_f,)``, max 1.

        Construction (Berman & Plemmons, *Nonnegative Matrices in the Mathematical
        Sciences*, SIAM 1994, Ch. 6, Thm 2.3; used for cooperative control on digraphs
        by Qu, *Cooperative Control of Dynamical Systems*, Springer 2009, Sec. 4.3, and
        Zhang, Lewis & Qu, IEEE TIE 59(7), 2012): for the nonsingular M-matrix ``M`` let
        ``q = M^-1 1 > 0``, ``r = M^-T 1 > 0`` and ``Psi = diag(r / q)``. Then
        ``S = Psi M + M^T Psi`` is a symmetric Z-matrix and, since ``Psi q = r``,
        ``S q = Psi 1 + M^T r = r/q + 1 > 0`` with ``q > 0``; so ``S`` is a nonsingular
        M-matrix and, being symmetric, positive definite. Normalised to ``max = 1`` (the
        bound of eq. (7) is invariant to scaling ``Psi``).
        """
        ones = torch.ones(self.n_f, 1, dtype=self.dtype, device=self.device)
        q = torch.linalg.solve(self.M, ones).squeeze(-1)
        r = torch.linalg.solve(self.M.T, ones).squeeze(-1)
        psi = r / q
        return psi / psi.max()

    @functools.cached_property
    def Psi_f(self) -> torch.Tensor:
        """``Psi_f = diag(v_f1, ..., v_fn_f) > 0``, shape ``(n_f, n_f)`` (see :attr:`psi`)."""
        return torch.diag(self.psi)

    @functools.cached_property
    def Pi_f(self) -> torch.Tensor:
        """``Pi_f = (Psi_f M + M^T Psi_f) / 2``, symmetric positive definite (verified)."""
        return self.Pi_of(self.Psi_f)

    def Pi_of(self, Psi: torch.Tensor) -> torch.Tensor:
        """``(Psi M + M^T Psi) / 2`` for a given positive diagonal ``Psi``; raises if not > 0."""
        Psi = _check_Psi(Psi, self.n_f, self.dtype, self.device)
        Pi = 0.5 * (Psi @ self.M + self.M.T @ Psi)
        lam_min = torch.linalg.eigvalsh(Pi)[0]
        if not bool(lam_min > 0):
            raise ValueError(
                f"Psi: expected Psi M + M^T Psi > 0, found minimum eigenvalue of Pi "
                f"{lam_min.item():.3e}"
            )
        return Pi

    # ------------------------------------------------------------------ observer gain
    def observer_gain_lower_bound(self, lipschitz: float, Psi: torch.Tensor | None = None) -> float:
        """Sufficient observer gain of eq. (7): ``(chi_l + 0.5) max(v_f) / lambda_min(Pi_f)``.

        Parameters
        ----------
        lipschitz : float
            Lipschitz constant ``chi_l`` of the leader dynamics ``f_l`` (1/s), Euclidean
            norm (see :func:`lipschitz_estimate`).
        Psi : torch.Tensor, shape (n_f, n_f), optional
            Positive diagonal certificate; default :attr:`Psi_f`. The bound depends on this
            choice; the default is one valid certificate, not the minimiser.

        Returns
        -------
        float
            The bound on ``varrho_l`` (1/s).
        """
        chi = check_real("lipschitz", lipschitz, at_least=0, unit="1/s")
        if Psi is None:
            Psi, Pi = self.Psi_f, self.Pi_f
        else:
            Pi = self.Pi_of(Psi)
        lam_min = torch.linalg.eigvalsh(Pi)[0]
        return float((chi + 0.5) * torch.diagonal(Psi).max() / lam_min)

    def check_observer_gain(
        self, gain: float, lipschitz: float, Psi: torch.Tensor | None = None
    ) -> float:
        """Warn with :class:`ObserverGainWarning` when ``gain`` is below the eq. (7) bound.

        Raises ``ValueError`` for a non-positive or non-finite ``gain``. Returns the bound.
        """
        g = check_real("gain", gain, above=0, unit="1/s")
        bound = self.observer_gain_lower_bound(lipschitz, Psi)
        if g < bound:
            warnings.warn(
                f"gain: observer gain varrho_l = {g:.6g} is below the sufficient bound "
                f"{bound:.6g} of eq. (7) (Lipschitz constant {float(lipschitz):.6g}); the "
                f"observers may still converge, but convergence is not guaranteed",
                ObserverGainWarning,
                stacklevel=2,
            )
        return bound

    # ------------------------------------------------------------------ containment error
    def _check_positions(self, p_f: torch.Tensor, p_l: torch.Tensor) -> None:
        for name, p, n in (("p_f", p_f, self.n_f), ("p_l", p_l, self.n_l)):
            if not isinstance(p, torch.Tensor):
                raise TypeError(f"{name}: expected a torch.Tensor, got {type(p).__name__}")
            if p.ndim < 2 or p.shape[-2] != n:
                sym = "n_f" if name == "p_f" else "n_l"
                raise ValueError(
                    f"{name}: expected shape (..., {sym}, d) = (..., {n}, d), got {tuple(p.shape)}"
                )
            if p.dtype != self.dtype:
                raise TypeError(
                    f"{name}: expected dtype {self.dtype} (the graph's; use graph.to(...)), "
                    f"got {p.dtype}"
                )
            if p.device != self.device:
                raise ValueError(
                    f"{name}: expected device {self.device} (the graph's; use graph.to(...)), "
                    f"got {p.device}"
                )
        if p_f.shape[-1] != p_l.shape[-1]:
            raise ValueError(
                f"p_f, p_l: expected the same last dimension, got {tuple(p_f.shape)} and "
                f"{tuple(p_l.shape)}"
            )
        check_batches_broadcast("p_f, p_l", p_f, p_l)

    def containment_error(self, p_f: torch.Tensor, p_l: torch.Tensor) -> torch.Tensor:
        """Local containment errors of eq. (5).

        ``e_pi = sum_j a_ij (p_fj - p_fi) + sum_v pinning[i, v] (p_lv - p_fi)``
        ``= (pinning p_l - M p_f)_i``.

        Parameters
        ----------
        p_f : torch.Tensor, shape (..., n_f, d)
            Follower positions (m); ``d = 3`` for positions, but any ``d`` works (e.g.
            the 6-dim observer states for the local estimation error ``eps_oi``).
        p_l : torch.Tensor, shape (..., n_l, d)
            Leader positions (m). Leading dimensions broadcast.

        Returns
        -------
        torch.Tensor, shape (..., n_f, d)
        """
        self._check_positions(p_f, p_l)
        return self._pinning @ p_l - self.M @ p_f

    def containment_error_compact(self, p_f: torch.Tensor, p_l: torch.Tensor) -> torch.Tensor:
        """Eq. (6) with Kronecker products, as printed up to two corrections.

        ``e_p = -sum_v (Phi_v ⊗ I_d) (p_bar_f - p_tilde_lv)`` with
        ``p_bar_f = vec(p_f)`` (``3 n_f``-stacked), ``p_tilde_lv = 1_{n_f} ⊗ p_lv``
        (printed as ``1_{n_l} ⊗ p_lv``, which has the wrong length; P7 of
        ``docs/paper-deviations.md``) and
        ``Phi_v = (1/n_l) L_f + W_v``. The paper prints ``(1/n_f) L_f``; summing over the
        ``n_l`` leaders, the Laplacian terms give ``(n_l * c) L_f p_bar_f`` (the
        ``L_f 1 = 0`` part vanishes), so (6) equals (5) only for ``c = 1/n_l`` (the printed
        factor is right only when ``n_f = n_l``; the paper has 4 and 5).

        A reference form (it builds ``(n_f d) x (n_f d)`` Kronecker matrices); use
        :meth:`containment_error` for computation. Same arguments and result shape.
        """
        return self._compact(p_f, p_l, 1.0 / self.n_l)

    def _compact(self, p_f: torch.Tensor, p_l: torch.Tensor, c: float) -> torch.Tensor:
        self._check_positions(p_f, p_l)
        d = p_f.shape[-1]
        batch = torch.broadcast_shapes(p_f.shape[:-2], p_l.shape[:-2])
        eye_d = torch.eye(d, dtype=self.dtype, device=self.device)
        ones = torch.ones(self.n_f, 1, dtype=self.dtype, device=self.device)
        p_bar = p_f.expand(batch + p_f.shape[-2:]).reshape(batch + (self.n_f * d,))
        e = torch.zeros_like(p_bar)
        for v in range(self.n_l):
            Phi_v = c * self.laplacian + self.W[v]
            p_tilde = torch.kron(ones, p_l[..., v, :].unsqueeze(-1)).squeeze(-1)
            e = e - (torch.kron(Phi_v, eye_d) @ (p_bar - p_tilde).unsqueeze(-1)).squeeze(-1)
        return e.reshape(batch + (self.n_f, d))


def _check_Psi(Psi, n_f: int, dtype, device) -> torch.Tensor:
    if not isinstance(Psi, torch.Tensor):
        raise TypeError(f"Psi: expected a torch.Tensor, got {type(Psi).__name__}")
    if Psi.shape != (n_f, n_f):
        raise ValueError(f"Psi: expected shape ({n_f}, {n_f}), got {tuple(Psi.shape)}")
    Psi = Psi.to(dtype=dtype, device=device)
    off = Psi - torch.diag(torch.diagonal(Psi))
    if bool((off != 0).any()) or not bool((torch.diagonal(Psi) > 0).all()):
        raise ValueError("Psi: expected a diagonal matrix with positive diagonal")
    return Psi


def lipschitz_estimate(f: Callable[[torch.Tensor], torch.Tensor], samples: torch.Tensor) -> float:
    """Largest spectral norm of the Jacobian of ``f`` over sample points.

    Parameters
    ----------
    f : callable
        ``f(z) -> dz/dt`` for a single state ``z`` of shape ``(n,)`` returning ``(m,)``;
        it must be composable with :func:`torch.func.vmap` and :func:`torch.func.jacfwd`
        (functions written on ``z[..., k]`` like the paper's ``f_l`` are).
    samples : torch.Tensor, shape (N, n)
        Points at which the Jacobian is evaluated.

    Returns
    -------
    float
        ``max_k ||df/dz(samples[k])||_2``. This is a *lower* estimate of the global
        Lipschitz constant (exact when the sup of the Jacobian norm is attained at a
        sample); use an analytic constant where one is known.
    """
    if not isinstance(samples, torch.Tensor) or not samples.is_floating_point():
        raise TypeError("samples: expected a floating-point torch.Tensor of shape (N, n)")
    if samples.ndim != 2 or samples.shape[0] < 1:
        raise ValueError(f"samples: expected shape (N, n) with N >= 1, got {tuple(samples.shape)}")
    J = vmap(jacfwd(f))(samples)
    if J.ndim != 3 or J.shape[0] != samples.shape[0]:
        raise ValueError(
            f"f: expected f to map a state of shape (n,) to a vector (m,), got a Jacobian "
            f"of shape {tuple(J.shape[1:])} per sample"
        )
    return float(torch.linalg.matrix_norm(J, ord=2).max())
