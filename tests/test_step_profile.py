"""``radau_step_profile`` (``python -m train.bench --sections radau_step``): the rates it
reports are the ones the steps evaluate (the README's rows a world-step), they issue the
same operators at any batch (the per-operation cost model its wall-time paragraph rests on),
and the profile leaves torch's thread count as it found it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from torchcontain.experiments import load_trained
from torchcontain.experiments.step_profile import radau_step_profile
from train import bench

CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"


def test_the_radau_step_profile_reports_the_rates_the_steps_evaluate():
    cfg, pol, b_hat, _ = load_trained(CKPT)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        # One renewal period (D46) of steps a call: after a warm-up of 5 (0.4 s), one timed
        # whole, the flight's steps 6K .. 7K - 1 timed for their rates, where neither world
        # halves a step (both at once would make a batch of the plain rows below, as in steps
        # 11K .. 12K - 1 after a warm-up of 10), then the counted step 7K.
        K = cfg.sim.jacobian_reuse
        warmup_s = 5 * K * cfg.sim.dt
        recs = radau_step_profile(cfg, pol, b_hat, worlds=(2, 4), warmup_s=warmup_s, repeats=1)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert [r["worlds"] for r in recs] == [2, 4]
    for r in recs:
        W, n_c = r["worlds"], r["n_c"]
        assert r["threads"] == 1 and r["device"] == "cpu" and r["steps"] == K
        assert r["warmup_s"] == pytest.approx(warmup_s)
        assert n_c == 6  # paper.pt's integral states eta_p, eta_Theta (D38)
        # Two Newton iterations a step on the 3 W stacked stages (from the last step's
        # collocation polynomial, D47), and the Jacobian's (13 + n_c) W rows at one of the
        # K = 16 timed steps (the flight's steps 6K .. 7K - 1: at k = 6K, D46). At the other
        # K - 1 the first iteration stacks the step's start as a fourth block (4 W rows: the
        # error estimate's f(y0), which the renewing step has from its finite differences).
        # Beside them only smaller batches: world subsets iterating on (3 rows a world), as
        # many as the flight needs.
        fixed = cfg.sim.extrapolated_iterations
        assert (K, fixed) == (16, 2)
        got = {q["rows"]: q["calls_a_step"] for q in r["rates"]}
        plain = {3 * W: fixed - (K - 1) / K, 4 * W: (K - 1) / K, (13 + n_c) * W: 1 / K}
        assert {rows: got.get(rows) for rows in plain} == plain
        assert all(rows < 3 * W and rows % 3 == 0 for rows in got.keys() - plain.keys())
        assert 0.0 < r["rates_share_of_step"] <= 1.0
        counted = [q["operator_calls"] for q in r["rates"] if q["operator_calls"] is not None]
        assert r["step_operator_calls"] > sum(counted) > 0

    # The same operators whatever the batch: no per-world Python loop in the closed loop.
    def calls(r):  # the counted step, k = 7K, renews the Jacobian: its and the Newton batches
        return {q["rows"] // r["worlds"]: q["operator_calls"] for q in r["rates"]
                if q["rows"] // r["worlds"] in (3, 13 + r["n_c"])}  # fmt: skip

    assert None not in calls(recs[0]).values()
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
