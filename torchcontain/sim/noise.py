"""Seeded random streams of the world (wind turbulence, packet loss, sensor noise).

World ``w`` of seed ``s`` draws stream ``k`` from its own ``torch.Generator``, seeded by
``numpy.random.SeedSequence([s, w, k])``, in blocks of a fixed number of samples: sample ``n``
of world ``w`` is the same whether the world flies alone or in a batch of any size, in any
chunk, and however far ahead the flight asks (the randomised parameters of
:mod:`torchcontain.experiments.randomize` use ``SeedSequence([s, w])``, a separate stream).
"""

from __future__ import annotations

import numpy as np
import torch

from torchcontain.checks import check_seed

__all__ = ["STREAMS", "BlockStream", "bind_worlds", "world_generator"]

#: Stream number of each random process of the world.
STREAMS = {"wind": 1, "links": 2, "sensors": 3, "accelerometer": 4}


def world_generator(seed: int, world: int, stream: str | None = None) -> torch.Generator:
    """The generator of ``world`` for ``seed`` (and ``stream``, a key of :data:`STREAMS`)."""
    key = [check_seed("seed", seed), int(world)] + ([] if stream is None else [STREAMS[stream]])
    state = np.random.SeedSequence(key).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def _ids(worlds):
    """World indices as a list (None stays None: bound to ``0 .. W-1`` at first use)."""
    return None if worlds is None else [int(w) for w in worlds]


def bind_worlds(part, worlds="keep"):
    """A fresh copy of ``part`` (a world's random process, or a sum of disturbances holding
    some) bound to the world indices ``worlds`` (``"keep"``: its own binding). Parts without
    random streams are returned as they are. A simulator samples its own copies (they hold
    state: the streams' positions, the filters', the delay line)."""
    if part is None:
        return None
    if hasattr(part, "terms"):  # a SumDisturbance
        return type(part)(*(bind_worlds(t, worlds) for t in part.terms))
    if hasattr(part, "for_worlds"):
        return part.for_worlds(part.worlds if worlds == "keep" else worlds)
    return part


class BlockStream:
    """Per-world draws ``(P, block, *shape)`` (float64, CPU), block after block.

    Parameters
    ----------
    seed : int
    worlds : sequence of int
        The world indices of the batch's rows.
    stream : str
        A key of :data:`STREAMS`.
    shape : tuple of int
        One sample's shape (per world).
    block : int
        Samples per block.
    kind : {"normal", "uniform"}
        Standard normal or uniform on [0, 1).

    Block ``b`` is drawn after blocks ``0 .. b-1`` from each world's generator; asking for an
    earlier block than the last one restarts the generators (a replay is rare: after a
    non-finite state, or a second flight).
    """

    def __init__(self, seed, worlds, stream, shape, block=256, kind="normal"):
        if kind not in ("normal", "uniform"):
            raise ValueError(f"BlockStream: kind must be 'normal' or 'uniform', got {kind!r}")
        self.seed, self.worlds = check_seed("seed", seed), [int(w) for w in worlds]
        self.stream = stream
        self.shape, self.block, self.kind = tuple(shape), int(block), kind
        self._restart()

    def _restart(self):
        self._gens = [world_generator(self.seed, w, self.stream) for w in self.worlds]
        self._index, self._last = -1, None

    def _draw(self, gen):
        size = (self.block, *self.shape)
        if self.kind == "normal":
            return torch.randn(size, generator=gen, dtype=torch.float64)
        return torch.rand(size, generator=gen, dtype=torch.float64)

    def get(self, b: int) -> torch.Tensor:
        """Block ``b``: ``(P, block, *shape)``."""
        if b < self._index:
            self._restart()
        while self._index < b:
            self._last = torch.stack([self._draw(g) for g in self._gens])
            self._index += 1
        return self._last

    def sample(self, n: int) -> torch.Tensor:
        """Sample ``n``: ``(P, *shape)``."""
        return self.get(n // self.block)[:, n % self.block]
