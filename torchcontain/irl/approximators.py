"""The approximators of eq. (19), batched over ``B`` independent learners:
``J_hat = K1 sigma1(Z)``, ``u_hat = K2 sigma2(Z)``, ``Delta_hat = K3 sigma3(Z)`` linear in their
weights (:class:`LinearApproximator` over a basis of :mod:`~torchcontain.irl.bases`), or an MLP
value (:class:`BatchedMLP`).

Inputs ``(B, ..., n_Z)`` (leading axis: the learner), outputs ``(B, ..., k)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from torchcontain.checks import check_count
from torchcontain.irl.bases import Features, PolynomialFeatures, _check_input

__all__ = ["BatchedMLP", "LinearApproximator", "ResidualValue", "value_gradient"]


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
        check_count("n_out", n_out)
        check_count("batch_size", batch_size)
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype: expected a floating-point torch dtype, got {dtype!r}")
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
        if isinstance(Z, torch.Tensor) and Z.dtype != self.weight.dtype:
            raise TypeError(
                f"Z: expected dtype {self.weight.dtype} like the approximator's weights, got "
                f"{Z.dtype} (convert the data, or build the approximator with its dtype)"
            )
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
        if not bool(torch.isfinite(K).all()):
            raise ValueError("K: expected finite values, got NaN or inf")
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
        last = check_count("square_dim", square_dim) if output == "square" else None
        widths = [
            check_count("in_dim", in_dim),
            *[check_count(f"hidden[{i}]", h) for i, h in enumerate(hidden)],
            last if last is not None else check_count("n_out", n_out),
        ]
        batch_size = check_count("batch_size", batch_size)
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

    def _hidden(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, M, in) -> last hidden layer
        for W, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            x = self.activation(torch.baddbmm(b.unsqueeze(1), x, W.transpose(1, 2)))
        return x

    def _net(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, M, in)
        W, b = self.weights[-1], self.biases[-1]
        return torch.baddbmm(b.unsqueeze(1), self._hidden(x), W.transpose(1, 2))

    def _scaled_input(self, Z: torch.Tensor) -> torch.Tensor:
        """``Z`` (B, ..., in) checked and divided by the input scale, as (B, M, in)."""
        _check_input("Z", Z, self.in_dim)
        B = Z.shape[0]
        if B != self.batch_size:
            raise ValueError(f"Z: expected batch size {self.batch_size} (the learners), got {B}")
        return Z.reshape(B, -1, self.in_dim) / self.scale.unsqueeze(1)

    def hidden_features(self, Z: torch.Tensor) -> torch.Tensor:
        """The last hidden layer, zero at ``Z = 0`` and times the output scale, (B, ..., width):
        ``output="linear"`` gives ``J = hidden_features(Z) @ weights[-1]^T``, linear in the
        output layer."""
        x = self._scaled_input(Z)
        h = self._hidden(x) - self._hidden(torch.zeros_like(x[:, :1]))
        h = h * self.output_scale.unsqueeze(1)
        return h.reshape(*Z.shape[:-1], h.shape[-1])

    def forward(self, Z: torch.Tensor) -> torch.Tensor:
        x = self._scaled_input(Z)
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


class ResidualValue(nn.Module):
    """``J(Z) = quadratic(Z) + mlp(Z)``: an MLP value with a skip that is the quadratic of (19).

    ``quadratic`` is a scalar :class:`LinearApproximator` (the quadratic basis: linear in its
    weights), ``mlp`` a scalar :class:`BatchedMLP` (``output="linear"``) whose output layer starts
    at zero, so the value starts as the quadratic. The gradient learner whitens the quadratic's
    columns with the policies' (D28) and steps the network's weights by autograd; why the skip
    (a tanh network alone does not fit the channels accurately enough to give their actor): D45.
    """

    def __init__(self, quadratic: LinearApproximator, mlp: BatchedMLP):
        super().__init__()
        if not isinstance(quadratic, LinearApproximator) or quadratic.n_out != 1:
            raise TypeError("quadratic: expected a scalar LinearApproximator")
        if not isinstance(mlp, BatchedMLP) or mlp.n_out != 1 or mlp.output != "linear":
            raise TypeError("mlp: expected a scalar BatchedMLP with output='linear'")
        if (quadratic.in_dim, quadratic.batch_size) != (mlp.in_dim, mlp.batch_size):
            raise ValueError(
                f"quadratic, mlp: expected the same in_dim and batch_size, got "
                f"{(quadratic.in_dim, quadratic.batch_size)} and {(mlp.in_dim, mlp.batch_size)}"
            )
        if len(mlp.weights) < 2:
            raise ValueError("mlp: expected at least one hidden layer (the learned part)")
        pq, pm = quadratic.weight, mlp.weights[0]
        if (pq.dtype, pq.device) != (pm.dtype, pm.device):
            raise ValueError(
                f"quadratic, mlp: expected the same dtype and device, got {pq.dtype} on "
                f"{pq.device} and {pm.dtype} on {pm.device}"
            )
        self.quadratic, self.mlp = quadratic, mlp
        with torch.no_grad():
            mlp.weights[-1].zero_()  # the value starts as the quadratic
            mlp.biases[-1].zero_()

    @property
    def in_dim(self) -> int:
        return self.quadratic.in_dim

    @property
    def batch_size(self) -> int:
        return self.quadratic.batch_size

    @property
    def n_out(self) -> int:
        return 1

    def forward(self, Z: torch.Tensor) -> torch.Tensor:
        return self.quadratic(Z) + self.mlp(Z)

    @torch.no_grad()
    def fit_normalization(self, Z: torch.Tensor) -> None:
        self.quadratic.fit_normalization(Z)
        self.mlp.fit_normalization(Z)

    def kernel(self) -> torch.Tensor:
        """The skip's kernel ``P`` (B, n_Z, n_Z) (the network adds its own Hessian at 0)."""
        return self.quadratic.kernel()

    @torch.no_grad()
    def network_fraction(self, Z: torch.Tensor) -> torch.Tensor:
        """RMS of the network's part over the quadratic's on samples ``Z`` (B, ..., n_Z), (B,)."""
        B = Z.shape[0]
        net, quad = self.mlp(Z).reshape(B, -1), self.quadratic(Z).reshape(B, -1)
        return net.pow(2).mean(1).sqrt() / quad.pow(2).mean(1).sqrt()


def value_gradient(value: nn.Module, Z: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """``grad_Z J_hat(Z)`` by autograd for a scalar approximator ``value`` (output ``(B, ..., 1)``).

    Returns a tensor shaped like ``Z``. Each sample's value depends on its own ``Z`` only, so
    the gradient of the sum is the per-sample gradient.
    """
    if not (isinstance(Z, torch.Tensor) and Z.is_floating_point()):
        what = f"{Z.dtype} tensor" if isinstance(Z, torch.Tensor) else type(Z).__name__
        raise TypeError(f"value_gradient: Z must be a floating-point tensor, got a {what}")
    with torch.enable_grad():
        Zg = Z.detach().requires_grad_(True)
        J = value(Zg)
        if J.shape[-1] != 1:
            raise ValueError(
                f"value: expected a scalar approximator (output (..., 1)), got {tuple(J.shape)}"
            )
        (g,) = torch.autograd.grad(J.sum(), Zg, create_graph=create_graph)
    return g
