"""One world of the containment task as a ``gymnasium.Env`` (what ``gymnasium.make`` and the
environment checker take); :class:`~torchcontain.envs.containment.ContainmentVectorEnv` is the
batched form."""

from __future__ import annotations

import gymnasium
import numpy as np

from torchcontain.envs.containment import ContainmentVectorEnv

__all__ = ["ContainmentEnv"]


class ContainmentEnv(gymnasium.Env):
    """:class:`ContainmentVectorEnv` with one world; the same keyword arguments (no
    ``num_envs``), numpy arrays out. It does not reset itself: call :meth:`reset` after an
    episode ends."""

    metadata = {"render_modes": []}

    def __init__(self, **kwargs):
        if "num_envs" in kwargs or kwargs.get("array", "numpy") != "numpy":
            raise ValueError("ContainmentEnv: one world, numpy arrays (use ContainmentVectorEnv)")
        self.vector = ContainmentVectorEnv(1, **kwargs)
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space

    def reset(self, *, seed=None, options=None):
        """Start an episode: ``(observation (n_f, 18 + 6 n_f + 6 n_l) float32, {})``, the layout
        of :mod:`torchcontain.envs.containment`. ``seed`` seeds the start offsets (the same
        seed, the same episode); ``options`` go to the vector env's ``reset``."""
        super().reset(seed=seed)
        if seed is not None or self.vector._np_random is None:
            self.vector._np_random = self.np_random  # one generator: the env's
        obs, _ = self.vector.reset(options=options)
        return obs[0], {}

    def step(self, action):
        """One control period under ``action`` (n_f, 3) in [-1, 1], the followers' commanded
        accelerations over ``accel_scale`` [m/s^2]: ``(observation, reward, terminated,
        truncated, info)``, the reward being minus the position-channel cost (11) over the period
        (D39). After an episode ends, call :meth:`reset`."""
        if bool(self.vector._done[0]):
            raise RuntimeError("ContainmentEnv.step: the episode has ended; call reset()")
        a = np.asarray(action)
        want = tuple(self.action_space.shape)
        if tuple(a.shape) != want:  # the vector env's message would name its batched shape
            raise ValueError(
                f"ContainmentEnv.step: action must have shape {want}, got {tuple(a.shape)}"
            )
        obs, r, term, trunc, info = self.vector.step(a[None])
        info = {k: v[0] for k, v in info.items() if not k.startswith("_")}
        return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), info
