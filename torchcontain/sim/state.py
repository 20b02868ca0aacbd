"""Team state, the per-evaluation record and the recorded trajectory of a rollout.

All arrays are batch-first over worlds ``W``; a :class:`Trajectory` adds a leading time axis.
"""

from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np
import torch

from torchcontain.checks import check_count

__all__ = [
    "NonFiniteStateError",
    "StepInfo",
    "TeamState",
    "Trajectory",
    "batch_worlds",
    "exogenous_sharing",
    "shared_exogenous",
    "tile_worlds",
    "world_subset",
]

#: ``(k, memo)`` while the evaluated batches share their leaders and observers (:func:`shared_exogenous`).
_SHARED_EXOGENOUS: contextvars.ContextVar = contextvars.ContextVar("shared_exogenous", default=None)

#: ``(index, P, cache)`` while a subset of a batch of ``P`` worlds is evaluated (:func:`world_subset`).
_SUBSET: contextvars.ContextVar = contextvars.ContextVar("world_subset", default=None)


def _subset():
    """The enclosing :func:`world_subset` block's ``(index, P, cache)``, or None. None while
    ``torch.compile`` traces: a compiled step never halves (D29), and a context variable would
    break its graph."""
    return None if torch.compiler.is_compiling() else _SUBSET.get()


@contextlib.contextmanager
def world_subset(index: torch.Tensor, P: int):
    """Evaluate worlds ``index`` (1-D, rows of the current batch of ``P`` worlds) on their own.

    Within the block, :func:`tile_worlds` reads every per-world tensor of the ``P`` worlds at
    these rows, so a batch of ``k len(index)`` rows sees those worlds' own vehicles, graphs,
    disturbances and streams; :func:`batch_worlds` says which world a row is. Nested blocks
    compose (``index`` is then relative to the enclosing subset). Used by the Radau step to
    halve the steps of only the worlds that need it (D29).
    """
    outer = _SUBSET.get()
    if outer is not None:
        if P != len(outer[0]):
            raise ValueError(
                f"world_subset: the batch has {P} rows, the enclosing subset {len(outer[0])}"
            )
        index, P = outer[0][index], outer[1]
    token = _SUBSET.set((index, P, {}))  # the dict: per-block values (subset_cache)
    try:
        yield
    finally:
        _SUBSET.reset(token)


def subset_size() -> int | None:
    """``P`` of the enclosing :func:`world_subset` (the whole batch's worlds), or None."""
    sub = _subset()
    return None if sub is None else sub[1]


@contextlib.contextmanager
def shared_exogenous(repeats: int = 1, memo: dict | None = None):
    """Declare what the batches evaluated within the block share in their leaders and observers.

    ``repeats = k``: a batch is ``k`` blocks of ``W / k`` rows with equal leaders and observers
    (the finite-difference copies of a Jacobian perturb only the followers' own states).
    ``memo``: the batches of the block mostly see the same leaders and observers (the
    simplified-Newton iterations of one implicit step); a computation of them alone may keep
    its inputs and result there and reuse the result for equal inputs. Read by
    :func:`exogenous_sharing`. A hint only: a reader checks it and computes in full where the
    inputs do not match, so a wrong declaration costs time, never a result. A no-op while
    ``torch.compile`` traces (a context variable breaks the graph).
    """
    check_count("shared_exogenous: repeats", repeats)
    if torch.compiler.is_compiling():  # a context variable would break the graph
        yield
        return
    token = _SHARED_EXOGENOUS.set((repeats, memo))
    try:
        yield
    finally:
        _SHARED_EXOGENOUS.reset(token)


def exogenous_sharing(W: int) -> tuple[int, dict | None]:
    """``(k, memo)`` of the enclosing :func:`shared_exogenous` block for a batch of ``W`` rows:
    ``(1, None)`` outside one; ``k = 1`` where ``repeats`` does not divide ``W``."""
    shared = None if torch.compiler.is_compiling() else _SHARED_EXOGENOUS.get()
    if shared is None:
        return 1, None
    k, memo = shared
    return (k if W % k == 0 else 1), memo


def subset_cache() -> dict | None:
    """A dict that lives as long as the enclosing :func:`world_subset` block (None outside one),
    for values that depend only on the block's worlds (their tiled vehicles and graphs)."""
    sub = _subset()
    return None if sub is None else sub[2]


