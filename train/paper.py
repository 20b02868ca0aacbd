"""Reproduce the paper's Section IV: learn both channels of every follower from simulated
data, then fly 20 s under the learned cascade and under the model-based one.

The default design adds integral action to both channels (docs/paper-deviations.md, D38);
``--config configs/paper_faithful.yaml`` learns the paper's own channels.

    python -m train.paper [--out DIR] [--seed N] [--device D] [--solver lstsq|adam]
                          [--config FILE] [--set KEY=VALUE ...] [--resume] [--quiet]
                          [--export PATH]

Writes into the run directory (default ``runs/paper``): ``config.json``, TensorBoard
events, ``checkpoints/latest.pt`` (after every policy iteration), ``metrics.json``,
``trajectories.npz`` and ``figures/``. ``tensorboard --logdir runs`` shows the curves.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from torchcontain.experiments.evaluation import evaluate_cascades
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.experiments.trainer import CHECKPOINT_KEYS, CascadeTrainer, check_resumable
from torchcontain.irl import ResidualValue
from torchcontain.workflow.checkpoint import CheckpointError, CheckpointManager, save_checkpoint
from torchcontain.workflow.config import ExperimentConfig, load_config, save_config
from torchcontain.workflow.runlog import RunLogger, run_paths
from torchcontain.workflow.schema import to_dict
from train.common import (
    add_common_arguments,
    check_flight_memory,
    output_run_dir,
    print_summary,
    progress_factory,
    refuse_existing,
    resolve_device,
    run_main,
    set_threads,
    warn_unreached_claims,
    write_evaluation,
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.paper", description=__doc__.split("\n\n")[0])
    add_common_arguments(p, out_default="runs/paper, i.e. log.run_dir/log.name", resumable=True)
    p.add_argument(
        "--config", default=None, help="YAML or JSON config file (e.g. configs/paper_literal.yaml)"
    )
    p.add_argument("--seed", type=int, default=None, help="sets learner.seed")
    p.add_argument(
        "--solver",
        choices=("lstsq", "adam", "sgd", "lbfgs"),
        default=None,
        help="policy-evaluation solver of both channels: least squares, or the gradient learner "
        "with that torch.optim optimizer",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out (or runs/<log.name>) from checkpoints/latest.pt",
    )
    p.add_argument(
        "--export",
        default=None,
        metavar="PATH",
        help="also write a small policy-only checkpoint (no replay buffers) to PATH",
    )
    return p.parse_args(argv)


def config_from_args(args) -> ExperimentConfig:
    """The configuration a run of these arguments trains: ``--config``, then ``--set``, then the
    flags that stand for fields (``--seed``, ``--solver``, ``--device``, ``--quiet``)."""
    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"learner.seed={args.seed}")
    if args.solver is not None:
        overrides += [
            f"learner.position.solver={args.solver}",
            f"learner.attitude.solver={args.solver}",
        ]
    if args.device is not None:
        overrides.append(f"sim.device={resolve_device(args.device)}")
    if args.quiet:
        overrides.append("log.quiet=true")
    cfg = load_config(ExperimentConfig, args.config, overrides)
    resolve_device(cfg.sim.device, flag="sim.device")  # one from --set or a file, too
    return cfg


def refuse_foreign_run(out: Path) -> None:
    """``--resume`` of a directory that holds other files than a train.paper run writes before
    its first checkpoint (its config, TensorBoard events) and no ``latest.pt`` exits with one
    line: training "from the start" there would write over another run (e.g. a Monte Carlo's)."""
    if not out.is_dir() or (out / "checkpoints" / CheckpointManager.LATEST).exists():
        return  # a new run, a resumable one, or a file in the way (output_run_dir says so)
    early = ("config.json", "checkpoints")
    foreign = sorted(  # hidden names: a killed write's leftover, a .gitkeep
        p.name
        for p in out.iterdir()
        if p.name not in early and not p.name.startswith(("events.", "."))
    )
    if foreign:
        sys.exit(
            f"error: --resume: {out} is not a train.paper run to resume (it holds "
            f"{', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''} and no "
            f"checkpoints/{CheckpointManager.LATEST}); choose another --out"
        )


def main(argv=None) -> dict:
    args = parse_args(argv)
    cfg = config_from_args(args)
    warn_unreached_claims(cfg.sim.duration)
    check_flight_memory(cfg, batch=2)  # the evaluation's two flights, before the training
    set_threads(cfg)  # its check before the run directory

    # Run directory: never overwrite a previous run silently.
    out = Path(args.out) if args.out is not None else Path(cfg.log.run_dir) / cfg.log.name
    if args.export is not None:  # before the training, not after
        refuse_existing(args.export, flag="--export")
    if args.resume:
        refuse_foreign_run(out)
    run_dir = output_run_dir(out, resume=args.resume)
    paths = run_paths(run_dir)
    ckpt = CheckpointManager(run_dir, keep_steps=cfg.log.keep_step_checkpoints)
    try:
        payload = (
            ckpt.resume_payload(expected_keys=CHECKPOINT_KEYS)
            if args.resume and ckpt.latest()
            else None
        )
        if payload is not None:  # before config.json is rewritten with another configuration
            check_resumable(payload, to_dict(cfg))
    except CheckpointError as exc:
        sys.exit(f"error: {exc}")
    if args.resume and payload is None:
        print(f"warning: --resume: {run_dir} holds no checkpoint to resume from; training from "
              "the start", file=sys.stderr)  # fmt: skip
    save_config(cfg, paths.config)
    print(f"run directory: {run_dir}" + (" (resuming)" if payload else ""))

    torch.manual_seed(cfg.learner.seed)
    scenario = scenario_from_config(
        cfg.scenario, dtype=cfg.sim.torch_dtype, device=cfg.sim.device, plant=cfg.plant
    )
    start_step = payload["counters"]["global_step"] if payload else 0
    # The checkpoint already holds iteration `start_step` (and its logged point): purge only
    # what a killed run logged after it.
    logger = RunLogger(
        run_dir, enabled=cfg.log.tensorboard, purge_step=start_step + 1 if payload else None
    )
    if not payload:
        logger.hparams_table(cfg)
    progress = progress_factory(cfg.log.progress and not cfg.log.quiet)

    def on_report(channel, rep, step):
        logger.scalars(
            {
                f"train/bellman_residual/{channel}": rep.bellman_residual,
                f"train/policy_change_u/{channel}": rep.policy_change_u,
                f"train/policy_change_delta/{channel}": rep.policy_change_delta,
                f"train/condition_number/{channel}": rep.condition_number,
                f"time/iteration_wall_s/{channel}": rep.wall_s,
            },
            step,
        )
        h = rep.history
        if h is not None:
            logger.scalar(
                f"train/condition_number_whitened/{channel}", rep.condition_number_whitened, step
            )
            # Per-step curves on their own axis: iteration * steps budget + step (monotone,
            # and unchanged by a resume); an MLP value's hidden-layer steps come first (D45).
            cc = getattr(cfg.learner, channel)
            hidden = cc.gd_hidden_steps if cc.value == "mlp" and cc.mlp_skip else 0
            base = step * (cc.gd_steps + hidden)
            for k, (loss, g, lr) in enumerate(zip(h.loss, h.grad_norm, h.lr, strict=True)):
                logger.scalars(
                    {
                        f"train/bellman_loss/{channel}": loss,
                        f"train/grad_norm/{channel}": g,
                        f"train/lr/{channel}": lr,
                    },
                    base + k,
                )
        if not cfg.log.quiet:
            print(
                f"[{channel}] iteration {rep.iteration + 1}: residual {rep.bellman_residual:.2e}, "
                f"policy change u {rep.policy_change_u:.2e}, Delta {rep.policy_change_delta:.2e}, "
                f"cond {rep.condition_number:.1e}{'  converged' if rep.converged else ''}"
            )

    def save(pl, step):
        # best.pt: the finished policies of both channels (policy iteration has no better
        # intermediate iterate to keep); latest.pt after every policy iteration.
        done = pl["counters"]["stage"] == "done"
        if step % cfg.log.checkpoint_every == 0 or done:
            ckpt.save(pl, step, is_best=done)

    def on_data(channel, sps, step):
        logger.scalar(f"time/sim_steps_per_s/{channel}_data", sps, step)

    trainer = CascadeTrainer(
        cfg, scenario, save=save, on_report=on_report, progress=progress, on_data=on_data
    )
    if payload:
        trainer.load_payload(payload)
    t0 = time.perf_counter()
    summary = trainer.run()
    train_wall = time.perf_counter() - t0
    for channel, s in summary.items():
        if not s["converged"]:
            print(
                f"warning: the {channel} policy iteration hit its cap "
                f"(learner.{channel}.max_iterations = {getattr(cfg.learner, channel).max_iterations}) "
                f"without converging"
            )
    ckpt.save(trainer.payload(), trainer.global_step, is_best=True)
    if args.export:
        save_checkpoint(
            args.export, trainer.payload(include_replay=False), step=trainer.global_step
        )
        print(f"exported policies to {args.export}")

    policies = {"position": trainer.position_policy(), "attitude": trainer.attitude_policy()}
    extra = {
        "policy_iterations_position": summary["position"]["iterations"],
        "policy_iterations_attitude": summary["attitude"]["iterations"],
        "converged_position": summary["position"]["converged"],
        "converged_attitude": summary["attitude"]["converged"],
        "train_wall_s": train_wall,
    }
    for c, pi in trainer.learners.items():  # how much of an MLP value is its network (D45)
        if isinstance(pi.value, ResidualValue):
            frac = pi.value.network_fraction(pi.data.Z)
            extra[f"value_network_rms_fraction_{c}_max"] = float(frac.max())
    ev = evaluate_cascades(
        cfg, scenario, policies, estimates=trainer.estimates, progress=progress,
        strict=args.strict, values={c: pi.value for c, pi in trainer.learners.items()},
    )  # fmt: skip
    metrics = write_evaluation(
        ev, run_dir, logger=logger, step=trainer.global_step, extra=extra,
        animation=cfg.log.animation,
    )  # fmt: skip
    logger.close()
    if not cfg.log.quiet:
        print_summary(metrics)
        print(
            f"train {train_wall:.1f} s, eval {metrics['eval_wall_s']:.1f} s; outputs in {run_dir}"
        )
    return metrics


if __name__ == "__main__":
    run_main(
        main,
        interrupted="interrupted: the run directory keeps its last checkpoint (one a policy "
        "iteration); the same command with --resume continues it",
    )
