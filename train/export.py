"""Export a checkpoint's learned policies as ONNX or as a JSON of gains, with a signal sidecar.

    python -m train.export --checkpoint PATH --format onnx|json --out FILE

``json``: one file with the gains ``K`` of both channels, ``b_p_hat``, the cascade's control
configuration and the signal contract (order, units, z-y-x Euler angles, frames);
``torchcontain.workflow.export.load_policy_json`` flies it again. ``onnx``: both channels as
one graph (inputs ``delta_position``, ``delta_attitude``; outputs ``nu_position``,
``u_attitude``; needs the ``export`` extra) and the signal contract beside it as
``FILE.signals.json``. An existing file is never overwritten.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torchcontain
from torchcontain.experiments.trainer import estimates_b_p_hat
from torchcontain.workflow.checkpoint import atomic_write_bytes
from torchcontain.workflow.config import to_dict
from torchcontain.workflow.export import export_onnx, policy_json, signals
from train.common import load_policy_checkpoint, refuse_existing, run_main


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.export", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint", required=True, help="checkpoint file (e.g. checkpoints/paper.pt)"
    )
    p.add_argument("--format", required=True, choices=("onnx", "json"), help="what to write")
    p.add_argument("--out", required=True, help="output file (e.g. policy.onnx, policy.json)")
    return p.parse_args(argv)


def main(argv=None) -> Path:
    args = parse_args(argv)
    out = Path(args.out)
    other = {"onnx": ".json", "json": ".onnx"}[args.format]
    if out.suffix.lower() == other:  # a file named for the other format would mislead a reader
        sys.exit(f"error: --out: {out} is named for {other[1:]}, --format is {args.format}")
    sidecar = out.with_name(out.name + ".signals.json")
    refuse_existing(*((out, sidecar) if args.format == "onnx" else (out,)))
    payload, cfg, policies = load_policy_checkpoint(args.checkpoint, "cpu")
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.format == "json":
        b_p_hat = estimates_b_p_hat(payload["estimates"])
        obj = policy_json(policies, b_p_hat, to_dict(cfg.control), torchcontain.__version__)
        atomic_write_bytes(out, (json.dumps(obj, indent=1) + "\n").encode())
    else:
        export_onnx(policies, out)
        contract = signals(policies["position"].n, policies["attitude"].n)
        atomic_write_bytes(sidecar, (json.dumps(contract, indent=1) + "\n").encode())
    print(f"wrote {out}" + (f" and {sidecar}" if args.format == "onnx" else ""))
    return out


if __name__ == "__main__":
    run_main(main)
