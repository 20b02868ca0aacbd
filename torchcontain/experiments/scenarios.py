"""The paper's Section IV scenario: every printed number, and a documented choice where
the paper is silent (see ``docs/paper-deviations.md``).

A :class:`Scenario` bundles what the simulator needs for one world: vehicle parameters,
communication graph, leader dynamics, disturbances and initial states. It holds no
controller: the cascade controller is built from learned or model-based policies by
:mod:`torchcontain.experiments`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from torchcontain import paper
from torchcontain.sim.disturbances import PaperDisturbance, ZeroDisturbance
from torchcontain.sim.graph import CommunicationGraph
from torchcontain.sim.leaders import LIPSCHITZ_PAPER, paper_leader_dynamics
from torchcontain.sim.observer import OBSERVER_INITS
from torchcontain.sim.params import QuadrotorParams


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
        Initial states ``(n_l, 6)``, ``(n_f, 12)``, ``(n_f, 6)``.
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

    @property
    def n_followers(self) -> int:
        return self.followers0.shape[0]

    @property
    def n_leaders(self) -> int:
        return self.leaders0.shape[0]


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
    """
    if observer_init not in OBSERVER_INITS:
        raise ValueError(f"observer_init: expected one of {OBSERVER_INITS}, got {observer_init!r}")
    if disturbance not in ("paper", "zero"):
        raise ValueError(f"disturbance: expected 'paper' or 'zero', got {disturbance!r}")
    kw = dict(dtype=dtype, device=device)

    def arr(name, value, default, shape):
        t = torch.as_tensor(default if value is None else value, **kw)
        if tuple(t.shape) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError(f"{name}: contains NaN or Inf")
        return t

    p_l = arr("leader_positions", leader_positions, paper.LEADER_POSITIONS, (5, 3))
    v_l = arr("leader_velocities", leader_velocities, torch.zeros(5, 3), (5, 3))
    p_f = arr("follower_positions", follower_positions, paper.FOLLOWER_POSITIONS, (4, 3))
    leaders0 = torch.cat([p_l, v_l], -1)
    followers0 = torch.cat([p_f, torch.zeros(4, 9, **kw)], -1)
    graph = CommunicationGraph(
        torch.tensor(paper.ADJACENCY, **kw), torch.tensor(paper.PINNING, **kw)
    )
    if observer_init == "target":
        observers0 = torch.linalg.solve(graph.M, graph.pinning) @ leaders0
    elif observer_init == "follower":
        observers0 = followers0[:, :6].clone()
    else:
        observers0 = torch.zeros(4, 6, **kw)
    return Scenario(
        params=QuadrotorParams.paper(4, dtype=dtype, device=device)
        if params is None
        else params.to(device, dtype),
        graph=graph,
        leader_dynamics=paper_leader_dynamics,
        leader_lipschitz=LIPSCHITZ_PAPER,
        observer_gain=float(observer_gain),
        disturbance=PaperDisturbance() if disturbance == "paper" else ZeroDisturbance(),
        leaders0=leaders0,
        followers0=followers0,
        observers0=observers0,
        name="paper",
        notes={"observer_init": observer_init, "disturbance": disturbance},
    )


def scenario_from_config(cfg, dtype: torch.dtype = torch.float64, device=None) -> Scenario:
    """Build the scenario described by a :class:`torchcontain.workflow.config.ScenarioConfig`."""
    if cfg.preset != "paper":
        raise ValueError(f"scenario.preset: expected 'paper', got {cfg.preset!r}")
    v = cfg.vehicle
    n_f = 4

    def per_follower(x, k):
        t = torch.as_tensor(x, dtype=dtype)
        if t.ndim == (1 if k else 0):
            t = t.expand(n_f, *t.shape)
        if tuple(t.shape) != ((n_f, k) if k else (n_f,)):
            raise ValueError(
                f"scenario.vehicle: expected one value or one per follower ({n_f}), got {x!r}"
            )
        return t

    params = QuadrotorParams(
        m=per_follower(v.m, 0),
        J=per_follower(v.J, 3),
        k_omega=per_follower(v.k_omega, 0),
        l_t=per_follower(v.l_t, 2),
        k_tau=per_follower(v.k_tau, 0),
    )
    return paper_scenario(
        observer_init=cfg.observer_init,
        disturbance=cfg.disturbance,
        observer_gain=cfg.observer_gain,
        leader_positions=cfg.leader_positions,
        leader_velocities=cfg.leader_velocities,
        follower_positions=cfg.follower_positions,
        params=params,
        dtype=dtype,
        device=device,
    )
