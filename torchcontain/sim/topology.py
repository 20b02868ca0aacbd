"""Graph generators: the follower topology ``A`` and the leader pinning of any team size.

Each generator returns a tensor in the conventions of :mod:`torchcontain.sim.graph`
(``A[i, j] > 0``: follower ``i`` receives from follower ``j``; ``pinning[i, v] > 0``:
follower ``i`` receives leader ``v``); :func:`make_graph` validates the pair by building a
:class:`~torchcontain.sim.graph.CommunicationGraph`. Random generators draw only from the
``torch.Generator`` they are given, so a seed fixes the graph.

With ``n_f = 4, n_l = 5``, ``("ring", "sparse")`` is the paper's graph (:mod:`torchcontain.paper`,
D13).
"""

from __future__ import annotations

import torch

from torchcontain.checks import check_count, is_real
from torchcontain.sim.graph import CommunicationGraph

__all__ = [
    "GRAPHS",
    "PINNINGS",
    "GraphBatch",
    "follower_adjacency",
    "make_graph",
    "pinning_pattern",
]

#: Follower topologies: directed ring (``i`` hears ``i - 1``), random strongly connected
#: digraph of a given mean in-degree, complete graph.
GRAPHS = ("ring", "random", "complete")
#: Pinning patterns: ``sparse`` (follower ``i`` hears leaders ``i`` and ``i + 1`` mod ``n_l``,
#: and leaders beyond ``n_f + 1`` are spread round-robin, so every leader is heard),
#: ``single`` (follower 0 hears every leader), ``random`` (each leader heard by one random
#: follower, plus each other pair with probability ``1 / n_f``).
PINNINGS = ("sparse", "single", "random")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {choices}, got {value!r}")


def follower_adjacency(
    kind: str,
    n_f: int,
    *,
    mean_degree: float = 2.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device=None,
) -> torch.Tensor:
    """Unit-weight follower adjacency ``A`` (n_f, n_f) of a topology in :data:`GRAPHS`.

    ``random``: a directed Hamiltonian cycle through a random permutation (so the graph is
    strongly connected) plus uniformly drawn extra edges until the edge count is
    ``round(mean_degree * n_f)``; ``mean_degree`` (mean in-degree) must lie in
    ``[1, n_f - 1]`` (ignored for ``n_f = 1``, which has no edges).
    """
    _check_choice("graph", kind, GRAPHS)
    n_f = check_count("n_f", n_f)
    A = torch.zeros(n_f, n_f, dtype=dtype)
    if n_f == 1:
        return A.to(device)
    i = torch.arange(n_f)
    if kind == "ring":
        A[i, (i - 1) % n_f] = 1.0
    elif kind == "complete":
        A = 1.0 - torch.eye(n_f, dtype=dtype)
    else:
        if not (is_real(mean_degree) and 1.0 <= mean_degree <= n_f - 1):  # float() takes "2"
            raise ValueError(
                f"mean_degree: expected a mean in-degree in [1, n_f - 1] = [1, {n_f - 1}] for "
                f"{n_f} followers, got {mean_degree!r}"
            )
        perm = torch.randperm(n_f, generator=generator)
        A[perm, perm.roll(1)] = 1.0
        free = ((A == 0) & ~torch.eye(n_f, dtype=torch.bool)).flatten().nonzero().flatten()
        extra = round(float(mean_degree) * n_f) - n_f
        pick = free[torch.randperm(free.numel(), generator=generator)[:extra]]
        A.view(-1)[pick] = 1.0
    return A.to(device)


def pinning_pattern(
    kind: str,
    n_f: int,
    n_l: int,
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device=None,
) -> torch.Tensor:
    """Unit-weight leader pinning (n_f, n_l) of a pattern in :data:`PINNINGS`; every leader is
    heard by at least one follower."""
    _check_choice("pinning", kind, PINNINGS)
    n_f, n_l = check_count("n_f", n_f), check_count("n_l", n_l)
    P = torch.zeros(n_f, n_l, dtype=dtype)
    i = torch.arange(n_f)
    if kind == "sparse":
        P[i, i % n_l] = 1.0
        P[i, (i + 1) % n_l] = 1.0
        v = torch.arange(min(n_f + 1, n_l), n_l)
        P[v % n_f, v] = 1.0
    elif kind == "single":
        P[0] = 1.0
    else:
        P[torch.randint(n_f, (n_l,), generator=generator), torch.arange(n_l)] = 1.0
        extra = torch.rand(n_f, n_l, generator=generator, dtype=dtype) < 1.0 / n_f
        P[extra] = 1.0
    return P.to(device)


def make_graph(
    graph: str = "ring",
    pinning: str = "sparse",
    n_f: int = 4,
    n_l: int = 5,
    *,
    mean_degree: float = 2.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device=None,
) -> CommunicationGraph:
    """A validated :class:`CommunicationGraph` from a topology and a pinning pattern.

    The adjacency is drawn before the pinning, both from ``generator``.
    """
    kw = dict(generator=generator, dtype=dtype, device=device)
    A = follower_adjacency(graph, n_f, mean_degree=mean_degree, **kw)
    return CommunicationGraph(A, pinning_pattern(pinning, n_f, n_l, **kw))


class GraphBatch:
    """One validated :class:`CommunicationGraph` per world, stacked: ``A`` (W, n_f, n_f),
    ``pinning`` (W, n_f, n_l), ``M`` (W, n_f, n_f). The simulator takes it like one graph."""

    def __init__(self, graphs: list[CommunicationGraph]):
        if not graphs:
            raise ValueError("GraphBatch: expected at least one graph")
        shapes = {(g.n_f, g.n_l) for g in graphs}
        if len(shapes) != 1:
            raise ValueError(
                f"GraphBatch: every world needs the same team, got (n_f, n_l) {shapes}"
            )
        self.graphs = list(graphs)
        self.A = torch.stack([g.A for g in graphs])
        self.pinning = torch.stack([g.pinning for g in graphs])
        self.M = torch.stack([g.M for g in graphs])
        self.n_f, self.n_l = graphs[0].n_f, graphs[0].n_l
        self.dtype, self.device = self.A.dtype, self.A.device

    def to(self, device=None, dtype: torch.dtype | None = None) -> GraphBatch:
        return GraphBatch([g.to(device, dtype) for g in self.graphs])
