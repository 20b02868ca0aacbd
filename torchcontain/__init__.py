"""torchcontain: RL-based optimal containment control of quadrotor teams in PyTorch.

Implements "Optimal Containment Control of Multiple Quadrotors via Reinforcement
Learning": a vectorised simulator of quadrotor followers and nonlinear leaders,
distributed containment observers, and a cascade controller whose position and
attitude loops are learned from data by off-policy integral RL for a discounted
H-infinity zero-sum game.

Layers (each imports only the ones above it): :mod:`torchcontain.sim` (the world),
:mod:`torchcontain.control` (the controller and the game), :mod:`torchcontain.irl` (the
learner), :mod:`torchcontain.workflow` (config, checkpoints, logs, metrics, figures),
:mod:`torchcontain.experiments` (the paper's experiments). The names below are the
curated entry points; everything else lives in those packages.
"""

__version__ = "0.1.0"

from torchcontain.control.cascade import CascadeController
from torchcontain.control.game import solve_game_are
from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments.scenarios import Scenario, paper_scenario
from torchcontain.experiments.trainer import CascadeTrainer, load_trained
from torchcontain.irl.buffer import IntervalBuffer
from torchcontain.irl.policy_iteration import PolicyIteration
from torchcontain.sim.params import QuadrotorParams
from torchcontain.sim.simulator import TeamSimulator
from torchcontain.workflow.checkpoint import load_checkpoint
from torchcontain.workflow.config import ExperimentConfig, load_config

__all__ = [
    "CascadeController",
    "CascadeTrainer",
    "ExperimentConfig",
    "IntervalBuffer",
    "LinearPolicy",
    "PolicyIteration",
    "QuadrotorParams",
    "Scenario",
    "TeamSimulator",
    "load_checkpoint",
    "load_config",
    "load_trained",
    "paper_scenario",
    "solve_game_are",
]
