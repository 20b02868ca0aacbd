"""Fly the policies of a checkpoint in the simulator: the same outputs as ``train.paper``.

    python -m train.evaluate --checkpoint PATH [--out DIR] [--duration S] [--seed N]
                             [--device D] [--set KEY=VALUE ...] [--quiet]

``--set`` overrides the scenario stored in the checkpoint, e.g.
``--set scenario.disturbance=zero`` or
``--set "scenario.follower_positions=[[0,0,0],[1,1,1],[2,0,1],[0,3,0]]"``. Writes
``metrics.json``, ``trajectories.npz`` and ``figures/`` into the run directory (default
``runs/eval``, never overwritten).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchcontain.experiments.evaluation import check_team, evaluate_cascades
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.experiments.trainer import load_policies, load_values
from torchcontain.workflow.config import apply_overrides, save_config
from torchcontain.workflow.runlog import run_paths
from train.common import (
    add_common_arguments,
    check_flight_memory,
    check_seed,
    flight_overrides,
    load_policy_checkpoint,
    output_run_dir,
    print_summary,
    progress_factory,
    resolve_device,
    run_main,
    set_threads,
    warn_unreached_claims,
    write_evaluation,
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m train.evaluate", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--checkpoint", required=True, help="checkpoint file (e.g. checkpoints/paper.pt)"
    )
    p.add_argument(
        "--duration", type=float, default=None, help="flight time [s] (default: sim.duration)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds torch's global generator (the flight is "
        "deterministic; kept for scenarios that draw)",
    )
    add_common_arguments(p, out_default="runs/eval, i.e. log.run_dir/eval")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    check_seed(args.seed)
    device = resolve_device(args.device) if args.device else "cpu"
    overrides = flight_overrides(args) + [f"sim.device={device}"]
    payload, cfg, policies = load_policy_checkpoint(args.checkpoint, device)
    if args.quiet:
        overrides.append("log.quiet=true")
    cfg = apply_overrides(cfg, overrides)
    warn_unreached_claims(cfg.sim.duration)
    check_flight_memory(cfg, batch=2)  # both cascades in one batch
    set_threads(cfg)
    torch.manual_seed(args.seed)

    # The world and its checks first: nothing is written for a scenario that cannot fly.
    scenario = scenario_from_config(
        cfg.scenario, dtype=cfg.sim.torch_dtype, device=cfg.sim.device, plant=cfg.plant
    )
    check_team(policies, scenario)
    out = Path(args.out) if args.out is not None else Path(cfg.log.run_dir) / "eval"
    run_dir = output_run_dir(out)
    save_config(cfg, run_paths(run_dir).config)
    if cfg.sim.torch_dtype != torch.float64:
        policies = load_policies(payload, dtype=cfg.sim.torch_dtype, device=cfg.sim.device)
    ev = evaluate_cascades(
        cfg,
        scenario,
        policies,
        estimates=payload.get("estimates"),
        progress=progress_factory(cfg.log.progress and not cfg.log.quiet),
        strict=args.strict,
        values=load_values(payload, cfg.learner),
    )
    extra = {
        "checkpoint": str(args.checkpoint),
        "checkpoint_stage": payload.get("counters", {}).get("stage"),  # "done": training ended
    }
    metrics = write_evaluation(ev, run_dir, extra=extra, animation=cfg.log.animation)
    if not cfg.log.quiet:
        print_summary(metrics)
        print(f"outputs in {run_dir}")
    return metrics


if __name__ == "__main__":
    run_main(main, interrupted="interrupted: no metrics written (the flights had not ended)")
