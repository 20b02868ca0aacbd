"""Experiments: the paper's scenario, data collection, training, flights and evaluation.

* :mod:`~torchcontain.experiments.scenarios` -- worlds as data: the paper's Section IV world, teams
  of any size (:func:`team_scenario`, :func:`random_scenario`) and their config;
  :mod:`~torchcontain.experiments.randomize` -- batches of randomised worlds (:func:`draw_worlds`).
* :mod:`~torchcontain.experiments.builders` -- the environment, the cascade, initial states.
* :mod:`~torchcontain.experiments.collection` -- the data of Algorithm 1 and the ``b_p``
  estimate (model-free, D1).
* :mod:`~torchcontain.experiments.trainer` -- both channels learned, resumable.
* :mod:`~torchcontain.experiments.evaluation` -- flights and the paper's claims.
* :mod:`~torchcontain.experiments.gains` -- model-based reference gains (comparison only).
* :mod:`~torchcontain.experiments.lq`, :mod:`~torchcontain.experiments.learner_bench` -- the LQ
  verification of the learner (``train.lq``) and its benchmark.
"""

from torchcontain.experiments.builders import (
    N_DELTA,
    N_INPUT,
    exploration_signal,
    initial_gain,
    initial_state,
    learner_layout,
    make_cascade,
    make_simulator,
)
from torchcontain.experiments.collection import (
    achieved_virtual_input,
    attitude_signals,
    collect_attitude_data,
    collect_position_data,
    error_from_rate,
    estimate_thrust_gain,
    position_signals,
)
from torchcontain.experiments.evaluation import Evaluation, evaluate_cascades, fly
from torchcontain.experiments.gains import (
    channel_matrices,
    learned_gains,
    model_based_gains,
    model_based_solutions,
)
from torchcontain.experiments.randomize import draw_worlds, world_draws
from torchcontain.experiments.scenarios import (
    Scenario,
    paper_scenario,
    random_scenario,
    scenario_from_config,
    team_scenario,
)
from torchcontain.experiments.trainer import (
    CHANNELS,
    CHECKPOINT_KEYS,
    CascadeTrainer,
    TrainedCascade,
    estimates_b_p_hat,
    load_policies,
    load_trained,
    make_approximators,
    make_learner,
)

__all__ = [
    "CHANNELS",
    "CHECKPOINT_KEYS",
    "N_DELTA",
    "N_INPUT",
    "CascadeTrainer",
    "Evaluation",
    "Scenario",
    "TrainedCascade",
    "achieved_virtual_input",
    "attitude_signals",
    "channel_matrices",
    "collect_attitude_data",
    "collect_position_data",
    "error_from_rate",
    "estimate_thrust_gain",
    "estimates_b_p_hat",
    "evaluate_cascades",
    "exploration_signal",
    "fly",
    "initial_gain",
    "initial_state",
    "learned_gains",
    "learner_layout",
    "load_policies",
    "load_trained",
    "make_approximators",
    "make_cascade",
    "make_learner",
    "make_simulator",
    "model_based_gains",
    "model_based_solutions",
    "position_signals",
    "draw_worlds",
    "paper_scenario",
    "random_scenario",
    "scenario_from_config",
    "team_scenario",
    "world_draws",
]
