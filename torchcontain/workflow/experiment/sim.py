"""The time integration's configuration: :class:`SimConfig`."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Literal

import torch

from torchcontain.sim.integrators import INTEGRATORS
from torchcontain.sim.team_dynamics import TeamDynamics
from torchcontain.workflow.schema import ConfigError, check_types, param
from torchcontain.workflow.validators import (
    check_multiple,
    check_positive,
    check_range,
)

#: The Radau step's options that :class:`SimConfig` exposes, at the simulator's own defaults
#: (one source: ``TeamDynamics.__init__``'s signature).
_STEP_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(TeamDynamics.__init__).parameters.items()
    if name in ("jacobian_reuse", "extrapolated_iterations")
}


@dataclass
class SimConfig:
    """Time integration of the team."""

    dt: float = param(5e-3, "integration step of the evaluation flights", "s")
    position_dt: float = param(
        2e-3,
        "integration step (RK4) of the position-channel data flight, "
        "recorded at every step (the learner needs data that satisfy the "
        "dynamics closely; measured gain error 2.6e-5 at 2e-3 s, 1.6e-6 at "
        "1e-3 s; D7)",
        "s",
    )
    attitude_dt: float = param(
        2.5e-4,
        "integration step (RK4) of the attitude-channel hover experiment, recorded at every step",
        "s",
    )
    duration: float = param(20.0, "simulated time of an evaluation run", "s")
    integrator: Literal[INTEGRATORS] = param(
        "radau5",
        "integrator of the flights under the cascade: 'radau5' (Radau IIA, order 5, stiffly "
        "accurate, on per-vehicle Jacobian blocks: a 20 s flight at 5 ms within 1e-4 m and "
        "1e-4 deg of a 4x smaller step at every sample, ~1.4x the cost of ros2w per flight; "
        "D27), "
        "'ros2w' (L-stable Rosenbrock on the same blocks: fast; on the paper's channels its "
        "stiff attitude lags by up to 1.2 deg in the start-up, under the default's integral "
        "action it diverges at 5 ms), 'exp2' (exponential Rosenbrock-Euler), 'ros2' "
        "(full exact Jacobian) or 'rk4' (explicit: unstable with the learned attitude loop)",
        "",
    )
    jacobian_reuse: int = param(
        _STEP_DEFAULTS["jacobian_reuse"],
        "radau5: the followers' Jacobian blocks and their LU factors serve this many "
        "consecutive steps of a flight (renewed for every world at once; 1: fresh at every "
        "step). Measured on 512 Monte Carlo worlds: 14.6 % less time than 4 steps a block, "
        "the claim metrics within 7.5e-7 m and 9.2e-8 deg of its flights (D46)",
        "",
    )
    extrapolated_iterations: int = param(
        _STEP_DEFAULTS["extrapolated_iterations"],
        "radau5: a step of a flight starts its simplified-Newton iteration from the last "
        "step's collocation polynomial (RADAU5's starting values) and makes this many fixed "
        "iterations instead of 3 from zero; worlds not yet converged iterate on (0: every "
        "step from zero; D47)",
        "",
    )
    record_every: int = param(
        2,
        "evaluation flights record one sample every record_every steps "
        "(the figures' and metrics' sample step is dt*record_every)",
        "",
    )
    dtype: Literal["float64", "float32"] = param(
        "float64",
        "floating-point precision (radau5 in float32: its float64-sized tolerances keep the "
        "start-up's steps iterating and halving, measured ~9x the cost a step: "
        "train.bench's closed_loop section)",
        "",
    )
    compile: bool = param(
        False,
        "torch.compile the evaluation flights' step: compiling costs minutes on 2 CPU cores, "
        "then each step is many times faster (python -m train.bench, closed_loop records); "
        "worth it for many or long flights, not for one",
        "",
    )
    threads: int = param(
        1,
        "CPU threads for torch (0 = torch's default). A paper team's tensors are "
        "tiny, so one thread avoids OpenMP overhead (measured: 2.8 vs 5.2 ms per "
        "ROS2-W step on 2 cores); raise it for many worlds",
        "",
    )
    device: str = param("cpu", "torch device, e.g. 'cpu', 'cuda', 'cuda:1'", "")

    def step_options(self) -> dict:
        """The Radau step's options for :class:`~torchcontain.sim.simulator.TeamSimulator`."""
        return {
            "jacobian_reuse": self.jacobian_reuse,
            "extrapolated_iterations": self.extrapolated_iterations,
        }

    @property
    def sample_dt(self) -> float:
        """Time between recorded samples, ``dt * record_every`` [s]."""
        return self.dt * self.record_every

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float64": torch.float64, "float32": torch.float32}[self.dtype]

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        check_positive(prefix + "dt", self.dt)
        check_positive(prefix + "attitude_dt", self.attitude_dt)
        check_positive(prefix + "position_dt", self.position_dt)
        check_positive(prefix + "duration", self.duration)
        check_range(prefix + "record_every", self.record_every, 1)
        check_range(prefix + "jacobian_reuse", self.jacobian_reuse, 1)
        check_range(prefix + "extrapolated_iterations", self.extrapolated_iterations, 0)
        check_range(prefix + "threads", self.threads, 0)
        if self.dt > self.duration:
            raise ConfigError(
                f"{prefix}dt: expected dt <= {prefix}duration = "
                f"{self.duration:g} s, got {self.dt:g} s"
            )
        # A flight is a whole number of steps (the rollout's own test, here before any run
        # directory is made or any training spent).
        check_multiple(prefix + "duration", self.duration, self.dt, prefix + "dt")
        try:
            torch.device(self.device)
        except (RuntimeError, ValueError):
            raise ConfigError(
                f"{prefix}device: expected a torch device string such as 'cpu' "
                f"or 'cuda:0', got {self.device!r}"
            ) from None
