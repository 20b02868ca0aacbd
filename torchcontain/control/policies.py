"""State-feedback policies of the cascade's channels.

Convention (``docs/conventions.md``): a policy maps the error ``delta`` of shape
``(..., n_f, n)`` (leading axes: worlds) to the input ``(..., n_f, m)``; a gain is shared
``(m, n)`` or one per follower ``(n_f, m, n)``. The learner's linear actor gives exactly
that per-follower gain (:meth:`~torchcontain.irl.LinearApproximator.gain`).
"""

from __future__ import annotations

import torch
from torch import nn

from torchcontain.sim.state import batch_worlds

__all__ = ["CHANNEL_STATE_SIZES", "LinearPolicy", "WorldPolicies"]

#: Sizes of a learned channel's state: ``[e; e_dot]`` (6, the paper's) or ``[e; e_dot; eta]``
#: (9, integral action, D38).
CHANNEL_STATE_SIZES = (6, 9)


class LinearPolicy(nn.Module):
    """Linear state feedback ``u = K delta``, batched.

    Parameters
    ----------
    K : torch.Tensor, shape (m, n) or (n_f, m, n)
        Gain, shared by all followers or one per follower. Stored as the buffer ``.K``
        (moves with ``.to()``, saved in ``state_dict``); cast to the input's dtype on use.

    Calling the policy with ``delta`` of shape ``(..., n)`` (shared K) or ``(..., n_f, n)``
    (per-follower K) returns ``u`` of shape ``(..., m)`` / ``(..., n_f, m)``.
    """

    def __init__(self, K: torch.Tensor):
        super().__init__()
        if not isinstance(K, torch.Tensor):
            raise TypeError(f"LinearPolicy: K must be a torch.Tensor, got {type(K).__name__}")
        if not K.is_floating_point():
            raise TypeError(f"LinearPolicy: K must be floating point, got {K.dtype}")
        if K.ndim not in (2, 3):
            raise ValueError(
                f"LinearPolicy: K must have shape (m, n) or (n_f, m, n), got {tuple(K.shape)}"
            )
        if not bool(torch.isfinite(K).all()):
            raise ValueError("LinearPolicy: K contains NaN or Inf")
        self.register_buffer("K", K.detach().clone())

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.K.shape[-2]

    @property
    def n(self) -> int:
        """State (error) dimension."""
        return self.K.shape[-1]

    def forward(self, delta: torch.Tensor) -> torch.Tensor:
        if not isinstance(delta, torch.Tensor) or not delta.is_floating_point():
            # K cast to an integer dtype would be truncated without a word
            raise TypeError(
                "LinearPolicy: delta must be a floating-point tensor, got "
                + (
                    f"dtype {delta.dtype}"
                    if isinstance(delta, torch.Tensor)
                    else type(delta).__name__
                )
            )
        if delta.device != self.K.device:  # torch's own message names neither tensor
            raise ValueError(
                f"LinearPolicy: delta is on {delta.device}, the gain K on {self.K.device}; move "
                "the policy with .to(device) (load_trained(..., device=...) does)"
            )
        K = self.K.to(dtype=delta.dtype)
        if delta.shape[-1] != self.n:
            raise ValueError(
                f"LinearPolicy: delta must have shape (..., {self.n}), got {tuple(delta.shape)}"
            )
        if K.ndim == 2:
            return delta @ K.mT
        if delta.ndim < 2 or delta.shape[-2] != K.shape[0]:
            raise ValueError(
                f"LinearPolicy: per-follower K of shape {tuple(K.shape)} needs delta "
                f"of shape (..., {K.shape[0]}, {self.n}), got {tuple(delta.shape)}"
            )
        # einsum: one product a follower over all worlds (K @ delta broadcast K to every world).
        return torch.einsum("foi,...fi->...fo", K, delta)

    def extra_repr(self) -> str:
        return f"K shape={tuple(self.K.shape)}"


class WorldPolicies(nn.Module):
    """Different policies in different worlds of one batch: world ``w`` uses ``policies[w % W]``.

    Lets one simulation fly, e.g., the learned and the model-based cascade side by side. The
    modulo makes it correct under the batch enlargements the simulator and the controller
    make (ROS2-W's finite-difference worlds, the reference rate's two ends), which repeat the
    ``W`` worlds as whole blocks. Every policy is evaluated on the whole batch (they are cheap
    next to the simulator) and the rows are selected.
    """

    def __init__(self, policies):
        super().__init__()
        self.policies = nn.ModuleList(policies)
        if not len(self.policies):
            raise ValueError("WorldPolicies: expected at least one policy, got none")
        dims = {getattr(p, "n", None) for p in self.policies}
        if len(dims) > 1:
            raise ValueError(f"WorldPolicies: the policies take states of different sizes {dims}")

    @property
    def n(self) -> int | None:
        """State (error) dimension of the policies (None when they do not say)."""
        return getattr(self.policies[0], "n", None)

    def forward(self, delta: torch.Tensor) -> torch.Tensor:
        if not isinstance(delta, torch.Tensor) or delta.ndim < 2:
            got = tuple(delta.shape) if isinstance(delta, torch.Tensor) else type(delta).__name__
            raise ValueError(f"WorldPolicies: delta: expected shape (W, ..., n), got {got}")
        W = len(self.policies)
        rows = batch_worlds(delta.shape[0], delta.device)  # inside a world subset (D29)
        if rows is None:
            if delta.shape[0] % W:
                raise ValueError(
                    f"WorldPolicies: the batch of {delta.shape[0]} worlds is not a multiple of "
                    f"the {W} policies; fly a multiple of {W} worlds"
                )
            rows = torch.arange(delta.shape[0], device=delta.device)
        which = rows % W
        outs = torch.stack([p(delta) for p in self.policies])  # (W, B, n_f, m)
        return outs[which, torch.arange(delta.shape[0], device=delta.device)]
