"""Flying cascades and evaluating them against the paper's claims (no file is written here:
``train.paper`` and ``train.evaluate`` write what :func:`evaluate_cascades` returns)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

import torchcontain.experiments.builders as builders
from torchcontain.control.policies import LinearPolicy, WorldPolicies
from torchcontain.experiments.gains import learned_gains, model_based_solutions
from torchcontain.experiments.scenarios import Scenario
from torchcontain.experiments.trainer import CHANNELS, estimates_b_p_hat
from torchcontain.sim.hull import hull_distance
from torchcontain.sim.noise import bind_worlds
from torchcontain.sim.observer import observer_error
from torchcontain.sim.params import GRAVITY
from torchcontain.workflow.config import ControlConfig


def fly(
    scenario: Scenario,
    position_policy,
    attitude_policy,
    control: ControlConfig,
    b_p_hat,
    duration: float,
    dt: float,
    integrator: str,
    record_dt: float = 0.01,
    progress: Callable[[float], None] | None = None,
    n_worlds: int = 1,
    sim_options: dict | None = None,
    strict: bool = True,
    plant_worlds=None,
) -> list[dict[str, np.ndarray]]:
    """Fly the scenario under a cascade; returns the arrays of ``trajectories.npz``, one dict
    per world (``n_worlds`` copies of the scenario in one batch; with :class:`WorldPolicies`
    each world flies its own policies).

    ``duration`` [s] is flown from ``t = 0`` at the integrator's step ``dt`` [s] (``"radau5"``,
    ``"ros2w"``, ``"ros2"``, ``"exp2"`` or ``"rk4"``) and recorded every ``record_dt`` [s], a
    multiple of ``dt``; ``b_p_hat`` (n_f,) is the position channel's input-gain estimate
    [m/s^2 per (rad/s)^2] the cascade's feedforward and limits use; ``progress`` is called
    with the fraction flown.

    Keys: ``t`` (T,) [s], ``leader_pos`` (T, n_l, 3), ``follower_pos``, ``follower_ref_pos``
    (T, n_f, 3) [m], ``follower_att``, ``follower_att_ref`` (T, n_f, 3) [rad] (``Theta_r`` of
    eq. (20), the reference the paper's attitude claim is measured against),
    ``follower_att_ref_tracked`` (only when the attitude loop tracks a smoothed reference:
    the prefilter's output), ``follower_ref_pos_tracked`` (only when the position loop tracks
    the filtered reference, D42: the filter's ``r``), ``observer_error`` (T, n_f) (norm of eps_oi of eq. (7)),
    ``hull_distance`` (T, n_f) [m], ``rotor_saturated``, ``tilt_limited``, ``thrust_limited``
    (T, n_f), ``accel_demand`` and ``accel_measured`` (T, n_f) [m/s^2] (norm of the
    acceleration the raw command asks for, ``b_p_hat u_p_raw - g e3``, and of the measured
    one). ``sim_options`` go to the simulator (e.g. ``{"compile": True}``).

    ``plant_worlds``: the world indices whose wind, sensor noise and packet loss each world of
    the batch flies (:func:`~torchcontain.sim.noise.bind_worlds`), e.g. ``[0, 0]`` for two
    cascades in the same realisation; default the scenario's own binding.

    ``strict=False``: a world whose state becomes non-finite does not stop the others; its
    arrays are NaN from then on and its dict gets ``nonfinite`` (the message naming the
    world, vehicle, component and time) and ``nonfinite_time`` [s].
    """
    for name, pol in (("position_policy", position_policy), ("attitude_policy", attitude_policy)):
        if isinstance(pol, WorldPolicies) and n_worlds % len(pol.policies):
            # The batch copies (finite-difference worlds, the rate's two ends) repeat the
            # worlds as blocks: world w keeps policies[w % P] only if P divides n_worlds.
            raise ValueError(
                f"fly: {name} has {len(pol.policies)} per-world policies, n_worlds = {n_worlds} "
                f"is not a multiple of it"
            )
    record_every = round(record_dt / dt)
    if record_every < 1 or abs(record_every * dt - record_dt) > 1e-9 * record_dt:
        raise ValueError(f"record_dt: expected a multiple of dt = {dt} s, got {record_dt} s")
    if plant_worlds is not None:
        scenario = dataclasses.replace(
            scenario,
            disturbance=bind_worlds(scenario.disturbance, plant_worlds),
            links=bind_worlds(scenario.links, plant_worlds),
            sensors=bind_worlds(scenario.sensors, plant_worlds),
        )
    sim = builders.make_simulator(scenario, dt, integrator, **(sim_options or {}))
    cascade = builders.make_cascade(sim, position_policy, attitude_policy, control, b_p_hat)
    ctrl = builders.plant_controller(scenario, cascade)
    signals = flight_signals(control)
    with torch.no_grad():
        traj = sim.rollout(
            builders.initial_state(sim, scenario, ctrl, n_worlds=n_worlds),
            ctrl,
            duration,
            record_every=record_every,
            progress=progress,
            strict=strict,
            signals=signals,
        )
    lost = {e.world: e for e in traj.nonfinite}
    g = torch.tensor((0.0, 0.0, GRAVITY), dtype=sim.dtype, device=sim.device)
    b = cascade.b_p_hat.to(sim.dtype).unsqueeze(-1)
    worlds = []
    for w in range(n_worlds):
        lead, fol = traj.leaders[:, w], traj.followers[:, w]
        A, P = (m[w] if m.ndim == 3 else m for m in (sim.A, sim.pinning))  # per-world graphs
        eps = observer_error(traj.observers[:, w], lead, A, P)
        out = {
            "t": traj.t,
            "leader_pos": lead[..., :3],
            "follower_pos": fol[..., :3],
            "follower_ref_pos": traj.observers[:, w, :, :3],
            "follower_att": fol[..., 6:9],
            "follower_att_ref": traj.signals["theta_ref_raw"][:, w],
            "observer_error": eps.norm(dim=-1),
            "hull_distance": hull_distance(fol[..., :3], lead[..., :3], check_finite=w not in lost),
            "rotor_saturated": traj.saturated[:, w],
            "tilt_limited": traj.signals["tilt_limited"][:, w, :, 0],
            "thrust_limited": traj.signals["thrust_limited"][:, w, :, 0],
            "accel_demand": (b * traj.signals["u_p_raw"][:, w] - g).norm(dim=-1),
            "accel_measured": traj.accel[:, w, :, :3].norm(dim=-1),
        }
        if control.attitude_reference == "prefilter":
            out["follower_att_ref_tracked"] = traj.signals["theta_ref"][:, w]
        if control.position_reference == "filtered":
            out["follower_ref_pos_tracked"] = traj.signals["r"][:, w]
        arrays = {k: v.detach().cpu().numpy() for k, v in out.items()}
        if w in lost:
            arrays["nonfinite"] = np.array(str(lost[w]))
            arrays["nonfinite_time"] = np.array(lost[w].time)
        worlds.append(arrays)
    return worlds


def flight_signals(control) -> set[str]:
    """The cascade's signals that :func:`fly` records and reads, under ``control`` (a
    ``ControlConfig``): the attitude reference of eq. (20), the limits' flags, the raw position
    command, and the tracked references where the loops track smoothed ones."""
    signals = {"theta_ref_raw", "tilt_limited", "thrust_limited", "u_p_raw"}
    if control.attitude_reference == "prefilter":
        signals.add("theta_ref")
    if control.position_reference == "filtered":
        signals.add("r")
    return signals


def world_metrics(traj: dict) -> dict:
    """:func:`~torchcontain.workflow.metrics.flight_metrics` of one world of :func:`fly`; a world
    that went non-finite gets NaN metrics and its ``nonfinite`` message instead."""
    from torchcontain.workflow.metrics import METRIC_KEYS, flight_metrics

    if "nonfinite" not in traj:
        return flight_metrics(traj)
    return {**{k: float("nan") for k in METRIC_KEYS}, "nonfinite": str(traj["nonfinite"])}


def check_team(policies: dict, scenario: Scenario, learner=None) -> None:
    """Raise :class:`~torchcontain.workflow.config.ConfigError` unless every policy is for the
    scenario's number of followers (a checkpoint flies the team it was learned for) and, with
    ``learner`` (a ``LearnerConfig``), takes the state its channel's config says (6, or 9 with
    integral action: the model-based comparison is designed from the config)."""
    from torchcontain.workflow.config import ConfigError

    for c in CHANNELS:
        n = policies[c].K.shape[0]
        if n != scenario.n_followers:
            raise ConfigError(
                f"scenario.n_followers: the {c} policy is for {n} followers, the scenario has "
                f"{scenario.n_followers}; a checkpoint flies the team it was learned for"
            )
        if learner is not None and policies[c].n != getattr(learner, c).n_state:
            raise ConfigError(
                f"learner.{c}.integral_weight: the {c} policy takes {policies[c].n} states, "
                f"the config's channel {getattr(learner, c).n_state} "
                f"(integral_weight = {getattr(learner, c).integral_weight})"
            )


@dataclass
class Evaluation:
    """What :func:`evaluate_cascades` returns; ``train/`` writes it to a run directory.

    Attributes
    ----------
    metrics : dict
        The claims of the learned cascade (``flight_metrics``), ``model_based`` (the same for
        the model-based one), the gains and their errors, the ``b_p`` estimate, timings.
    trajectories : dict
        ``{"learned": arrays, "model_based": arrays}``, the arrays of :func:`fly`.
    figures : dict
        The paper's figures of the learned cascade (name -> matplotlib Figure).
    """

    metrics: dict
    trajectories: dict
    figures: dict = field(default_factory=dict)


def evaluate_cascades(
    cfg,
    scenario: Scenario,
    policies: dict[str, LinearPolicy],
    *,
    estimates: dict,
    duration: float | None = None,
    progress=None,
    figures: bool = True,
    strict: bool = False,
    values: dict | None = None,
) -> Evaluation:
    """Fly the learned and the model-based cascade (two worlds of one batch) and measure them.

    Both cascades use the same estimated input gain ``estimates["b_p_hat"]`` (like with
    like); the model-based one has the game-ARE gains of the true plant (eq. (14)) with the
    ``D`` of the learner's ``Delta`` units (:func:`~torchcontain.experiments.gains.channel_matrices`).
    ``duration`` [s]: the flight's length, default ``cfg.sim.duration``; ``progress(desc)`` may
    return a ``fraction -> None`` callback, as for the trainer. Nothing is written: the
    scripts write ``metrics.json``, the trajectories and the figures.
    ``strict=False`` (default): a cascade whose flight goes non-finite gets NaN metrics and its
    ``nonfinite`` message, counted in ``non_finite_worlds``, and the other flies on; ``True``
    raises :class:`~torchcontain.sim.NonFiniteStateError`. ``values``: the learned value
    approximators by channel; their Hessian at 0 over 2 against the game ARE's kernel ``P``
    becomes ``value_hessian_rel_error_<channel>_max`` (Frobenius, relative, worst follower).
    """
    import time

    from torchcontain.workflow.plotting import make_paper_figures

    duration = cfg.sim.duration if duration is None else float(duration)
    record_dt = cfg.sim.dt * cfg.sim.record_every
    check_team(policies, scenario, cfg.learner)
    solutions = model_based_solutions(scenario, cfg.learner)  # (P, K) by channel
    mb = {c: K for c, (_, K) in solutions.items()}
    b_hat = estimates_b_p_hat(
        estimates, dtype=scenario.followers0.dtype, device=scenario.followers0.device
    )
    # World 0 flies the learned cascade, world 1 the model-based one, in one batch.
    pp = WorldPolicies([policies["position"], LinearPolicy(mb["position"])])
    pa = WorldPolicies([policies["attitude"], LinearPolicy(mb["attitude"])])
    cb = progress("flights (learned, model-based)") if progress else None
    t0 = time.perf_counter()
    flown = fly(
        scenario,
        pp,
        pa,
        cfg.control,
        b_hat,
        duration,
        cfg.sim.dt,
        cfg.sim.integrator,
        record_dt=record_dt,
        progress=cb,
        n_worlds=2,
        strict=strict,
        plant_worlds=[0, 0],  # both cascades in the same wind, noise and packet losses
        sim_options={"compile": cfg.sim.compile, **cfg.sim.step_options()},
    )
    wall = time.perf_counter() - t0
    trajs = {"learned": flown[0], "model_based": flown[1]}
    metrics = world_metrics(trajs["learned"])
    metrics["model_based"] = world_metrics(trajs["model_based"])
    metrics["non_finite_worlds"] = sum("nonfinite" in tr for tr in flown)
    K = learned_gains(policies)
    for c in CHANNELS:
        rel = (K[c] - mb[c]).flatten(1).norm(dim=1) / mb[c].flatten(1).norm(dim=1)
        metrics[f"gain_rel_error_{c}_max"] = float(rel.max())
        # Entry by entry, relative to the largest entry of the follower's gain (every axis).
        ent = (K[c] - mb[c]).abs().amax(dim=(1, 2)) / mb[c].abs().amax(dim=(1, 2))
        metrics[f"gain_entry_rel_error_{c}_max"] = float(ent.max())
    if values is not None:
        from torchcontain.experiments.trainer import value_hessians

        for c, (P, _) in solutions.items():
            H = value_hessians(values[c], P.shape[0], P.shape[-1]).to(P)
            rel = (0.5 * H - P).flatten(1).norm(dim=1) / P.flatten(1).norm(dim=1)
            metrics[f"value_hessian_rel_error_{c}_max"] = float(rel.max())
    metrics["gains"] = {
        "learned": {c: K[c].tolist() for c in ("position", "attitude")},
        "model_based": {c: mb[c].tolist() for c in ("position", "attitude")},
    }
    b_true = scenario.params.b_p.to(b_hat)
    metrics["b_p_estimate"] = {
        "b_p_hat": b_hat.tolist(),
        "b_p_true": b_true.tolist(),
        "rel_error_max": float(((b_hat - b_true).abs() / b_true).max()),
    }
    metrics["eval_wall_s"] = wall
    metrics["eval_sim_steps_per_s"] = duration / cfg.sim.dt / wall
    draw = figures and "nonfinite" not in trajs["learned"]
    figs = make_paper_figures(trajs["learned"], label="learned cascade") if draw else {}
    return Evaluation(metrics, trajs, figs)
