"""checkpoints/paper.pt: loadable with weights_only, and its policies meet the paper's claims."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from torchcontain.training import CHECKPOINT_KEYS, learned_gains, load_policies

CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"


def test_released_checkpoint_loads_with_weights_only():
    payload = torch.load(CKPT, map_location="cpu", weights_only=True)
    assert set(CHECKPOINT_KEYS) <= set(payload)
    assert payload["replay"] is None                      # policies only: small
    assert CKPT.stat().st_size < 1_000_000
    assert payload["counters"]["stage"] == "done"
    K = learned_gains(load_policies(payload))
    for c in ("attitude", "position"):
        assert K[c].shape == (4, 3, 6) and torch.isfinite(K[c]).all()


@pytest.mark.slow
def test_released_checkpoint_meets_the_papers_claims(tmp_path):
    from train.evaluate import main
    metrics = main(["--checkpoint", str(CKPT), "--out", str(tmp_path / "eval"), "--quiet"])
    assert metrics["position_error_max_m_after_7s"] < 0.5
    assert metrics["attitude_error_max_deg_after_3s"] < 0.2
    assert metrics["hull_distance_max_m_after_10s"] < 1e-3
    assert metrics["min_follower_separation_m_final"] > 0.5
    # Learned no worse than 1.1x the model-based cascade.
    mb = metrics["model_based"]
    assert metrics["position_error_max_m_after_7s"] <= 1.1 * mb["position_error_max_m_after_7s"]
    assert metrics["attitude_error_max_deg_after_3s"] <= 1.1 * mb["attitude_error_max_deg_after_3s"]
    on_disk = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert math.isclose(on_disk["position_error_max_m_after_7s"], metrics["position_error_max_m_after_7s"])
