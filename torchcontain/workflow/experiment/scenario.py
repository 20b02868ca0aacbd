"""The world's configuration: :class:`ScenarioConfig` (team, graph, leaders, observers,
disturbances; its :class:`VehicleConfig` and :class:`RangesConfig`) and :class:`PlantConfig`
(rotors, wind, sensors, links)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

from torchcontain import paper
from torchcontain.checks import is_real
from torchcontain.sim.leaders import LEADER_DYNAMICS
from torchcontain.sim.observer import OBSERVER_INITS
from torchcontain.sim.topology import GRAPHS, PINNINGS
from torchcontain.workflow.schema import ConfigError, check_types, param
from torchcontain.workflow.validators import (
    _check_points,
    check_nonnegative,
    check_positive,
    check_range,
)


@dataclass
class VehicleConfig:
    """The plant's true numbers (eq. (1)): a preset (``torchcontain.sim.vehicles``) and, per field,
    null (the preset's) or one value for all followers or a list of one per follower (``J`` and
    ``l_t``: a triple / pair, or a list of them). Only the simulator sees them; the learner and
    the learned cascade never do (D1)."""

    preset: Literal["paper", "crazyflie"] = param(
        "paper",
        "'paper': Section IV's numbers (no real vehicle); 'crazyflie': a Crazyflie 2.x "
        "(RotorPy's parameters from Foerster 2015; torchcontain/sim/vehicles.py)",
        "",
    )
    m: float | list[float] | None = param(None, "mass (null: the preset's)", "kg")
    J: list[float] | list[list[float]] | None = param(
        None, "principal moments of inertia (J_x, J_y, J_z) (null: the preset's)", "kg m^2"
    )
    k_omega: float | list[float] | None = param(
        None, "rotor thrust coefficient (null: the preset's)", "N/(rad/s)^2"
    )
    l_t: list[float] | list[list[float]] | None = param(
        None, "rotor arm factors (l_x, l_y) (null: the preset's)", "m"
    )
    k_tau: float | list[float] | None = param(
        None, "rotor drag-torque factor (null: the preset's)", "m"
    )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        for name, k in (("m", 0), ("J", 3), ("k_omega", 0), ("l_t", 2), ("k_tau", 0)):
            v = getattr(self, name)
            if v is None:
                continue
            flat = [v] if k == 0 and not isinstance(v, list) else v
            vals = [x for row in flat for x in (row if isinstance(row, list) else [row])]
            if k and not (
                len(flat) == k
                and not isinstance(flat[0], list)
                or all(isinstance(r, list) and len(r) == k for r in flat)
            ):
                raise ConfigError(
                    f"{prefix}{name}: expected {k} numbers or a list of {k}-lists, got {v!r}"
                )
            if not all(is_real(x) and math.isfinite(x) and x > 0 for x in vals):
                raise ConfigError(f"{prefix}{name}: expected finite positive numbers, got {v!r}")


_RANGE_UNITS = {
    "mass_scale": ("multiplier of each follower's mass m", "", True),
    "inertia_scale": ("multiplier of each moment of inertia J_x, J_y, J_z (per axis)", "", True),
    "k_omega_scale": ("multiplier of the rotor thrust coefficient k_omega", "", True),
    "arm_scale": ("multiplier of the arm factors l_x, l_y (per axis)", "", True),
    "k_tau_scale": ("multiplier of the drag-torque factor k_tau", "", True),
    "follower_offset": ("offset of each follower's start, per axis", "m", False),
    "leader_offset": ("offset of each leader's start, per axis", "m", False),
    "leader_velocity": ("each leader's initial velocity, per axis (added)", "m/s", False),
    "disturbance_scale": ("multiplier of the paper disturbance's amplitudes, per world", "", False),
    "disturbance_phase": ("phase added to the paper disturbance, per follower", "rad", False),
}


@dataclass
class RangesConfig:
    """Ranges of randomised worlds (``torchcontain.experiments.randomize.draw_worlds``): each
    ``[lo, hi]`` (uniform, or a truncated normal for the names in ``normal``) or null (not
    varied). World k of seed s is drawn from its own generator (s, k)."""

    mass_scale: list[float] | None = param(None, *_RANGE_UNITS["mass_scale"][:2])
    inertia_scale: list[float] | None = param(None, *_RANGE_UNITS["inertia_scale"][:2])
    k_omega_scale: list[float] | None = param(None, *_RANGE_UNITS["k_omega_scale"][:2])
    arm_scale: list[float] | None = param(None, *_RANGE_UNITS["arm_scale"][:2])
    k_tau_scale: list[float] | None = param(None, *_RANGE_UNITS["k_tau_scale"][:2])
    follower_offset: list[float] | None = param(None, *_RANGE_UNITS["follower_offset"][:2])
    leader_offset: list[float] | None = param(None, *_RANGE_UNITS["leader_offset"][:2])
    leader_velocity: list[float] | None = param(None, *_RANGE_UNITS["leader_velocity"][:2])
    disturbance_scale: list[float] | None = param(None, *_RANGE_UNITS["disturbance_scale"][:2])
    disturbance_phase: list[float] | None = param(None, *_RANGE_UNITS["disturbance_phase"][:2])
    graph: bool = param(
        False,
        "redraw the follower graph and pinning per world (the scenario's scenario.graph, "
        "scenario.pinning and scenario.mean_degree), each checked",
    )
    normal: list[str] = param(
        [],
        "names drawn from a normal of mean (lo+hi)/2 and std (hi-lo)/4, clamped to [lo, hi]",
    )

    @property
    def varied(self) -> bool:
        """Whether any world differs from the nominal scenario (a range set, or the graph)."""
        return self.graph or any(
            getattr(self, f.name) is not None
            for f in fields(self)
            if f.name not in ("graph", "normal")
        )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        for name, (_, _, positive) in _RANGE_UNITS.items():
            r = getattr(self, name)
            if r is None:
                continue
            if len(r) != 2 or not all(math.isfinite(x) for x in r):
                raise ConfigError(f"{prefix}{name}: expected [lo, hi] (finite numbers), got {r!r}")
            if r[0] > r[1]:
                raise ConfigError(f"{prefix}{name}: expected lo <= hi, got [{r[0]}, {r[1]}]")
            if positive and r[0] <= 0:
                raise ConfigError(
                    f"{prefix}{name}: expected lo > 0 (a scale of a physical parameter must keep "
                    f"it positive), got [{r[0]}, {r[1]}]"
                )
            if name == "disturbance_scale" and r[0] < 0:
                raise ConfigError(f"{prefix}{name}: expected lo >= 0, got [{r[0]}, {r[1]}]")
        bad = [n for n in self.normal if n not in _RANGE_UNITS]
        if bad:
            raise ConfigError(f"{prefix}normal: unknown names {bad}; valid: {list(_RANGE_UNITS)}")
        unset = [n for n in self.normal if getattr(self, n) is None]
        if unset:
            raise ConfigError(f"{prefix}normal: {unset} have no range")


#: Team sizes of the presets (followers, leaders).
_PRESET_TEAM = {"paper": (4, 5), "random": (4, 5)}


@dataclass
class ScenarioConfig:
    """Team, graph, leaders, observers and disturbances (``torchcontain.experiments.scenarios``).
    ``None`` fields take the preset's."""

    preset: Literal["paper", "random"] = param(
        "paper",
        "'paper': the paper's Section IV world with the documented choices "
        "(docs/paper-deviations.md; the paper-literal variant is configs/paper_literal.yaml); "
        "'random': a team of scenario.n_followers and scenario.n_leaders on a seeded graph, "
        "starting uniformly in a cube of side scenario.spread",
        "",
    )
    n_followers: int | None = param(
        None, "number of followers n_f (null: the preset's, 4; the paper preset has 4)", ""
    )
    n_leaders: int | None = param(
        None, "number of leaders n_l (null: the preset's, 5; the paper preset has 5)", ""
    )
    graph: Literal[GRAPHS] | None = param(
        None,
        "follower topology: 'ring' (i hears i-1), 'random' (strongly connected, mean in-degree "
        "scenario.mean_degree), 'complete' (null: paper -> ring, random -> random)",
        "",
    )
    mean_degree: float = param(2.0, "graph='random': mean in-degree, in [1, n_f - 1]", "")
    pinning: Literal[PINNINGS] | None = param(
        None,
        "leader->follower pinning: 'sparse' (i hears leaders i and i+1 mod n_l; every leader "
        "heard), 'single' (follower 0 hears all), 'random' (null: sparse, the paper's)",
        "",
    )
    seed: int = param(0, "seed of the random graph, pinning and starts", "")
    spread: float = param(
        20.0, "preset 'random': side of the cube (centred at 0) the starts are drawn in", "m"
    )
    leader_dynamics: Literal[LEADER_DYNAMICS] = param(
        "paper",
        "leader dynamics f_l: 'paper' (Section IV) or 'linear' (zeta_dot = F zeta, "
        "F = scenario.leader_matrix)",
        "",
    )
    leader_matrix: list[list[float]] | None = param(
        None,
        "leader_dynamics='linear': F (6x6) on zeta = [p, v] (null: constant velocity, "
        "F = [[0, I], [0, 0]])",
        "1/s",
    )
    observer_gain: float = param(
        paper.OBSERVER_GAIN, "containment-observer gain varrho_l of eq. (7)", "1/s"
    )
    observer_gain_check: Literal["error", "warn"] = param(
        "error",
        "a gain below the sufficient bound of eq. (7) for the graph is an error, or a warning "
        "(the bound is sufficient, not necessary)",
        "",
    )
    observer_init: Literal[OBSERVER_INITS] = param(
        "follower",
        "initial observer states xi (paper silent): 'follower' = each at its own "
        "follower's position and velocity (distributed: the follower's own information); "
        "'target' = at its containment target (M^-1 W) zeta(0) (centralised: needs the "
        "whole graph and every leader's state); 'zero' = all at the origin",
        "",
    )
    disturbance: Literal["paper", "zero"] = param(
        "paper", "disturbances d_p, d_Theta: the paper's (on every follower), or none", ""
    )
    disturbance_force_scale: float = param(
        1.0,
        "multiplier of the paper's force amplitudes (0.3, 0.2, 0.3 N), e.g. the mass ratio for "
        "another vehicle",
        "",
    )
    disturbance_torque_scale: float = param(
        1.0,
        "multiplier of the paper's torque amplitudes (0.9, 0.8, 0.9 N m), e.g. the inertia ratio",
        "",
    )
    vehicle: VehicleConfig = param(
        VehicleConfig(), "the followers' true parameters (the plant; known to the simulator only)"
    )
    leader_positions: list[list[float]] | None = param(
        None, "initial leader positions, one [x, y, z] per leader (null: preset)", "m"
    )
    leader_velocities: list[list[float]] | None = param(
        None, "initial leader velocities, one [vx, vy, vz] per leader (null: preset, zero)", "m/s"
    )
    follower_positions: list[list[float]] | None = param(
        None,
        "initial follower positions, one [x, y, z] per follower (null: preset); "
        "followers start at rest and level, as in the paper",
        "m",
    )
    ranges: RangesConfig = param(
        RangesConfig(),
        "ranges of randomised evaluation worlds around this scenario (draw_worlds; null: fixed)",
    )

    def team_size(self) -> tuple[int, int]:
        """``(n_f, n_l)``: the fields, or the preset's where they are null."""
        d_f, d_l = _PRESET_TEAM[self.preset]
        return (
            d_f if self.n_followers is None else self.n_followers,
            d_l if self.n_leaders is None else self.n_leaders,
        )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        for name in ("n_followers", "n_leaders"):
            if getattr(self, name) is not None:
                check_range(prefix + name, getattr(self, name), 1)
        n_f, n_l = self.team_size()
        if self.preset == "paper" and (n_f, n_l) != _PRESET_TEAM["paper"]:
            raise ConfigError(
                f"{prefix}n_followers, {prefix}n_leaders: the paper preset has 4 followers and "
                f"5 leaders, got {n_f} and {n_l}; use {prefix}preset=random for other teams"
            )
        check_positive(prefix + "mean_degree", self.mean_degree)
        check_positive(prefix + "spread", self.spread)
        check_positive(prefix + "observer_gain", self.observer_gain)
        check_nonnegative(prefix + "disturbance_force_scale", self.disturbance_force_scale)
        check_nonnegative(prefix + "disturbance_torque_scale", self.disturbance_torque_scale)
        if self.leader_matrix is not None and self.leader_dynamics != "linear":
            raise ConfigError(
                f"{prefix}leader_matrix: only used with {prefix}leader_dynamics=linear, "
                f"got leader_dynamics={self.leader_dynamics!r}"
            )
        self.vehicle.validate(prefix + "vehicle.")
        self.ranges.validate(prefix + "ranges.")
        for name, n, what in (
            ("leader_positions", n_l, "leaders"),
            ("leader_velocities", n_l, "leaders"),
            ("follower_positions", n_f, "followers"),
        ):
            k = _check_points(prefix + name, getattr(self, name), 3)
            if k is not None and k != n:
                raise ConfigError(f"{prefix}{name}: expected {n} entries ({n} {what}), got {k}")


