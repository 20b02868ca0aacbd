"""Physical parameters of the quadrotor followers.

All quantities are SI. One :class:`QuadrotorParams` holds the parameters of every
follower of a team (batch shape ``(n_f,)``) or of every follower of every world (batch
shape ``(W, n_f)``), so teams may be heterogeneous. See ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from torchcontain.checks import check_count
from torchcontain.sim.vehicles import VEHICLES

#: Gravitational acceleration [m/s^2]; the inertial z axis points up.
GRAVITY = 9.81

# (field, number of trailing per-vehicle entries, meaning) -- the shape contract.
_FIELDS = (
    ("m", 0, "mass [kg]"),
    ("J", 3, "principal moments of inertia (J_x, J_y, J_z) [kg m^2]"),
    ("k_omega", 0, "rotor thrust coefficient [N/(rad/s)^2]"),
    ("l_t", 2, "rotor arm factors (l_x, l_y) [m]"),
    ("k_tau", 0, "rotor drag-torque factor [m]"),
)


def _index_name(idx: tuple[int, ...], batch_ndim: int) -> str:
    """Human name of a batch index: ``follower i`` or ``world w, follower i``."""
    if batch_ndim == 1:
        return f"follower {idx[0]}"
    return f"world {idx[0]}, follower {idx[1]}"


@dataclass
class QuadrotorParams:
    """Per-vehicle parameters of the follower model of eq. (1).

    Parameters
    ----------
    m : torch.Tensor, shape (...)
        Mass [kg].
    J : torch.Tensor, shape (..., 3)
        Diagonal inertia ``(J_x, J_y, J_z)`` [kg m^2] (the paper's ``J_i`` is diagonal).
    k_omega : torch.Tensor, shape (...)
        Thrust per squared rotor speed [N/(rad/s)^2].
    l_t : torch.Tensor, shape (..., 2)
        Arm factors ``(l_x, l_y)`` [m] of the roll and pitch torques. The paper uses one
        ``l_t`` for both; its printed ``b_Theta = diag(43.65, 44.18, 118.54)`` needs two.
    k_tau : torch.Tensor, shape (...)
        Yaw drag-torque factor [m] (torque per unit thrust difference).

    The batch shape ``...`` is ``(n_f,)`` or ``(W, n_f)``; fields broadcast against each
    other and are stored broadcast to the common batch shape. Non-tensor inputs become
    float64 tensors; tensor fields must share one floating dtype and one device.

    Raises
    ------
    TypeError
        A field is not floating point, or fields disagree on dtype or device.
    ValueError
        Wrong trailing size, batch shapes that do not broadcast or are not 1-D/2-D, or a
        value that is not finite and positive (the message names the field and follower).
    """

    m: torch.Tensor
    J: torch.Tensor
    k_omega: torch.Tensor
    l_t: torch.Tensor
    k_tau: torch.Tensor

    def __post_init__(self) -> None:
        ref = next(
            (getattr(self, n) for n, _, _ in _FIELDS if torch.is_tensor(getattr(self, n))), None
        )
        dtype = ref.dtype if ref is not None else torch.float64
        device = ref.device if ref is not None else None
        values = {}
        for name, trail, meaning in _FIELDS:
            v = getattr(self, name)
            if torch.is_tensor(v):
                if not v.is_floating_point():
                    raise TypeError(
                        f"QuadrotorParams.{name}: expected a floating-point tensor ({meaning}), "
                        f"got dtype {v.dtype}"
                    )
                if v.dtype != dtype or v.device != ref.device:
                    raise TypeError(
                        f"QuadrotorParams.{name}: all fields must share dtype and device; "
                        f"expected {dtype} on {ref.device}, got {v.dtype} on {v.device}"
                    )
            else:
                v = torch.as_tensor(v, dtype=dtype, device=device)
            if trail and (v.ndim == 0 or v.shape[-1] != trail):
                raise ValueError(
                    f"QuadrotorParams.{name}: expected shape (..., {trail}) ({meaning}), "
                    f"got shape {tuple(v.shape)}"
                )
            values[name] = v
        batch_shapes = {
            n: tuple(v.shape[:-1] if t else v.shape)
            for (n, t, _), v in zip(_FIELDS, values.values(), strict=True)
        }
        try:
            batch = torch.broadcast_shapes(*batch_shapes.values())
        except RuntimeError:
            raise ValueError(
                "QuadrotorParams: batch shapes of the fields do not broadcast: "
                + ", ".join(f"{n}: {s}" for n, s in batch_shapes.items())
            ) from None
        if len(batch) not in (1, 2):
            raise ValueError(
                "QuadrotorParams: expected a batch shape (n_f,) or (W, n_f), got "
                f"{tuple(batch)} from " + ", ".join(f"{n}: {s}" for n, s in batch_shapes.items())
            )
        if 0 in batch:
            raise ValueError(
                "QuadrotorParams: expected at least one follower and one world, got batch shape "
                f"{tuple(batch)} (n_f last)"
            )
        for name, trail, meaning in _FIELDS:
            v = values[name].expand(*batch, *((trail,) if trail else ())).clone()
            bad = ~(torch.isfinite(v) & (v > 0))
            if bad.any():
                pos = tuple(int(i) for i in bad.nonzero()[0])
                where = _index_name(pos[: len(batch)], len(batch))
                comp = f"[{pos[len(batch)]}]" if trail else ""
                raise ValueError(
                    f"QuadrotorParams.{name}: expected finite positive values ({meaning}), got "
                    f"{name}{comp} = {v[pos].item()!r} for {where}"
                )
            object.__setattr__(self, name, v)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def preset(
        cls,
        name: str,
        n_followers: int = 4,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> QuadrotorParams:
        """``n_followers`` identical copies of a vehicle of :data:`torchcontain.sim.vehicles.VEHICLES`
        (``"paper"`` or ``"crazyflie"``; sources and units there)."""
        if name not in VEHICLES:
            raise ValueError(f"vehicle preset: expected one of {tuple(VEHICLES)}, got {name!r}")
        check_count("QuadrotorParams.preset: n_followers", n_followers)
        kw = {"dtype": dtype, "device": device}
        return cls(
            **{
                k: torch.tensor(v, **kw).expand(
                    n_followers, *((len(v),) if isinstance(v, tuple) else ())
                )
                for k, v in VEHICLES[name].items()
            }
        )

    @classmethod
    def paper(
        cls,
        n_followers: int = 4,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> QuadrotorParams:
        """The paper's Section IV vehicles, ``n_followers`` identical copies.

        ``m = k_omega = 1`` reproduce ``b_p = I``; ``J = diag(0.013, 0.015, 0.0076)e-3``;
        ``l_t = (43.65, 44.18)`` and ``k_tau = 118.54`` reproduce
        ``b_Theta = diag(43.65, 44.18, 118.54)`` (conventions.md; the paper gives only
        ``b_p`` and ``b_Theta``, the split into ``m``, ``k_omega``, ``l_t`` is ours).
        """
        return cls.preset("paper", n_followers, dtype, device)

    # ------------------------------------------------------------------ derived
    @property
    def batch_shape(self) -> torch.Size:
        """``(n_f,)`` or ``(W, n_f)``."""
        return self.m.shape

    @property
    def n_followers(self) -> int:
        return self.m.shape[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.m.dtype

    @property
    def device(self) -> torch.device:
        return self.m.device

    @property
    def b_p(self) -> torch.Tensor:
        """Translational input gain ``k_omega / m`` [m/s^2 per (rad/s)^2], shape (...)."""
        return self.k_omega / self.m

    @property
    def b_theta(self) -> torch.Tensor:
        """Torque gains ``(l_x k_omega, l_y k_omega, k_tau k_omega)`` [N m per (rad/s)^2], shape (..., 3)."""
        return torch.stack(
            (
                self.l_t[..., 0] * self.k_omega,
                self.l_t[..., 1] * self.k_omega,
                self.k_tau * self.k_omega,
            ),
            dim=-1,
        )

    def hover_command(self) -> torch.Tensor:
        """Commands ``[m g / k_omega, 0, 0, 0]`` that hold a level vehicle still, shape (..., 4)."""
        u = torch.zeros(*self.batch_shape, 4, dtype=self.dtype, device=self.device)
        u[..., 0] = self.m * GRAVITY / self.k_omega
        return u

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> QuadrotorParams:
        """A copy on ``device`` and/or with floating ``dtype``."""
        return QuadrotorParams(
            **{f.name: getattr(self, f.name).to(device=device, dtype=dtype) for f in fields(self)}
        )
