"""Rotor dynamics: first-order lag of each rotor's squared speed, around any controller.

The world side of the actuators (``plant.rotor_tau``, D33): the controller's command ``u``
(``[u_z, u_phi, u_theta, u_psi]``, (rad/s)^2) is mapped to rotor demands
``w2_cmd = ALLOCATION^-1 u``, limited to ``[0, w2_max]``, and each rotor follows its demand with
``w2_dot = (w2_cmd - w2) / tau``; the vehicle receives ``u = ALLOCATION w2``. The four rotor
states ride as extra controller states of each follower (so the implicit integrators treat a
fast rotor inside the follower's own Jacobian block), after the wrapped controller's own.

A controller that uses the accelerometer reads what the vehicle does: the acceleration under
the rotors' current collective, not under the collective it commands.
"""

from __future__ import annotations

import torch

from torchcontain.sim.dynamics import ALLOCATION, ALLOCATION_INV
from torchcontain.sim.state import tile_worlds

__all__ = ["RotorLag"]


class RotorLag:
    """``controller`` flown through first-order rotors.

    Parameters
    ----------
    controller
        Any controller of the simulator's protocol (``torchcontain.control.cascade``).
    tau : float or tensor broadcastable to (n_f, 4)
        Rotor time constants [s], positive.
    w2_start : tensor (n_f,) or (W, n_f)
        Squared rotor speed every rotor starts at [(rad/s)^2] (hover: ``m g / (4 k_omega)``).
    w2_max : float or tensor broadcastable to (W, n_f, 1), optional
        Upper limit of a rotor's squared speed [(rad/s)^2]; the lower limit is 0.
    """

    def __init__(self, controller, tau, w2_start, w2_max=None):
        t = torch.as_tensor(tau, dtype=torch.float64)
        if not bool(torch.isfinite(t).all() and (t > 0).all()):
            raise ValueError(f"rotor_tau: expected finite positive time constants [s], got {tau!r}")
        self.inner = controller
        self.tau, self.w2_start, self.w2_max = tau, w2_start, w2_max
        self.n_inner = getattr(controller, "n_states", 0)
        self.n_states = self.n_inner + 4
        self.uses_accelerometer = getattr(controller, "uses_accelerometer", False)
        self.accepts_world_time = getattr(controller, "accepts_world_time", False)

    def initial_state(self, state) -> torch.Tensor:
        x = state.followers
        w0 = torch.as_tensor(self.w2_start, dtype=x.dtype, device=x.device)
        w = w0.unsqueeze(-1).expand(*x.shape[:-1], 4)
        if not self.n_inner:
            return w.clone()
        inner = self.inner.initial_state(state._replace(ctrl=state.ctrl[..., : self.n_inner]))
        return torch.cat([inner, w], -1)

    def __call__(self, t, state, accelerometer=None):
        n = self.n_inner
        w = state.ctrl[..., n:]
        alloc = ALLOCATION.to(w)
        u_now = w @ alloc.T
        inner_state = state._replace(ctrl=state.ctrl[..., :n])
        if self.uses_accelerometer:
            out = self.inner(
                t, inner_state, accelerometer=lambda _u_z: accelerometer(u_now[..., :1])
            )
        else:
            out = self.inner(t, inner_state)
        u_cmd, cdot, signals = out
        w_cmd = (u_cmd @ ALLOCATION_INV.to(w).T).clamp_min(0.0)
        if self.w2_max is not None:
            w_max = torch.as_tensor(self.w2_max).to(w)
            if w_max.ndim == 3:  # per-world limits, tiled for an integrator's copies
                w_max = tile_worlds(w_max, w.shape[0])
            w_cmd = torch.minimum(w_cmd, w_max)
        tau = torch.as_tensor(self.tau).to(w)
        w_dot = (w_cmd - w) / tau
        cdot = w_dot if cdot is None else torch.cat([cdot, w_dot], -1)
        return u_now, cdot, {**signals, "rotor_w2": w, "u_commanded": u_cmd}
