"""Wind: steady, a 1-cosine gust, or Dryden turbulence, as a force on each follower (D35).

The wind velocity ``v_w(t)`` [m/s] (inertial frame, z up) pushes a follower with the linear
drag force ``d_p = c_w v_w`` [N], ``c_w`` [N s/m] (``plant.wind_drag``). That is the drag of
a vehicle at rest in the air; the part ``-c_w p_dot`` that the vehicle's own motion adds is a
damping that eq. (1) leaves out, and is left out here too (the wind stays an exogenous
disturbance, recorded as applied). No torque.

Turbulence is the Dryden model of MIL-F-8785C at low altitude ``h`` (below 1000 ft), frozen
and carried past the hovering vehicle at the mean wind speed ``V`` (Taylor's hypothesis):
``sigma_w = 0.1 V``, ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``,
``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2`` (``h`` and ``L`` in feet), and the
forming filters (``T = L / V``)

    H_u(s) = sigma_u sqrt(2 T / pi) / (1 + T s),
    H_v(s) = sigma_v sqrt(T / pi) (1 + sqrt(3) T s) / (1 + T s)^2    (and H_w alike),

driven by unit white noise (``E[n(t) n(t')] = pi delta(t - t')``, so that the one-sided
spectrum over angular frequency is ``|H(j omega)|^2`` and the variance ``sigma^2``). The noise
is held over samples of ``sample_period`` and the filters are discretised exactly for a held
input (zero-order hold); the wind between samples is linear in ``t``. ``u`` blows along the
mean wind, ``v`` across it (horizontal), ``w`` up. Every follower of every world has its own
seeded turbulence (:mod:`torchcontain.sim.noise`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchcontain.checks import check_real, check_seed, check_step
from torchcontain.sim.disturbances import Disturbance
from torchcontain.sim.noise import BlockStream, _ids
from torchcontain.sim.state import subset_size, tile_worlds

__all__ = ["WINDS", "WindDisturbance", "dryden_filters", "dryden_scales"]

#: ``plant.wind`` kinds.
WINDS = ("none", "steady", "gust", "dryden")
_FT = 0.3048  # m per ft


def dryden_scales(speed: float, altitude: float) -> tuple[np.ndarray, np.ndarray]:
    """``(sigma (3,) [m/s], L (3,) [m])`` of the u, v, w components (module docstring), for
    the mean wind ``speed`` > 0 [m/s] at ``altitude`` [m] above ground (0 < h < 304.8 m)."""
    check_real("wind_speed", speed, above=0, unit="m/s")  # L / speed is the filters' time scale
    h = check_real("wind_altitude", altitude, unit="m") / _FT
    if not 0 < h < 1000:
        raise ValueError(
            f"wind_altitude: the low-altitude Dryden model needs 0 < h < 304.8 m, got {altitude!r}"
        )
    c = 0.177 + 0.000823 * h
    s_w = 0.1 * speed
    return np.array([s_w / c**0.4, s_w / c**0.4, s_w]), np.array([h / c**1.2, h / c**1.2, h]) * _FT


def dryden_filters(speed: float, altitude: float):
    """The forming filters ``H_u, H_v, H_w`` as ``(num, den)`` polynomials in ``s`` [1/s] of
    the Dryden turbulence for the mean wind ``speed`` > 0 [m/s] at ``altitude`` [m]
    (:func:`dryden_scales`); white noise of unit intensity through them gives the gust
    velocities [m/s]."""
    sigma, L = dryden_scales(speed, altitude)
    T = L / speed
    u = ([sigma[0] * math.sqrt(2 * T[0] / math.pi)], [T[0], 1.0])
    vw = [
        (
            [s * math.sqrt(Tk / math.pi) * math.sqrt(3) * Tk, s * math.sqrt(Tk / math.pi)],
            [Tk * Tk, 2 * Tk, 1.0],
        )
        for s, Tk in zip(sigma[1:], T[1:], strict=True)
    ]
    return [u, *vw]


class WindDisturbance(Disturbance):
    """The wind's force on the followers (module docstring).

    Parameters
    ----------
    kind : {"steady", "gust", "dryden"}
    speed : float
        Mean (steady, Dryden) or peak (gust) wind speed [m/s], >= 0 (> 0 for Dryden).
    direction : float
        Heading the mean wind blows toward [rad], from +x toward +y.
    drag : float
        Linear drag coefficient ``c_w`` [N s/m].
    altitude : float
        Dryden: height above ground [m] for the scales.
    gust_start, gust_duration : float
        Gust: the pulse ``speed (1 - cos(2 pi (t - t0) / T)) / 2`` on ``[t0, t0 + T]`` [s].
    seed : int
        Dryden: the turbulence seed.
    worlds : sequence of int, optional
        Dryden: world indices of the batch's rows (default ``0 .. W-1`` at the first call).
    sample_period : float
        Dryden: the noise sample period [s] (the filters' fastest pole is ``V / L_w``, 0.5
        rad/s at 5 m/s and 10 m, far below the 157 rad/s Nyquist rate of 20 ms).
    """

    def __init__(self, kind, speed, direction=0.0, drag=0.1, altitude=10.0, gust_start=5.0,
                 gust_duration=2.0, seed=0, worlds=None, sample_period=0.02):  # fmt: skip
        if kind not in WINDS[1:]:
            raise ValueError(f"wind: expected one of {WINDS[1:]}, got {kind!r}")
        speed = check_real("wind_speed", speed, at_least=0, unit="m/s")
        drag = check_real("wind_drag", drag, at_least=0, unit="N s/m")
        direction = check_real("wind_direction", direction, unit="rad")
        altitude = check_real("wind_altitude", altitude, above=0, unit="m")
        gust_start = check_real("gust_start", gust_start, unit="s")
        gust_duration = check_real("gust_duration", gust_duration, above=0, unit="s")
        sample_period = check_step("wind sample_period", sample_period)
        seed = check_seed("wind seed", seed)
        if kind == "dryden" and not speed > 0:
            raise ValueError("wind_speed: Dryden turbulence needs a mean wind speed > 0 m/s")
        self.kind, self.speed, self.drag = kind, float(speed), float(drag)
        self.direction, self.altitude = float(direction), float(altitude)
        self.gust_start, self.gust_duration = float(gust_start), float(gust_duration)
        self.seed, self.worlds, self.sample_period = seed, worlds, sample_period
        self._stream = None
        if kind == "dryden":
            import scipy.signal  # here: its import costs every process ~0.7 s, calm or not

            self._filters = [
                scipy.signal.cont2discrete(f, sample_period, method="zoh")[:2]
                for f in dryden_filters(self.speed, self.altitude)
            ]

    def for_worlds(self, worlds=None) -> WindDisturbance:
        """The same wind bound to the world indices ``worlds`` (a randomised batch)."""
        return WindDisturbance(self.kind, self.speed, self.direction, self.drag, self.altitude,
                               self.gust_start, self.gust_duration, self.seed, _ids(worlds),
                               self.sample_period)  # fmt: skip

    def _frame(self, dtype, device):
        c, s = math.cos(self.direction), math.sin(self.direction)
        return torch.tensor(
            [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device
        )

    def _turbulence_block(self, b: int) -> torch.Tensor:
        """Block ``b`` of the filtered turbulence, ``(P, block, n_f, 3)`` [m/s] (u, v, w)."""
        import scipy.signal

        while len(self._blocks) <= b:
            n = self._stream.get(len(self._blocks)) * math.sqrt(math.pi / self.sample_period)
            out = np.empty(n.shape)
            for c, (num, den) in enumerate(self._filters):
                y, self._zi[c] = scipy.signal.lfilter(
                    num.ravel(), den, n[..., c].numpy(), axis=1, zi=self._zi[c]
                )
                out[..., c] = y
            self._blocks.append(torch.from_numpy(out))
        return self._blocks[b]

    def _ensure(self, P: int, n_f: int):
        stale = self.worlds is None and len(self._stream.worlds) != P if self._stream else True
        if stale or self._stream.shape[0] != n_f:
            worlds = range(P) if self.worlds is None else self.worlds
            self._stream = BlockStream(self.seed, worlds, "wind", (n_f, 3), kind="normal")
            order = [len(den) - 1 for _, den in self._filters]
            self._zi = [np.zeros((len(self._stream.worlds), k, n_f)) for k in order]
            self._blocks = []

    def samples(self, n: int, P: int, n_f: int) -> torch.Tensor:
        """The first ``n`` turbulence samples (u, v, w) at ``0, sample_period, ...``:
        ``(P, n, n_f, 3)`` [m/s], float64 on the CPU (``P`` worlds unless bound to ``worlds``)."""
        self._ensure(P, n_f)
        B = self._stream.block
        return torch.cat([self._turbulence_block(b) for b in range(-(-n // B))], 1)[:, :n]

    def turbulence(self, t, P: int, n_f: int, dtype, device) -> torch.Tensor:
        """``(P, n_f, 3)`` turbulence (u, v, w) at ``t`` [s], linear between samples."""
        self._ensure(P, n_f)
        x = t / self.sample_period
        k = max(int(math.floor(float(x))), 0)
        B = self._stream.block
        a = self._turbulence_block(k // B)[:, k % B]
        b = self._turbulence_block((k + 1) // B)[:, (k + 1) % B]
        frac = x - k
        a, b = a.to(dtype=dtype, device=device), b.to(dtype=dtype, device=device)
        return a + frac * (b - a)

    def velocity(self, t, W: int, n_f: int, dtype, device) -> torch.Tensor:
        """The wind velocity ``(W, n_f, 3)`` [m/s] at ``t`` [s], inertial frame."""
        t = torch.as_tensor(t, dtype=dtype, device=device)
        R = self._frame(dtype, device)  # rows: along, across, up
        if self.kind == "steady":
            return (self.speed * R[0]).expand(W, n_f, 3)
        if self.kind == "gust":
            s = ((t - self.gust_start) / self.gust_duration).clamp(0.0, 1.0)
            return (0.5 * self.speed * (1 - torch.cos(2 * math.pi * s)) * R[0]).expand(W, n_f, 3)
        P = W if self.worlds is None else len(self.worlds)
        sub = subset_size()
        if sub is not None:  # some worlds of the batch on their own (D29)
            P = sub
        elif self._stream is not None and W % len(self._stream.worlds) == 0:
            # An integrator's copies of the worlds of the first call (a simulator's own copy
            # of the wind, bind_worlds, is bound to its batch at its first call).
            P = len(self._stream.worlds)
        turb = tile_worlds(self.turbulence(t, P, n_f, dtype, device), W)
        return (self.speed * R[0] + turb @ R).expand(W, n_f, 3)

    def __call__(self, t, W, n_f, dtype, device):
        d_p = self.drag * self.velocity(t, W, n_f, dtype, device)
        return d_p, torch.zeros_like(d_p)
