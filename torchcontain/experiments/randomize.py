"""Randomised worlds: a batch of ``W`` variations of a scenario, drawn from ranges, built in
one call and flown in one batched rollout.

World ``k`` of seed ``s`` is drawn from its own ``torch.Generator``, seeded by
``numpy.random.SeedSequence([s, k])``: one vector of uniforms per world, mapped to every
parameter in a fixed order (:data:`DRAWN`), so a world is the same whether it is drawn alone or
in a batch of any size, in any chunk. A range ``[lo, hi]`` is uniform, or, for a name listed
in ``ranges.normal``, a normal of mean ``(lo + hi) / 2`` and standard deviation
``(hi - lo) / 4`` clamped to ``[lo, hi]`` (the 4.6 % beyond 2 sigma lands on the bounds).
"""

from __future__ import annotations

import dataclasses
import numbers

import numpy as np
import torch

from torchcontain.checks import check_count
from torchcontain.experiments.scenarios import Scenario
from torchcontain.sim.disturbances import PaperDisturbance, SumDisturbance
from torchcontain.sim.graph import CommunicationGraph
from torchcontain.sim.noise import bind_worlds, world_generator
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.topology import GraphBatch, follower_adjacency, pinning_pattern
from torchcontain.workflow.validators import check_seed

__all__ = ["DRAWN", "draw_worlds", "world_draws"]

#: (name, per-world shape as a function of (n_f, n_l)) in the order the uniforms are used.
DRAWN = (
    ("mass_scale", lambda f, l: (f,)),
    ("inertia_scale", lambda f, l: (f, 3)),
    ("k_omega_scale", lambda f, l: (f,)),
    ("arm_scale", lambda f, l: (f, 2)),
    ("k_tau_scale", lambda f, l: (f,)),
    ("follower_offset", lambda f, l: (f, 3)),
    ("leader_offset", lambda f, l: (l, 3)),
    ("leader_velocity", lambda f, l: (l, 3)),
    ("disturbance_scale", lambda f, l: ()),
    ("disturbance_phase", lambda f, l: (f,)),
)
#: The neutral value of a parameter whose range is null (not randomised).
_NEUTRAL = {"mass_scale": 1.0, "inertia_scale": 1.0, "k_omega_scale": 1.0, "arm_scale": 1.0,
            "k_tau_scale": 1.0, "disturbance_scale": 1.0}  # fmt: skip


def world_draws(
    ranges, n_f: int, n_l: int, worlds, seed: int = 0, topology=None
) -> dict[str, torch.Tensor]:
    """The drawn values of ``worlds`` (an iterable of world indices): ``name -> (W, *shape)``
    float64 tensors, every name of :data:`DRAWN` (neutral where the range is null), and, with
    ``topology = (graph, pinning, mean_degree)`` (:func:`~torchcontain.sim.topology.make_graph`'s
    kinds), each world's ``A`` (W, n_f, n_f) and ``pinning`` (W, n_f, n_l)."""
    check_seed("seed", seed)
    worlds = list(worlds)
    bad = [k for k in worlds if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0]
    if bad:  # numpy's SeedSequence takes non-negative integers only
        raise ValueError(f"worlds: expected integers >= 0, got {bad[0]!r}")
    shapes = [(name, shape(n_f, n_l)) for name, shape in DRAWN]
    sizes = [int(np.prod(sh, dtype=np.int64)) for _, sh in shapes]
    normal = set(ranges.normal)
    out: dict[str, list] = {name: [] for name, _ in shapes}
    if topology:
        out["A"], out["pinning"] = [], []
    for k in worlds:
        gen = world_generator(seed, k)
        u = torch.rand(sum(sizes), generator=gen, dtype=torch.float64)
        for (name, sh), part in zip(shapes, u.split(sizes), strict=True):
            rng = getattr(ranges, name)
            if rng is None:
                v = torch.full(sh, _NEUTRAL.get(name, 0.0), dtype=torch.float64)
            else:
                lo, hi = rng
                if name in normal:
                    q = torch.special.ndtri(part)
                    v = (0.5 * (lo + hi) + 0.25 * (hi - lo) * q).clamp(lo, hi).reshape(sh)
                else:
                    v = (lo + (hi - lo) * part).reshape(sh)
            out[name].append(v)
        if topology:
            # After the uniforms, from the same generator: the world's own graph.
            kind, pin, degree = topology
            A = follower_adjacency(kind, n_f, mean_degree=degree, generator=gen)
            out["A"].append(A)
            out["pinning"].append(pinning_pattern(pin, n_f, n_l, generator=gen))
    return {name: torch.stack(v) for name, v in out.items()}


