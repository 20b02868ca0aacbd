"""Animate a run's flight: the 3D team, the leaders' hull, the observers' references, trails.

    python -m train.animate RUN_DIR|TRAJECTORIES.npz [--out FILE.gif|FILE.mp4] [--fps F]
                            [--speed S] [--model-based]

Reads ``RUN_DIR/trajectories.npz`` (``--model-based``: ``trajectories_model_based.npz``; or
the ``.npz`` file given, whose folder is then the run directory), as
written by ``train.paper`` and ``train.evaluate`` (which also write the learned flight's
animation by default, ``log.animation``), and writes the first of
``RUN_DIR/figures/animation.gif``, ``animation-1.gif``, ... that does not exist
(``animation_model_based[-N].gif`` with ``--model-based``) unless ``--out`` names the file
(``.mp4`` needs ffmpeg). An existing file is never overwritten.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import zipfile
from pathlib import Path

import numpy as np

from torchcontain.workflow.animation import (
    AnimationError,
    animate,
    encoder_available,
    save_animation,
)
from train.common import ANIMATION_FPS, ANIMATION_SPEED, refuse_existing, run_main


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m train.animate", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "run_dir", help="run directory holding trajectories.npz, or one of its .npz files"
    )
    p.add_argument(
        "--out",
        default=None,
        help="output file (default: the first free RUN_DIR/figures/animation[-N].gif, "
        "animation_model_based[-N].gif with --model-based)",
    )
    p.add_argument("--fps", type=float, default=ANIMATION_FPS, help="frames per second of the file")
    p.add_argument(
        "--speed", type=float, default=ANIMATION_SPEED, help="seconds of flight per second shown"
    )
    p.add_argument("--model-based", action="store_true", help="the model-based cascade's flight")
    return p.parse_args(argv)


def main(argv=None) -> Path:
    args = parse_args(argv)
    run_dir = Path(args.run_dir)
    if run_dir.suffix == ".npz" and not run_dir.is_file():
        sys.exit(f"error: {run_dir}: no such file")
    if run_dir.suffix == ".npz":  # the file itself
        if args.model_based:
            sys.exit("error: --model-based: name the run directory, or the model-based file")
        src, run_dir = run_dir, run_dir.parent
        args.model_based = "model_based" in src.stem
    else:
        src = run_dir / ("trajectories_model_based.npz" if args.model_based else "trajectories.npz")
    if not src.is_file():
        sys.exit(f"error: {src}: no such file (a run directory of train.paper or train.evaluate?)")
    if args.out:
        out = Path(args.out)
    else:  # next to the one the run wrote, which stays
        base = run_dir / "figures" / f"animation{'_model_based' if args.model_based else ''}.gif"
        names = (base.with_stem(f"{base.stem}-{i}") if i else base for i in itertools.count())
        out = next(p for p in names if not p.exists())
    refuse_existing(out)
    if not encoder_available(out):
        sys.exit(f"error: --out: no encoder for {out.suffix!r} here (.gif: Pillow, .mp4: ffmpeg)")
    try:
        with np.load(src) as z:
            traj = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        sys.exit(f"error: {src}: not a trajectories file of this package ({e})")
    label = "model-based cascade" if args.model_based else "learned cascade"
    try:
        anim = animate(traj, fps=args.fps, speed=args.speed, label=label)
        save_animation(anim, out)
    except AnimationError as e:
        sys.exit(f"error: {e}")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    run_main(main)
