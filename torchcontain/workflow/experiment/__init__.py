"""The concrete configurations of this project: :class:`ExperimentConfig` gathers
:class:`ScenarioConfig` (with :class:`VehicleConfig` and :class:`RangesConfig`),
:class:`PlantConfig`, :class:`SimConfig`, :class:`ControlConfig`, :class:`LearnerConfig` (one
:class:`ChannelLearnerConfig` per learned channel) and :class:`LogConfig`: the world's in
:mod:`.scenario`, the others in :mod:`.sim`, :mod:`.control` and :mod:`.learner`,
``LogConfig`` and ``ExperimentConfig`` here.

Defaults are the paper's numbers where the paper gives them (:mod:`torchcontain.paper`) and
documented choices elsewhere (``docs/paper-deviations.md``); the controller's defaults come
from :mod:`torchcontain.control`. ``ExperimentConfig.validate()`` checks every single-field and
cross-field rule; errors name the dotted field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torchcontain.workflow.experiment.control import ControlConfig
from torchcontain.workflow.experiment.learner import ChannelLearnerConfig, LearnerConfig
from torchcontain.workflow.experiment.scenario import (
    PlantConfig,
    RangesConfig,
    ScenarioConfig,
    VehicleConfig,
)
from torchcontain.workflow.experiment.sim import SimConfig
from torchcontain.workflow.schema import ConfigError, check_types, param
from torchcontain.workflow.validators import check_multiple, check_range

__all__ = [
    "ChannelLearnerConfig",
    "ControlConfig",
    "ExperimentConfig",
    "LearnerConfig",
    "LogConfig",
    "PlantConfig",
    "RangesConfig",
    "ScenarioConfig",
    "SimConfig",
    "VehicleConfig",
]


@dataclass
class LogConfig:
    """Run directory, monitoring and checkpoints."""

    run_dir: str = param("runs", "root directory of the runs; a run writes runs/<name>/", "")
    name: str = param(
        "paper",
        "run name; an existing runs/<name> is never overwritten "
        "(a suffix -1, -2, ... is added) unless resuming",
        "",
    )
    quiet: bool = param(False, "no progress bars", "")
    tensorboard: bool = param(True, "write TensorBoard events into the run directory", "")
    checkpoint_every: int = param(
        1, "write checkpoints/latest.pt every this many policy iterations", ""
    )
    keep_step_checkpoints: bool = param(
        False, "also keep checkpoints/step_XXXXXX.pt for every checkpoint written", ""
    )
    progress: bool = param(
        True, "progress bars on long loops (off anyway when quiet or stderr is not a terminal)", ""
    )
    animation: bool = param(
        True,
        "write figures/animation.gif of the learned flight (train.paper, train.evaluate; "
        "train.montecarlo: its worst world); skipped with a message when no encoder is found",
        "",
    )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        if not self.run_dir:
            raise ConfigError(f"{prefix}run_dir: expected a non-empty path")
        if not self.name or self.name in (".", "..") or "/" in self.name or "\\" in self.name:
            raise ConfigError(
                f"{prefix}name: expected a non-empty directory name without path "
                f"separators, got {self.name!r}"
            )
        check_range(prefix + "checkpoint_every", self.checkpoint_every, 1)


@dataclass
class ExperimentConfig:
    """Everything a training or evaluation run needs; saved in the run directory and in
    every checkpoint (``to_dict``)."""

    scenario: ScenarioConfig = param(ScenarioConfig(), "team, leaders, observers, disturbances")
    plant: PlantConfig = param(
        PlantConfig(), "rotors, wind, sensors and links beyond the paper's model"
    )
    sim: SimConfig = param(SimConfig(), "time integration")
    control: ControlConfig = param(ControlConfig(), "cascade controller")
    learner: LearnerConfig = param(LearnerConfig(), "reinforcement learning of both channels")
    log: LogConfig = param(LogConfig(), "run directory, monitoring, checkpoints")

    def validate(self) -> ExperimentConfig:
        """Check every field and the cross-field rules; returns ``self``.

        Cross-field rules: each channel's ``delta_T`` is an even multiple of its data's sample
        step (``sim.position_dt`` for the position channel, ``sim.attitude_dt`` for the attitude
        channel; even for Simpson's rule); ``exploration_w_max`` is below that step's Nyquist
        frequency; ``learner.attitude.data_error_from_rate`` needs ``plant.delay = 0``.
        """
        check_types(self)
        self.scenario.validate("scenario.")
        self.plant.validate("plant.")
        self.sim.validate("sim.")
        self.control.validate("control.")
        self.learner.validate("learner.")
        self.log.validate("log.")
        steps = {
            "position": ("sim.position_dt", self.sim.position_dt),
            "attitude": ("sim.attitude_dt", self.sim.attitude_dt),
        }
        for key, on in (
            ("delay", self.plant.delay > 0),
            ("packet_period", self.plant.packet_loss is not None),
        ):
            for name, h in [("sim.dt", self.sim.dt), *steps.values()] if on else ():
                v = getattr(self.plant, key)
                check_multiple(f"plant.{key}", v, h, f"the simulator step {name}")
        for ch in ("position", "attitude"):
            c = getattr(self.learner, ch)
            name, h = steps[ch]
            k = check_multiple(f"learner.{ch}.delta_T", c.delta_T, h, f"the sample step {name}")
            if k % 2:
                raise ConfigError(
                    f"learner.{ch}.delta_T: Simpson's rule needs an even number of sample "
                    f"steps {name} per interval, got delta_T/{name} = {k}"
                )
            nyquist = math.pi / h
            if c.exploration_w_max >= nyquist:
                raise ConfigError(
                    f"learner.{ch}.exploration_w_max: expected < the Nyquist "
                    f"frequency pi/{name} = {nyquist:g} rad/s, "
                    f"got {c.exploration_w_max:g} rad/s"
                )
        if self.learner.attitude.data_error_from_rate and self.plant.delay > 0:
            # A delayed measurement holds the initial state for the delay's first steps, where
            # the measured rate is not the derivative of the measured angle (not measured).
            raise ConfigError(
                f"learner.attitude.data_error_from_rate: needs undelayed measurements (the "
                f"delay holds the initial state, whose rate is not the angle's derivative "
                f"there); got plant.delay = {self.plant.delay} s"
            )
        return self
