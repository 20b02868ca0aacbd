"""Second-order prefilter of the attitude reference (the ``attitude_reference="prefilter"``
option of the cascade; the default tracks the exact reference, D3)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["DEFAULT_PREFILTER_OMEGA", "DEFAULT_PREFILTER_ZETA", "ReferencePrefilter"]

#: Default prefilter natural frequency [rad/s]: 25 rad/s (critically damped: 90 % of a step
#: in ~0.16 s) is far faster than the position loop's fastest closed-loop mode (~4.9 1/s),
#: so the inner-loop lag barely changes the position dynamics, and far slower than the
#: attitude loop's rate mode (~3e7 1/s), so the reference stays trackable.
DEFAULT_PREFILTER_OMEGA = 25.0

#: Default prefilter damping ratio: critical damping, so the filtered reference never
#: overshoots the (tilt-limited) raw reference.
DEFAULT_PREFILTER_ZETA = 1.0


class ReferencePrefilter(nn.Module):
    """Second-order low-pass on the attitude reference, giving an exact reference rate.

    Per axis: ``Theta_f'' = omega^2 (Theta_r - Theta_f) - 2 zeta omega Theta_f'``. The
    controller state is ``c = [Theta_f (3), Theta_f' (3)]`` (``n_states = 6``), started at
    the vehicle's current attitude with zero rate (:meth:`initial_state`), so the attitude
    error starts at exactly zero.

    The smoothed alternative to the default exact reference rate (D3), kept as
    ``attitude_reference="prefilter"``: the optimal attitude loop's angle mode decays at only
    ~0.98 1/s, so a moving reference must enter the attitude error with its rate; the
    prefilter gives a rate exactly (it is a state) for a *smoothed* reference, and its lag
    behind ``Theta_r`` stays in the attitude error measured against ``Theta_r`` (~4 deg at
    3 s for the paper's run). Metrics report the error to the filtered reference under
    its own name.

    Parameters
    ----------
    omega : float or torch.Tensor of shape (3,)
        Natural frequency per axis [rad/s], > 0; default :data:`DEFAULT_PREFILTER_OMEGA`.
    zeta : float or torch.Tensor of shape (3,)
        Damping ratio per axis, > 0; default :data:`DEFAULT_PREFILTER_ZETA` (critical).
    """

    n_states = 6

    def __init__(
        self,
        omega: float | torch.Tensor = DEFAULT_PREFILTER_OMEGA,
        zeta: float | torch.Tensor = DEFAULT_PREFILTER_ZETA,
    ):
        super().__init__()
        for name, v in (("omega", omega), ("zeta", zeta)):
            t = torch.as_tensor(v, dtype=torch.float64)
            if t.ndim > 1 or (t.ndim == 1 and t.shape[0] != 3):
                raise ValueError(
                    f"ReferencePrefilter: {name} must be a scalar or have shape (3,), "
                    f"got shape {tuple(t.shape)}"
                )
            if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
                raise ValueError(f"ReferencePrefilter: {name} must be finite and > 0, got {v!r}")
            self.register_buffer(name, t.expand(3).clone())

    def initial_state(
        self, theta: torch.Tensor, theta_dot: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``c(0) = [theta, theta_dot]``, ``theta_dot = 0`` unless given; shape ``(..., 6)``."""
        if theta.shape[-1:] != (3,):
            raise ValueError(
                f"ReferencePrefilter.initial_state: theta must have shape (..., 3), "
                f"got {tuple(theta.shape)}"
            )
        rate = torch.zeros_like(theta) if theta_dot is None else theta_dot.expand_as(theta)
        return torch.cat((theta, rate), dim=-1)

    @staticmethod
    def output(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Theta_ref, Theta_ref_dot)`` [rad, rad/s] from the state ``c`` of shape (..., 6)."""
        return c[..., :3], c[..., 3:]

    def derivative(self, c: torch.Tensor, theta_r: torch.Tensor) -> torch.Tensor:
        """``dc/dt`` for the raw reference ``theta_r (..., 3)`` [rad]; shape ``(..., 6)``."""
        w = self.omega.to(c.dtype)
        z = self.zeta.to(c.dtype)
        th, rate = c[..., :3], c[..., 3:]
        acc = w * w * (theta_r - th) - 2.0 * z * w * rate
        return torch.cat((rate, acc), dim=-1)

    def extra_repr(self) -> str:
        return f"omega={self.omega.tolist()}, zeta={self.zeta.tolist()}"
