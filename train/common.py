"""Argument handling shared by the training and evaluation scripts (thin by design)."""

from __future__ import annotations

import argparse
import json
import math
import numbers
import sys
import tempfile
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcontain.workflow.runlog import make_run_dir


def _stderr_is_tty() -> bool:
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):  # replaced or closed stream
        return False


def progress(
    iterable: Iterable | int | None = None,
    desc: str | None = None,
    enabled: bool = True,
    total: int | None = None,
    **tqdm_kwargs: Any,
):
    """A :class:`tqdm.tqdm` progress bar on stderr, disabled when ``enabled`` is False or
    stderr is not a terminal.

    ``iterable`` may be an iterable (wrapped) or an int (the total, for a bar advanced
    with ``.update(n)``). The returned object is always iterable / updatable, so callers
    need no branch for the disabled case.
    """
    from tqdm import tqdm

    if isinstance(iterable, numbers.Integral) and not isinstance(iterable, bool):
        total, iterable = iterable, None
    disable = (not enabled) or not _stderr_is_tty()
    return tqdm(
        iterable,
        desc=desc,
        total=total,
        disable=disable,
        file=sys.stderr,
        dynamic_ncols=True,
        **tqdm_kwargs,
    )


def add_common_arguments(
    p: argparse.ArgumentParser, out_default: str, resumable: bool = False
) -> None:
    """``--out`` (its default as ``out_default`` says; ``resumable``: ``--resume`` reuses
    it), ``--device``, ``--set``, ``--strict`` and ``--quiet``."""
    p.add_argument(
        "--out",
        default=None,
        help=f"run directory (default: {out_default}); never overwritten: "
        "an existing one gets a -1, -2, ... suffix" + (" unless --resume" if resumable else ""),
    )
    p.add_argument(
        "--device", default=None, help="torch device, e.g. cpu or cuda (sets sim.device)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --set learner.position.gamma2=5 (repeatable)",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="stop at the first non-finite state (default: a flight that goes non-finite gets "
        "NaN metrics, is reported by world, vehicle and time, and the others fly on)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def progress_factory(enabled: bool):
    """``desc -> (fraction -> None)`` callbacks driving tqdm bars; without a terminal (a log
    file) a line on stderr at each quarter instead, so a long flight is not silent."""
    if not enabled:
        return None

    def make(desc: str):
        bar = progress(
            100,
            desc=desc,
            enabled=True,
            leave=False,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
        )
        state = {"done": 0, "t0": time.perf_counter()}

        def update(fraction: float) -> None:
            target = int(round(100 * fraction))
            if target > state["done"]:
                if bar.disable and target // 25 > state["done"] // 25:
                    wall = time.perf_counter() - state["t0"]
                    print(f"{desc}: {target // 25 * 25} % after {wall:.0f} s", file=sys.stderr,
                          flush=True)  # fmt: skip
                bar.update(target - state["done"])
                state["done"] = target
            if fraction >= 1.0:
                bar.close()

        return update

    return make


SUMMARY_KEYS = (
    "position_error_max_m_after_7s",
    "attitude_error_max_deg_after_3s",
    "hull_distance_max_m_after_10s",
    "min_follower_separation_m_final",
)


def print_summary(metrics: dict) -> None:
    """The paper's claims, learned beside model-based."""
    print(
        json.dumps(
            {
                k: {"learned": metrics[k], "model_based": metrics["model_based"][k]}
                for k in SUMMARY_KEYS
            },
            indent=1,
        )
    )


def write_evaluation(
    ev, run_dir, *, logger=None, step: int = 0, extra: dict | None = None, animation: bool = False
) -> dict:
    """Write an :class:`~torchcontain.experiments.evaluation.Evaluation` into ``run_dir``:
    ``trajectories.npz`` (learned; every figure is drawn from it), ``trajectories_model_based.npz``,
    ``figures/*.png`` (with ``animation``: ``figures/animation.gif`` of the learned flight too)
    and ``metrics.json`` (with ``extra`` merged in); logs ``eval/*`` scalars and the figures when
    a logger is given. Returns the metrics written."""
    import matplotlib.pyplot as plt

    from torchcontain.workflow.plotting import save_figures

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(run_dir / "trajectories.npz", **ev.trajectories["learned"])
    np.savez_compressed(run_dir / "trajectories_model_based.npz", **ev.trajectories["model_based"])
    pngs = save_figures(ev.figures, run_dir / "figures")
    for fig in ev.figures.values():  # logged from their files below: not drawn twice
        plt.close(fig)
    if animation:
        write_animation(ev.trajectories["learned"], run_dir / "figures" / "animation.gif",
                        label="learned cascade")  # fmt: skip
    metrics = {**ev.metrics, **(extra or {})}
    if logger is not None:
        # The issue's tag names (README), holding the claims' metrics, for both cascades. A
        # claim whose window the flight ends before has no value (warn_unreached_claims says
        # so once) and is not logged; a flight that went non-finite logs its NaN. The flight's
        # planned end is its recording's last time (a lost flight's states are NaN, not its t).
        from torchcontain.workflow.metrics import CLAIM_START_S

        cascades = (
            ("", metrics, "learned"),
            ("model_based/", metrics["model_based"], "model_based"),
        )
        scalars = {  # the tag is the claim's key without its window: eval/position_error_max_m
            f"eval/{prefix}{key.rsplit('_after_', 1)[0]}": m[key]
            for prefix, m, c in cascades
            for key, start in CLAIM_START_S.items()
            if float(ev.trajectories[c]["t"][-1]) >= start - 1e-9
        }
        scalars["eval/observer_error_max_final"] = metrics["observer_error_max_final"]
        scalars["time/sim_steps_per_s"] = metrics["eval_sim_steps_per_s"]
        logger.scalars(scalars, step)
        # The learning errors against the game ARE, where the run has them.
        logger.scalars(
            {
                f"eval/{name}/{c}": metrics[f"{name}_{c}_max"]
                for name in ("gain_rel_error", "value_hessian_rel_error")
                for c in ("position", "attitude")
                if f"{name}_{c}_max" in metrics
            },
            step,
        )
        for name, png in pngs.items():
            logger.image(f"eval/{name}", png, step)
    for key, m in (("learned", metrics), ("model_based", metrics["model_based"])):
        if "nonfinite" in m:
            print(f"warning: the {key} flight went non-finite: {m['nonfinite']}", file=sys.stderr)
    with open(run_dir / "metrics.json", "w") as f:
        json.dump(metrics, f, indent=2, sort_keys=True)
    return metrics


def set_threads(cfg) -> None:
    """Torch's CPU threads from ``sim.threads`` (0 keeps torch's default); more threads than
    this process may run on is an error (each a thread of its own: thousands crash torch)."""
    from torchcontain.experiments.cluster import available_cpus

    n, cpus = cfg.sim.threads, available_cpus()
    if n > cpus:
        sys.exit(f"error: sim.threads: expected at most the {cpus} CPUs this process may run on, "
                 f"got {n}")  # fmt: skip
    if n:
        torch.set_num_threads(n)


def refuse_existing(*paths, flag: str = "--out") -> None:
    """Exit with one line naming the first of ``paths`` (output files) that exists, or whose
    nearest existing folder takes no files: the scripts never overwrite an output file and
    find out before the work, not after (the writers make missing folders)."""
    for path in map(Path, paths):
        if path.name in ("", ".", ".."):
            sys.exit(f"error: {flag}: expected a file name, got {str(path)!r}")
        if path.exists():
            sys.exit(f"error: {flag}: {path} exists; choose another name (nothing is overwritten)")
        # Nothing is made here (a folder made now could push a run directory to its -1): the
        # nearest existing folder must be one that takes files.
        base = next(p for p in path.absolute().parents if p.exists())
        if not base.is_dir():
            sys.exit(f"error: {flag}: {base} is a file, not a directory")
        try:  # as root os.access says yes to /proc: a file made and removed says
            tempfile.TemporaryFile(dir=base).close()
        except OSError as exc:
            sys.exit(f"error: {flag}: cannot write in {base} ({_reason(exc)})")


def output_run_dir(out, resume: bool = False) -> Path:
    """The run directory of ``--out`` (:func:`~torchcontain.workflow.runlog.make_run_dir`: a
    new one, ``-1``, ``-2``, ... where it exists, or with ``resume`` that one); a path that
    cannot be one exits with one line."""
    out = Path(out)
    try:
        return make_run_dir(out.parent, out.name, resume=resume)
    except OSError as exc:
        sys.exit(f"error: --out: cannot make the run directory {out} ({_reason(exc)})")
    except ValueError as exc:
        sys.exit(f"error: --out: {exc}")


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def check_seed(seed: int, flag: str = "--seed") -> None:
    """Exit with one line unless ``seed`` is a seed (the library's rule,
    :func:`~torchcontain.workflow.validators.check_seed`)."""
    from torchcontain.workflow.validators import check_seed as library_check

    try:
        library_check(flag, seed)
    except ValueError as exc:
        sys.exit(f"error: {exc}")


def flight_overrides(args) -> list[str]:
    """The ``--set`` overrides of a script that flies a checkpoint, with ``--duration`` as
    ``sim.duration`` after them; ``sim.device`` is the script's ``--device`` (which also maps
    the checkpoint), so a ``--set`` of it exits with one line rather than being overridden."""
    overrides = list(args.overrides)
    for o in overrides:
        if o.split("=", 1)[0].strip() == "sim.device":
            sys.exit("error: --set sim.device: use --device (it also loads the checkpoint there)")
    if args.duration is not None:
        if not math.isfinite(args.duration):  # YAML would read "nan" as a string
            sys.exit(f"error: --duration: expected a finite number of seconds, got {args.duration}")
        overrides.append(f"sim.duration={args.duration!r}")
    return overrides


def parse_counts(text: str, flag: str) -> tuple[int, ...]:
    """``"1,64,1024"`` as ``(1, 64, 1024)``; anything but integers >= 1 exits with one line."""
    parts = [p.strip() for p in text.split(",")]
    if not all(p.isdecimal() and int(p) >= 1 for p in parts):
        sys.exit(f"error: {flag}: expected comma-separated integers >= 1, got {text!r}")
    return tuple(int(p) for p in parts)


def resolve_device(device: str, flag: str = "--device") -> str:
    """``device`` checked before anything is loaded onto it (a checkpoint mapped to a device
    torch does not know would otherwise read as a corrupted file); ``flag`` names where it
    came from in the message."""
    try:
        kind = torch.device(device).type
    except (RuntimeError, TypeError):
        sys.exit(f"error: {flag} {device}: not a torch device (e.g. cpu, cuda, cuda:1)")
    if device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit(f"error: {flag} {device}: CUDA is not available on this machine")
    try:  # mps, xpu, cuda:7 on a machine without them
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as exc:
        reason = str(exc).splitlines()[0].split(". ")[0][:120]  # torch's first sentence
        sys.exit(f"error: {flag} {device}: not available here ({reason})")
    if kind == "meta":
        sys.exit(f"error: {flag} {device}: holds no data; fly on cpu or cuda")
    return device


def load_policy_checkpoint(path, device: str):
    """``(payload, cfg, policies)`` of a checkpoint (float64 policies on ``device``); a bad file
    exits with one line ``error: ...``.

    The display settings (``DISPLAY_KEYS``: ``log.quiet``, ``log.progress``) are this command's,
    not the training run's: a checkpoint of ``train.paper --quiet`` once made every later
    evaluation of it silent. A checkpoint written mid-training (its ``counters.stage`` not
    ``done``) is flown as asked, with a warning on stderr."""
    import dataclasses

    from torchcontain.experiments.trainer import DISPLAY_KEYS, load_trained
    from torchcontain.workflow.checkpoint import CheckpointError
    from torchcontain.workflow.config import LogConfig

    try:
        cfg, policies, _, payload = load_trained(path, device=device)
    except CheckpointError as exc:
        sys.exit(f"error: {exc}")
    names = [key.split(".")[1] for key in DISPLAY_KEYS]  # all in log
    display = {name: getattr(LogConfig(), name) for name in names}
    cfg = dataclasses.replace(cfg, log=dataclasses.replace(cfg.log, **display))
    counters = payload.get("counters", {})
    if counters.get("stage", "done") != "done":
        print(f"warning: {path} was written mid-training (stage {counters['stage']!r}, "
              f"{counters.get('iterations_position', 0)} position and "
              f"{counters.get('iterations_attitude', 0)} attitude iterations): its policies are "
              "not the run's final ones (train.paper --resume finishes the run)",
              file=sys.stderr)  # fmt: skip
    return payload, cfg, policies


def warn_unreached_claims(duration: float) -> None:
    """Say on stderr which claims a flight of ``duration`` [s] ends before measuring: their
    metrics are NaN and they count as not met (a short flight is a smoke test, not a result)."""
    from torchcontain.workflow.metrics import CLAIM_START_S

    late = [f"{k} (t >= {t0:g} s)" for k, t0 in CLAIM_START_S.items() if duration < t0]
    if late:
        print(f"warning: {duration:g} s flights end before these claims are measured: "
              f"{', '.join(late)}; they are NaN and count as not met", file=sys.stderr)  # fmt: skip


def check_flight_memory(cfg, worlds: int = 1, batch: int = 1, flights_here: bool = True) -> int:
    """Exit with one line where ``worlds`` flights of ``cfg.sim.duration``, at least ``batch``
    of them recorded together, cannot fit this machine's available memory however they are
    chunked (``montecarlo.check_memory``; flights on a GPU count their rows only): before any
    training, writing or flight. Returns the samples a flight records."""
    from torchcontain.experiments.cluster import available_memory
    from torchcontain.experiments.montecarlo import check_memory

    samples = round(cfg.sim.duration / cfg.sim.sample_dt) + 1
    n_f = cfg.scenario.team_size()[0]
    here = flights_here and str(cfg.sim.device).startswith("cpu")
    try:
        check_memory(worlds, samples, n_f, available_memory(), flights_here=here, batch=batch)
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    return samples


def run_main(main, argv=None, interrupted: str = "interrupted"):
    """Run a script's ``main``; the library's own errors and the scripts' ``sys.exit("error:
    ...")`` become one line ``error: ...`` on stderr and exit status 2 (argparse's status for
    bad usage), not a traceback; Ctrl-C becomes the line ``interrupted`` and status 130 (the
    shell's for SIGINT), the script's own words on what was kept."""
    from torchcontain.control.game import GammaTooSmallError
    from torchcontain.experiments.cluster import ClusterError
    from torchcontain.irl.gradient import NonFiniteLossError
    from torchcontain.irl.solvers import RankDeficientError
    from torchcontain.sim.simulator import NonFiniteStateError
    from torchcontain.workflow.checkpoint import CheckpointError
    from torchcontain.workflow.config import ConfigError
    from torchcontain.workflow.export import ExportError

    # A script's warnings read as its own one-line notes, without the library's source line.
    formatwarning = warnings.formatwarning
    warnings.formatwarning = lambda message, category, *a, **k: f"warning: {message}\n"
    try:
        return main(argv)
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        raise SystemExit(130) from None
    except SystemExit as exc:
        if not isinstance(exc.code, str):  # argparse's 2, an interrupted run's 130, 0
            raise
        print(exc.code, file=sys.stderr)
        raise SystemExit(2) from None
    except (
        ConfigError,
        CheckpointError,
        GammaTooSmallError,
        RankDeficientError,
        NonFiniteStateError,
        NonFiniteLossError,
        ExportError,
        ClusterError,
    ) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        warnings.formatwarning = formatwarning


#: Frame rate [1/s] and playback speed (s of flight per s shown) of the scripts' animations.
ANIMATION_FPS, ANIMATION_SPEED = 10.0, 2.0


def write_animation(
    traj, out, *, label: str, fps: float = ANIMATION_FPS, speed: float = ANIMATION_SPEED
):
    """Render a flight (the arrays of ``trajectories.npz``) to ``out``; with no encoder for its
    format, say so on stderr and return None (the scripts that fly write one by default)."""
    from torchcontain.workflow.animation import animate, encoder_available, save_animation

    if not encoder_available(out):
        print(f"animation skipped: no encoder for {Path(out).suffix} on this machine "
              f"(GIF needs Pillow, MP4 ffmpeg)", file=sys.stderr)  # fmt: skip
        return None
    return save_animation(animate(traj, fps=fps, speed=speed, label=label), out)
