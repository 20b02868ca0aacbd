"""Learning and flying the cascade containment controller on a scenario.

The library side of ``train.paper`` and ``train.evaluate`` (the scripts only parse
arguments, log and write files). The steps follow Algorithm 1 for each channel:

1. :func:`collect_attitude_data` -- hover experiment: constant thrust, attitude loop under a
   weak admissible policy plus exploration on ``u_Theta`` and on the disturbance torque.
2. :func:`make_learner` on that buffer -> learned attitude actor.
3. :func:`collect_position_data` -- the scenario flown by the cascade with the attitude
   channel's behaviour policy and a behaviour position policy plus exploration on ``u_p``
   and on the disturbance force (D7).
4. :func:`make_learner` on that buffer -> learned position actor.
5. :func:`fly` -- the scenario under the learned cascade (or a model-based one, for
   comparison), returning the arrays of ``trajectories.npz``.

Model-free (docs/paper-deviations.md, D1): data collection, the learner and the learned
cascade see only recorded signals -- states, the commands as applied, and the exogenous
disturbance as the environment applies it (force [N], torque [N m]: the scenario's plus the
exploratory injection). No vehicle number is passed to them; the one number the cascade
needs, the translational input gain ``b_p`` of the feedforward and hover command, is
*estimated* from the hover experiment's recorded velocities (:func:`estimate_thrust_gain`).
Only the world's and the comparison's side read ``scenario.params`` (D1 lists them); the
learner reads the states as the controller measured them (D36).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torchcontain.control.policies import CHANNEL_STATE_SIZES, LinearPolicy
from torchcontain.experiments.builders import N_DELTA, N_INPUT, initial_gain
from torchcontain.experiments.collection import (
    collect_attitude_data,
    collect_position_data,
    estimate_thrust_gain,
)
from torchcontain.experiments.scenarios import Scenario
from torchcontain.irl import (
    BatchedMLP,
    Gradient,
    IntervalBuffer,
    LeastSquares,
    LinearApproximator,
    PolicyIteration,
    PolynomialFeatures,
    ResidualValue,
)
from torchcontain.irl.gradient import NonFiniteLossError
from torchcontain.irl.initial import initial_gain_from_data
from torchcontain.workflow.config import ChannelLearnerConfig, ExperimentConfig


def make_approximators(
    n_f: int,
    dtype=torch.float64,
    device=None,
    value: str = "quadratic",
    mlp_width: int = 32,
    n_state: int = N_DELTA,
    mlp_skip: bool = True,
) -> dict:
    """The approximators of eq. (19) for one channel of ``n_f`` followers on a state of
    ``n_state`` (6, or 9 with integral action).

    Value: quadratic basis in ``delta`` (21 terms for 6 states, the LQ value ``delta^T P delta``),
    or an MLP (one tanh hidden layer of ``mlp_width``, Xavier initialisation seeded with 0):
    with ``mlp_skip`` a :class:`~torchcontain.irl.ResidualValue`, the quadratic plus the
    network with a linear output layer starting at zero (D45); without, the network alone,
    ``output="square"`` (non-negative, zero at 0; ``max(8, n_state)`` squared outputs, so that
    its Hessian at 0, of rank at most that, can be the channel's positive definite kernel);
    actor and disturbance: linear basis (``u = K delta``, ``Delta = L delta``).
    """
    quad = PolynomialFeatures(n_state, quadratic=True)
    lin = lambda: PolynomialFeatures(n_state, quadratic=False, linear=True)  # noqa: E731
    J = LinearApproximator(quad, 1, n_f, dtype=dtype, device=device)
    if value == "mlp":
        gen = torch.Generator().manual_seed(0)
        net = BatchedMLP(
            n_state,
            (mlp_width,),
            1,
            n_f,
            output="linear" if mlp_skip else "square",
            square_dim=max(8, n_state),
            generator=gen,
            dtype=dtype,
        ).to(device)
        J = ResidualValue(J, net) if mlp_skip else net
    return {
        "value": J,
        "actor": LinearApproximator(lin(), N_INPUT, n_f, dtype=dtype, device=device),
        "disturbance": LinearApproximator(lin(), N_INPUT, n_f, dtype=dtype, device=device),
    }


def make_learner(buffer: IntervalBuffer, cfg: ChannelLearnerConfig, seed: int) -> PolicyIteration:
    """Algorithm 1 for one channel of every follower at once (batch = followers)."""
    Z = buffer.data().Z
    n_f = Z.shape[0]
    if Z.shape[-1] != cfg.n_state:
        from torchcontain.workflow.config import ConfigError

        raise ConfigError(
            f"learner.<channel>.integral_weight: the buffer holds states of {Z.shape[-1]}, "
            f"the channel's config {cfg.n_state} (integral_weight = {cfg.integral_weight})"
        )
    apx = make_approximators(
        n_f, Z.dtype, Z.device, cfg.value, cfg.mlp_width, cfg.n_state, cfg.mlp_skip
    )
    Q, R = cfg.Q_matrix(Z.dtype, Z.device), cfg.R_matrix(Z.dtype, Z.device)
    if cfg.initial_policy == "identified":
        K0 = initial_gain_from_data(buffer, Q, R, cfg.gamma2, cfg.alpha)
    else:
        K0 = initial_gain(cfg, n_f, dtype=Z.dtype, device=Z.device)
    solver = (
        LeastSquares(ridge=cfg.ridge)
        if cfg.solver == "lstsq"
        else Gradient(
            optimizer=cfg.solver,
            lr=cfg.gd_lr,
            lr_final=cfg.gd_lr_final,
            schedule=cfg.gd_schedule,
            steps=cfg.gd_steps,
            batch_size=cfg.gd_batch_size or None,
            precondition=cfg.gd_precondition,
            hidden_steps=cfg.gd_hidden_steps,
            hidden_lr=cfg.gd_hidden_lr,
            hidden_lr_decay=cfg.gd_hidden_lr_decay,
            output_ridge=cfg.gd_output_ridge,
        )
    )
    return PolicyIteration(
        buffer,
        apx["value"],
        apx["actor"],
        apx["disturbance"],
        Q=Q,
        R=R,
        gamma2=cfg.gamma2,
        alpha=cfg.alpha,
        initial_policy=K0,
        solver=solver,
        eps_u=cfg.eps_u,
        eps_delta=cfg.eps_delta,
        seed=seed,
    )


CHANNELS = ("attitude", "position")
#: Top-level keys of a training checkpoint (docs: README "Checkpoint format").
CHECKPOINT_KEYS = ("config", "counters", "policies", "estimates", "replay", "rng")


def _generator(seed: int, channel: str) -> torch.Generator:
    # One generator per channel, so that resuming one channel's data never depends on how
    # far the other one's random stream had advanced.
    return torch.Generator().manual_seed(int(seed) * 2 + CHANNELS.index(channel))


#: Configuration that changes only what a run shows, not what it computes: a resume may change it.
DISPLAY_KEYS = ("log.quiet", "log.progress")


def _without_display(config: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    for key in DISPLAY_KEYS:
        section, name = key.split(".")
        if isinstance(out.get(section), dict):
            out[section].pop(name, None)
    return out


def check_resumable(payload: dict, config: dict) -> None:
    """Raise :class:`~torchcontain.workflow.checkpoint.CheckpointError` naming the fields in
    which the configuration ``config`` (``to_dict``) differs from the one ``payload`` was
    written with: a resumed run continues the same run or none. The display settings
    (:data:`DISPLAY_KEYS`) may differ, and the saved configuration is read as the version that
    wrote it meant it (:func:`~torchcontain.workflow.config.saved_config`: a field added since
    takes the default it had then, so a library update alone does not stop a resume)."""
    from torchcontain.workflow.checkpoint import CheckpointError
    from torchcontain.workflow.config import ConfigError, saved_config
    from torchcontain.workflow.schema import config_differences, to_dict

    try:
        written = to_dict(saved_config(payload["config"]))
    except ConfigError as exc:
        raise CheckpointError(f"resume: the checkpoint's config: {exc}") from exc
    saved, given = _without_display(written), _without_display(config)
    if saved != given:
        raise CheckpointError(
            "resume: the checkpoint was written with a different configuration ("
            f"{config_differences(saved, given)}); resume with the same config, or start a new run"
        )


class CascadeTrainer:
    """Algorithm 1 for the attitude, then the position channel of every follower, resumable.

    The trainer holds the replay buffers and the policy-iteration objects; after every
    policy iteration it hands a checkpoint payload to ``save`` (so a killed run redoes at
    most that iteration). It prints nothing: ``on_report(channel, report, step)`` receives
    every :class:`~torchcontain.irl.IterationReport` with the global iteration counter and
    ``progress(desc)`` may return a ``fraction -> None`` callback for long simulations.

    Parameters
    ----------
    cfg : ExperimentConfig
    scenario : Scenario
    save : callable ``(payload, step) -> None``, optional
    on_report, progress : callables, optional
    on_data : callable ``(channel, sim_steps_per_s, step) -> None``, optional
        Called after each data collection.
    """

    def __init__(
        self, cfg, scenario: Scenario, save=None, on_report=None, progress=None, on_data=None
    ):
        from torchcontain.workflow.config import to_dict

        self.cfg, self.scenario = cfg, scenario
        self._config_dict = to_dict(cfg)
        self.save_fn, self.on_report, self.progress, self.on_data = (
            save,
            on_report,
            progress,
            on_data,
        )
        self.stage = CHANNELS[0]
        self.buffers: dict[str, IntervalBuffer | None] = {c: None for c in CHANNELS}
        self.learners: dict[str, PolicyIteration | None] = {c: None for c in CHANNELS}
        self._pending: dict[str, dict | None] = {c: None for c in CHANNELS}
        self.data_wall_s: dict[str, float] = {}
        self.sim_steps_per_s: dict[str, float] = {}
        #: Estimates from the recorded data: ``b_p_hat`` (n_f,) and its fit report (D1).
        self.estimates: dict | None = None

    # ---------------------------------------------------------------- persistence
    @property
    def global_step(self) -> int:
        return sum(pi.iteration for pi in self.learners.values() if pi is not None) + sum(
            int(sd["iteration"])
            for c, sd in self._pending.items()
            if sd is not None and self.learners[c] is None
        )

    def payload(self, include_replay: bool = True) -> dict:
        """Checkpoint payload: config, counters, learner states, replay buffers, RNG states."""
        from torchcontain.workflow.checkpoint import rng_state

        counters = {"stage": self.stage, "global_step": self.global_step}
        policies = {}
        for c in CHANNELS:
            pi = self.learners[c]
            sd = pi.state_dict() if pi is not None else self._pending[c]
            counters[f"iterations_{c}"] = 0 if sd is None else int(sd["iteration"])
            policies[c] = sd
        replay = (
            {c: (b.state_dict() if b is not None else None) for c, b in self.buffers.items()}
            if include_replay
            else None
        )
        return {
            "config": self._config_dict,
            "counters": counters,
            "policies": policies,
            "estimates": self.estimates,
            "replay": replay,
            "rng": rng_state(),
        }

    def load_payload(self, payload: dict) -> None:
        """Continue from a checkpoint written by :meth:`payload` (same config)."""
        from torchcontain.workflow.checkpoint import set_rng_state

        check_resumable(payload, self._config_dict)
        self.stage = payload["counters"]["stage"]
        replay = payload.get("replay") or {}
        for c in CHANNELS:
            sd = replay.get(c)
            if sd is not None:
                cfg_c = getattr(self.cfg.learner, c)
                buf = IntervalBuffer(self._dt(c), cfg_c.delta_T)
                buf.load_state_dict(sd)
                self.buffers[c] = buf
            self._pending[c] = payload["policies"].get(c)
        self.estimates = payload.get("estimates")
        set_rng_state(payload["rng"])

    def _save(self) -> None:
        if self.save_fn is not None:
            self.save_fn(self.payload(), self.global_step)

    # ---------------------------------------------------------------- stages
    def _dt(self, channel: str) -> float:
        return self.cfg.sim.attitude_dt if channel == "attitude" else self.cfg.sim.position_dt

    def _collect(self, channel: str) -> IntervalBuffer:
        import time

        cfg_c = getattr(self.cfg.learner, channel)
        gen = _generator(self.cfg.learner.seed, channel)
        cb = self.progress(f"{channel} data") if self.progress else None
        t0 = time.perf_counter()
        if channel == "attitude":
            buf, traj = collect_attitude_data(
                self.scenario, cfg_c, self._dt(channel), gen, progress=cb
            )
            b_hat, report = estimate_thrust_gain(traj, cfg_c.delta_T)
            self.estimates = {"b_p_hat": b_hat.detach().cpu(), **report}
        else:
            # The behaviour attitude loop (not the learned, stiff one) flies the position data:
            # the flight is then non-stiff and RK4 gives data that satisfy the dynamics to
            # ~1e-9, and the recorded nu_a makes the data exact whatever the attitude does (D7).
            behaviour = LinearPolicy(
                initial_gain(
                    self.cfg.learner.attitude,
                    self.scenario.n_followers,
                    dtype=self.scenario.followers0.dtype,
                    device=self.scenario.followers0.device,
                )
            )
            buf, traj = collect_position_data(
                self.scenario,
                cfg_c,
                self.cfg.control,
                behaviour,
                self.b_p_hat(),
                self._dt(channel),
                "rk4",
                gen,
                progress=cb,
            )
        wall = time.perf_counter() - t0
        self.data_wall_s[channel] = wall
        self.sim_steps_per_s[channel] = (len(traj) - 1) / wall
        if self.on_data is not None:
            self.on_data(channel, self.sim_steps_per_s[channel], self.global_step)
        return buf

    def _learner(self, channel: str) -> PolicyIteration:
        if self.learners[channel] is None:
            cfg_c = getattr(self.cfg.learner, channel)
            pi = make_learner(self.buffers[channel], cfg_c, self.cfg.learner.seed)
            if self._pending[channel] is not None:
                pi.load_state_dict(self._pending[channel])
                self._pending[channel] = None
            self.learners[channel] = pi
        return self.learners[channel]

    def run(self) -> dict:
        """Run (or finish) both channels; returns ``{channel: PIResult-like dict}``."""
        summary = {}
        for channel in CHANNELS:
            if self.stage == "done" or CHANNELS.index(self.stage) > CHANNELS.index(channel):
                pi = self._learner(channel)
                summary[channel] = {"iterations": pi.iteration, "converged": pi.converged}
                continue
            if self.buffers[channel] is None:
                self.buffers[channel] = self._collect(channel)
                self._save()
            pi = self._learner(channel)
            cfg_c = getattr(self.cfg.learner, channel)
            while not pi.converged and pi.iteration < cfg_c.max_iterations:
                try:
                    report = pi.step()
                except NonFiniteLossError as e:  # the last saved checkpoint stays the good one
                    raise NonFiniteLossError(e.learners, e.step, e.iteration, channel) from None
                if self.on_report is not None:
                    self.on_report(channel, report, self.global_step)
                self._save()
            summary[channel] = {
                "iterations": pi.iteration,
                "converged": pi.converged,
                "hit_iteration_cap": not pi.converged,
            }
            self.stage = (
                CHANNELS[CHANNELS.index(channel) + 1] if channel != CHANNELS[-1] else "done"
            )
            self._save()
        return summary

    # ---------------------------------------------------------------- results
    def b_p_hat(self) -> torch.Tensor:
        """The estimated translational input gain (n_f,) (after the attitude data)."""
        return estimates_b_p_hat(self.estimates)

    def attitude_policy(self) -> LinearPolicy:
        return LinearPolicy(self._learner("attitude").actor.gain().detach())

    def position_policy(self) -> LinearPolicy:
        return LinearPolicy(self._learner("position").actor.gain().detach())


def load_policies(payload: dict, dtype=torch.float64, device=None) -> dict[str, LinearPolicy]:
    """The learned actors of a checkpoint as controller policies, checked key by key and shape by shape."""
    from torchcontain.workflow.checkpoint import CheckpointError, load_state_dict_strict

    pols = payload.get("policies") or {}
    out = {}
    for c in CHANNELS:
        sd = pols.get(c)
        if sd is None or "actor" not in sd:
            raise CheckpointError(
                f"checkpoint: no learned {c} policy (policies.{c}.actor); was training finished?"
            )
        n_f, n = sd["actor"]["weight"].shape[0], sd["actor"]["weight"].shape[-1]
        if n not in CHANNEL_STATE_SIZES:
            raise CheckpointError(
                f"checkpoint: policies.{c}.actor takes {n} states, expected "
                f"{CHANNEL_STATE_SIZES[0]} or {CHANNEL_STATE_SIZES[1]} (integral action)"
            )
        actor = make_approximators(n_f, dtype=dtype, device=device, n_state=n)["actor"]
        # Per-learner normalisation buffers get their (n_f, .) shape from a fit; the values
        # are then overwritten by the checkpoint's.
        actor.fit_normalization(torch.ones(n_f, 1, n, dtype=dtype, device=device))
        load_state_dict_strict(actor, sd["actor"], name=f"policies.{c}.actor")
        out[c] = LinearPolicy(actor.gain().detach())
    return out


def load_values(payload: dict, learner, dtype=torch.float64, device=None) -> dict:
    """The learned value approximators of a checkpoint, built as ``learner`` (its channels'
    ``value``, ``mlp_width``, ``mlp_skip``) describes them and loaded key by key."""
    from torchcontain.workflow.checkpoint import CheckpointError, load_state_dict_strict

    out = {}
    for c in CHANNELS:
        sd = (payload.get("policies") or {}).get(c) or {}
        if "value" not in sd or "actor" not in sd:
            raise CheckpointError(f"checkpoint: no learned {c} value (policies.{c}.value)")
        n_f, n = sd["actor"]["weight"].shape[0], sd["actor"]["weight"].shape[-1]
        cc = getattr(learner, c)
        value = make_approximators(n_f, dtype, device, cc.value, cc.mlp_width, n, cc.mlp_skip)[
            "value"
        ]
        # Per-learner normalisation buffers get their shapes from a fit (then overwritten).
        value.fit_normalization(torch.ones(n_f, 1, n, dtype=dtype, device=device))
        net = getattr(value, "mlp", value)
        if isinstance(net, BatchedMLP):
            net.set_output_scale(torch.ones(n_f, dtype=dtype, device=device))
        load_state_dict_strict(value, sd["value"], name=f"policies.{c}.value")
        out[c] = value
    return out


def value_hessians(value, n_f: int, n: int) -> torch.Tensor:
    """``d^2 J / d Z^2`` at ``Z = 0`` of a batched scalar approximator, (n_f, n, n)."""
    p = next(value.parameters())
    Z0 = torch.zeros(n_f, n, dtype=p.dtype, device=p.device)

    def total(Z):  # each follower's value of its own Z: the Hessian is block diagonal
        return value(Z.reshape(n_f, 1, n)).sum()

    # Block diagonal: the Hessian-vector product along e_j on every follower at once is
    # column j of every follower's block (n products, not the (n_f n)^2 Hessian).
    grad = torch.func.grad(total)
    E = torch.eye(n, dtype=p.dtype, device=p.device)
    cols = [torch.func.jvp(grad, (Z0,), (E[j].expand(n_f, n),))[1] for j in range(n)]
    return torch.stack(cols, -1).detach()


def estimates_b_p_hat(estimates: dict | None, dtype=torch.float64, device=None) -> torch.Tensor:
    """``b_p_hat`` (n_f,) of a checkpoint's ``estimates`` entry, with a clear error when absent."""
    from torchcontain.workflow.checkpoint import CheckpointError

    if not estimates or "b_p_hat" not in estimates:
        raise CheckpointError(
            "checkpoint: no estimated input gain (estimates.b_p_hat); it is written "
            "after the attitude data collection"
        )
    b = torch.as_tensor(estimates["b_p_hat"], dtype=dtype, device=device)
    if b.ndim != 1 or not bool(torch.isfinite(b).all() and (b > 0).all()):
        raise CheckpointError(
            "checkpoint: estimates.b_p_hat: expected one finite gain > 0 a follower, shape "
            f"(n_f,), got {b.tolist()}"
        )
    return b


class TrainedCascade(NamedTuple):
    """What :func:`load_trained` reads from a training checkpoint."""

    #: The run's configuration as it meant it (:func:`~torchcontain.workflow.config.saved_config`).
    config: ExperimentConfig
    #: ``{"position": LinearPolicy, "attitude": LinearPolicy}``, the learned actors' gains.
    policies: dict[str, LinearPolicy]
    #: ``b_p_hat (n_f,)`` [m/s^2 per (rad/s)^2], the data-driven input-gain estimate.
    b_p_hat: torch.Tensor
    #: The whole checkpoint (its ``counters``, ``estimates``, ``policies``' values, ...).
    payload: dict


def load_trained(path, dtype=torch.float64, device="cpu") -> TrainedCascade:
    """A training checkpoint's learned cascade, as ``train.evaluate`` flies it: the run's
    configuration, the learned policies and ``b_p_hat``, in ``dtype`` on ``device``.

    Raises
    ------
    CheckpointError
        The file is missing, not a training checkpoint (a key of :data:`CHECKPOINT_KEYS`
        absent), has no learned policy of a channel or no ``b_p`` estimate, or a config that
        does not read (an unknown key, a bad value); the message names what is wrong.
    ValueError
        ``dtype`` is not a float dtype, or ``device`` names no device of this machine.
    """
    from torchcontain.workflow.checkpoint import CheckpointError, load_checkpoint
    from torchcontain.workflow.config import ConfigError, saved_config

    if dtype not in (torch.float32, torch.float64):  # the policies' weights are real floats
        raise ValueError(f"dtype: expected torch.float64 or torch.float32, got {dtype!r}")
    payload = load_checkpoint(path, map_location=device, expected_keys=CHECKPOINT_KEYS)
    try:
        cfg = saved_config(payload["config"])
    except ConfigError as exc:  # the file's fault, not the command line's
        raise CheckpointError(f"checkpoint '{path}': its config: {exc}") from exc
    return TrainedCascade(
        cfg,
        load_policies(payload, dtype=dtype, device=device),
        estimates_b_p_hat(payload.get("estimates"), dtype=dtype, device=device),
        payload,
    )
