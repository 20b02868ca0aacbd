"""Batched time signals: sums of sinusoids, used for exploration inputs and disturbances, and
the C2 ramp of the soft starts."""

from __future__ import annotations

import torch


def smoothstep(s: torch.Tensor) -> torch.Tensor:
    """Quintic ramp ``10 s^3 - 15 s^4 + 6 s^5`` on ``clamp(s, 0, 1)``: 0 -> 1 with zero first and
    second derivatives at both ends (C2), so that a rate computed through it stays continuous (the soft start, D5)."""
    s = torch.clamp(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class SumOfSinusoids(torch.nn.Module):
    """``s(t)[..., k] = sum_j a[..., k, j] * sin(w[..., k, j] * t + phi[..., k, j])``.

    Parameters
    ----------
    amplitude, frequency, phase : torch.Tensor, shape (..., k, n_terms)
        Amplitudes (units of the signal), angular frequencies [rad/s] and phases [rad].
        They broadcast against each other; the batch shape ``...`` is e.g. ``(W, n_f)``.

    Calling the module with a time ``t`` (float or 0-dim tensor, seconds) returns a
    tensor of shape ``(..., k)``. Being an ``nn.Module`` with buffers, it moves with
    ``.to(device, dtype)`` and is saved in ``state_dict``.
    """

    def __init__(
        self, amplitude: torch.Tensor, frequency: torch.Tensor, phase: torch.Tensor | None = None
    ):
        super().__init__()
        amplitude = torch.as_tensor(amplitude)
        frequency = torch.as_tensor(frequency, dtype=amplitude.dtype, device=amplitude.device)
        phase = (
            torch.zeros_like(frequency)
            if phase is None
            else torch.as_tensor(phase, dtype=amplitude.dtype, device=amplitude.device)
        )
        for name, v in (("amplitude", amplitude), ("frequency", frequency), ("phase", phase)):
            if v.ndim < 1:
                raise ValueError(
                    f"SumOfSinusoids: {name} needs a trailing n_terms axis, got a scalar"
                )
            if not torch.isfinite(v).all():
                raise ValueError(f"SumOfSinusoids: {name} contains NaN or Inf")
        a, w, ph = torch.broadcast_tensors(amplitude, frequency, phase)
        self.register_buffer("amplitude", a.clone())
        self.register_buffer("frequency", w.clone())
        self.register_buffer("phase", ph.clone())

    @classmethod
    def random(
        cls,
        shape: tuple[int, ...],
        n_terms: int,
        amplitude: float,
        w_min: float,
        w_max: float,
        generator: torch.Generator | None = None,
        dtype=torch.float64,
        device=None,
    ) -> SumOfSinusoids:
        """Random multisine: ``n_terms`` frequencies uniform in ``[w_min, w_max]`` rad/s and random
        phases per channel of ``shape``; each term has amplitude ``amplitude / sqrt(n_terms)`` so the
        RMS of the sum is ``amplitude / sqrt(2)`` whatever ``n_terms`` is."""
        if n_terms < 1 or not (0 <= w_min < w_max):
            raise ValueError(
                f"SumOfSinusoids.random: need n_terms >= 1 and 0 <= w_min < w_max, "
                f"got n_terms={n_terms}, w_min={w_min}, w_max={w_max}"
            )
        full = (*shape, n_terms)
        w = w_min + (w_max - w_min) * torch.rand(
            full, generator=generator, dtype=dtype, device=device
        )
        ph = 2 * torch.pi * torch.rand(full, generator=generator, dtype=dtype, device=device)
        a = torch.full(full, amplitude / n_terms**0.5, dtype=dtype, device=device)
        return cls(a, w, ph)

    def forward(self, t: torch.Tensor | float) -> torch.Tensor:
        """The signal at time ``t`` [s] (a number or a tensor broadcasting against the batch
        shape): ``sum_k a_k sin(w_k t + phi_k)``, in the amplitudes' units."""
        return (self.amplitude * torch.sin(self.frequency * t + self.phase)).sum(-1)
