"""Reference prefilters of the cascade: a second-order one of the attitude reference (the
``attitude_reference="prefilter"`` option; the default tracks the exact reference, D3) and a
fourth-order one of the position reference (the ``position_reference="filtered"`` option, for
packet loss, D42)."""

from __future__ import annotations

import math

import torch
from torch import nn

from torchcontain.checks import is_real
from torchcontain.sim.signals import smoothstep

__all__ = [
    "DEFAULT_POSITION_FILTER_OMEGA",
    "DEFAULT_POSITION_FILTER_START_OMEGA",
    "DEFAULT_PREFILTER_OMEGA",
    "DEFAULT_PREFILTER_ZETA",
    "PositionReferenceFilter",
    "ReferencePrefilter",
]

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


#: Default final pole of the position-reference filter [rad/s] (D42): its lag behind a
#: reference accelerating at ``A`` is ``6 A / w^2`` (0.24 m for the paper's leaders' ~4 m/s^2,
#: against the claim's 0.5 m); a faster pole passes more of the observer's jitter (``4 w^3``).
DEFAULT_POSITION_FILTER_OMEGA = 10.0

#: Default start pole [rad/s] (D42): the observers' start-up transient (rates of hundreds of
#: m/s) is followed closely, then the pole moves to its final value over the start time.
DEFAULT_POSITION_FILTER_START_OMEGA = 300.0


class PositionReferenceFilter(nn.Module):
    """Fourth-order tracking filter of the position reference, whose state is ``(r, r_dot,
    r_ddot, r_dddot)``: a reference that stays C3 when the observer's rates jump (D42).

    Under packet loss the observer's position ``p_hat`` is continuous, but its rate
    ``xi_dot[:3] = v_hat + rho eps[:3]`` steps whenever a link comes back (the held value it
    used is replaced by the live one in ``eps``), and its acceleration jumps by hundreds of
    m/s^2. Used as the reference, each step lands in ``delta_v = v - r_dot``, outside the
    position channel's model, and in ``u_p``, whose jump ``Theta_r`` follows. Per axis this
    filter integrates, with ``x^(k)`` the k-th time derivative::

        r^(4) = w^4 (p_hat - r) + 4 w^3 (p_hat_dot - r_dot) - 6 w^2 r_ddot - 4 w r_dddot

    (all four poles at ``-w``), driven by the observer's position and exact rate
    (:class:`ObserverReference`; the rate steps, the filter's state does not). The tracking
    error ``e = r - p_hat`` obeys ``(s + w)^4 e = -(6 w^2 s^2 + 4 w s^3 + s^4) p_hat``: it is
    ``-6 A / w^2`` behind a constant acceleration ``A``, and the observer's jitter reaches
    ``r_ddot`` only through ``4 w^3 / s`` at high frequency. Feeding the observer's
    acceleration forward as well would remove the lag and pass the jitter's acceleration
    (through ``6 w^2`` times the position jitter), which jumps by hundreds of m/s^2.

    ``w`` moves from ``start_omega`` at ``t = 0`` to ``omega`` at ``t = start_time`` (a C2 ramp
    of :func:`~torchcontain.sim.signals.smoothstep`), so that the fast start-up
    transient of observers started at the followers is followed closely (measured in
    ``tests/test_position_filter.py``: 0.21 m off ``p_hat``, against 10.8 m at ``omega = 10``
    throughout). The filter reads the
    follower's own observer, nothing of the vehicle, and ``delta_p = [p - r; v - r_dot]`` keeps
    the channel exactly linear. The claims are still measured against ``p_hat``.

    Parameters
    ----------
    omega : float
        Final four-fold pole [rad/s], > 0; default :data:`DEFAULT_POSITION_FILTER_OMEGA`.
    start_omega : float
        Pole at ``t = 0`` [rad/s], >= ``omega``; default
        :data:`DEFAULT_POSITION_FILTER_START_OMEGA`.
    start_time : float
        Time [s] over which the pole moves to ``omega``, > 0; default 1 s (the cascade's
        soft start, D5).
    """

    n_states = 12

    def __init__(
        self,
        omega: float = DEFAULT_POSITION_FILTER_OMEGA,
        start_omega: float = DEFAULT_POSITION_FILTER_START_OMEGA,
        start_time: float = 1.0,
    ):
        super().__init__()
        where = "PositionReferenceFilter"
        for name, v in (("omega", omega), ("start_omega", start_omega), ("start_time", start_time)):
            if not is_real(v):
                raise TypeError(f"{where}: {name} must be a float, got {type(v).__name__}")
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{where}: {name} must be finite and > 0, got {v!r}")
        if start_omega < omega:
            raise ValueError(
                f"{where}: start_omega must be >= omega, got start_omega={start_omega!r}, "
                f"omega={omega!r}"
            )
        self.omega, self.start_omega = float(omega), float(start_omega)
        self.start_time = float(start_time)

    def pole(self, t) -> torch.Tensor | float:
        """The four-fold pole ``w(t)`` [rad/s] (``t`` a float or a tensor)."""
        s = t / self.start_time
        ramp = smoothstep(
            s if isinstance(s, torch.Tensor) else torch.tensor(s, dtype=torch.float64)
        )
        w = self.omega + (self.start_omega - self.omega) * (1.0 - ramp)
        return w if isinstance(t, torch.Tensor) else float(w)

    @staticmethod
    def initial_state(raw) -> torch.Tensor:
        """``c(0) = [r, r_dot, r_ddot, r_dddot]`` of the raw reference, shape ``(..., 12)``."""
        if len(raw) != 4 or any(x.shape[-1:] != (3,) for x in raw):
            raise ValueError(
                "PositionReferenceFilter.initial_state: expected the raw reference "
                "(r, r_dot, r_ddot, r_dddot), each of shape (..., 3)"
            )
        return torch.cat(tuple(raw), dim=-1)

    @staticmethod
    def output(c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(r, r_dot, r_ddot, r_dddot)`` [m, m/s, m/s^2, m/s^3] of the state ``c (..., 12)``."""
        return c[..., 0:3], c[..., 3:6], c[..., 6:9], c[..., 9:12]

    def derivative(self, t, c: torch.Tensor, raw) -> torch.Tensor:
        """``dc/dt`` at time ``t`` [s] (a 0-dim tensor or broadcasting as ``(W, 1, 1)``) for the
        raw reference ``raw = (p_hat, p_hat_dot, ...)``; shape ``(..., 12)``."""
        w = self.pole(t.to(c.dtype) if isinstance(t, torch.Tensor) else float(t))
        r, r_dot, r_ddot, r_dddot = self.output(c)
        w2 = w * w
        snap = (
            w2 * w2 * (raw[0] - r)
            + 4.0 * w2 * w * (raw[1] - r_dot)
            - 6.0 * w2 * r_ddot
            - 4.0 * w * r_dddot
        )
        return torch.cat((r_dot, r_ddot, r_dddot, snap), dim=-1)

    def extra_repr(self) -> str:
        return f"omega={self.omega}, start_omega={self.start_omega}, start_time={self.start_time}"
