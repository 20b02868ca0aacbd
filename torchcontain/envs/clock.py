"""Per-world episode time and the held action of the containment environment.

The simulator keeps one clock for a batch of worlds; an environment restarts its worlds'
episodes at different times. :class:`EpisodeClock` shows a controller each world's own
episode time, and :class:`HeldAction` is the agent's action as a signal of that time.
"""

from __future__ import annotations

import torch

from torchcontain.sim.signals import smoothstep
from torchcontain.sim.state import tile_worlds

__all__ = ["EpisodeClock", "HeldAction"]


def _tiled(v: torch.Tensor, n: int) -> torch.Tensor:
    """``v`` (P, ...) tiled to a batch of ``n`` rows (an integrator's copies of the worlds)."""
    return tile_worlds(v, n)  # also reads a world subset's rows (D29)


class EpisodeClock:
    """``controller`` called with each world's episode time ``t - start[w]`` (shape (W, 1, 1)).

    ``start`` (W, 1, 1) holds the simulator time [s] at which each world's episode began. The
    wrapped controller must accept per-world times (the cascade does). Attributes of the
    simulator's controller protocol are passed through.
    """

    accepts_world_time = True

    def __init__(self, controller, start: torch.Tensor):
        self.inner = controller
        self.start = start
        self.n_states = getattr(controller, "n_states", 0)
        self.uses_accelerometer = getattr(controller, "uses_accelerometer", False)

    def initial_state(self, state) -> torch.Tensor:
        return self.inner.initial_state(state)

    def __call__(self, t, state, accelerometer=None):
        t = torch.as_tensor(t, dtype=self.start.dtype, device=self.start.device)
        t = t.reshape(-1, 1, 1) if t.ndim else t
        t_episode = t - _tiled(self.start, state.followers.shape[0])
        if self.uses_accelerometer:
            return self.inner(t_episode, state, accelerometer=accelerometer)
        return self.inner(t_episode, state)


class HeldAction:
    """The agent's action as a signal of episode time: ``a(t) = a_prev + s (a_next - a_prev)``,
    ``s = smoothstep((t - t_k) / ramp)`` (quintic, C2) from ``a_prev`` (held) to the action
    ``a_next`` given at ``t_k``.

    A zero-order hold would make the attitude reference ``Theta_r`` jump at every action, and the
    stiff attitude loop answers a jump in its reference with a spike of rotor commands (D6, D39); the
    C2 ramp keeps ``Theta_r`` and its exact rate continuous. Shapes: actions (W, n_f, 3), times
    (W, 1, 1); a call with per-world times of an integrator's copies ``(k W, 1, 1)`` tiles them.
    """

    accepts_world_time = True

    def __init__(self, W: int, n_f: int, ramp: float, dtype=torch.float64, device=None):
        if not ramp > 0:
            raise ValueError(f"HeldAction: ramp must be a positive time in s, got {ramp!r}")
        self.ramp = float(ramp)
        kw = dict(dtype=dtype, device=device)
        self.prev = torch.zeros(W, n_f, 3, **kw)
        self.next = torch.zeros(W, n_f, 3, **kw)
        self.t_k = torch.zeros(W, 1, 1, **kw)

    def set(self, action: torch.Tensor, t_k: torch.Tensor) -> None:
        """A new action (W, n_f, 3) from episode time ``t_k`` (W, 1, 1): the ramp starts from
        where the previous one stands at ``t_k``."""
        self.prev = self(t_k)
        self.next = action.to(self.prev)
        self.t_k = t_k.to(self.prev).clone()

    def hold(self, mask: torch.Tensor, value: torch.Tensor) -> None:
        """Worlds ``mask`` (W,) hold ``value`` (W, n_f, 3) from now on (an episode restart)."""
        m = mask.view(-1, 1, 1)
        self.prev = torch.where(m, value, self.prev)
        self.next = torch.where(m, value, self.next)

    def __call__(self, t) -> torch.Tensor:
        t = torch.as_tensor(t, dtype=self.prev.dtype, device=self.prev.device)
        t = t.reshape(-1, 1, 1) if t.ndim else t
        n = t.shape[0] if t.ndim else self.prev.shape[0]
        prev, nxt, t_k = (_tiled(v, n) for v in (self.prev, self.next, self.t_k))
        return prev + smoothstep((t - t_k) / self.ramp) * (nxt - prev)
