"""Basis functions ``sigma`` of the approximators of eq. (19), batched over ``B`` learners
(the approximators are in :mod:`~torchcontain.irl.approximators`).

Every module here takes inputs of shape ``(B, ..., n_Z)`` -- the leading axis indexes the
learner (follower x world), any axes in between are samples -- and returns ``(B, ..., k)``.

Feature normalisation
---------------------
A feature module returns ``raw(Z) / divisor`` with a per-learner ``divisor`` buffer of shape
``(B, p)`` (or ``(1, p)`` before fitting) that :meth:`Features.fit` sets *from data* (the
recorded samples of the replay buffer, never from a model): for polynomial features the RMS
of every coordinate ``y_i`` gives ``divisor(y_i y_j) = rms_i rms_j``; for user features the
RMS of each feature. This keeps badly scaled channels (attitude: input gain
``b_Theta / J ~ 3.4e6``) well conditioned for gradient descent and MLPs. It changes the
meaning of the weights, so approximators refit through
:meth:`LinearApproximator.fit_normalization`, which rescales the weights so that the
represented function is unchanged; the divisors are buffers, saved in ``state_dict``.

Coordinates: :class:`PolynomialFeatures` works on ``y = T Z`` where ``coords`` gives ``T``
(identity, an index subset, or a matrix); :meth:`LinearApproximator.kernel` and
:meth:`LinearApproximator.gain` always return results in the *original* ``Z`` coordinates.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from torchcontain.checks import check_count

__all__ = ["CallableFeatures", "Features", "PolynomialFeatures"]


def _bcast(v: torch.Tensor, ndim: int) -> torch.Tensor:
    """(B, p) -> (B, 1, ..., 1, p), to broadcast against a (B, ..., p) tensor of ``ndim`` dims."""
    return v.reshape(v.shape[0], *([1] * (ndim - 2)), v.shape[-1])


def _check_input(name: str, Z: torch.Tensor, in_dim: int) -> None:
    if not isinstance(Z, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(Z).__name__}")
    if Z.ndim < 2 or Z.shape[-1] != in_dim:
        raise ValueError(f"{name}: expected shape (B, ..., {in_dim}), got {tuple(Z.shape)}")


class Features(nn.Module):
    """Base class: ``forward(Z) = raw(Z) / divisor`` with a data-fitted per-learner divisor.

    Subclasses implement :meth:`raw` (batch-agnostic, ``(..., n_Z) -> (..., p)``) and
    :meth:`_fit_divisor`. Attributes ``in_dim`` (``n_Z``) and ``n_features`` (``p``).
    """

    def __init__(self, in_dim: int, n_features: int):
        super().__init__()
        check_count("in_dim", in_dim)
        self.in_dim = int(in_dim)
        self.n_features = int(n_features)
        self.register_buffer("divisor", torch.ones(1, self.n_features, dtype=torch.float64))

    def raw(self, Z: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _fit_divisor(self, Z: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def feature_names(self) -> list[str]:
        return [f"f{k}" for k in range(self.n_features)]

    def same_as(self, other: Features) -> bool:
        """True if ``other`` computes exactly the same features (lets callers share work)."""
        return other is self

    def forward(self, Z: torch.Tensor) -> torch.Tensor:
        _check_input("Z", Z, self.in_dim)
        phi = self.raw(Z)
        div = self.divisor.to(phi.dtype)
        if div.shape[0] not in (1, Z.shape[0]):
            raise ValueError(
                f"Z: expected batch size {div.shape[0]} (the learners this basis was fitted for), "
                f"got {Z.shape[0]}"
            )
        return phi / _bcast(div, phi.ndim)

    @torch.no_grad()
    def fit(self, Z: torch.Tensor) -> Features:
        """Set the per-learner divisor from recorded samples ``Z`` of shape ``(B, ..., n_Z)``."""
        _check_input("Z", Z, self.in_dim)
        Zf = Z.reshape(Z.shape[0], -1, self.in_dim)
        div = self._fit_divisor(Zf)
        # Coordinates that never move carry no information; keep them unscaled (the least
        # squares will report the rank deficiency rather than dividing by zero here).
        div = torch.where(torch.isfinite(div) & (div > 0), div, torch.ones_like(div))
        self.divisor = div.to(Z.dtype)
        return self


class PolynomialFeatures(Features):
    """Monomials of degree <= 2 in chosen coordinates ``y = T Z``.

    Feature order: quadratic ``y_i y_j`` (``i <= j``, row-major upper triangle), then linear
    ``y_i``, then the constant 1.

    Parameters
    ----------
    in_dim : int
        ``n_Z``.
    quadratic, linear, constant : bool
        Which degrees to include (default: quadratic only, the LQ value ``Z^T P Z``).
    coords : None, sequence of int, or tensor (k, n_Z)
        ``None``: ``y = Z``; indices: ``y = Z[..., coords]``; a matrix: ``y = T Z`` (e.g. the
        tracking error ``[I, -I] [z; xi]`` of the augmented position channel).
    """

    def __init__(
        self,
        in_dim: int,
        *,
        quadratic: bool = True,
        linear: bool = False,
        constant: bool = False,
        coords: Sequence[int] | torch.Tensor | None = None,
    ):
        check_count("in_dim", in_dim)
        if coords is None:
            T = torch.eye(in_dim, dtype=torch.float64)
        elif isinstance(coords, torch.Tensor) and coords.ndim == 2:
            if coords.shape[1] != in_dim:
                raise ValueError(
                    f"coords: expected a matrix of shape (k, {in_dim}), got {tuple(coords.shape)}"
                )
            T = coords.detach().to(torch.float64).cpu()
        else:
            idx = [int(i) for i in coords]
            if not idx or any(not (0 <= i < in_dim) for i in idx) or len(set(idx)) != len(idx):
                raise ValueError(
                    f"coords: expected distinct indices in [0, {in_dim}), got {list(coords)}"
                )
            T = torch.eye(in_dim, dtype=torch.float64)[idx]
        k = T.shape[0]
        if not (quadratic or linear or constant):
            raise ValueError(
                "PolynomialFeatures: at least one of quadratic, linear, constant must be True"
            )
        n = (k * (k + 1) // 2 if quadratic else 0) + (k if linear else 0) + (1 if constant else 0)
        super().__init__(in_dim, n)
        self.k = k
        self.quadratic, self.linear, self.constant = bool(quadratic), bool(linear), bool(constant)
        self.register_buffer("T", T)
        self._identity = bool(k == in_dim and torch.equal(T, torch.eye(in_dim, dtype=T.dtype)))
        iu = torch.triu_indices(k, k)
        self.register_buffer("iu", iu, persistent=False)
        self.n_quadratic = iu.shape[1] if quadratic else 0

    def coordinates(self, Z: torch.Tensor) -> torch.Tensor:
        """``y = T Z``, shape ``(..., k)``."""
        if self._identity:
            return Z
        return Z @ self.T.to(Z.dtype).T

    def raw(self, Z: torch.Tensor) -> torch.Tensor:
        y = self.coordinates(Z)
        parts = []
        if self.quadratic:
            parts.append(y[..., self.iu[0]] * y[..., self.iu[1]])
        if self.linear:
            parts.append(y)
        if self.constant:
            parts.append(torch.ones_like(y[..., :1]))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def same_as(self, other: Features) -> bool:
        """True if ``other`` computes exactly the same features (lets callers share work)."""
        return (
            isinstance(other, PolynomialFeatures)
            and other.in_dim == self.in_dim
            and (other.quadratic, other.linear, other.constant)
            == (self.quadratic, self.linear, self.constant)
            and other.T.shape == self.T.shape
            and torch.equal(other.T, self.T)
            and other.divisor.shape == self.divisor.shape
            and torch.equal(other.divisor, self.divisor)
        )

    def _fit_divisor(self, Z: torch.Tensor) -> torch.Tensor:
        s = self.coordinates(Z).pow(2).mean(dim=1).sqrt()  # (B, k)
        s = torch.where(s > 0, s, torch.ones_like(s))
        parts = []
        if self.quadratic:
            parts.append(s[:, self.iu[0]] * s[:, self.iu[1]])
        if self.linear:
            parts.append(s)
        if self.constant:
            parts.append(torch.ones_like(s[:, :1]))
        return torch.cat(parts, dim=-1)

    def feature_names(self) -> list[str]:
        names = []
        if self.quadratic:
            names += [f"y{i}*y{j}" for i, j in self.iu.T.tolist()]
        if self.linear:
            names += [f"y{i}" for i in range(self.k)]
        if self.constant:
            names.append("1")
        return names

    def decompose(self, weight: torch.Tensor) -> dict[str, torch.Tensor | None]:
        """Split weights ``(B, n_out, p)`` of ``weight @ forward(Z)`` into polynomials in ``Z``.

        Returns ``quadratic`` ``(B, n_out, n_Z, n_Z)`` (symmetric ``P`` with ``Z^T P Z``),
        ``linear`` ``(B, n_out, n_Z)`` and ``constant`` ``(B, n_out)``; absent parts are None.
        """
        w = weight / self.divisor.to(weight.dtype).unsqueeze(1)  # raw-feature weights
        T = self.T.to(weight.dtype)
        out: dict[str, torch.Tensor | None] = {"quadratic": None, "linear": None, "constant": None}
        pos = 0
        if self.quadratic:
            nq = self.n_quadratic
            wq = w[..., :nq]
            Py = torch.zeros((*w.shape[:-1], self.k, self.k), dtype=w.dtype, device=w.device)
            Py[..., self.iu[0], self.iu[1]] = wq
            Py = 0.5 * (Py + Py.transpose(-1, -2))  # off-diagonal weights count twice in y^T P y
            out["quadratic"] = T.T @ Py @ T
            pos = nq
        if self.linear:
            out["linear"] = w[..., pos : pos + self.k] @ T
            pos += self.k
        if self.constant:
            out["constant"] = w[..., pos]
        return out


class CallableFeatures(Features):
    """User features ``fn(Z) -> (..., n_features)`` (e.g. the leaders' nonlinearity ``f_l(xi)``).

    ``fn`` must act on the last axis and broadcast over the leading ones, and be composable with
    :mod:`torch.func` if used with a recorded ``drift``. ``fit`` divides every feature by its RMS.
    """

    def __init__(
        self,
        fn: Callable[[torch.Tensor], torch.Tensor],
        in_dim: int,
        n_features: int,
        names: Sequence[str] | None = None,
    ):
        if not callable(fn):
            raise TypeError(f"fn: expected a callable Z -> features, got {type(fn).__name__}")
        super().__init__(in_dim, n_features)
        self.fn = fn
        if names is not None and len(names) != n_features:
            raise ValueError(f"names: expected {n_features} names, got {len(names)}")
        self._names = list(names) if names is not None else None

    def raw(self, Z: torch.Tensor) -> torch.Tensor:
        phi = self.fn(Z)
        if phi.shape[:-1] != Z.shape[:-1] or phi.shape[-1] != self.n_features:
            raise ValueError(
                f"fn: expected output shape {tuple(Z.shape[:-1]) + (self.n_features,)}, "
                f"got {tuple(phi.shape)}"
            )
        return phi

    def _fit_divisor(self, Z: torch.Tensor) -> torch.Tensor:
        return self.raw(Z).pow(2).mean(dim=1).sqrt()

    def feature_names(self) -> list[str]:
        return self._names or super().feature_names()
