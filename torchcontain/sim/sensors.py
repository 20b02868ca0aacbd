"""What the controller measures of its own vehicle (``plant.position_noise_std``,
``plant.attitude_noise_std``, ``plant.delay``; D36).

At the start of every simulator step the world samples each follower's sensors: position
``p`` [m] and attitude ``Theta`` [rad] get independent Gaussian noise (one seeded stream per
world, :mod:`torchcontain.sim.noise`), held over the step. With a delay of ``d`` steps the
whole measured vehicle state (``p, p_dot, Theta, Theta_dot``) is the state of ``d`` steps
before (the initial state before ``t = d dt``), held over the step: the controller then runs
sampled-data at the step rate on delayed measurements. Without a delay the rates are measured
at every stage of the step (the continuous-time loop of the paper) and only the noise is held.
The observers exchange their own states, which are not measured, and are not delayed.
"""

from __future__ import annotations

import math

import torch

from torchcontain.sim.noise import BlockStream, _ids
from torchcontain.sim.state import tile_worlds

__all__ = ["Sensors"]

#: Delayed steps kept beyond the delay, for the replay that locates a non-finite state.
_REPLAY_WINDOW = 64


class Sensors:
    """Noisy and delayed measurements of the followers' own states.

    Parameters
    ----------
    position_std : float
        Standard deviation of the position noise [m], per axis.
    attitude_std : float
        Standard deviation of the attitude noise [rad], per Euler angle.
    delay : float
        Measurement delay [s], a whole number of simulator steps.
    seed : int
    worlds : sequence of int, optional
        World indices of the batch's rows (default ``0 .. W-1`` at the first step).
    """

    def __init__(self, position_std=0.0, attitude_std=0.0, delay=0.0, seed=0, worlds=None):
        for name, v in (
            ("position_noise_std", position_std),
            ("attitude_noise_std", attitude_std),
            ("delay", delay),
        ):
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not (math.isfinite(v) and v >= 0)
            ):
                raise ValueError(f"{name}: expected a finite value >= 0, got {v!r}")
        self.position_std, self.attitude_std = float(position_std), float(attitude_std)
        self.delay, self.seed, self.worlds = float(delay), int(seed), worlds
        self._stream, self._history, self._held = None, {}, None

    def for_worlds(self, worlds=None) -> Sensors:
        """The same sensors bound to the world indices ``worlds`` (a randomised batch)."""
        return Sensors(self.position_std, self.attitude_std, self.delay, self.seed, _ids(worlds))

    def delay_steps(self, dt: float) -> int:
        """The delay in steps of ``dt``; raises unless it is a whole number of them."""
        d = round(self.delay / dt)
        if abs(d * dt - self.delay) > 1e-9 * max(self.delay, dt):
            raise ValueError(f"delay: {self.delay} s is not a whole number of steps dt = {dt} s")
        return d

    def begin_step(self, k: int, followers: torch.Tensor, dt: float) -> None:
        """Sample the sensors at the start of step ``k``; ``followers`` (W, n_f, 12) true states."""
        W, n_f = followers.shape[:2]
        noisy = self.position_std > 0 or self.attitude_std > 0
        if noisy:
            if self._stream is None or (self.worlds is None and len(self._stream.worlds) != W):
                worlds = range(W) if self.worlds is None else self.worlds
                self._stream = BlockStream(self.seed, worlds, "sensors", (n_f, 6))
            if len(self._stream.worlds) != W:
                raise ValueError(
                    f"sensors: the noise streams are bound to {len(self._stream.worlds)} worlds, "
                    f"the batch has {W}"
                )
            n = self._stream.sample(k).to(followers)
            std = followers.new_tensor([self.position_std] * 3 + [self.attitude_std] * 3)
            noise = followers.new_zeros(W, n_f, 12)
            noise[..., 0:3], noise[..., 6:9] = (n * std).split(3, -1)
        d = self.delay_steps(dt)
        if d:
            if k == 0 or not self._history:
                self._history = {}
            self._history[k] = followers.detach().clone()
            for old in [j for j in self._history if j < k - d - _REPLAY_WINDOW]:
                del self._history[old]
            past = max(k - d, min(self._history))
            base = self._history[past]
            self._held = (base + noise if noisy else base, None)
        else:
            self._held = (None, noise if noisy else None)

    def restart_worlds(self, mask: torch.Tensor, followers: torch.Tensor) -> None:
        """The worlds of ``mask`` (W,) start a new flight at ``followers`` (W, n_f, 12): their
        delay line holds that state (a vehicle put down does not remember its last flight)."""
        m = mask.view(-1, 1, 1)
        self._history = {k: torch.where(m, followers, h) for k, h in self._history.items()}

    def measure(self, followers: torch.Tensor) -> torch.Tensor:
        """The measured states for the current step, shaped like ``followers`` (W', n_f, 12),
        ``W'`` a multiple of the sampled batch (an integrator's copies)."""
        if self._held is None:
            raise RuntimeError("sensors: measure() before the first begin_step()")
        held, noise = self._held
        W = followers.shape[0]
        if held is not None:
            return tile_worlds(held, W).to(followers)
        return followers if noise is None else followers + tile_worlds(noise, W)
