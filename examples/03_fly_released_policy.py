"""Load the released policies (checkpoints/paper.pt) and fly them on the paper's scenario.

python examples/03_fly_released_policy.py [--duration S] [--checkpoint PATH]
"""

import argparse
from pathlib import Path

from torchcontain import load_trained, paper_scenario
from torchcontain.experiments import fly
from torchcontain.workflow.checkpoint import CheckpointError
from torchcontain.workflow.metrics import position_errors
from torchcontain.workflow.validators import check_multiple

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "paper.pt"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="flight time [s]")
    ap.add_argument("--checkpoint", default=str(CHECKPOINT))
    args = ap.parse_args(argv)

    # A weights_only load; the config as the version that wrote it meant it; a LinearPolicy
    # per channel, gains (n_f, 3, 9): [e; e_dot; eta], integral action (D38), or (n_f, 3, 6)
    # for checkpoints/paper_faithful.pt, the paper's own channels; b_p_hat estimated from
    # data at training time.
    try:
        cfg, policies, b_p_hat, _ = load_trained(args.checkpoint)
    except CheckpointError as exc:  # a missing or broken file: one line, not a traceback
        ap.error(str(exc))
    try:  # a flight is a whole number of the checkpoint's steps
        check_multiple("--duration", args.duration, cfg.sim.dt, "the checkpoint's step sim.dt [s]")
    except ValueError as exc:
        ap.error(str(exc))
    traj = fly(
        paper_scenario(),
        policies["position"],
        policies["attitude"],
        cfg.control,
        b_p_hat,
        args.duration,
        cfg.sim.dt,
        cfg.sim.integrator,
        record_dt=0.01,
    )[0]
    err = position_errors(traj)  # (T, n_f) [m], |p - p_hat_r|
    print(
        f"flew {args.duration:g} s; position error at the end: {err[-1].max():.4f} m "
        f"(max over followers)"
    )
    return {"position_error_end": float(err[-1].max())}


if __name__ == "__main__":
    main()