def draw_worlds(
    scenario: Scenario, ranges, n_worlds: int, seed: int = 0, start: int = 0
) -> Scenario:
    """Worlds ``start .. start + n_worlds - 1`` of ``scenario`` varied by ``ranges``
    (a :class:`~torchcontain.workflow.experiment.RangesConfig`), as one batched scenario.

    Vehicle numbers are the scenario's times the drawn scales (per follower; inertia and arm per
    axis); follower and leader starts are offset [m], leaders get the drawn initial velocities
    [m/s]; the paper disturbance's amplitudes are scaled per world and its phase shifted per
    follower [rad]. Observers start at their own follower, or (``observer_init='target'``) at
    the drawn world's target. With ``ranges.graph`` every world redraws the scenario's generated
    graph (its topology, pinning pattern and mean degree) and is checked (reachability, strong
    connectivity, the eq.-(7) gain bound), an error naming the world; otherwise the graph is the
    scenario's. The leader dynamics are the scenario's. ``notes["draws"]`` holds
    :func:`world_draws` of these worlds.
    """
    if scenario.n_worlds is not None:
        raise ValueError("draw_worlds: scenario is already a batch of worlds")
    check_count("n_worlds", n_worlds)
    check_count("start", start, least=0)
    n_f, n_l = scenario.n_followers, scenario.n_leaders
    kw = dict(dtype=scenario.followers0.dtype, device=scenario.followers0.device)
    topology = None
    if ranges.graph:
        topology = scenario.notes.get("topology")
        if topology is None:
            raise ValueError(
                "ranges.graph: the scenario has no generated graph to redraw (build it with "
                "scenario_from_config or random_scenario)"
            )
    ids = range(start, start + n_worlds)
    draws = world_draws(ranges, n_f, n_l, ids, seed, topology)
    d = {k: v.to(**kw) for k, v in draws.items()}
    graph = scenario.graph
    if topology:
        graphs = []
        for w, k in enumerate(ids):
            try:
                g = CommunicationGraph(d["A"][w], d["pinning"][w])
                bound = g.observer_gain_lower_bound(scenario.leader_lipschitz)
            except ValueError as e:
                raise ValueError(f"ranges.graph: world {k} (seed {seed}): {e}") from None
            if scenario.observer_gain < bound and scenario.notes.get("gain_check") != "warn":
                raise ValueError(
                    f"ranges.graph: world {k} (seed {seed}): observer gain "
                    f"{scenario.observer_gain:g} 1/s is below its eq.-(7) bound {bound:.4g} 1/s"
                )
            graphs.append(g)
        graph = GraphBatch(graphs)
    p = scenario.params
    params = QuadrotorParams(
        m=p.m * d["mass_scale"],
        J=p.J * d["inertia_scale"],
        k_omega=p.k_omega * d["k_omega_scale"],
        l_t=p.l_t * d["arm_scale"],
        k_tau=p.k_tau * d["k_tau_scale"],
    )
    leaders0 = scenario.leaders0.expand(n_worlds, n_l, 6).clone()
    leaders0[..., :3] += d["leader_offset"]
    leaders0[..., 3:] += d["leader_velocity"]
    followers0 = scenario.followers0.expand(n_worlds, n_f, 12).clone()
    followers0[..., :3] += d["follower_offset"]
    if scenario.notes.get("observer_init") == "target":
        observers0 = torch.linalg.solve(graph.M, graph.pinning) @ leaders0
    elif scenario.notes.get("observer_init") == "zero":
        observers0 = torch.zeros(n_worlds, n_f, 6, **kw)
    else:
        observers0 = followers0[..., :6].clone()
    dist = scenario.disturbance
    terms = dist.terms if isinstance(dist, SumDisturbance) else (dist,)
    if not any(isinstance(d, PaperDisturbance) for d in terms) and (
        ranges.disturbance_scale is not None or ranges.disturbance_phase is not None
    ):
        raise ValueError(
            "ranges.disturbance_scale, ranges.disturbance_phase: only the paper disturbance is "
            f"randomised, the scenario has {type(dist).__name__}"
        )
    scale = d["disturbance_scale"]

    def vary(p):
        if not isinstance(p, PaperDisturbance):
            return p
        shift = d["disturbance_phase"] if p.phase is None else p.phase + d["disturbance_phase"]
        return PaperDisturbance(p.force_scale * scale, p.torque_scale * scale, shift)

    terms = [vary(p) for p in terms]
    # The world's random processes (wind, sensors, links) follow the worlds' indices.
    dist = bind_worlds(SumDisturbance(*terms) if len(terms) > 1 else terms[0], ids)
    notes = {**scenario.notes, "seed": seed, "worlds": (start, start + n_worlds), "draws": draws}
    return dataclasses.replace(
        scenario, params=params, graph=graph, leaders0=leaders0, followers0=followers0,
        observers0=observers0, disturbance=dist, notes=notes,
        links=bind_worlds(scenario.links, ids), sensors=bind_worlds(scenario.sensors, ids),
    )  # fmt: skip
