"""What the controller measures of its own vehicle (``plant.position_noise_std``,
``plant.attitude_noise_std``, ``plant.accelerometer_noise_std``, ``plant.delay``; D36).

At the start of every simulator step the world samples each follower's sensors: position
``p`` [m] and attitude ``Theta`` [rad] get independent Gaussian noise (one seeded stream per
world, :mod:`torchcontain.sim.noise`), held over the step. With a delay of ``d`` steps the
whole measured vehicle state (``p, p_dot, Theta, Theta_dot``) is the state of ``d`` steps
before (the initial state before ``t = d dt``), held over the step: the controller then runs
sampled-data at the step rate on delayed measurements. Without a delay the rates are measured
at every stage of the step (the continuous-time loop of the paper) and only the noise is held.
The observers exchange their own states, which are not measured, and are not delayed.

The accelerometer (read by the exact attitude reference, D3) reports the vehicle's current
acceleration under the command the controller gives, plus its own Gaussian noise [m/s^2]
from a separate stream, held over the step; it is not delayed (D36).
"""

from __future__ import annotations

import torch

from torchcontain.checks import check_real, check_seed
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
    accelerometer_std : float
        Standard deviation of the accelerometer's noise [m/s^2], per axis.
    delay : float
        Measurement delay [s], a whole number of simulator steps.
    seed : int
    worlds : sequence of int, optional
        World indices of the batch's rows (default ``0 .. W-1`` at the first step).
    """

    def __init__(
        self,
        position_std=0.0,
        attitude_std=0.0,
        delay=0.0,
        seed=0,
        worlds=None,
        accelerometer_std=0.0,
    ):
        for name, v in (
            ("position_noise_std", position_std),
            ("attitude_noise_std", attitude_std),
            ("delay", delay),
            ("accelerometer_noise_std", accelerometer_std),
        ):
            check_real(name, v, at_least=0)
        self.position_std, self.attitude_std = float(position_std), float(attitude_std)
        self.delay, self.seed, self.worlds = float(delay), check_seed("sensor seed", seed), worlds
        self.accelerometer_std = float(accelerometer_std)
        self._stream, self._history, self._held = None, {}, None
        self._accel_stream, self._accel_noise = None, None

    def for_worlds(self, worlds=None) -> Sensors:
        """The same sensors bound to the world indices ``worlds`` (a randomised batch)."""
        return Sensors(
            self.position_std,
            self.attitude_std,
            self.delay,
            self.seed,
            _ids(worlds),
            self.accelerometer_std,
        )

    def _bound(self, stream, name: str, shape, W: int) -> BlockStream:
        """``stream``, or a new one bound to this batch's worlds; refuses another batch size."""
        if stream is None or (self.worlds is None and len(stream.worlds) != W):
            stream = BlockStream(self.seed, range(W) if self.worlds is None else self.worlds,
                                 name, shape)  # fmt: skip
        if len(stream.worlds) != W:
            raise ValueError(
                f"sensors: the noise streams are bound to {len(stream.worlds)} worlds, "
                f"the batch has {W}"
            )
        return stream

    def delay_steps(self, dt: float) -> int:
        """The delay in steps of ``dt`` [s]; raises unless it is a whole number of them."""
        d = round(self.delay / dt)
        if abs(d * dt - self.delay) > 1e-9 * max(self.delay, dt):
            raise ValueError(f"delay: {self.delay} s is not a whole number of steps dt = {dt} s")
        return d

    def begin_step(self, k: int, followers: torch.Tensor, dt: float) -> None:
        """Sample the sensors at the start of step ``k`` (of ``dt`` [s]); ``followers``
        (W, n_f, 12) the true states (layout and units in ``docs/conventions.md``)."""
        W, n_f = followers.shape[:2]
        noisy = self.position_std > 0 or self.attitude_std > 0
        if self.accelerometer_std > 0:
            self._accel_stream = self._bound(self._accel_stream, "accelerometer", (n_f, 3), W)
            a = self._accel_stream.sample(k).to(followers)
            self._accel_noise = a * self.accelerometer_std
        if noisy:
            self._stream = self._bound(self._stream, "sensors", (n_f, 6), W)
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

    def accelerometer_noise(self, W: int) -> torch.Tensor | None:
        """The accelerometer's noise of the current step (W, n_f, 3) [m/s^2], ``W`` a multiple
        of the sampled batch; ``None`` without accelerometer noise."""
        if self.accelerometer_std == 0:
            return None
        if self._accel_noise is None:
            raise RuntimeError("sensors: accelerometer_noise() before the first begin_step()")
        return tile_worlds(self._accel_noise, W)
