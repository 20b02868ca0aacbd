"""The containment task as a Gymnasium vector environment over ``W`` batched worlds.

Each world is one team of the project's scenario (the paper's by default): leaders, the
followers' containment observers and the quadrotor followers, flown by the batched simulator.
The agent replaces the cascade's position policy; the attitude loop stays inside.

Action (per world ``(n_f, 3)``, each entry in [-1, 1], clipped)
    The position channel's virtual input ``nu`` of every follower, as an acceleration
    ``a * accel_scale`` [m/s^2] (``nu = a * accel_scale / b_p_hat``). It is held over the
    control period with a C2 ramp from the previous action (:class:`HeldAction`, D39); the
    cascade adds the feed-forward, applies the thrust and tilt limits, extracts the attitude
    reference of eq. (20) and its inner attitude loop (learned or model-based) tracks it.
Observation (per world ``(n_f, 18 + 6 n_f + 6 n_l)``, float32)
    Row ``i`` is follower ``i``'s view: ``delta_p = [p - r; v - r_dot]`` (6, [m], [m/s]),
    ``delta_Theta = [Theta - Theta_ref; Theta_dot - Theta_ref_dot]`` (6, [rad], [rad/s], z-y-x
    Euler), its observer state ``xi_i = [p_hat; v_hat]`` (6), then the observer state of every
    follower ``j`` it hears (``A[i, j] > 0``; zeros otherwise) and the state of every leader
    pinned to it (``pinning[i, l] > 0``; zeros otherwise), each 6: what eq. (7) lets it know.
Reward (per world)
    Minus the paper's position-channel cost of eq. (11) over the control period, summed over
    the followers: ``-int (delta_p^T Q_p delta_p + nu^T R_p nu - gamma_p^2 d_p^T d_p) dt``
    (trapezoidal over the simulator steps; undiscounted inside the period: the paper's discount
    ``e^{-alpha t}`` is the RL discount :attr:`ContainmentVectorEnv.discount` per step).
Episode end
    Terminated when a world's state becomes non-finite or a follower flips (|roll| or |pitch|
    beyond 90 deg; the step then returns the world's previous observation, the last in
    flight); truncated after ``episode_s``. Autoreset: next step (Gymnasium's default):
    the step after an episode ends returns that world's reset observation, reward 0.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from torchcontain.checks import check_count, check_real
from torchcontain.control.policies import LinearPolicy
from torchcontain.envs.clock import EpisodeClock, HeldAction
from torchcontain.envs.design import env_design
from torchcontain.experiments.builders import (
    initial_state,
    make_cascade,
    make_simulator,
    plant_controller,
)

__all__ = ["ContainmentVectorEnv", "observation_size"]


def observation_size(n_f: int, n_l: int) -> int:
    """Entries of one follower's observation row."""
    return 18 + 6 * n_f + 6 * n_l


def _mask_rows(mask: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.view(-1, *([1] * (new.ndim - 1))), new, old)