def batch_worlds(W: int, device=None) -> torch.Tensor | None:
    """The world (among the whole batch's) of each row of a batch of ``W = k s`` rows inside a
    :func:`world_subset` of ``s`` worlds (``(W,)``), or None outside one."""
    sub = _subset()
    if sub is None:
        return None
    index = sub[0]
    if W % len(index):
        raise ValueError(
            f"a batch of {W} rows is not a multiple of the subset's {len(index)} worlds"
        )
    return index.to(device).repeat(W // len(index))


def tile_worlds(v: torch.Tensor, W: int) -> torch.Tensor:
    """A per-world tensor ``(P, ...)`` for a batch of ``W = k P`` worlds laid out as ``k``
    copies of the ``P`` worlds (the integrators' finite-difference and stacked-stage batches):
    copy ``j`` of world ``w`` is row ``j P + w``. ``P`` equal to ``W`` or 1 is returned as is.
    Inside a :func:`world_subset` a tensor of the whole batch's ``P`` worlds is first read at
    the subset's rows."""
    sub = _subset()
    if sub is not None and v.shape[0] == sub[1] and sub[1] > 1:
        v = v[sub[0].to(v.device)]
    P = v.shape[0]
    if P in (1, W):
        return v
    if W % P:
        raise ValueError(f"tile_worlds: a batch of {W} worlds is not a multiple of the {P} given")
    return v.repeat(W // P, *([1] * (v.ndim - 1)))


_LEADER_COMPONENTS = ("p_x", "p_y", "p_z", "v_x", "v_y", "v_z")
_FOLLOWER_COMPONENTS = (
    "p_x",
    "p_y",
    "p_z",
    "v_x",
    "v_y",
    "v_z",
    "phi",
    "theta",
    "psi",
    "phi_dot",
    "theta_dot",
    "psi_dot",
)


class NonFiniteStateError(FloatingPointError):
    """The simulated state became NaN or Inf.

    Attributes
    ----------
    world : int
        Index of the first affected world.
    kind : str
        ``"leader"``, ``"observer"``, ``"follower"`` or ``"controller"`` (controller state).
    vehicle : int
        Index of the vehicle within its kind.
    component : str
        Name of the first non-finite state component.
    time : float
        Time [s] of the first non-finite state.
    n_bad : int
        Number of non-finite entries in the whole batch at that time.
    """

    def __init__(
        self,
        world: int,
        kind: str,
        vehicle: int,
        component: str,
        time: float,
        n_bad: int,
        note: str = "",
    ):
        self.world, self.kind, self.vehicle, self.component = world, kind, vehicle, component
        self.time, self.n_bad = time, n_bad
        super().__init__(
            f"non-finite state at t = {time:.9g} s in world {world}, {kind} {vehicle} "
            f"(component {component}); {n_bad} non-finite entries in the batch{note}"
        )


class TeamState(NamedTuple):
    """State of ``W`` worlds.

    Attributes
    ----------
    leaders : torch.Tensor, shape (W, n_l, 6)
        ``zeta = [p (m), v (m/s)]``.
    observers : torch.Tensor, shape (W, n_f, 6)
        ``xi = [p_hat_r (m), v_hat_r (m/s)]``.
    followers : torch.Tensor, shape (W, n_f, 12)
        ``[p, v, Theta, Theta_dot]``.
    ctrl : torch.Tensor, shape (W, n_f, n_c)
        Controller states (``n_c`` may be 0).
    """

    leaders: torch.Tensor
    observers: torch.Tensor
    followers: torch.Tensor
    ctrl: torch.Tensor

    @property
    def n_worlds(self) -> int:
        return self.followers.shape[0]

    @staticmethod
    def size(n_l: int, n_f: int, n_c: int = 0) -> int:
        """Length ``n`` of the packed per-world state."""
        return 6 * n_l + 6 * n_f + 12 * n_f + n_c * n_f

    def pack(self) -> torch.Tensor:
        """Flat ``(W, n)``: leaders, observers, followers, controller states."""
        W = self.followers.shape[0]
        return torch.cat([v.reshape(W, -1) for v in self], dim=-1)

    @staticmethod
    def unpack(flat: torch.Tensor, n_l: int, n_f: int, n_c: int = 0) -> TeamState:
        """Inverse of :meth:`pack` (views of ``flat``), ``flat`` of shape ``(W, n)``."""
        n = TeamState.size(n_l, n_f, n_c)
        if not torch.is_tensor(flat) or flat.ndim != 2 or flat.shape[1] != n:
            got = tuple(flat.shape) if torch.is_tensor(flat) else type(flat).__name__
            raise ValueError(
                f"TeamState.unpack: flat must have shape (W, {n}) for n_l={n_l}, n_f={n_f}, "
                f"n_c={n_c}, got {got}"
            )
        W = flat.shape[0]
        o1, o2, o3 = 6 * n_l, 6 * n_l + 6 * n_f, 6 * n_l + 18 * n_f
        return TeamState(
            flat[:, :o1].reshape(W, n_l, 6),
            flat[:, o1:o2].reshape(W, n_f, 6),
            flat[:, o2:o3].reshape(W, n_f, 12),
            flat[:, o3:].reshape(W, n_f, n_c),
        )


class StepInfo(NamedTuple):
    """What happened at one evaluation of the team dynamics (all batch-first)."""

    xi_dot: torch.Tensor  # (W, n_f, 6) observer rates
    u_cmd: torch.Tensor  # (W, n_f, 4) commanded
    u_applied: torch.Tensor  # (W, n_f, 4) after rotor limits
    saturated: torch.Tensor  # (W, n_f) bool
    d_p: torch.Tensor  # (W, n_f, 3) [N]
    d_theta: torch.Tensor  # (W, n_f, 3) [N m]
    accel: torch.Tensor  # (W, n_f, 6) [p_ddot, Theta_ddot]
    signals: dict  # name -> (W, n_f, k)


@dataclass
class Trajectory:
    """Recorded rollout: every array is time-first, ``T`` records.

    State fields hold the state at ``t``; ``xi_dot``, ``u_cmd``, ``u_applied``,
    ``saturated``, ``d_p``, ``d_theta``, ``accel`` and ``signals`` were evaluated at that
    same ``(t, state)``. This is the form the off-policy learner's replay buffer takes.
    """

    t: torch.Tensor  # (T,) [s]
    leaders: torch.Tensor  # (T, W, n_l, 6)
    observers: torch.Tensor  # (T, W, n_f, 6)
    followers: torch.Tensor  # (T, W, n_f, 12)
    ctrl: torch.Tensor  # (T, W, n_f, n_c)
    xi_dot: torch.Tensor  # (T, W, n_f, 6)
    u_cmd: torch.Tensor  # (T, W, n_f, 4)
    u_applied: torch.Tensor  # (T, W, n_f, 4)
    saturated: torch.Tensor  # (T, W, n_f) bool
    d_p: torch.Tensor  # (T, W, n_f, 3)
    d_theta: torch.Tensor  # (T, W, n_f, 3)
    accel: torch.Tensor  # (T, W, n_f, 6)
    signals: dict = field(default_factory=dict)  # name -> (T, W, n_f, k)
    #: Worlds that became non-finite in a non-strict rollout, one NonFiniteStateError each
    #: (world, vehicle, component, first time); their states are NaN from then on.
    nonfinite: list = field(default_factory=list)

    def __len__(self) -> int:
        return self.t.shape[0]

    def state(self, k: int = -1) -> TeamState:
        """The recorded :class:`TeamState` number ``k`` (default: the final one)."""
        return TeamState(self.leaders[k], self.observers[k], self.followers[k], self.ctrl[k])

    def to_numpy_dict(self) -> dict:
        """``{name: ndarray}``; signals are stored as ``"signals/<name>"``."""
        out = {
            f.name: getattr(self, f.name).detach().cpu().numpy()
            for f in fields(self)
            if f.name not in ("signals", "nonfinite")
        }
        out.update({f"signals/{k}": v.detach().cpu().numpy() for k, v in self.signals.items()})
        return out

    def save_npz(self, path) -> None:
        """Write :meth:`to_numpy_dict` to a compressed ``.npz`` file."""
        np.savez_compressed(path, **self.to_numpy_dict())
