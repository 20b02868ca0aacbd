"""External disturbances acting on the followers.

A disturbance is any callable ``d(t, W, n_f, dtype, device) -> (d_p, d_theta)`` returning
the inertial-frame force ``d_p`` [N] and the torque ``d_theta`` [N m], each of shape
``(W, n_f, 3)``, at time ``t`` [s] (a 0-dim tensor). They enter eq. (1) as
``m p_ddot = ... + d_p`` and ``J Theta_ddot = ... + d_theta``.

For the Rosenbrock integrator the output must be a torch function of ``t`` (it is
differentiated in ``t`` by forward-mode autodiff) and must not depend on the state.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from torchcontain.checks import is_real
from torchcontain.sim.signals import SumOfSinusoids
from torchcontain.sim.state import tile_worlds

__all__ = [
    "CallableDisturbance",
    "Disturbance",
    "PaperDisturbance",
    "SinusoidDisturbance",
    "SumDisturbance",
    "ZeroDisturbance",
    "check_disturbance_output",
]


def check_disturbance_output(
    out, W: int, n_f: int, dtype: torch.dtype, device, name: str = "disturbance"
):
    """Validate ``(d_p, d_theta)`` returned by a disturbance; raises with a precise message."""
    if not (isinstance(out, tuple) and len(out) == 2):
        raise TypeError(f"{name}: expected a tuple (d_p, d_theta), got {type(out).__name__}")
    for label, d in zip(("d_p", "d_theta"), out, strict=True):
        if not torch.is_tensor(d):
            raise TypeError(f"{name}: {label} must be a torch.Tensor, got {type(d).__name__}")
        if tuple(d.shape) != (W, n_f, 3):
            raise ValueError(
                f"{name}: {label} must have shape (W, n_f, 3) = {(W, n_f, 3)}, got {tuple(d.shape)}"
            )
        if d.dtype != dtype or d.device != torch.device(device):
            raise TypeError(
                f"{name}: {label} must be {dtype} on {torch.device(device)}, got {d.dtype} on {d.device}"
            )
        if not torch.isfinite(d).all():
            w, i, k = (int(j) for j in (~torch.isfinite(d)).nonzero()[0])
            raise ValueError(
                f"{name}: {label} is not finite: {label}[{w}, {i}, {k}] = {d[w, i, k].item()} "
                f"(world {w}, follower {i})"
            )
    return out


class Disturbance:
    """Base class: subclasses implement ``__call__(t, W, n_f, dtype, device)``.

    ``d1 + d2`` is their sum (:class:`SumDisturbance`).
    """

    #: True only for a disturbance that is identically zero (lets the simulator skip it).
    is_zero = False

    def __call__(
        self, t: torch.Tensor, W: int, n_f: int, dtype: torch.dtype, device
    ):  # pragma: no cover
        raise NotImplementedError

    def __add__(self, other: Disturbance) -> SumDisturbance:
        if not callable(other):
            return NotImplemented
        return SumDisturbance(self, other)


class ZeroDisturbance(Disturbance):
    """No disturbance."""

    is_zero = True

    def __call__(self, t, W, n_f, dtype, device):
        z = torch.zeros((W, n_f, 3), dtype=dtype, device=device)
        return z, z


class PaperDisturbance(Disturbance):
    """The disturbances of Section IV.

    ``d_p,i = [0.3 E_c,i, 0.2 E_s,i, 0.3 E_c,i]`` [N] and
    ``d_Theta,i = [0.9 E_s,i, 0.8 E_c,i, 0.9 E_s,i]`` [N m] with
    ``E_c,i = (-1)^i cos t``, ``E_s,i = (-1)^i sin t`` and ``i = 1, 2, ...`` the 1-based
    follower number. The paper states them for ``i = 1, 2, 3`` only although it has four
    followers (``docs/paper-deviations.md``, D11);
    the same formula is applied to every follower, so follower 4 gets ``E_c,4 = +cos t``.
    Units follow eq. (1): a force and a torque. Taken literally, 0.9 N m on the paper's
    ``J_x = 1.3e-5 kg m^2`` is an angular acceleration of ~7e4 rad/s^2; ``torque_scale``
    and ``force_scale`` let a study scale them.

    Randomised worlds: ``force_scale``, ``torque_scale`` may be tensors (P,) or (P, n_f) and
    ``phase`` [rad] (P, n_f), added to ``t`` in ``E_c``, ``E_s``, one row per world.
    """

    def __init__(self, force_scale=1.0, torque_scale=1.0, phase=None):
        self.force_scale = self._checked("force_scale", force_scale)
        self.torque_scale = self._checked("torque_scale", torque_scale)
        self.phase = None if phase is None else self._checked("phase", phase)

    @staticmethod
    def _checked(name, v):
        if not (is_real(v) or isinstance(v, torch.Tensor)):
            raise ValueError(f"PaperDisturbance: {name} must be a number or a tensor, got {v!r}")
        if torch.is_tensor(v):
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"PaperDisturbance: {name} must be finite")
            return v
        if not math.isfinite(v):
            raise ValueError(f"PaperDisturbance: {name} must be a finite number, got {v!r}")
        return float(v)

    @staticmethod
    def _per_world(v, W, n_f, dtype, device):
        """A number, or a per-world tensor (P,) / (P, n_f) as (W, n_f); tiled when the
        integrator evaluates W = k P copies of the P worlds (``TeamSimulator._per_world``)."""
        if not torch.is_tensor(v):
            return v
        v = v.to(dtype=dtype, device=device)
        return tile_worlds(v.reshape(v.shape[0], -1).expand(v.shape[0], n_f), W)

    def __call__(self, t, W, n_f, dtype, device):
        t = torch.as_tensor(t, dtype=dtype, device=device)
        # (-1)^i for i = 1..n_f  ->  -1, +1, -1, ...
        i = torch.arange(1, n_f + 1, dtype=dtype, device=device)
        sign = 1.0 - 2.0 * torch.remainder(i, 2.0)
        arg = t if self.phase is None else t + self._per_world(self.phase, W, n_f, dtype, device)
        ec, es = sign * torch.cos(arg), sign * torch.sin(arg)
        fp = self._per_world(self.force_scale, W, n_f, dtype, device)
        ft = self._per_world(self.torque_scale, W, n_f, dtype, device)
        d_p = torch.stack((0.3 * fp * ec, 0.2 * fp * es, 0.3 * fp * ec), dim=-1)
        d_t = torch.stack((0.9 * ft * es, 0.8 * ft * ec, 0.9 * ft * es), dim=-1)
        return d_p.expand(W, n_f, 3), d_t.expand(W, n_f, 3)


class SinusoidDisturbance(Disturbance):
    """Sums of sinusoids (:class:`~torchcontain.signals.SumOfSinusoids`) as force and torque.

    Parameters
    ----------
    force, torque : SumOfSinusoids, optional
        Signals whose output (shape broadcastable to ``(W, n_f, 3)``) is the force [N]
        resp. torque [N m]; None means zero. They must already have the simulation's
        dtype and device (move them with ``.to``); a mismatch raises instead of silently
        copying every step.
    """

    def __init__(self, force: SumOfSinusoids | None = None, torque: SumOfSinusoids | None = None):
        for name, s in (("force", force), ("torque", torque)):
            if s is not None and not isinstance(s, SumOfSinusoids):
                raise TypeError(
                    f"SinusoidDisturbance: {name} must be a SumOfSinusoids or None, "
                    f"got {type(s).__name__}"
                )
        self.force, self.torque = force, torque

    def _eval(self, s, name, t, W, n_f, dtype, device):
        if s is None:
            return torch.zeros((W, n_f, 3), dtype=dtype, device=device)
        if s.amplitude.dtype != dtype or s.amplitude.device != torch.device(device):
            raise TypeError(
                f"SinusoidDisturbance: {name} signal is {s.amplitude.dtype} on {s.amplitude.device}, "
                f"the simulation runs {dtype} on {torch.device(device)}; move it with .to()"
            )
        out = s(t)
        try:
            return out.expand(W, n_f, 3)
        except RuntimeError:
            raise ValueError(
                f"SinusoidDisturbance: {name} signal has output shape {tuple(out.shape)}, "
                f"not broadcastable to (W, n_f, 3) = {(W, n_f, 3)}"
            ) from None

    def __call__(self, t, W, n_f, dtype, device):
        return (
            self._eval(self.force, "force", t, W, n_f, dtype, device),
            self._eval(self.torque, "torque", t, W, n_f, dtype, device),
        )


class CallableDisturbance(Disturbance):
    """Wrap ``fn(t) -> (d_p, d_theta)``, each broadcastable to ``(W, n_f, 3)``.

    ``t`` is a 0-dim tensor [s]; use torch operations on it (so the Rosenbrock
    integrator can differentiate in ``t``).
    """

    def __init__(self, fn: Callable[[torch.Tensor], tuple]):
        if not callable(fn):
            raise TypeError(f"CallableDisturbance: fn must be callable, got {type(fn).__name__}")
        self.fn = fn

    def __call__(self, t, W, n_f, dtype, device):
        out = self.fn(t)
        if not (isinstance(out, (tuple, list)) and len(out) == 2):
            raise TypeError(
                f"CallableDisturbance: fn(t) must return (d_p, d_theta), got {type(out).__name__}"
            )
        res = []
        for label, d in zip(("d_p", "d_theta"), out, strict=True):
            d = torch.as_tensor(d, dtype=dtype, device=device)
            try:
                res.append(d.expand(W, n_f, 3))
            except RuntimeError:
                raise ValueError(
                    f"CallableDisturbance: {label} has shape {tuple(d.shape)}, not broadcastable "
                    f"to (W, n_f, 3) = {(W, n_f, 3)}"
                ) from None
        return tuple(res)


class SumDisturbance(Disturbance):
    """The sum of several disturbances."""

    def __init__(self, *disturbances):
        for k, d in enumerate(disturbances):
            if not callable(d):
                raise TypeError(
                    f"SumDisturbance: argument {k} must be a disturbance callable, got {type(d).__name__}"
                )
        # Flatten nested sums so a + b + c is one level.
        flat = []
        for d in disturbances:
            flat.extend(d.terms if isinstance(d, SumDisturbance) else [d])
        self.terms = tuple(flat)
        self.is_zero = all(getattr(d, "is_zero", False) for d in self.terms)

    def __call__(self, t, W, n_f, dtype, device):
        d_p = torch.zeros((W, n_f, 3), dtype=dtype, device=device)
        d_t = torch.zeros((W, n_f, 3), dtype=dtype, device=device)
        for d in self.terms:
            a, b = d(t, W, n_f, dtype, device)
            d_p, d_t = d_p + a, d_t + b
        return d_p, d_t
