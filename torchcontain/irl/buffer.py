"""Replay buffer of integration intervals for off-policy integral RL.

A channel's recorded trajectories are split into intervals ``[t_k, t_k + delta_T]``
(paper: ``delta_T = 0.06 s``). Every interval keeps its *raw samples* on the uniform grid of
step ``dt`` -- ``S = delta_T / dt + 1`` samples, both end points included -- so that the
integrals of the Bellman equation (18), which depend on the current policies ``u^n`` and
``Delta^n``, can be recomputed from the data at every policy iteration (by composite Simpson,
see :func:`simpson_discount_weights`). ``delta_T / dt`` must be an even integer.

Batch layout: every tensor is ``(B, N, S, dim)`` with ``B`` independent learners (e.g.
``W * n_f`` followers in ``W`` worlds, flattened), ``N`` intervals, ``S`` samples. All learners
hold the same number of intervals.

Recorded fields (per sample)

========  =============  ===========================================================
name      dim            meaning
========  =============  ===========================================================
``Z``     ``n_Z``        channel state; the bases are functions of ``Z``
``u``     ``m``          applied (behaviour) input
``Delta`` ``q``          measured disturbance as applied (N or N m for the quadrotor)
``delta`` ``n_delta``    tracking error used in the cost ``delta^T Q delta``;
                         optional, ``delta = Z`` when absent
``drift`` ``n_Z``        optional known part ``w`` of ``dZ/dt`` that the value's HJI
                         equation excludes (the paper's ``T_p eps_o`` term of (16)-(18))
========  =============  ===========================================================
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, replace

import torch

from torchcontain.checks import as_real_tensor, check_count, check_real, check_step

__all__ = ["IntervalBuffer", "IntervalData", "simpson_discount_weights"]

_FIELDS = ("Z", "u", "Delta", "delta", "drift")


@dataclass
class IntervalData:
    """A batch of intervals (all tensors ``(B, N, S, dim)``; ``delta``/``drift`` may be None).

    ``dt`` is the sample step [s]; ``delta_T = (S - 1) * dt`` the interval length [s].
    """

    Z: torch.Tensor
    u: torch.Tensor
    Delta: torch.Tensor
    delta: torch.Tensor | None
    drift: torch.Tensor | None
    dt: float

    @property
    def batch_size(self) -> int:
        return self.Z.shape[0]

    @property
    def n_intervals(self) -> int:
        return self.Z.shape[1]

    @property
    def n_samples(self) -> int:
        """Samples per interval ``S`` (both ends included)."""
        return self.Z.shape[2]

    @property
    def delta_T(self) -> float:
        """The interval length ``(S - 1) dt`` [s]."""
        return (self.n_samples - 1) * self.dt

    @property
    def error(self) -> torch.Tensor:
        """The tracking error ``delta`` of the cost (``Z`` when none was recorded)."""
        return self.Z if self.delta is None else self.delta

    def check(self) -> IntervalData:
        """``self``, or a ``ValueError`` naming the field: every tensor ``(B, N, S, dim)``
        with ``Z``'s ``B, N, S`` (``drift``: ``Z``'s ``dim`` too), ``Z``'s dtype and device,
        finite values, ``S`` odd and at least 3 (composite Simpson), ``dt`` finite and > 0."""
        check_step("dt", self.dt)
        if not isinstance(self.Z, torch.Tensor) or self.Z.ndim != 4:
            got = tuple(self.Z.shape) if isinstance(self.Z, torch.Tensor) else type(self.Z)
            raise ValueError(f"Z: expected a tensor of shape (B, N, S, dim), got {got}")
        B, N, S, n = self.Z.shape
        if S < 3 or S % 2 == 0:
            raise ValueError(f"Z: expected an odd number S >= 3 of samples an interval, got {S}")
        for name in _FIELDS:
            v = getattr(self, name)
            if v is None:
                continue
            lead = (B, N, S, n) if name == "drift" else (B, N, S)
            if (
                not isinstance(v, torch.Tensor)
                or v.ndim != 4
                or tuple(v.shape[: len(lead)]) != lead
            ):
                got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
                dims = ", ".join(map(str, lead)) + ("" if name == "drift" else ", dim")
                raise ValueError(f"{name}: expected shape ({dims}) like Z, got {got}")
            if v.dtype != self.Z.dtype or v.device != self.Z.device:
                raise ValueError(
                    f"{name}: expected dtype/device {self.Z.dtype}/{self.Z.device} like Z, got "
                    f"{v.dtype}/{v.device}"
                )
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{name}: expected finite values, got NaN or inf")
        return self

    def to(self, *args, **kwargs) -> IntervalData:
        return replace(
            self,
            **{
                f: (getattr(self, f).to(*args, **kwargs) if getattr(self, f) is not None else None)
                for f in _FIELDS
            },
        )


def simpson_discount_weights(
    n_samples: int, dt: float, alpha, dtype=torch.float64, device=None
) -> torch.Tensor:
    """Weights ``c_s``: ``sum_s c_s f(t_s) ~= int_0^{delta_T} exp(-alpha tau) f(tau) dtau``.

    Composite Simpson rule (order 4) on ``S = n_samples`` equally spaced samples ``dt`` [s]
    apart, times the discount factor at each node. ``alpha`` [1/s], ``>= 0``, is a float or a
    tensor of shape ``(B,)`` (per-learner discount); the result has shape ``(S,)`` or
    ``(B, S)``.
    """
    check_count("n_samples", n_samples, least=3)
    dt = check_step("dt", dt)
    a = as_real_tensor("alpha", alpha, torch.float64)
    if a.ndim > 1 or not bool(torch.isfinite(a).all() and (a >= 0).all()):
        raise ValueError(
            f"alpha: expected finite discount rates >= 0 [1/s], a number or shape (B,), got "
            f"{alpha if a.ndim == 0 else tuple(a.shape) if a.ndim > 1 else alpha}"
        )
    n_sub = n_samples - 1
    if n_sub < 2 or n_sub % 2:
        raise ValueError(
            f"n_samples: Simpson's rule needs an even number of subintervals, got {n_samples} "
            "samples"
        )
    w = torch.ones(n_samples, dtype=dtype, device=device)
    w[1:-1:2] = 4.0
    w[2:-1:2] = 2.0
    w = w * (dt / 3.0)
    tau = dt * torch.arange(n_samples, dtype=dtype, device=device)
    # The checked rates, not a second conversion of the input; (S,) for one rate, (B, S) for B.
    return w * torch.exp(-a.to(dtype=dtype, device=device)[..., None] * tau)


class IntervalBuffer:
    """Intervals of recorded channel data, batched over ``B`` learners.

    Parameters
    ----------
    dt : float
        Sample step of the recorded data [s].
    delta_T : float
        Interval length [s] (paper: 0.06). Must be an even multiple of ``dt`` (Simpson's rule),
        up to a relative ``1e-9``.
    capacity : int, optional
        Largest number of intervals kept; the oldest are dropped first (FIFO) when appending
        beyond it. ``None``: unbounded.
    """

    def __init__(self, dt: float, delta_T: float, capacity: int | None = None):
        # As floats before any arithmetic: numpy's float32 would keep the ratio in float32.
        dt = check_real("dt", dt, above=0, unit="s")
        delta_T = check_real("delta_T", delta_T, above=0, unit="s")
        ratio = delta_T / dt
        steps = round(ratio)
        if steps < 2 or abs(ratio - steps) > 1e-9 * ratio:
            raise ValueError(
                f"delta_T: expected an integer multiple (>= 2) of the sample step dt = {dt:g} s, "
                f"got delta_T = {delta_T:g} s = {ratio:.9g} dt"
            )
        if steps % 2:
            raise ValueError(
                f"delta_T: Simpson's rule needs an even number of sample steps per interval, got "
                f"delta_T / dt = {steps}; use delta_T = {steps + 1} dt or resample the data"
            )
        if capacity is not None:
            capacity = check_count("capacity", capacity)
        self.dt = float(dt)
        self.delta_T = steps * self.dt
        self.steps_per_interval = steps
        self.capacity = capacity
        self._data: dict[str, torch.Tensor | None] = {f: None for f in _FIELDS}

    # ------------------------------------------------------------------ properties
    @property
    def n_samples(self) -> int:
        """Samples per interval, ``S = delta_T / dt + 1``."""
        return self.steps_per_interval + 1

    @property
    def n_intervals(self) -> int:
        Z = self._data["Z"]
        return 0 if Z is None else Z.shape[1]

    @property
    def batch_size(self) -> int | None:
        Z = self._data["Z"]
        return None if Z is None else Z.shape[0]

    def __len__(self) -> int:
        return self.n_intervals

    # ------------------------------------------------------------------ append
    def _split(self, name: str, x: torch.Tensor, T_ref: int | None) -> torch.Tensor:
        """(B, T, d) or (B, E, T, d) trajectory -> (B, E * n_int, S, d) intervals."""
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
        if x.ndim == 3:
            x = x.unsqueeze(1)
        if x.ndim != 4:
            raise ValueError(
                f"{name}: expected shape (B, T, dim) or (B, episodes, T, dim), got {tuple(x.shape)}"
            )
        T = x.shape[2]
        if T_ref is not None and T != T_ref:
            raise ValueError(
                f"{name}: expected {T_ref} samples along the time axis like Z, got {T}"
            )
        s = self.steps_per_interval
        if T < s + 1 or (T - 1) % s:
            raise ValueError(
                f"{name}: the number of samples T must be k * (delta_T / dt) + 1 = k * {s} + 1 "
                f"(consecutive intervals share their end samples), got T = {T}"
            )
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: contains NaN or Inf")
        n_int = (T - 1) // s
        # Interval k holds samples k*s .. (k+1)*s; unfold makes them without a Python loop.
        iv = x.unfold(2, s + 1, s)  # (B, E, n_int, d, S)
        iv = iv.permute(0, 1, 2, 4, 3)  # (B, E, n_int, S, d)
        return iv.reshape(x.shape[0], x.shape[1] * n_int, s + 1, x.shape[-1]).contiguous()

    def append(
        self,
        Z: torch.Tensor,
        u: torch.Tensor,
        Delta: torch.Tensor,
        delta: torch.Tensor | None = None,
        drift: torch.Tensor | None = None,
    ) -> int:
        """Append recorded trajectories; returns the number of intervals added per learner.

        Parameters
        ----------
        Z, u, Delta : torch.Tensor, shape (B, T, dim) or (B, E, T, dim)
            Channel state, applied input and measured disturbance on the uniform grid of step
            ``dt``; ``E`` independent episodes per learner may be given at once.
            ``T = k * delta_T / dt + 1``.
        delta : torch.Tensor, optional, same layout
            Tracking error of the cost; omit when it equals ``Z``.
        drift : torch.Tensor, optional, same layout as ``Z``
            Known part of ``dZ/dt`` excluded from the value's HJI equation.
        """
        new = {"Z": self._split("Z", Z, None)}

        def lead(x):  # (B, T, d) is one episode: (B, 1, T, d)
            return tuple((x.unsqueeze(1) if x.ndim == 3 else x).shape[:-1])

        given = {"u": u, "Delta": Delta, "delta": delta, "drift": drift}
        for name, v in given.items():  # one u per interval of Z, never broadcast over them
            if isinstance(v, torch.Tensor) and v.ndim in (3, 4) and lead(v) != lead(Z):
                raise ValueError(
                    f"{name}: expected shape ({', '.join(map(str, lead(Z)))}, dim) like Z's "
                    f"leading dimensions (B, episodes, T), got {tuple(v.shape)}"
                )
        T = Z.shape[-2]
        new["u"] = self._split("u", u, T)
        new["Delta"] = self._split("Delta", Delta, T)
        new["delta"] = None if delta is None else self._split("delta", delta, T)
        new["drift"] = None if drift is None else self._split("drift", drift, T)
        Bz = new["Z"].shape[0]
        for name, v in new.items():
            if v is not None and v.shape[0] != Bz:
                raise ValueError(f"{name}: expected batch size {Bz} like Z, got {v.shape[0]}")
            if v is not None and (v.dtype != new["Z"].dtype or v.device != new["Z"].device):
                raise ValueError(
                    f"{name}: expected dtype/device {new['Z'].dtype}/{new['Z'].device} like Z, "
                    f"got {v.dtype}/{v.device}"
                )
        if new["drift"] is not None and new["drift"].shape[-1] != new["Z"].shape[-1]:
            raise ValueError(
                f"drift: expected last dimension {new['Z'].shape[-1]} like Z, got "
                f"{new['drift'].shape[-1]}"
            )
        if self.n_intervals:
            for name, v in new.items():
                old = self._data[name]
                if (old is None) != (v is None):
                    raise ValueError(
                        f"{name}: the buffer {'holds' if old is not None else 'does not hold'} "
                        "this "
                        f"field; every append must give the same fields"
                    )
                if v is not None and (old.shape[0] != v.shape[0] or old.shape[-1] != v.shape[-1]):
                    raise ValueError(
                        f"{name}: expected shape (B={old.shape[0]}, T, {old.shape[-1]}) like the "
                        "buffered "
                        f"data, got batch {v.shape[0]} and dim {v.shape[-1]}"
                    )
                if v is not None and (v.dtype != old.dtype or v.device != old.device):
                    raise ValueError(
                        f"{name}: expected dtype/device {old.dtype}/{old.device} like the "
                        "buffered data"
                    )
            for name, v in new.items():
                if v is not None:
                    self._data[name] = torch.cat([self._data[name], v], dim=1)
        else:
            self._data = new
        if self.capacity is not None and self.n_intervals > self.capacity:
            drop = self.n_intervals - self.capacity
            self._data = {
                k: (v[:, drop:].contiguous() if v is not None else None)
                for k, v in self._data.items()
            }
        return new["Z"].shape[1]

    # ------------------------------------------------------------------ access
    def _require(self) -> None:
        if self.n_intervals == 0:
            raise ValueError(
                "IntervalBuffer: the buffer is empty; append recorded trajectories first"
            )

    def data(self) -> IntervalData:
        """All buffered intervals (views, no copy)."""
        self._require()
        return IntervalData(dt=self.dt, **self._data)

    def sample(self, n: int, generator: torch.Generator | None = None) -> IntervalData:
        """``n`` intervals drawn without replacement, independently for every learner.

        Deterministic given ``generator`` (which must live on the buffer's device).
        """
        self._require()
        N = self.n_intervals
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not (1 <= n <= N):
            raise ValueError(
                f"n: expected an integer in [1, {N}] (the buffered intervals), got {n!r}"
            )
        Z = self._data["Z"]
        keys = torch.rand(
            (Z.shape[0], N), generator=generator, dtype=torch.float64, device=Z.device
        )
        idx = keys.argsort(dim=1)[:, :n]  # (B, n)

        def take(v):
            if v is None:
                return None
            return torch.take_along_dim(v, idx[:, :, None, None], dim=1)

        return IntervalData(dt=self.dt, **{k: take(v) for k, v in self._data.items()})

    def rms(self, name: str = "Z") -> torch.Tensor:
        """Root mean square over all buffered samples, per learner and coordinate: ``(B, dim)``."""
        self._require()
        v = self._data[name]
        if v is None:
            raise ValueError(f"name: the buffer holds no field {name!r}")
        return v.pow(2).mean(dim=(1, 2)).sqrt()

    def to(self, *args, **kwargs) -> IntervalBuffer:
        """Move the stored tensors (like ``Tensor.to``); returns ``self``."""
        self._data = {
            k: (v.to(*args, **kwargs) if v is not None else None) for k, v in self._data.items()
        }
        return self

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors only (loadable with ``torch.load(..., weights_only=True)``)."""
        sd = {
            "dt": torch.tensor(self.dt, dtype=torch.float64),
            "steps_per_interval": torch.tensor(self.steps_per_interval),
            "capacity": torch.tensor(-1 if self.capacity is None else self.capacity),
        }
        for k, v in self._data.items():
            if v is not None:
                sd[k] = v
        return sd

    def load_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        """Restore from :meth:`state_dict`; the sample step and interval length must match."""
        missing = [k for k in ("dt", "steps_per_interval", "capacity") if k not in sd]
        if missing:
            raise ValueError(f"state_dict: missing keys {missing}")
        dt = float(sd["dt"])
        steps = int(sd["steps_per_interval"])
        if abs(dt - self.dt) > 1e-12 * self.dt or steps != self.steps_per_interval:
            raise ValueError(
                f"state_dict: recorded with dt = {dt:g} s and {steps} steps per interval, this "
                "buffer "
                f"has dt = {self.dt:g} s and {self.steps_per_interval}"
            )
        unknown = set(sd) - {"dt", "steps_per_interval", "capacity", *_FIELDS}
        if unknown:
            raise ValueError(f"state_dict: unknown keys {sorted(unknown)}")
        data = {k: sd.get(k) for k in _FIELDS}
        for k in ("Z", "u", "Delta"):
            if (data[k] is None) != (data["Z"] is None):
                raise ValueError(f"state_dict: key {k!r} is missing")
        if data["Z"] is not None:
            ref = data["Z"]
            for k, v in data.items():
                if v is not None and (v.ndim != 4 or v.shape[:3] != ref.shape[:3]):
                    raise ValueError(
                        f"state_dict: {k} has shape {tuple(v.shape)}, expected (B, N, S, dim) = "
                        f"{tuple(ref.shape[:3])} + (dim,)"
                    )
            if ref.shape[2] != self.n_samples:
                raise ValueError(
                    f"state_dict: intervals of {ref.shape[2]} samples, expected {self.n_samples}"
                )
        cap = int(sd["capacity"])
        self.capacity = None if cap < 0 else cap
        self._data = data
