"""Basis functions and the approximators of eq. (19), batched over ``B`` independent learners.

``J_hat = K1 sigma1(Z)``, ``u_hat = K2 sigma2(Z)``, ``Delta_hat = K3 sigma3(Z)``.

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

import itertools
import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

__all__ = [
    "BatchedMLP",
    "CallableFeatures",
    "Features",
    "LinearApproximator",
    "PolynomialFeatures",
    "value_gradient",
]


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
        if int(in_dim) != in_dim or in_dim < 1:
            raise ValueError(f"in_dim: expected a positive integer, got {in_dim!r}")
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


class LinearApproximator(nn.Module):
    """Linear-in-weights approximator ``out = K sigma(Z)`` (eq. (19)), batched over learners.

    Parameters
    ----------
    features : Features
        The basis ``sigma``.
    n_out : int
        1 for the value ``J_hat``; ``m`` for the actor, ``q`` for the disturbance.
    batch_size : int
        Number of learners ``B``.
    dtype, device : optional

    Attributes
    ----------
    weight : nn.Parameter, shape (B, n_out, p)
        ``K`` of eq. (19) for the *normalised* features (see the module docstring);
        :meth:`kernel` and :meth:`gain` give the physical quantities.
    """

    def __init__(
        self,
        features: Features,
        n_out: int,
        batch_size: int = 1,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        if not isinstance(features, Features):
            raise TypeError(
                "features: expected a torchcontain.irl.bases.Features, got "
                f"{type(features).__name__}"
            )
        if int(n_out) != n_out or n_out < 1 or int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(
                f"n_out, batch_size: expected positive integers, got {n_out!r}, {batch_size!r}"
            )
        self.features = features.to(device=device)
        self.n_out = int(n_out)
        self.weight = nn.Parameter(
            torch.zeros(batch_size, n_out, features.n_features, dtype=dtype, device=device)
        )

    @property
    def in_dim(self) -> int:
        return self.features.in_dim

    @property
    def batch_size(self) -> int:
        return self.weight.shape[0]

    def forward(self, Z: torch.Tensor) -> torch.Tensor:
        phi = self.features(Z)  # (B, ..., p)
        B = phi.shape[0]
        if B != self.batch_size:
            raise ValueError(f"Z: expected batch size {self.batch_size} (the learners), got {B}")
        flat = phi.reshape(B, -1, phi.shape[-1])
        out = torch.bmm(flat, self.weight.transpose(1, 2))
        return out.reshape(*phi.shape[:-1], self.n_out)

    @torch.no_grad()
    def fit_normalization(self, Z: torch.Tensor) -> None:
        """Refit the feature divisor from data ``Z`` (B, ..., n_Z), keeping the function."""
        old = self.features.divisor.to(self.weight.dtype)
        self.features.fit(Z)
        new = self.features.divisor.to(self.weight.dtype)
        self.weight.mul_((new / old).unsqueeze(1).expand_as(self.weight))

    def _poly(self) -> PolynomialFeatures:
        if not isinstance(self.features, PolynomialFeatures):
            raise TypeError(
                f"this approximator's features are {type(self.features).__name__}, not "
                "PolynomialFeatures"
            )
        return self.features

    def decompose(self) -> dict[str, torch.Tensor | None]:
        """Polynomial parts in the original coordinates (:meth:`PolynomialFeatures.decompose`)."""
        return self._poly().decompose(self.weight.detach())

    def kernel(self) -> torch.Tensor:
        """Value kernel ``P`` (B, n_Z, n_Z): quadratic part ``Z^T P Z`` of a scalar approximator."""
        if self.n_out != 1:
            raise ValueError(
                "kernel: defined for a scalar (value) approximator, this one has n_out = "
                f"{self.n_out}"
            )
        q = self.decompose()["quadratic"]
        if q is None:
            raise ValueError("kernel: the basis has no quadratic terms")
        return q[:, 0]

    def gain(self) -> torch.Tensor:
        """Gain ``K`` (B, n_out, n_Z) of a linear actor ``out = K Z`` (no quadratic/constant)."""
        parts = self.decompose()
        if (
            parts["quadratic"] is not None
            or parts["constant"] is not None
            or parts["linear"] is None
        ):
            raise ValueError(
                "gain: defined for purely linear features (PolynomialFeatures(linear=True, "
                "quadratic=False, constant=False))"
            )
        return parts["linear"]

    @torch.no_grad()
    def set_gain(self, K: torch.Tensor) -> None:
        """Set the weights so that ``out = K Z`` (purely linear features in ``y = T Z``).

        ``K`` of shape ``(n_out, n_Z)`` or ``(B, n_out, n_Z)`` must lie in the row space of ``T``
        (always true for the default identity coordinates).
        """
        poly = self._poly()
        if poly.quadratic or poly.constant or not poly.linear:
            raise ValueError("set_gain: needs purely linear PolynomialFeatures")
        K = torch.as_tensor(K, dtype=self.weight.dtype, device=self.weight.device)
        if K.shape[-2:] != (self.n_out, self.in_dim):
            raise ValueError(
                f"K: expected shape (B, {self.n_out}, {self.in_dim}), got {tuple(K.shape)}"
            )
        T = poly.T.to(K.dtype)
        Ky = K @ torch.linalg.pinv(T)  # y-coordinate gain
        if not torch.allclose(
            Ky @ T, K, rtol=1e-10, atol=1e-12 * float(K.abs().max().clamp_min(1e-300))
        ):
            raise ValueError(
                "K: not representable in the basis coordinates y = T Z (not in the row space of T)"
            )
        w = Ky * poly.divisor.to(K.dtype).unsqueeze(1)
        self.weight.copy_(torch.broadcast_to(w, self.weight.shape))


class BatchedMLP(nn.Module):
    """An MLP per learner (own weights for each of ``B`` learners), for MLP value critics.

    ``J(Z) = output_scale * (h(Z / scale) - h(0))`` (``output="linear"``, ``n_out`` outputs) or
    ``J(Z) = output_scale * mean_k (h_k(Z / scale) - h_k(0))^2`` (``output="square"``: one
    non-negative output from ``square_dim`` hidden outputs, a quadratic-like inductive bias for
    value functions of error channels). Both vanish at ``Z = 0``: the error channel's value
    does, and with ``alpha = 0`` a constant offset is not identifiable from (18) anyway.
    ``scale`` (B, n_Z) and ``output_scale`` (B, 1) are buffers set from data
    (:meth:`fit_normalization`; :class:`~torchcontain.irl.PolicyIteration` sets the output
    scale to the RMS running cost ``delta^T Q delta`` times 1 s).

    Parameters
    ----------
    in_dim : int
    hidden : sequence of int
        Hidden widths.
    n_out : int
        Outputs (``output="linear"`` only; a value critic has 1).
    batch_size : int
    activation : callable
        Elementwise nonlinearity (default ``torch.tanh``; must be smooth for ``grad J``).
    output : {"linear", "square"}
    square_dim : int
        Hidden outputs squared and averaged by ``output="square"``.
    generator : torch.Generator, optional
        For a deterministic initialisation (Xavier-uniform, zero biases).
    """

    def __init__(
        self,
        in_dim: int,
        hidden: Sequence[int] = (32, 32),
        n_out: int = 1,
        batch_size: int = 1,
        activation: Callable[[torch.Tensor], torch.Tensor] = torch.tanh,
        output: str = "linear",
        square_dim: int = 8,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        if output not in ("linear", "square"):
            raise ValueError(f"output: expected 'linear' or 'square', got {output!r}")
        if output == "square" and n_out != 1:
            raise ValueError(f"n_out: output='square' gives one output, got n_out = {n_out}")
        last = int(square_dim) if output == "square" else int(n_out)
        widths = [int(in_dim), *[int(h) for h in hidden], last]
        if any(w < 1 for w in widths) or int(batch_size) < 1:
            raise ValueError(
                f"in_dim, hidden, n_out/square_dim, batch_size: expected positive integers, got "
                f"widths {widths}, batch_size {batch_size}"
            )
        self.in_dim, self.n_out, self.output = widths[0], int(n_out), output
        self.activation = activation
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in itertools.pairwise(widths):
            bound = math.sqrt(6.0 / (a + b))
            W = (torch.rand(batch_size, b, a, generator=generator, dtype=dtype) * 2 - 1) * bound
            self.weights.append(nn.Parameter(W.to(device)))
            self.biases.append(nn.Parameter(torch.zeros(batch_size, b, dtype=dtype, device=device)))
        self.register_buffer("scale", torch.ones(1, self.in_dim, dtype=dtype, device=device))
        self.register_buffer("output_scale", torch.ones(1, 1, dtype=dtype, device=device))

    @property
    def batch_size(self) -> int:
        return self.weights[0].shape[0]

    def _net(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, M, in)
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b.unsqueeze(1), x, W.transpose(1, 2))
            if i < len(self.weights) - 1:
                x = self.activation(x)
        return x

    def forward(self, Z: torch.Tensor) -> torch.Tensor:
        _check_input("Z", Z, self.in_dim)
        B = Z.shape[0]
        if B != self.batch_size:
            raise ValueError(f"Z: expected batch size {self.batch_size} (the learners), got {B}")
        x = Z.reshape(B, -1, self.in_dim) / self.scale.unsqueeze(1)
        h = self._net(x) - self._net(torch.zeros_like(x[:, :1]))
        out = h.pow(2).mean(-1, keepdim=True) if self.output == "square" else h
        out = out * self.output_scale.unsqueeze(1)
        return out.reshape(*Z.shape[:-1], self.n_out)

    @torch.no_grad()
    def fit_normalization(self, Z: torch.Tensor) -> None:
        """Set the input scale to the per-learner RMS of ``Z``, keeping the function unchanged."""
        _check_input("Z", Z, self.in_dim)
        s = Z.reshape(Z.shape[0], -1, self.in_dim).pow(2).mean(1).sqrt()
        s = torch.where(s > 0, s, torch.ones_like(s))
        # The first layer sees Z / scale: rescale its columns by new/old so that W x/old = W' x/new.
        self.weights[0].mul_((s / self.scale).unsqueeze(1))
        self.scale = s.to(self.scale.dtype)

    @torch.no_grad()
    def set_output_scale(self, scale: torch.Tensor) -> None:
        """Set the output scale (B,) or scalar, keeping the function (last layer rescaled)."""
        new = torch.as_tensor(scale, dtype=self.output_scale.dtype, device=self.output_scale.device)
        new = new.reshape(-1, 1).expand(self.batch_size, 1)
        if not bool((new > 0).all()):
            raise ValueError("scale: expected positive output scales")
        ratio = self.output_scale / new  # (B, 1)
        k = ratio.sqrt() if self.output == "square" else ratio
        self.weights[-1].mul_(k.unsqueeze(-1))
        self.biases[-1].mul_(k)
        self.output_scale = new.clone()


def value_gradient(value: nn.Module, Z: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """``grad_Z J_hat(Z)`` by autograd for a scalar approximator ``value`` (output ``(B, ..., 1)``).

    Returns a tensor shaped like ``Z``. Each sample's value depends on its own ``Z`` only, so
    the gradient of the sum is the per-sample gradient.
    """
    with torch.enable_grad():
        Zg = Z.detach().requires_grad_(True)
        J = value(Zg)
        if J.shape[-1] != 1:
            raise ValueError(
                f"value: expected a scalar approximator (output (..., 1)), got {tuple(J.shape)}"
            )
        (g,) = torch.autograd.grad(J.sum(), Zg, create_graph=create_graph)
    return g
