"""What the containment environment flies: the config, the worlds and the inner loop."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import Scenario, scenario_from_config

__all__ = ["EnvDesign", "env_design"]


@dataclass
class EnvDesign:
    """``cfg`` (ExperimentConfig), ``worlds`` (the scenario, a batch of W worlds when
    randomised), the attitude policy and ``b_p_hat`` (n_f,) of the cascade, and ``inner``:
    ``"learned"`` (a checkpoint's) or ``"model_based"`` (the game-ARE gain of the nominal
    model)."""

    cfg: object
    worlds: Scenario
    attitude_policy: LinearPolicy
    b_p_hat: torch.Tensor
    inner: str


def env_design(
    num_envs: int,
    checkpoint: str | Path | None,
    config,
    overrides,
    randomize: bool,
    world_seed: int,
    device: str,
) -> EnvDesign:
    """Load the checkpoint (or not), apply ``config`` (an ExperimentConfig or a YAML/JSON file
    applied over the checkpoint's or the default config) and the ``KEY=VALUE`` overrides, build
    the scenario and, with ``randomize``, draw worlds ``0 .. num_envs - 1`` of ``world_seed`` from
    ``scenario.ranges`` (as ``train.montecarlo`` does)."""
    from torchcontain.experiments.evaluation import check_team
    from torchcontain.experiments.gains import model_based_gains
    from torchcontain.experiments.trainer import load_trained
    from torchcontain.workflow.config import ExperimentConfig, apply_overrides

    trained = None if checkpoint is None else load_trained(checkpoint, device=device)
    base = trained.config if trained else ExperimentConfig()
    path = None
    if isinstance(config, ExperimentConfig):
        base = config  # an explicit config replaces the checkpoint's
    elif config is not None:
        path = config  # a file is applied over it
    cfg = apply_overrides(base, [*overrides, f"sim.device={device}"], path=path)
    nominal = scenario_from_config(cfg.scenario, device=device, plant=cfg.plant)
    if trained is not None:
        check_team(trained.policies, nominal)
        attitude, b_hat = trained.policies["attitude"], trained.b_p_hat
        inner = "learned"
    else:
        attitude = LinearPolicy(model_based_gains(nominal, cfg.learner)["attitude"])
        b_hat = nominal.params.b_p.clone()
        inner = "model_based"
    worlds = (
        draw_worlds(nominal, cfg.scenario.ranges, num_envs, seed=world_seed)
        if randomize
        else nominal
    )
    return EnvDesign(cfg, worlds, attitude, b_hat, inner)
