"""``radau_step_profile`` (``python -m train.bench --sections radau_step``): what it records,
that the closed-loop rates issue the same operators at any batch (the per-operation cost model
the README's wall-time paragraph rests on), and that it leaves the thread count alone."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from torchcontain.experiments import load_trained
from torchcontain.experiments.step_profile import radau_step_profile
from train import bench

CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"


def test_the_radau_step_profile_records_each_batch_and_formats():
    cfg, pol, b_hat, _ = load_trained(CKPT)
    before = torch.get_num_threads()
    recs = radau_step_profile(cfg, pol, b_hat, worlds=(2, 4), warmup_s=0.01, steps=1, repeats=1)
    assert torch.get_num_threads() == before
    assert [r["worlds"] for r in recs] == [2, 4]
    for r in recs:
        assert r["threads"] == 1 and r["device"] == "cpu" and r["warmup_s"] == pytest.approx(0.01)
        assert r["world_step_us"] == pytest.approx(1e3 * r["step_ms"] / r["worlds"])
        # A step evaluates the rates several times (Jacobian, three Newton iterations, ...).
        assert r["step_operator_calls"] > 3 * r["rates"][0]["operator_calls"] > 0
        assert [q["copies"] for q in r["rates"]] == [1, 3, 13 + r["n_c"]]
        assert [q["rows"] for q in r["rates"]] == [k * r["worlds"] for k in (1, 3, 13 + r["n_c"])]
    # The same operators whatever the batch: no per-world Python loop in the closed loop.
    calls = lambda r: [q["operator_calls"] for q in r["rates"]]  # noqa: E731
    assert calls(recs[0]) == calls(recs[1])
    lines = bench._format({"radau_step": recs}).splitlines()
    assert len(lines) == 2 and lines[1].startswith(
        "radau step, 4 Monte Carlo worlds (cpu, 1 thread)"
    )


def test_the_radau_step_profile_refuses_another_integrator():
    cfg, pol, b_hat, _ = load_trained(CKPT)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, integrator="ros2w"))
    with pytest.raises(ValueError, match="needs sim.integrator radau5, got 'ros2w'"):
        radau_step_profile(cfg, pol, b_hat, worlds=(1,))
