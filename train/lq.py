"""Learn the LQ verification systems (i)-(iii) with both solvers and compare with the game ARE.

    python -m train.lq --out lq.json [--seed 0] [--device cpu] [--dtype float64]

Writes ``{"systems": [{"name", "A", "B", "D", "Q", "R", "gamma2", "alpha", "P_star", "results":
{"lstsq": {"P", "K", "rel_error_P", "rel_error_K", "iterations", "condition_number", "wall_s", ...},
"adam": {...}}}]}`` (see :func:`torchcontain.experiments.lq.lq_report`) and prints a summary.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchcontain.experiments.lq import lq_report
from train.common import check_seed, refuse_existing, resolve_device, run_main


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.lq", description=__doc__.split("\n")[0])
    p.add_argument(
        "--out", required=True, type=Path, help="JSON file to write (a new one: never overwritten)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the recorded data (default 0)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument(
        "--dtype", default="float64", choices=["float64", "float32"], help="default float64"
    )
    p.add_argument(
        "--systems",
        nargs="+",
        choices=["position", "attitude", "f16"],
        default=None,
        help="subset of systems (default: all)",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    refuse_existing(args.out)
    check_seed(args.seed)
    report = lq_report(
        seed=args.seed,
        dtype=getattr(torch, args.dtype),
        device=torch.device(resolve_device(args.device)),
        systems=tuple(args.systems) if args.systems else None,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "x") as fh:  # "x": nor a file made while learning
        fh.write(json.dumps(report, indent=1))
    for s in report["systems"]:
        for name, r in s["results"].items():
            print(
                f"{s['name']:9s} {name:23s} rel_err P {r['rel_error_P']:.2e}  K "
                f"{r['rel_error_K']:.2e}  "
                f"iterations {r['iterations']:2d}  converged {r['converged']!s:5s}  cond "
                f"{r['condition_number']:.2e}  "
                f"{r['wall_s']:.3f} s"
            )
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    run_main(main)