class ContainmentVectorEnv(VectorEnv):
    """``num_envs`` containment worlds stepped as one batch (see the module docstring).

    Parameters
    ----------
    num_envs : int
        Worlds ``W`` (>= 1).
    checkpoint : str or Path, optional
        A training checkpoint (e.g. ``checkpoints/paper.pt``): its config and its learned
        attitude policy and ``b_p_hat``. None: the default config and the model-based attitude
        gain (the game ARE of the nominal model) with the nominal ``b_p``.
    config : ExperimentConfig, str or Path, optional
        A config replacing the checkpoint's (an ExperimentConfig) or a YAML/JSON file applied
        over it (e.g. ``configs/montecarlo.yaml`` for its ranges).
    overrides : sequence of str
        ``KEY=VALUE`` items as ``--set`` takes them, e.g. ``scenario.n_followers=8``.
    randomize : bool
        Draw world ``w`` from ``scenario.ranges`` (world ``w`` of ``world_seed``, as
        ``train.montecarlo``); False: every world is the nominal scenario.
    world_seed : int
        Seed of the drawn worlds.
    control_period : float
        Time between actions [s], a whole number of simulator steps ``sim.dt``.
    episode_s : float, optional
        Episode length [s] (default ``sim.duration``): an episode is truncated at the first
        control period that ends at or after it, so a length that is not a whole number of
        periods is rounded up to one.
    accel_scale : float
        Acceleration of a unit action [m/s^2].
    start_jitter_m : float
        Every reset moves each follower's start by a uniform offset in
        ``[-start_jitter_m, start_jitter_m]^3`` [m] (drawn from the env's seeded generator;
        observers that start at their follower move with it). 0: every episode starts alike.
    action_ramp : float, optional
        Duration [s] of the C2 ramp from one action to the next, in ``(0, control_period]``
        (default: the control period). Much shorter ramps approach a zero-order hold, which
        the stiff attitude loop does not survive (D39).
    max_halvings : int
        Radau step halvings per simulator step (the simulator's ``max_halvings``; D29, D39). A
        world that flips halves its steps down to the cap (measured when the halving was still
        batched: 4802 Radau steps in one control period with the simulator's default 10, 124
        with 4).
    attitude_reference : {"prefilter", "exact", "raw"}
        What the inner attitude loop tracks (``control.attitude_reference``, set after
        ``config`` and ``overrides``). Default ``"prefilter"`` (D39): an agent's exploratory
        actions make the exact reference rate rough, and Radau halves its steps: measured
        69.0 s against 3.8 s for 50 control periods of 8 worlds under actions of standard
        deviation 0.2, the same returns to 0.2 % (``python -m train.bench --sections env``).
    device : str
        Torch device of the simulation (``cpu``, ``cuda``).
    array : {"numpy", "torch"}
        What observations, rewards and flags are returned as (torch: tensors on ``device``).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        *,
        checkpoint=None,
        config=None,
        overrides=(),
        randomize: bool = False,
        world_seed: int = 0,
        control_period: float = 0.02,
        episode_s: float | None = None,
        accel_scale: float = 5.0,
        start_jitter_m: float = 1.0,
        action_ramp: float | None = None,
        max_halvings: int = 4,
        attitude_reference: str = "prefilter",
        device: str = "cpu",
        array: str = "numpy",
    ):
        where = "ContainmentVectorEnv"
        check_count(f"{where}: num_envs", num_envs)
        if array not in ("numpy", "torch"):
            raise ValueError(f"{where}: array must be 'numpy' or 'torch', got {array!r}")
        accel_scale = check_real(f"{where}: accel_scale", accel_scale, above=0, unit="m/s^2")
        control_period = check_real(f"{where}: control_period", control_period, above=0, unit="s")
        start_jitter_m = check_real(
            f"{where}: start_jitter_m", start_jitter_m, at_least=0, unit="m"
        )
        overrides = [*overrides, f"control.attitude_reference={attitude_reference}"]
        d = env_design(num_envs, checkpoint, config, overrides, randomize, world_seed, device)
        cfg, sc = d.cfg, d.worlds
        self.cfg, self.scenario, self.inner = cfg, sc, d.inner
        dt = cfg.sim.dt
        self.n_sub = round(control_period / dt)
        if self.n_sub < 1 or abs(self.n_sub * dt - control_period) > 1e-9 * control_period:
            raise ValueError(
                f"{where}: control_period = {control_period} s must be a whole number of "
                f"simulator steps sim.dt = {dt} s"
            )
        self.control_period = float(control_period)
        self.episode_s = cfg.sim.duration if episode_s is None else float(episode_s)
        if not (math.isfinite(self.episode_s) and self.episode_s >= control_period):
            raise ValueError(
                f"{where}: episode_s must be at least one control period ({control_period} s), "
                f"got {self.episode_s!r}"
            )
        self.num_envs, self.array, self.device = num_envs, array, torch.device(device)
        W, n_f, n_l = num_envs, sc.n_followers, sc.n_leaders
        self.n_followers, self.n_leaders = n_f, n_l
        self.accel_scale, self.start_jitter_m = float(accel_scale), float(start_jitter_m)
        self.sim = make_simulator(
            sc,
            dt,
            cfg.sim.integrator,
            max_halvings=max_halvings,
            **cfg.sim.step_options(),
        )
        kw = dict(dtype=self.sim.dtype, device=self.device)
        ramp = self.control_period if action_ramp is None else action_ramp
        ramp = check_real(
            f"{where}: action_ramp", ramp, above=0, at_most=self.control_period, unit="s"
        )
        self._action = HeldAction(W, n_f, ramp=float(ramp), **kw)
        zero = LinearPolicy(torch.zeros(n_f, 3, 6, **kw))  # the agent is the position policy
        cascade = make_cascade(
            self.sim,
            zero,
            d.attitude_policy,
            cfg.control,
            d.b_p_hat,
            exploration_position=self._action,
        )
        self._b_hat = cascade.b_p_hat.to(**kw).view(1, n_f, 1)
        self._start = torch.zeros(W, 1, 1, **kw)
        self._ctrl = EpisodeClock(plant_controller(sc, cascade), self._start)
        pos = cfg.learner.position
        self._Q = torch.as_tensor(pos.Q_matrix(), **kw)[:6, :6]
        self._R = torch.as_tensor(pos.R_matrix(), **kw)
        self._gamma2 = float(pos.gamma2)
        #: The paper's discount ``exp(-alpha_p * control_period)`` as an RL discount per step.
        self.discount = math.exp(-pos.alpha * self.control_period)
        A, P = (m.to(**kw).expand(W, *m.shape[-2:]) for m in (self.sim.A, self.sim.pinning))
        self._hears, self._pinned = (A > 0).unsqueeze(-1), (P > 0).unsqueeze(-1)
        self._base = initial_state(self.sim, sc, self._ctrl, n_worlds=W)
        self._observer_init = sc.notes.get("observer_init", "follower")

        k = observation_size(n_f, n_l)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (n_f, k), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (n_f, 3), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (W, n_f, k), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (W, n_f, 3), np.float32)
        self._t = 0.0  # simulator time [s]
        self._state = None
        self._obs = None
        self._done = torch.zeros(W, dtype=torch.bool, device=self.device)
        self._np_random = None

    # ----------------------------------------------------------------- helpers
    def _fresh(self, mask: torch.Tensor):
        """The base start with this reset's follower offsets, in the worlds of ``mask``."""
        s = self._base
        fol, obs = s.followers.clone(), s.observers.clone()
        if self.start_jitter_m > 0:
            j = self.start_jitter_m
            off = self.np_random.uniform(-j, j, size=(self.num_envs, self.n_followers, 3))
            fol[..., :3] += torch.as_tensor(off, dtype=fol.dtype, device=fol.device)
            if self._observer_init == "follower":
                obs = fol[..., :6].clone()
        fresh = s._replace(followers=fol, observers=obs)
        fresh = fresh._replace(ctrl=self._ctrl.initial_state(fresh))
        if self._state is None:
            return fresh
        return type(s)(*(_mask_rows(mask, a, b) for a, b in zip(fresh, self._state, strict=True)))

    def _observe(self, followers, observers, leaders, signals) -> torch.Tensor:
        W = followers.shape[0]
        own = torch.cat(
            [signals["delta_p"][..., :6], signals["delta_theta"][..., :6], observers], -1
        )
        heard = (self._hears * observers.unsqueeze(1)).reshape(W, self.n_followers, -1)
        pinned = (self._pinned * leaders.unsqueeze(1)).reshape(W, self.n_followers, -1)
        return torch.cat([own, heard, pinned], -1).to(torch.float32)

    def _out(self, x: torch.Tensor):
        return x if self.array == "torch" else x.cpu().numpy()

    def _restart(self, mask: torch.Tensor, state) -> None:
        """The worlds of ``mask`` start an episode now, at their rows of ``state`` (the new state
        of every world): their episode clock and the plant's memories (sensor delay, held
        packets) start again."""
        self._state = state
        self._start.copy_(torch.where(mask.view(-1, 1, 1), self._t, self._start))
        if self.sim.sensors is not None:
            self.sim.sensors.restart_worlds(mask, state.followers)
        if self.sim.links is not None:
            self.sim.links.restart_worlds(mask, state.observers, state.leaders)

    def _actions(self, actions) -> torch.Tensor:
        a = torch.as_tensor(actions, device=self.device).to(self.sim.dtype)
        shape = (self.num_envs, self.n_followers, 3)
        if tuple(a.shape) != shape:
            raise ValueError(
                f"ContainmentVectorEnv.step: actions must have shape (W, n_f, 3) = {shape}, "
                f"got {tuple(a.shape)}"
            )
        if not bool(torch.isfinite(a).all()):
            w, i = (int(v) for v in (~torch.isfinite(a)).nonzero()[0][:2])
            raise ValueError(
                f"ContainmentVectorEnv.step: action of world {w}, follower {i} is not finite"
            )
        return a.clamp(-1.0, 1.0)

    # ----------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start every world's episode (or, with ``options={"reset_mask": mask}``, those of
        ``mask`` (W,) bool); ``seed`` seeds the start offsets."""
        if seed is not None or self._np_random is None:
            from gymnasium.utils import seeding

            self._np_random, self._np_random_seed = seeding.np_random(seed)
        W = self.num_envs
        mask = torch.ones(W, dtype=torch.bool, device=self.device)
        if options and "reset_mask" in options:
            mask = torch.as_tensor(options["reset_mask"], dtype=torch.bool, device=self.device)
            if tuple(mask.shape) != (W,):
                raise ValueError(
                    f"reset: reset_mask must have shape ({W},), got {tuple(mask.shape)}"
                )
        if self._state is None:
            mask = torch.ones_like(mask)
        if bool(mask.all()):  # a whole new start: the world's clock (disturbance, noise) too
            self._t = 0.0
        self._restart(mask, self._fresh(mask))
        self._action.hold(mask, torch.zeros_like(self._action.prev))
        self._done = self._done & ~mask
        with torch.no_grad():  # a flight of no steps: the signals at the start (sensors sampled)
            traj = self.sim.rollout(self._state, self._ctrl, 0.0, t0=self._t)
        s, sig = self._state, {k: traj.signals[k][0] for k in ("delta_p", "delta_theta")}
        obs = self._observe(s.followers, s.observers, s.leaders, sig)
        self._obs = obs if self._obs is None else _mask_rows(mask, obs, self._obs)
        return self._out(self._obs.clone()), {}

    def step(self, actions):
        """One control period for every world; see the module docstring."""
        if self._state is None:
            raise RuntimeError("ContainmentVectorEnv.step: call reset() first")
        a = self._actions(actions)
        restart = self._done.clone()
        if bool(restart.any()):  # next-step autoreset: these worlds start a new episode
            self._restart(restart, self._fresh(restart))
        nu = a * self.accel_scale / self._b_hat
        self._action.set(nu, self._t - self._start)
        self._action.hold(restart, torch.zeros_like(nu))  # a restarting world's action is void
        with torch.no_grad():
            traj = self.sim.rollout(
                self._state, self._ctrl, self.control_period, t0=self._t, strict=False
            )
        self._t += self.control_period
        lost = torch.zeros_like(restart)
        lost[[e.world for e in traj.nonfinite]] = True
        # In flight at a record: finite, no follower past 90 deg of roll or pitch, and so at
        # every earlier record of the period.
        att = traj.followers[..., 6:8].abs().nan_to_num(math.inf)  # (T, W, n_f, 2)
        flying = (att <= math.pi / 2).flatten(2).all(-1).to(torch.int64).cumprod(0).bool()
        flipped = ~flying[-1] & ~lost
        # The cost of eq. (11) at every simulator step of the period, then trapezoids, over the
        # part of the period in flight (an ended world: up to its flip).
        dp, nu_rec, d_p = traj.signals["delta_p"][..., :6], traj.signals["nu"], traj.d_p
        cost = (
            torch.einsum("twfi,ij,twfj->twf", dp, self._Q, dp)
            + torch.einsum("twfi,ij,twfj->twf", nu_rec, self._R, nu_rec)
            - self._gamma2 * d_p.pow(2).sum(-1)
        ).sum(-1)
        cost = torch.where(flying, cost, 0.0)
        dt = self.sim.dt
        reward = -(0.5 * dt * (cost[1:] + cost[:-1])).sum(0)
        reward = torch.where(restart, 0.0, reward)
        end = traj.state(-1)
        obs = self._observe(end.followers, end.observers, end.leaders,
                            {k: traj.signals[k][-1] for k in ("delta_p", "delta_theta")})  # fmt: skip
        if bool(restart.any()):  # their reset observation: the period's first record
            start_obs = self._observe(traj.followers[0], traj.observers[0], traj.leaders[0],
                                      {k: traj.signals[k][0] for k in ("delta_p", "delta_theta")})  # fmt: skip
            obs = _mask_rows(restart, start_obs, obs)
        terminated = (lost | flipped) & ~restart
        # An ended world returns its last observation in flight: a flip's state is no flight
        # (measured up to 1e14 deg of attitude), and it would poison running normalisers.
        obs = _mask_rows(terminated, self._obs, obs)
        t_episode = (self._t - self._start).view(-1)
        truncated = (t_episode >= self.episode_s - 1e-9) & ~terminated & ~restart
        # Restarted worlds hold their reset state (their simulated period is discarded).
        self._state = end
        if bool(restart.any()):
            self._restart(restart, type(end)(*(_mask_rows(restart, a0, a1)
                                               for a0, a1 in zip(traj.state(0), end, strict=True))))  # fmt: skip
        if bool(lost.any()):  # keep the state finite for the next (reset) step
            self._state = type(end)(*(_mask_rows(lost, a0, a1)
                                      for a0, a1 in zip(self._base, self._state, strict=True)))  # fmt: skip
        self._done = terminated | truncated
        self._obs = obs
        info = {
            "episode_time": self._out(torch.where(restart, 0.0, t_episode)),
            "_episode_time": self._out(torch.ones_like(restart)),
            "rotor_saturated": self._out(traj.saturated.float().mean((0, 2))),
            "_rotor_saturated": self._out(torch.ones_like(restart)),
        }
        if traj.nonfinite:
            msgs = np.full(self.num_envs, "", dtype=object)
            for e in traj.nonfinite:
                msgs[e.world] = str(e)
            info["nonfinite"], info["_nonfinite"] = msgs, lost.cpu().numpy()
        return (
            self._out(obs.clone()),
            self._out(reward),
            self._out(terminated),
            self._out(truncated),
            info,
        )

    def close_extras(self, **kwargs):
        self._state = None
