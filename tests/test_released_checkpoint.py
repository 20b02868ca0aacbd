"""checkpoints/paper.pt (the default design, integral action: D38) and
checkpoints/paper_faithful.pt (the paper's channels, written before D38 existed): loadable with
weights_only, their policies the game-ARE gains of their channels; paper.pt meets the paper's
claims (paper_faithful.pt's flights: README, train.evaluate)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from torchcontain.experiments import (
    CHECKPOINT_KEYS,
    estimates_b_p_hat,
    learned_gains,
    load_policies,
    model_based_gains,
)
from torchcontain.experiments.scenarios import paper_scenario
from torchcontain.workflow.config import saved_config

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
CKPT = CHECKPOINTS / "paper.pt"
#: Released checkpoint -> its channels' state dimension.
RELEASED = {"paper.pt": 9, "paper_faithful.pt": 6}


@pytest.mark.parametrize("name", RELEASED)
def test_released_checkpoint_loads_with_weights_only(name):
    path = CHECKPOINTS / name
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert set(CHECKPOINT_KEYS) <= set(payload)
    assert payload["replay"] is None  # policies only: small
    assert path.stat().st_size < 1_000_000
    assert payload["counters"]["stage"] == "done"
    K = learned_gains(load_policies(payload))
    for c in ("attitude", "position"):
        assert K[c].shape == (4, 3, RELEASED[name]) and torch.isfinite(K[c]).all()


@pytest.mark.parametrize("name", RELEASED)
def test_released_policies_are_the_game_are_gains_of_the_paper_plant(name):
    """Learning quality of the released policies, entry-wise relative to the largest entry
    (measured: paper.pt position 2.6e-5, attitude 1.2e-4; paper_faithful.pt 3.6e-5, 1.6e-4;
    b_p estimated to ~1e-14). paper_faithful.pt's config predates ``integral_weight``:
    ``saved_config`` reads it as the paper's channels, not as today's default."""
    payload = torch.load(CHECKPOINTS / name, map_location="cpu", weights_only=True)
    cfg = saved_config(payload["config"])
    assert cfg.learner.position.n_state == cfg.learner.attitude.n_state == RELEASED[name]
    K = learned_gains(load_policies(payload))
    K_mb = model_based_gains(paper_scenario(), cfg.learner)
    for c, tol in (("position", 3e-4), ("attitude", 1e-3)):
        rel = (K[c] - K_mb[c]).abs().amax(dim=(1, 2)) / K_mb[c].abs().amax(dim=(1, 2))
        assert rel.max() < tol, c
    torch.testing.assert_close(
        estimates_b_p_hat(payload["estimates"]),
        torch.ones(4, dtype=torch.float64),
        rtol=1e-13,  # measured 7.3e-15 for both releases
        atol=0,
    )


@pytest.mark.slow
def test_released_checkpoint_meets_the_papers_claims(tmp_path):
    from train.evaluate import main

    # Without the animation (its 20 s of frames cost ~15 s; tests/test_animation.py has it).
    args = ["--checkpoint", str(CKPT), "--out", str(tmp_path / "eval"), "--quiet"]
    metrics = main([*args, "--set", "log.animation=false"])
    assert metrics["position_error_max_m_after_7s"] < 0.5
    assert metrics["attitude_error_max_deg_after_3s"] < 0.2
    assert metrics["hull_distance_max_m_after_10s"] < 1e-3
    assert metrics["min_follower_separation_m_final"] > 0.5
    # The learned values' Hessians at 0 against the game AREs' kernels (measured 4.8e-5, 1.2e-5).
    assert metrics["value_hessian_rel_error_position_max"] < 4.8e-4
    assert metrics["value_hessian_rel_error_attitude_max"] < 1.2e-4
    # Learned no worse than 1.1x the model-based cascade.
    mb = metrics["model_based"]
    assert metrics["position_error_max_m_after_7s"] <= 1.1 * mb["position_error_max_m_after_7s"]
    assert metrics["attitude_error_max_deg_after_3s"] <= 1.1 * mb["attitude_error_max_deg_after_3s"]
    on_disk = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert math.isclose(
        on_disk["position_error_max_m_after_7s"], metrics["position_error_max_m_after_7s"]
    )


def test_load_trained_gives_a_flight_what_it_needs_and_names_what_is_missing(tmp_path):
    """``load_trained``: the run's config (paper_faithful.pt's read as the paper's channels,
    as ``saved_config`` reads a file without ``integral_weight``), the policies and ``b_p_hat``
    in the asked dtype; a checkpoint without a channel's actor or the estimate is refused by
    name."""
    from torchcontain import load_trained
    from torchcontain.workflow.checkpoint import CheckpointError, save_checkpoint

    cfg, policies, b_p_hat, payload = load_trained(
        CHECKPOINTS / "paper_faithful.pt", dtype=torch.float32
    )
    assert cfg.learner.position.integral_weight is None and payload["counters"]["stage"] == "done"
    assert policies["position"].K.dtype == b_p_hat.dtype == torch.float32
    assert policies["position"].K.shape == (4, 3, 6) and b_p_hat.shape == (4,)
    full = torch.load(CKPT, map_location="cpu", weights_only=True)
    for broken, named in (
        ({**full, "estimates": {}}, "estimates.b_p_hat"),
        ({**full, "policies": {"attitude": full["policies"]["attitude"]}}, "policies.position"),
    ):
        path = tmp_path / f"{named}.pt"
        save_checkpoint(path, {k: v for k, v in broken.items() if k in CHECKPOINT_KEYS})
        with pytest.raises(CheckpointError, match=named.replace(".", r"\.")):
            load_trained(path)
