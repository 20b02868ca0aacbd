"""Worlds as data: the paper's Section IV scenario (every printed number, and a documented
choice where the paper is silent, ``docs/paper-deviations.md``) and teams of any size.

:func:`team_scenario` builds and checks a world from its parts; :func:`paper_scenario` and
:func:`random_scenario` are presets on top of it; :func:`scenario_from_config` builds the
world a :class:`~torchcontain.workflow.config.ScenarioConfig` describes.

A :class:`Scenario` bundles what the simulator needs for one world: vehicle parameters,
communication graph, leader dynamics, disturbances and initial states. It holds no
controller: the cascade controller is built from learned or model-based policies by
:mod:`torchcontain.experiments`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from torchcontain import paper
from torchcontain.checks import check_real, check_seed
from torchcontain.sim.disturbances import PaperDisturbance, ZeroDisturbance
from torchcontain.sim.graph import CommunicationGraph
from torchcontain.sim.leaders import LIPSCHITZ_PAPER, LinearLeaderDynamics, paper_leader_dynamics
from torchcontain.sim.links import LinkLoss
from torchcontain.sim.observer import OBSERVER_INITS
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.sensors import Sensors
from torchcontain.sim.topology import make_graph
from torchcontain.sim.wind import WindDisturbance

#: Named disturbances: the paper's d_p, d_Theta on every follower, or none.
DISTURBANCES = ("paper", "zero")
#: What :func:`team_scenario` does when the observer gain is below the eq.-(7) bound.
GAIN_CHECKS = ("error", "warn")


@dataclass
class Scenario:
    """One world of the containment problem.

    Attributes
    ----------
    params : QuadrotorParams
        Follower parameters, batch shape ``(n_f,)``.
    graph : CommunicationGraph
        Follower graph ``A`` and leader pinning weights.
    leader_dynamics : callable
        ``f_l(zeta) -> zeta_dot`` on ``(..., 6)``.
    leader_lipschitz : float
        Lipschitz constant of ``f_l`` (for the observer-gain bound of eq. (7)).
    observer_gain : float
        ``rho_l`` of eq. (7) [1/s].
    disturbance : callable
        ``d(t, W, n_f, dtype, device) -> (d_p [N], d_Theta [N m])``.
    leaders0, followers0, observers0 : torch.Tensor
        Initial states ``(n_l, 6)``, ``(n_f, 12)``, ``(n_f, 6)``; a batch of randomised worlds
        has ``(W, n_l, 6)``, ... and ``params`` of batch ``(W, n_f)``.
    rotor_tau : float, optional
        First-order rotor time constant [s] (:class:`~torchcontain.sim.actuators.RotorLag`);
        None: the rotors follow their commands at once (the paper's model).
    w2_max_ratio : float, optional
        Upper limit of each rotor's squared speed over its hover value (None: no upper limit).
    links : LinkLoss, optional
        Packet loss on the graph's links (:class:`~torchcontain.sim.links.LinkLoss`).
    sensors : Sensors, optional
        Measurement noise and delay (:class:`~torchcontain.sim.sensors.Sensors`).
    """

    params: QuadrotorParams
    graph: CommunicationGraph
    leader_dynamics: Callable[[torch.Tensor], torch.Tensor]
    leader_lipschitz: float
    observer_gain: float
    disturbance: Callable
    leaders0: torch.Tensor
    followers0: torch.Tensor
    observers0: torch.Tensor
    name: str = "custom"
    notes: dict = field(default_factory=dict)
    rotor_tau: float | None = None
    w2_max_ratio: float | None = None
    links: LinkLoss | None = None
    sensors: Sensors | None = None

    @property
    def n_followers(self) -> int:
        return self.followers0.shape[-2]

    @property
    def n_leaders(self) -> int:
        return self.leaders0.shape[-2]

    @property
    def n_worlds(self) -> int | None:
        """None for one world; ``W`` for a batch of randomised worlds (states ``(W, ., .)``,
        parameters ``(W, n_f)``; :func:`torchcontain.experiments.randomize.draw_worlds`)."""
        return None if self.followers0.ndim == 2 else self.followers0.shape[0]


def _points(name, value, default, shape, kw):
    t = torch.as_tensor(default if value is None else value, **kw)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return t


def team_scenario(
    graph: CommunicationGraph,
    leaders0: torch.Tensor,
    follower_positions: torch.Tensor,
    *,
    params: QuadrotorParams | None = None,
    leader_dynamics: Callable[[torch.Tensor], torch.Tensor] = paper_leader_dynamics,
    leader_lipschitz: float = LIPSCHITZ_PAPER,
    observer_gain: float = paper.OBSERVER_GAIN,
    observer_init: str = "follower",
    disturbance="paper",
    gain_check: str = "error",
    name: str = "custom",
) -> Scenario:
    """A checked world of ``graph.n_l`` leaders and ``graph.n_f`` followers.

    Parameters
    ----------
    graph : CommunicationGraph
        Follower graph and pinning (validated: every follower reached by a leader).
    leaders0 : tensor (n_l, 6)
        Initial leader states ``[p (m), v (m/s)]``.
    follower_positions : tensor (n_f, 3)
        Initial follower positions [m]; followers start at rest and level.
    params : QuadrotorParams, optional
        The followers' true parameters, batch ``(n_f,)``; default the paper's vehicle.
    leader_dynamics, leader_lipschitz
        ``f_l`` on ``(..., 6)`` and its Lipschitz constant [1/s] (for eq. (7)).
    observer_gain : float
        ``varrho_l`` [1/s].
    observer_init : {"follower", "target", "zero"}
        Initial observer states (D4; see :func:`paper_scenario`).
    disturbance : {"paper", "zero"} or callable
        ``d(t, W, n_f, dtype, device) -> (d_p, d_Theta)``.
    gain_check : {"error", "warn"}
        An observer gain below the sufficient bound of eq. (7) raises ``ValueError``
        (default) or warns with :class:`~torchcontain.sim.graph.ObserverGainWarning`.
    """
    if observer_init not in OBSERVER_INITS:
        raise ValueError(f"observer_init: expected one of {OBSERVER_INITS}, got {observer_init!r}")
    if isinstance(disturbance, str) and disturbance not in DISTURBANCES:
        raise ValueError(f"disturbance: expected one of {DISTURBANCES}, got {disturbance!r}")
    if gain_check not in GAIN_CHECKS:
        raise ValueError(f"gain_check: expected one of {GAIN_CHECKS}, got {gain_check!r}")
    observer_gain = check_real("observer_gain", observer_gain, above=0, unit="1/s")
    leader_lipschitz = check_real("leader_lipschitz", leader_lipschitz, at_least=0, unit="1/s")
    n_f, n_l = graph.n_f, graph.n_l
    kw = dict(dtype=graph.dtype, device=graph.device)
    leaders0 = _points("leaders0", leaders0, None, (n_l, 6), kw)
    p_f = _points("follower_positions", follower_positions, None, (n_f, 3), kw)
    if params is None:
        params = QuadrotorParams.paper(n_f, **kw)
    if tuple(params.batch_shape) != (n_f,):
        raise ValueError(
            f"params: expected the batch shape ({n_f},) of {n_f} followers, got "
            f"{tuple(params.batch_shape)}"
        )
    bound = graph.observer_gain_lower_bound(leader_lipschitz)
    if gain_check == "error" and observer_gain < bound:
        raise ValueError(
            f"observer_gain: varrho_l = {observer_gain:g} 1/s is below the sufficient bound "
            f"{bound:.4g} 1/s of eq. (7) for this graph (Lipschitz constant "
            f"{leader_lipschitz:g}); raise the gain, pin more followers, or accept the "
            f"risk (observer_gain_check / gain_check = 'warn')"
        )
    graph.check_observer_gain(observer_gain, leader_lipschitz)  # checks the gain; warns below
    followers0 = torch.cat([p_f, torch.zeros(n_f, 9, **kw)], -1)
    if observer_init == "target":
        observers0 = torch.linalg.solve(graph.M, graph.pinning) @ leaders0
    elif observer_init == "follower":
        observers0 = followers0[:, :6].clone()
    else:
        observers0 = torch.zeros(n_f, 6, **kw)
    if disturbance == "paper":
        disturbance = PaperDisturbance()
    elif disturbance == "zero":
        disturbance = ZeroDisturbance()
    return Scenario(
        params=params.to(graph.device, graph.dtype),
        graph=graph,
        leader_dynamics=leader_dynamics,
        leader_lipschitz=float(leader_lipschitz),
        observer_gain=float(observer_gain),
        disturbance=disturbance,
        leaders0=leaders0,
        followers0=followers0,
        observers0=observers0,
        name=name,
        notes={
            "observer_init": observer_init,
            "observer_gain_bound": bound,
            "gain_check": gain_check,
        },
    )


def paper_scenario(
    observer_init: str = "follower",
    disturbance: str = "paper",
    observer_gain: float = paper.OBSERVER_GAIN,
    leader_positions=None,
    leader_velocities=None,
    follower_positions=None,
    params: QuadrotorParams | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    graph: CommunicationGraph | None = None,
) -> Scenario:
    """Build the Section IV scenario.

    Parameters
    ----------
    observer_init : {"follower", "target", "zero"}
        Initial observer states (paper silent). ``"follower"`` (default, distributed): each
        observer starts at its own follower's position and velocity, the only information a
        follower has at t = 0 (the observer then reaches its target within ~1/(rho_l
        lambda_min) s; the cascade's soft start and thrust bound absorb that transient, D4-D6).
        ``"target"`` (centralised): at the containment target ``(M^-1 W) zeta(0)`` for the
        initial leader states, which needs the whole graph and every leader's state;
        ``"zero"``: all at the origin.
    disturbance : {"paper", "zero"}
        The printed d_p, d_Theta (applied to all four followers) or none.
    observer_gain : float
        rho_l [1/s].
    leader_positions, leader_velocities, follower_positions : array-like, optional
        Overrides of the initial states, shapes (5, 3), (5, 3), (4, 3) [m, m/s]; leaders'
        velocities default to zero (paper silent).
    params : QuadrotorParams, optional
        The followers' true parameters (batch (4,)); default the paper's vehicle.
    graph : CommunicationGraph, optional
        Another graph of 4 followers and 5 leaders; default the paper's (D13).
    """
    kw = dict(dtype=dtype, device=device)
    p_l = _points("leader_positions", leader_positions, paper.LEADER_POSITIONS, (5, 3), kw)
    v_l = _points("leader_velocities", leader_velocities, torch.zeros(5, 3), (5, 3), kw)
    p_f = _points("follower_positions", follower_positions, paper.FOLLOWER_POSITIONS, (4, 3), kw)
    if graph is None:
        graph = CommunicationGraph(
            torch.tensor(paper.ADJACENCY, **kw), torch.tensor(paper.PINNING, **kw)
        )
    sc = team_scenario(
        graph.to(device, dtype),
        torch.cat([p_l, v_l], -1),
        p_f,
        params=params,
        observer_gain=observer_gain,
        observer_init=observer_init,
        disturbance=disturbance,
        name="paper",
    )
    sc.notes["disturbance"] = disturbance
    return sc


def random_team(
    n_followers: int,
    n_leaders: int,
    *,
    graph: str = "random",
    pinning: str = "sparse",
    mean_degree: float = 2.0,
    seed: int = 0,
    spread: float = 20.0,
) -> tuple[CommunicationGraph, torch.Tensor, torch.Tensor]:
    """A seeded graph and starts: ``(graph, leader_positions (n_l, 3), follower_positions
    (n_f, 3))``, float64 on the CPU.

    The graph (:func:`~torchcontain.sim.topology.make_graph`), then the leaders' and the
    followers' positions (uniform in the cube of side ``spread`` [m] centred at the origin)
    are drawn in that order from a ``torch.Generator`` seeded with ``seed``.
    """
    spread = check_real("spread", spread, above=0, unit="m")  # the cube's side
    gen = torch.Generator().manual_seed(check_seed("seed", seed))
    g = make_graph(graph, pinning, n_followers, n_leaders, mean_degree=mean_degree, generator=gen)
    box = lambda n: spread * (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5)  # noqa: E731
    return g, box(n_leaders), box(n_followers)


def random_scenario(
    n_followers: int,
    n_leaders: int,
    *,
    graph: str = "random",
    pinning: str = "sparse",
    mean_degree: float = 2.0,
    seed: int = 0,
    spread: float = 20.0,
    dtype: torch.dtype = torch.float64,
    device=None,
    **options,
) -> Scenario:
    """A random team of ``n_followers`` and ``n_leaders`` at rest: the graph of topology
    ``graph`` (``mean_degree`` its mean in-degree for ``"random"``) and pinning ``pinning``,
    leaders and followers uniform in a cube of side ``spread`` [m], all drawn from ``seed``
    (:func:`random_team`); ``dtype`` and ``device`` of the tensors; ``options`` (e.g.
    ``params``, ``observer_gain`` [1/s], ``disturbance``) go to :func:`team_scenario`."""
    g, p_l, p_f = random_team(
        n_followers,
        n_leaders,
        graph=graph,
        pinning=pinning,
        mean_degree=mean_degree,
        seed=seed,
        spread=spread,
    )
    kw = dict(dtype=dtype, device=device)
    leaders0 = torch.cat([p_l, torch.zeros_like(p_l)], -1).to(**kw)
    sc = team_scenario(g.to(device, dtype), leaders0, p_f.to(**kw), name="random", **options)
    sc.notes["topology"] = (graph, pinning, float(mean_degree))
    return sc


def _vehicle_params(v, n_f: int, dtype) -> QuadrotorParams:
    """The config's vehicle: its preset, with every field that is not None overriding it."""
    base = QuadrotorParams.preset(v.preset, n_f, dtype=dtype)

    def per_follower(name, k):
        x = getattr(v, name)
        if x is None:
            return getattr(base, name)
        t = torch.as_tensor(x, dtype=dtype)
        if t.ndim == (1 if k else 0):
            t = t.expand(n_f, *t.shape)
        if tuple(t.shape) != ((n_f, k) if k else (n_f,)):
            raise ValueError(
                f"scenario.vehicle.{name}: expected one value or one per follower ({n_f}), "
                f"got {x!r}"
            )
        return t

    return QuadrotorParams(
        **{
            n: per_follower(n, k)
            for n, k in (("m", 0), ("J", 3), ("k_omega", 0), ("l_t", 2), ("k_tau", 0))
        }
    )


def scenario_from_config(
    cfg, dtype: torch.dtype = torch.float64, device=None, plant=None
) -> Scenario:
    """Build the scenario described by a :class:`torchcontain.workflow.config.ScenarioConfig`
    (and, optionally, a :class:`~torchcontain.workflow.config.PlantConfig`: rotor dynamics and
    limits).

    Every check runs here, before any flight: a graph that fails (a follower no leader
    reaches, a follower graph that is not strongly connected, an impossible mean degree), an
    observer gain below the eq.-(7) bound (unless ``observer_gain_check='warn'``), shapes of
    the initial states and of per-follower vehicle numbers. Errors name the field.
    """
    from torchcontain.workflow.experiment import PlantConfig, ScenarioConfig
    from torchcontain.workflow.schema import ConfigError

    if not isinstance(cfg, ScenarioConfig):  # e.g. the whole ExperimentConfig
        hint = " (pass its .scenario)" if hasattr(cfg, "scenario") else ""
        raise TypeError(f"cfg: expected a ScenarioConfig{hint}, got {type(cfg).__name__}")
    if plant is not None and not isinstance(plant, PlantConfig):
        raise TypeError(f"plant: expected a PlantConfig or None, got {type(plant).__name__}")
    n_f, n_l = cfg.team_size()
    kw = dict(dtype=dtype, device=device)
    try:
        lead = {}
        if cfg.leader_dynamics == "linear":
            f_l = LinearLeaderDynamics(cfg.leader_matrix)
            lead = dict(leader_dynamics=f_l, leader_lipschitz=f_l.lipschitz)
        if cfg.preset == "paper":
            gen = torch.Generator().manual_seed(cfg.seed)
            graph = make_graph(
                cfg.graph or "ring",
                cfg.pinning or "sparse",
                n_f,
                n_l,
                mean_degree=cfg.mean_degree,
                generator=gen,
            )
            p_l0, p_f0 = paper.LEADER_POSITIONS, paper.FOLLOWER_POSITIONS
        else:
            graph, p_l0, p_f0 = random_team(
                n_f,
                n_l,
                graph=cfg.graph or "random",
                pinning=cfg.pinning or "sparse",
                mean_degree=cfg.mean_degree,
                seed=cfg.seed,
                spread=cfg.spread,
            )
        p_l = _points("leader_positions", cfg.leader_positions, p_l0, (n_l, 3), kw)
        v_l = _points("leader_velocities", cfg.leader_velocities, torch.zeros(n_l, 3), (n_l, 3), kw)
        p_f = _points("follower_positions", cfg.follower_positions, p_f0, (n_f, 3), kw)
        sc = team_scenario(
            graph.to(device, dtype),
            torch.cat([p_l, v_l], -1),
            p_f,
            params=_vehicle_params(cfg.vehicle, n_f, dtype),
            observer_gain=cfg.observer_gain,
            observer_init=cfg.observer_init,
            disturbance=(
                PaperDisturbance(cfg.disturbance_force_scale, cfg.disturbance_torque_scale)
                if cfg.disturbance == "paper"
                else cfg.disturbance
            ),
            gain_check=cfg.observer_gain_check,
            name=cfg.preset,
            **lead,
        )
    except ValueError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith("scenario.") else f"scenario.{msg}") from None
    sc.notes["disturbance"] = cfg.disturbance
    sc.notes["topology"] = (
        cfg.graph or ("ring" if cfg.preset == "paper" else "random"),
        cfg.pinning or "sparse",
        float(cfg.mean_degree),
    )
    if plant is not None:
        apply_plant(sc, plant)
    return sc


def apply_plant(sc: Scenario, plant) -> Scenario:
    """Give ``sc`` (in place) the parts of a :class:`~torchcontain.workflow.config.PlantConfig`:
    rotor dynamics and limits, wind (added to the scenario's disturbance), sensors, packet loss."""
    sc.rotor_tau, sc.w2_max_ratio = plant.rotor_tau, plant.w2_max_ratio
    if plant.wind != "none":
        wind = WindDisturbance(
            plant.wind, plant.wind_speed, math.radians(plant.wind_direction), plant.wind_drag,
            plant.wind_altitude, plant.gust_start, plant.gust_duration, seed=plant.seed,
        )  # fmt: skip
        sc.disturbance = (
            wind if getattr(sc.disturbance, "is_zero", False) else sc.disturbance + wind
        )
    noise = (plant.position_noise_std, plant.attitude_noise_std, plant.accelerometer_noise_std)
    if any(noise) or plant.delay:
        sc.sensors = Sensors(*noise[:2], plant.delay, seed=plant.seed, accelerometer_std=noise[2])
    if plant.packet_loss is not None:
        sc.links = LinkLoss(plant.packet_loss, plant.packet_period, seed=plant.seed)
    return sc
