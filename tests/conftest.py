"""Fixtures shared by the test modules."""

import os
from pathlib import Path

import pytest
import torch

# Under pytest-xdist (the README's test command runs one worker per core) each worker gets
# its share of the cores: two workers of two OpenMP threads each on 2 cores would fight.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _share = (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])
    torch.set_num_threads(max(1, _share))

from torchcontain.experiments import model_based_gains, paper_scenario
from torchcontain.workflow.config import ExperimentConfig, load_config


@pytest.fixture
def one_thread():
    """Small tensors: OpenMP threads only add overhead (and stall badly on a loaded 2-core box)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def paper_setup():
    """The paper's channels (configs/paper_faithful.yaml: the default without integral action),
    the paper's scenario and its model-based gains (n_f, 3, 6)."""
    cfg = load_config(
        ExperimentConfig, Path(__file__).parents[1] / "configs" / "paper_faithful.yaml"
    )
    sc = paper_scenario()
    return cfg, sc, model_based_gains(sc, cfg.learner)


@pytest.fixture
def cuda_device():
    """``"cuda"``; the test is skipped on a machine without CUDA."""
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    return "cuda"
