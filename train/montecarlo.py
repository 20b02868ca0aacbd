"""Fly a checkpoint's learned cascade and the model-based one on N randomised worlds.

    python -m train.montecarlo --checkpoint PATH --worlds N [--config FILE] [--set KEY=VALUE ...]
                               [--out DIR] [--seed S] [--first K] [--chunk C|auto] [--duration S]
                               [--device D] [--workers N|auto] [--ray [ADDRESS]] [--quiet]
    python -m train.montecarlo --merge RUN_DIR [RUN_DIR ...] [--out DIR] [--quiet]

The worlds vary the checkpoint's scenario by ``scenario.ranges`` (default file
``configs/montecarlo.yaml``: mass +-20 %, inertia +-30 %, starts in a 20 m cube, disturbance
x[0, 3] with random phases); both cascades keep their nominal design. Writes ``worlds.csv``
(one row a world: its draws and both cascades' metrics), ``summary.json`` (pass fractions with
95 % Wilson intervals, percentiles, the learned p99s against the model-based ones with paired
bootstrap intervals, failures by kind), ``figures/`` (the claim metrics' empirical CDFs and
paired differences, the worst learned world's flight and ``worst_world.gif``) and TensorBoard
scalars. ``--workers N`` flies N chunks at a time in local processes, ``--ray`` on a Ray
cluster's workers (one task a chunk); either merges them into the same rows as one process.
``--merge`` joins runs of one checkpoint, config and seed that flew different worlds
(``--first``) into one run's ``worlds.csv``, ``summary.json`` (its ``wall_s`` the parts' sum)
and CDF figures, flying nothing.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

from torchcontain.experiments.evaluation import check_team
from torchcontain.experiments.montecarlo import (
    AUTO_CHUNK_MAX,
    MONTE_CARLO_RANGES,
    auto_chunk,
    chunk_bytes,
    monte_carlo,
    summarize,
)
from torchcontain.experiments.montecarlo_runs import MergeError, merge_runs, write_csv
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.workflow.checkpoint import atomic_write_bytes
from torchcontain.workflow.config import apply_overrides, save_config
from torchcontain.workflow.runlog import RunLogger, run_paths
from train.common import (
    check_flight_memory,
    check_seed,
    flight_overrides,
    load_policy_checkpoint,
    output_run_dir,
    progress,
    resolve_device,
    run_main,
    set_threads,
    warn_unreached_claims,
    write_animation,
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m train.montecarlo", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--checkpoint", help="checkpoint file (e.g. checkpoints/paper.pt)")
    p.add_argument("--worlds", type=int, help="number of worlds N (>= 1)")
    p.add_argument("--merge", nargs="+", metavar="RUN_DIR", default=None,
                   help="join these runs' worlds (one checkpoint, config and seed) instead of "
                        "flying")  # fmt: skip
    p.add_argument(
        "--config",
        default=str(MONTE_CARLO_RANGES),
        help="ranges file applied to the checkpoint's config (default: "
        "configs/montecarlo.yaml, the acceptance's ranges; another file replaces it, and "
        "only the ranges it sets are drawn)",
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override after --config, e.g. --set scenario.ranges.mass_scale=[0.9,1.1]")  # fmt: skip
    p.add_argument(
        "--out", default=None, help="run directory (default runs/montecarlo; never overwritten)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="world seed: world k of seed S draws the same parameters, bit for bit; its flight "
        "is the same to the integrator's accuracy in another chunk (batched kernels round "
        "differently, D32)",
    )
    p.add_argument("--first", type=int, default=0,
                   help="index of the first world: worlds FIRST .. FIRST+N-1 (default 0)")  # fmt: skip
    p.add_argument("--chunk", default="auto",
                   help="worlds per batched rollout (memory; default 'auto': the worlds shared "
                        f"evenly among the workers in chunks of at most {AUTO_CHUNK_MAX}, within "
                        "this machine's available memory)")  # fmt: skip
    p.add_argument("--duration", type=float, default=None,
                   help="flight time [s] (sets sim.duration, which config.json records)")  # fmt: skip
    p.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda")
    p.add_argument("--workers", default="1", metavar="N",
                   help="fly the chunks side by side in N local processes of one torch thread "
                        "each ('auto': one a CPU; default 1: this process)")  # fmt: skip
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="fly the chunks on Ray workers: a local instance (no ADDRESS), 'auto' "
                        "or HOST:PORT of a running cluster (needs the ray extra)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    return p.parse_args(argv)


def write_outputs(run_dir: Path, rows: list[dict], summary: dict, worst=None) -> None:
    """``worlds.csv``, ``summary.json`` and the figures of a run."""
    from torchcontain.workflow.plotting import make_montecarlo_figures

    write_csv(run_dir / "worlds.csv", rows)
    atomic_write_bytes(run_dir / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    (run_dir / "figures").mkdir(exist_ok=True)
    for name, fig in make_montecarlo_figures(rows, worst).items():
        fig.savefig(run_dir / "figures" / f"{name}.png", dpi=120)


def merge(args) -> dict:
    """``--merge``: one run's outputs from several runs' files, checked before anything is written."""
    try:
        m = merge_runs([Path(d) for d in args.merge])
    except MergeError as e:
        sys.exit(f"error: --merge: {e}")
    for w in m.warnings:
        print(f"warning: --merge: {w}", file=sys.stderr)
    out = (
        Path(args.out) if args.out is not None else Path(args.merge[0]).parent / "montecarlo_merged"
    )
    run_dir = output_run_dir(out)
    run_paths(run_dir).config.write_text(json.dumps(m.config, indent=2) + "\n")
    summary = {**summarize(m.rows), **m.summary}
    write_outputs(run_dir, m.rows, summary)
    if not args.quiet:
        _print_summary(summary, len(m.rows), run_dir)
    return summary


def _print_summary(summary: dict, n: int, run_dir: Path) -> None:
    for c in ("learned", "model_based"):
        a = summary[c]["all_claims"]
        print(f"{c}: all claims in {a['pass_fraction']:.1%} of {n} worlds "
              f"(95 % Wilson [{a['wilson_low']:.3f}, {a['wilson_high']:.3f}])")  # fmt: skip
    for key, d in summary["comparison"].items():
        print(f"p99 learned - model-based, {key}: {d['difference']:+.3g} (95 % paired bootstrap "
              f"[{d['ci95_low']:+.3g}, {d['ci95_high']:+.3g}]: {d['verdict']})")  # fmt: skip
    print(f"failures {summary['failures']}; {summary['wall_s']:.1f} s; outputs in {run_dir}")


def _interrupted(kept: int, worlds: int, first: int, run_dir: Path) -> str:
    """What an interrupted run kept in ``run_dir``, and the command that goes on from there."""
    if kept == 0:
        return f"interrupted: no world was flown to the end; {run_dir} holds nothing to merge"
    if kept == worlds:
        return (f"interrupted: all {worlds} worlds are in {run_dir}/worlds.csv; --merge "
                f"{run_dir} writes their summary, comparison and figures")  # fmt: skip
    n = worlds - kept
    return (f"interrupted: {kept} of {worlds} worlds kept in {run_dir} (worlds.csv, "
            f"summary.json); fly the other {n} with --first {first + kept} --worlds {n} and "
            "join the runs with --merge")  # fmt: skip


def time_left(wall: float, done: int, total: int, chunk: int, workers: int) -> float:
    """Seconds left [s] after ``wall`` seconds, when ``done`` of ``total`` worlds are flown in
    chunks of ``chunk``, ``workers`` chunks side by side and reported in order: the chunks go in
    rounds of ``workers``, the chunk just reported closes its round, and the rounds left take
    as long as those so far. (Counting worlds instead takes the chunks in flight for unstarted
    ones: 1024 worlds in chunks of 128 on two workers, 7 rounds left for 3 at the first.)"""
    n_chunks, finished = math.ceil(total / chunk), math.ceil(done / chunk)
    rounds, closed = math.ceil(n_chunks / workers), (finished - 1) // workers + 1
    return wall * (rounds - closed) / closed


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.merge is not None:
        flying = [flag for flag, given in (
            ("--checkpoint", args.checkpoint is not None), ("--worlds", args.worlds is not None),
            ("--config", args.config != str(MONTE_CARLO_RANGES)), ("--set", bool(args.overrides)),
            ("--seed", args.seed != 0), ("--first", args.first != 0),
            ("--chunk", args.chunk != "auto"), ("--duration", args.duration is not None),
            ("--device", args.device is not None), ("--workers", args.workers != "1"),
            ("--ray", args.ray is not None)) if given]  # fmt: skip
        if flying:
            sys.exit(f"error: --merge joins runs as they were flown: {', '.join(flying)} "
                     f"do not apply")  # fmt: skip
        return merge(args)
    if args.checkpoint is None or args.worlds is None:
        sys.exit("error: --checkpoint and --worlds are required (or --merge RUN_DIR ...)")
    if args.worlds < 1:
        sys.exit(f"error: --worlds: expected an integer >= 1, got {args.worlds}")
    if args.first < 0:
        sys.exit(f"error: --first: expected an integer >= 0, got {args.first}")
    check_seed(args.seed)
    if args.chunk != "auto" and not (args.chunk.isdecimal() and int(args.chunk) >= 1):
        sys.exit(f"error: --chunk: expected an integer >= 1 or 'auto', got {args.chunk!r}")
    from torchcontain.experiments.cluster import (
        ProcessBackend,
        RayBackend,
        available_cpus,
        available_memory,
    )

    cpus = available_cpus()
    if args.workers == "auto":
        workers = cpus
    elif args.workers.isdecimal() and int(args.workers) >= 1:
        workers = int(args.workers)
    else:
        sys.exit(f"error: --workers: expected an integer >= 1 or 'auto', got {args.workers!r}")
    if workers > cpus:  # each a process of its own: the extra ones only queue
        print(f"warning: --workers {workers} on the {cpus} CPUs this process may run "
              "on: the processes take turns on them, each with its own memory", file=sys.stderr)  # fmt: skip
    device = resolve_device(args.device) if args.device else "cpu"
    for flag, on in (("--ray", args.ray is not None), (f"--workers {workers}", workers > 1)):
        if on and not device.startswith("cpu"):
            sys.exit(f"error: {flag} flies every chunk on one worker CPU; drop --device {device}")
    if args.ray is not None and workers > 1:
        sys.exit("error: --ray and --workers: choose one (Ray runs a task on each worker CPU)")
    payload, cfg, policies = load_policy_checkpoint(args.checkpoint, device)
    # --duration is checked as the config's sim.duration, and recorded in config.json.
    overrides = [*flight_overrides(args), f"sim.device={device}"]
    cfg = apply_overrides(cfg, overrides, path=args.config)
    warn_unreached_claims(cfg.sim.duration)
    if not cfg.scenario.ranges.varied:
        print(f"warning: no scenario.ranges are set (--config {args.config} and --set): every "
              "world has the nominal parameters, only the plant's random streams (wind, sensors, "
              "links) differ (the acceptance's ranges are configs/montecarlo.yaml)",
              file=sys.stderr)  # fmt: skip
    set_threads(cfg)
    nominal = scenario_from_config(cfg.scenario, device=cfg.sim.device, plant=cfg.plant)
    check_team(policies, nominal)  # before anything is written or flown
    n_f = nominal.n_followers
    # A Ray cluster's workers hold their chunks on their own machines; a local instance's on
    # this one, as local processes do. The rows stay in this process either way.
    here, local = available_memory(), args.ray in (None, "local")
    samples = check_flight_memory(cfg, args.worlds, flights_here=local)
    backend, kind = None, "serial"
    if args.ray is not None:  # connect before anything is written or flown
        backend, kind = RayBackend(None if args.ray == "local" else args.ray), "ray"
        workers = backend.workers
    if args.chunk == "auto":
        chunk = auto_chunk(args.worlds, workers, samples, n_f, here if local else None)
    else:
        chunk = int(args.chunk)
    n_chunks = math.ceil(args.worlds / chunk)
    side = min(workers, n_chunks)  # processes flying at once
    need = side * chunk_bytes(min(chunk, args.worlds), samples, n_f)
    if local and device.startswith("cpu") and here is not None and need > 0.75 * here:
        fix = "fewer --workers" if chunk == 1 else "fewer --workers or a smaller --chunk"
        print(f"warning: chunks of {chunk} worlds on {side} process{'es' if side > 1 else ''} "
              f"need ~{need / 1e9:.3g} GB, {need / here:.0%} of the {here / 1e9:.3g} GB "
              f"available; {fix} would leave the machine room", file=sys.stderr)  # fmt: skip
    if backend is None and workers > 1:
        backend, kind = ProcessBackend(min(workers, n_chunks)), "processes"
    out = Path(args.out) if args.out is not None else Path(cfg.log.run_dir) / "montecarlo"
    run_dir = output_run_dir(out)
    save_config(cfg, run_paths(run_dir).config)
    bar = progress(args.worlds, desc="worlds", enabled=not args.quiet)
    t0 = time.perf_counter()
    meta = {"seed": args.seed, "first": args.first, "backend": kind, "chunk": chunk,
            "workers": min(backend.workers, n_chunks) if backend else 1,  # flying at once
            "checkpoint": str(args.checkpoint), "duration_s": cfg.sim.duration,
            "checkpoint_sha256": hashlib.sha256(Path(args.checkpoint).read_bytes()).hexdigest()}  # fmt: skip
    kept = [0]

    def save_so_far(rows):  # a run stopped midway is a run of the worlds it finished
        # (its bootstrap comparison is left to the end, or to --merge: it is not free at scale)
        summary = {**summarize(rows, compare=False), **meta, "wall_s": time.perf_counter() - t0}
        write_csv(run_dir / "worlds.csv", rows)
        kept[0] = len(rows)  # what --merge reads
        atomic_write_bytes(run_dir / "summary.json", (json.dumps(summary) + "\n").encode())

    def report(done, total):
        bar.update(max(0, done - bar.n))  # flying() may have counted other chunks' flights
        if bar.disable and not args.quiet:  # no terminal (a log file): one line a chunk
            wall = time.perf_counter() - t0
            left = time_left(wall, done, total, chunk, meta["workers"])
            print(f"worlds {done}/{total} flown, {wall:.0f} s, ~{left:.0f} s left",
                  file=sys.stderr, flush=True)  # fmt: skip

    tenths = [0]

    def flying(worlds, total):  # within the chunks: the bar, or a line every tenth of the run
        if not bar.disable:
            bar.update(max(0, int(worlds) - bar.n))
        elif int(10 * worlds / total) > tenths[0] and worlds < total:
            tenths[0] = int(10 * worlds / total)
            print(f"worlds ~{worlds:.1f}/{total} flown (the chunks under way by their flight "
                  f"time), {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)  # fmt: skip

    try:
        res = monte_carlo(
            cfg, nominal, policies, payload["estimates"], args.worlds, seed=args.seed,
            chunk=chunk, progress=report, on_chunk=save_so_far,
            in_flight=None if args.quiet else flying,
            map_chunks=backend.map if backend else None, first=args.first,
        )  # fmt: skip
    except KeyboardInterrupt:
        bar.close()
        print(_interrupted(kept[0], args.worlds, args.first, run_dir), file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        if backend:
            backend.close()
    bar.close()
    summary = {**res.summary, **meta, "wall_s": time.perf_counter() - t0}
    write_outputs(run_dir, res.rows, summary, res.worst)
    if cfg.log.animation and res.worst is not None:
        cascade, world, traj = res.worst
        write_animation(traj, run_dir / "figures" / "worst_world.gif",
                        label=f"world {world}, {cascade} cascade")  # fmt: skip
    logger = RunLogger(run_dir)
    for c in ("learned", "model_based"):
        for key, s in summary[c].items():
            logger.scalar(f"eval/pass_fraction/{key}/{c}", s["pass_fraction"], 0)
    for key, d in summary["comparison"].items():
        if math.isfinite(d["difference"]):  # undefined where a p99 is a failed flight
            logger.scalar(f"eval/p99_learned_minus_model_based/{key}", d["difference"], 0)
    logger.scalar("time/montecarlo_wall_s", summary["wall_s"], 0)
    logger.close()
    if not args.quiet:
        _print_summary(summary, args.worlds, run_dir)
    return summary


if __name__ == "__main__":
    run_main(main)
