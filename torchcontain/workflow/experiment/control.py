"""The cascade controller's configuration: :class:`ControlConfig`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from torchcontain.control.cascade import (
    ATTITUDE_REFERENCES,
    DEFAULT_SOFT_START_S,
    POSITION_REFERENCES,
)
from torchcontain.control.prefilter import (
    DEFAULT_POSITION_FILTER_OMEGA,
    DEFAULT_POSITION_FILTER_START_OMEGA,
    DEFAULT_PREFILTER_OMEGA,
    DEFAULT_PREFILTER_ZETA,
)
from torchcontain.control.reference import (
    DEFAULT_LIMIT_KNEE,
    DEFAULT_MAX_THRUST_FRACTION,
    DEFAULT_MIN_THRUST_FRACTION,
    DEFAULT_TILT_MAX,
)
from torchcontain.workflow.schema import ConfigError, check_types, param
from torchcontain.workflow.validators import (
    check_positive,
    check_range,
)


@dataclass
class ControlConfig:
    """Cascade controller details outside the learned gains (``torchcontain.control``)."""

    tilt_max_deg: float | None = param(
        math.degrees(DEFAULT_TILT_MAX),
        "maximum angle between the thrust vector u_p and e3 in the reference extraction "
        "(prevents flips; null disables it, paper-literal)",
        "deg",
    )
    min_thrust_fraction: float | None = param(
        DEFAULT_MIN_THRUST_FRACTION,
        "lower bound of the vertical virtual input as a fraction of its (estimated) hover "
        "value (null disables it, paper-literal)",
        "",
    )
    max_thrust_fraction: float | None = param(
        DEFAULT_MAX_THRUST_FRACTION,
        "upper bound of |u_p| as a fraction of its (estimated) hover value: the thrust-to-"
        "weight ratio (null: unbounded, paper-literal)",
        "",
    )
    limit_knee: float | None = param(
        DEFAULT_LIMIT_KNEE,
        "the limits are C6-smooth, exact up to this fraction of each limit (null: hard "
        "limits; the exact reference rate needs smooth ones; D6)",
        "",
    )
    attitude_reference: Literal[ATTITUDE_REFERENCES] = param(
        "exact",
        "what the attitude loop tracks: 'exact' = Theta_r of eq. (20) with its exact rate "
        "along the measured motion (accelerometer); 'prefilter' = a smoothed Theta_r from a "
        "2nd-order prefilter; 'raw' = Theta_r with zero rate (paper-literal)",
        "",
    )
    position_reference: Literal[POSITION_REFERENCES] = param(
        "observer",
        "what the position loop tracks: 'observer' = the containment observer's position and "
        "its exact rates (D3); 'filtered' = the state of a 4th-order tracking filter driven by "
        "them, whose rates stay continuous when packet loss makes the observer's step (D42)",
        "",
    )
    position_filter_omega: float = param(
        DEFAULT_POSITION_FILTER_OMEGA,
        "the position filter's four-fold pole after its start (D42): lag 6 A / w^2 behind an "
        "acceleration A",
        "rad/s",
    )
    position_filter_start_omega: float = param(
        DEFAULT_POSITION_FILTER_START_OMEGA,
        "the position filter's pole at t = 0, moved to position_filter_omega over the soft "
        "start (1 s when soft_start_s is null), so the observers' start-up is followed (D42)",
        "rad/s",
    )
    soft_start_s: float | None = param(
        DEFAULT_SOFT_START_S,
        "the position command is faded in from hover over this time (C2 ramp), so that Theta_r "
        "starts at the vehicle's level attitude (null: no ramp)",
        "s",
    )
    integral_band_m: float | None = param(
        1.0,
        "with integral action in the position channel: anti-windup by conditional "
        "integration, eta_dot = e / (1 + |e|^2 / band^2), so that the approach to the target "
        "does not wind the integral up (D38; null: eta_dot = e)",
        "m",
    )
    prefilter_omega: float = param(DEFAULT_PREFILTER_OMEGA, "prefilter natural frequency", "rad/s")
    prefilter_zeta: float = param(DEFAULT_PREFILTER_ZETA, "prefilter damping ratio", "")
    yaw_ref: float = param(0.0, "yaw reference psi_r (not given by the paper)", "rad")

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        if self.integral_band_m is not None:
            check_positive(prefix + "integral_band_m", self.integral_band_m)
        if self.tilt_max_deg is not None:
            check_range(
                prefix + "tilt_max_deg", self.tilt_max_deg, 0.0, 90.0, lo_open=True, hi_open=True
            )
        if self.min_thrust_fraction is not None:
            check_range(
                prefix + "min_thrust_fraction", self.min_thrust_fraction, 0.0, 1.0, hi_open=True
            )
        if self.max_thrust_fraction is not None:
            check_range(prefix + "max_thrust_fraction", self.max_thrust_fraction, 1.0, lo_open=True)
            # Hover must lie below where the (soft) vertical cap starts, or the vehicle
            # cannot hold altitude.
            cap = self.max_thrust_fraction * (
                self.limit_knee if self.limit_knee is not None else 1.0
            )
            if cap < 1.0:
                raise ConfigError(
                    f"{prefix}max_thrust_fraction: the vertical cap max_thrust_fraction * "
                    f"limit_knee = {cap:.3g} is below hover (1): the vehicle could not hold "
                    f"altitude; got max_thrust_fraction = {self.max_thrust_fraction}"
                )
        if self.limit_knee is not None:
            check_range(
                prefix + "limit_knee", self.limit_knee, 0.0, 1.0, lo_open=True, hi_open=True
            )
        if self.soft_start_s is not None:
            check_positive(prefix + "soft_start_s", self.soft_start_s)
        check_positive(prefix + "prefilter_omega", self.prefilter_omega)
        check_positive(prefix + "prefilter_zeta", self.prefilter_zeta)
        check_positive(prefix + "position_filter_omega", self.position_filter_omega)
        check_range(
            prefix + "position_filter_start_omega",
            self.position_filter_start_omega,
            self.position_filter_omega,
        )
        check_range(prefix + "yaw_ref", self.yaw_ref, -math.pi, math.pi)
