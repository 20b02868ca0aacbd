"""Packet loss on the graph's links (``plant.packet_loss``, D37).

Time is cut into packet periods (``plant.packet_period``, a whole number of simulator
steps). In each period every link that carries data to a follower (a follower edge
``a_ij > 0``, a leader pinning ``w_ik > 0``) is down with probability ``p``, independently,
from each world's seeded stream (:mod:`torchcontain.sim.noise`). A follower whose link is down
uses the last value it received on it: the sender's state at the start of the first period
of the outage, held (networked control's zero-order hold). The link keeps its weight, so the
observer's error of eq. (7) is ``sum_j a_ij (x_ij - xi_i) + sum_k w_ik (z_ik - xi_i)`` with
``x_ij = xi_j`` live when the link is up and held when it is down. ``p = 0`` is the loss-free
observer exactly. Dropping the edge instead (a switching graph) makes the reference
acceleration jump by ``varrho_l a_ij (xi_j - xi_i)`` at every switch: measured, it flips the
paper's followers within 20 ms.
"""

from __future__ import annotations

import torch

from torchcontain.checks import check_real, check_seed
from torchcontain.sim.noise import BlockStream, _ids

__all__ = ["LinkLoss"]


class LinkLoss:
    """Links down with probability ``p`` per packet period, per world.

    Parameters
    ----------
    p : float
        Probability that a link is down in one packet period, in [0, 1].
    period : float
        Packet period [s] (None: one simulator step).
    seed : int
    worlds : sequence of int, optional
        World indices of the batch's rows (default ``0 .. W-1`` at the first step).
    """

    def __init__(self, p: float, period: float | None = None, seed: int = 0, worlds=None):
        self.p = check_real("packet_loss", p, at_least=0, at_most=1)  # a probability
        self.period = (
            None if period is None else check_real("packet_period", period, above=0, unit="s")
        )
        self.seed, self.worlds = check_seed("packet_loss seed", seed), worlds
        self._stream, self._index = None, None

    def for_worlds(self, worlds=None) -> LinkLoss:
        """The same loss bound to the world indices ``worlds`` (a randomised batch)."""
        return LinkLoss(self.p, self.period, self.seed, _ids(worlds))

    def period_steps(self, dt: float) -> int:
        """The packet period in steps of ``dt`` [s]; raises unless it is a whole number of them."""
        if self.period is None:
            return 1
        n = round(self.period / dt)
        if n < 1 or abs(n * dt - self.period) > 1e-9 * self.period:
            raise ValueError(
                f"packet_period: {self.period} s is not a whole number of steps dt = {dt} s"
            )
        return n

    def restart_worlds(self, mask: torch.Tensor, xi: torch.Tensor, zeta: torch.Tensor) -> None:
        """The worlds of ``mask`` (W,) start a new flight at observers ``xi`` (W, n_f, 6) and
        leaders ``zeta`` (W, n_l, 6): a link that is down holds those values, not the last
        flight's."""
        if self._index is None:
            return
        live = torch.cat([xi, zeta], 1).unsqueeze(1).expand_as(self._held)
        self._held = torch.where(mask.view(-1, 1, 1, 1), live, self._held)

    def begin_step(self, k: int, dt: float, A, pinning, xi, zeta):
        """This step's ``(A_up, pinning_up, degree, held)``: the weights of the links that are up
        (W, n_f, .), the full in-degree (W, n_f, 1) and ``sum`` of the weights times the held
        values of the links that are down (W, n_f, 6), for step ``k`` of ``dt`` and the states
        ``xi`` (W, n_f, 6), ``zeta`` (W, n_l, 6) at its start."""
        W, n_f, n_l = xi.shape[0], xi.shape[1], zeta.shape[1]
        if self._stream is None or (self.worlds is None and len(self._stream.worlds) != W):
            worlds = range(W) if self.worlds is None else self.worlds
            self._stream = BlockStream(self.seed, worlds, "links", (n_f, n_f + n_l), kind="uniform")
            self._index = None
        if len(self._stream.worlds) != W:
            raise ValueError(
                f"packet_loss: the link streams are bound to {len(self._stream.worlds)} worlds, "
                f"the batch has {W}"
            )
        j = k // self.period_steps(dt)
        weights = torch.cat([A.expand(W, n_f, n_f), pinning.expand(W, n_f, n_l)], -1)
        live = torch.cat([xi, zeta], 1).unsqueeze(1).expand(W, n_f, n_f + n_l, 6)
        if self._index is None or (j == 0 and self._index != 0):  # a new flight
            self._up = torch.ones_like(weights, dtype=torch.bool)
            self._held = live.clone()
            self._index = -1
        if j != self._index:
            # A replay (j earlier than the last period) starts again from the live values.
            up = (self._stream.sample(j) >= self.p).to(weights.device)
            newly_down = ~up & self._up if j == self._index + 1 else ~up
            self._held = torch.where(newly_down.unsqueeze(-1), live, self._held)
            self._up, self._index = up, j
        w_up = weights * self._up
        down = weights - w_up
        held = (down.unsqueeze(-1) * self._held).sum(-2)
        degree = (A.sum(-1) + pinning.sum(-1)).unsqueeze(-1).expand(W, n_f, 1)  # as _error
        return w_up[..., :n_f], w_up[..., n_f:], degree, held
