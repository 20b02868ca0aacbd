"""Argument handling shared by the training and evaluation scripts (thin by design)."""

from __future__ import annotations

import argparse
import json
import sys

import torch

from torchcontain.workflow.runlog import progress as progress_bar


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, help="run directory (default: runs/<log.name>); never overwritten: "
                                                 "an existing one gets a -1, -2, ... suffix unless --resume")
    p.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda (sets sim.device)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set learner.position.gamma2=5 (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def progress_factory(enabled: bool):
    """``desc -> (fraction -> None)`` callbacks driving tqdm bars (off when not a terminal)."""
    if not enabled:
        return None

    def make(desc: str):
        bar = progress_bar(100, desc=desc, enabled=True, leave=False,
                           bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")
        state = {"done": 0}

        def update(fraction: float) -> None:
            target = int(round(100 * fraction))
            if target > state["done"]:
                bar.update(target - state["done"])
                state["done"] = target
            if fraction >= 1.0:
                bar.close()
        return update
    return make


SUMMARY_KEYS = ("position_error_max_m_after_7s", "attitude_error_max_deg_after_3s", "hull_distance_max_m_after_10s",
                "min_follower_separation_m_final")


def print_summary(metrics: dict) -> None:
    """The paper's claims, learned beside model-based."""
    print(json.dumps({k: {"learned": metrics[k], "model_based": metrics["model_based"][k]} for k in SUMMARY_KEYS},
                     indent=1))


def resolve_device(device: str) -> str:
    if device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit(f"error: --device {device}: CUDA is not available on this machine")
    return device


def run_main(main, argv=None):
    """Run a script's ``main``; the library's own errors become one line ``error: ...`` on
    stderr and exit status 2 (argparse's status for bad usage), not a traceback."""
    from torchcontain.workflow.checkpoint import CheckpointError
    from torchcontain.workflow.config import ConfigError
    from torchcontain.control.game import GammaTooSmallError
    from torchcontain.irl.learner import RankDeficientError
    from torchcontain.sim.simulator import NonFiniteStateError
    try:
        return main(argv)
    except (ConfigError, CheckpointError, GammaTooSmallError, RankDeficientError, NonFiniteStateError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