@dataclass
class PlantConfig:
    """What the paper's rigid-body model leaves out (D33, D35, D36), each part optional; the
    simulator's only: the learner and the learned cascade never see these numbers (the wind's
    force is recorded as the disturbance it applies, like the paper's)."""

    rotor_tau: float | None = param(
        None, "first-order rotor time constant (null: rotors follow their commands at once)", "s"
    )
    w2_max_ratio: float | None = param(
        None,
        "upper limit of each rotor's squared speed over its hover value (null: no upper limit; "
        "the lower limit 0 always holds)",
        "",
    )

    wind: Literal["none", "steady", "gust", "dryden"] = param(
        "none",
        "wind as a drag force (D35): steady, a 1-cosine gust, or Dryden turbulence (MIL-F-8785C, "
        "low altitude) around a steady mean",
    )
    wind_speed: float = param(
        5.0, "mean wind speed (steady, Dryden: also sets sigma_w = 0.1 x it) or gust peak", "m/s"
    )
    wind_direction: float = param(0.0, "heading the mean wind blows toward, from +x to +y", "deg")
    wind_drag: float = param(
        0.1, "linear drag coefficient: the wind's force is wind_drag x wind velocity", "N s/m"
    )
    wind_altitude: float = param(10.0, "height for the Dryden scales (0 < h < 304.8 m)", "m")
    gust_start: float = param(5.0, "start of the 1-cosine gust", "s")
    gust_duration: float = param(2.0, "duration of the 1-cosine gust", "s")
    position_noise_std: float = param(
        0.0, "standard deviation of the measured position's noise, per axis (D36)", "m"
    )
    attitude_noise_std: float = param(
        0.0, "standard deviation of the measured Euler angles' noise, per angle (D36)", "rad"
    )
    accelerometer_noise_std: float = param(
        0.0,
        "standard deviation of the accelerometer's noise, per axis (read by the exact attitude "
        "reference, D3; not delayed, D36)",
        "m/s^2",
    )
    delay: float = param(
        0.0,
        "delay of the measured vehicle state, a whole number of every simulator step (D36)",
        "s",
    )
    packet_loss: float | None = param(
        None, "probability that a graph link drops in one step (null: no loss model)", ""
    )
    packet_period: float = param(
        0.01, "packet period: links go down and up per period (a multiple of every step)", "s"
    )
    seed: int = param(0, "seed of the wind turbulence, sensor noise and packet loss streams", "")

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        if self.rotor_tau is not None:
            check_positive(prefix + "rotor_tau", self.rotor_tau)
        if self.w2_max_ratio is not None:
            check_range(prefix + "w2_max_ratio", self.w2_max_ratio, 1.0, lo_open=True)
        for name in ("wind_speed", "wind_drag", "gust_start", "position_noise_std",
                     "attitude_noise_std", "accelerometer_noise_std", "delay"):  # fmt: skip
            check_nonnegative(prefix + name, getattr(self, name))
        check_range(prefix + "wind_direction", self.wind_direction)
        check_positive(prefix + "gust_duration", self.gust_duration)
        check_range(prefix + "wind_altitude", self.wind_altitude, 0.0, 304.8, lo_open=True,
                    hi_open=True)  # fmt: skip
        if self.wind == "dryden" and not self.wind_speed > 0:
            raise ConfigError(f"{prefix}wind_speed: Dryden turbulence needs a mean wind > 0 m/s")
        if self.packet_loss is not None:
            check_range(prefix + "packet_loss", self.packet_loss, 0.0, 1.0)
        check_positive(prefix + "packet_period", self.packet_period)
