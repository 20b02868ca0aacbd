"""Throughput benchmark of the simulator and the closed loop (a benchmark, not a test).

    python -m train.bench --out bench.json [--quick] [--device cpu|cuda|all] [--no-compile]
                          [--vehicles N,...] [--worlds N,...] [--sections NAME,...]
                          [--checkpoint PATH]

The sections are documented in :mod:`torchcontain.experiments.bench`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from torchcontain import load_trained
from torchcontain.experiments.bench import (
    CHECKPOINT_SECTIONS,
    OPT_IN_SECTIONS,
    SECTIONS,
    WORLDS_SECTIONS,
    BenchConfig,
    check_memory,
    check_sections,
    chosen_sections,
    run,
)
from torchcontain.experiments.cluster import available_memory
from train.common import parse_counts, refuse_existing, resolve_device, run_main


def _format(report: dict) -> str:
    lines = []
    if report.get("closed_loop"):
        lines.append(
            "closed loop (learned cascade, paper team, the checkpoint's integrator at 5 ms): "
            "worlds dtype mode device integrator: 20 s flight wall [s] (from the seconds "
            "flown), follower-steps/s, peak RSS [MB]"
        )
    for r in report.get("closed_loop", []):
        flown = f"(from {r['flown_s']:g} s)" if r["extrapolated"] else ""
        lines.append(
            f"  {r['worlds']:>6} {r['dtype']:8} {r['mode']:9} {r['device']:5} {r['integrator']:6} "
            f"{r['flight_wall_s']:10.3g} {flown:13} {r['follower_steps_per_s']:10.3g} "
            f"{r['peak_rss_mb']:8.0f}"
        )
    if report.get("results"):
        lines.append(
            f"{'device':6} {'dtype':8} {'mode':9} {'thr':>3} {'vehicles':>8} "
            f"{'vehicle-steps/s':>16} {'us/step':>10}"
        )
    for r in report.get("results", []):
        lines.append(
            f"{r['device']:6} {r['dtype']:8} {r['mode']:9} {r['threads']:>3} {r['vehicles']:>8} "
            f"{r['vehicle_steps_per_s']:>16.4g} {r['step_us']:>10.2f}"
        )
    for r in report.get("env", []):
        lines.append(
            f"env (8 paper worlds, 50 control periods, Gaussian actions sd 0.2), "
            f"{r['attitude_reference']:9} reference: {r['wall_s']:.1f} s, "
            f"{r['env_steps_per_s']:.0f} env-steps/s, mean return {r['mean_return']:.0f}, "
            f"{r['terminated']} terminated"
        )
    if "paper_team" in report:
        lines.append(
            "paper team (4 followers, 5 leaders, observers, cascade PD), us per step: "
            + ", ".join(f"{k}={v:.1f}" for k, v in report["paper_team"].items())
        )
    for r in report.get("team_results", []):
        lines.append(
            f"team simulator {r['teams']} teams {r['dtype']} {r['mode']}: "
            f"{r['follower_steps_per_s']:.4g} follower-steps/s ({r['team_step_us']:.0f} us/step)"
        )
    if "baselines" in report:
        b = report["baselines"]
        lines.append(
            f"baselines: scipy solve_ivp {b['scipy_solve_ivp_vehicle_steps_per_s']:.4g}, "
            f"numpy RK4 {b['numpy_rk4_vehicle_steps_per_s']:.4g} vehicle-steps/s"
        )
    if "roofline" in report:
        for k, v in report["roofline"].items():
            if isinstance(v, dict) and "roof_vehicle_steps_per_s" in v:
                frac = v["fraction_of_roof"]
                lines.append(
                    f"roofline {k}: roof {v['roof_vehicle_steps_per_s']:.3g} vehicle-steps/s "
                    f"({v['bound']}-bound; peak {v['peak_fma_flops_per_s']:.3g} FLOP/s, "
                    f"{v['peak_sin_cos_per_s']:.3g} sin/s, {v['bandwidth_bytes_per_s']:.3g} B/s)"
                    + ("" if frac is None else f", best measured = {frac:.2f} of roof")
                )
    acc = report.get("accuracy")
    if acc:
        lines.append(
            f"accuracy over {acc['duration_s']:g} s against {acc['reference']['integrator']} at "
            f"{acc['reference']['dt']:g} s "
            f"(attitude claim {acc['reference']['attitude_error_max_deg_after_3s']:.4f} deg):"
        )
        for v in acc["variants"]:
            lines.append(
                f"  {v['integrator']:6} dt {v['dt']:g}: position diff {v['position_diff_max_m']:.2e} m "
                f"({v['position_diff_max_m_after_3s']:.2e} after 3 s), attitude diff "
                f"{v['attitude_diff_max_deg']:.2e} deg ({v['attitude_diff_max_deg_after_3s']:.2e}), "
                f"attitude claim {v['attitude_error_max_deg_after_3s']:.4f} deg"
            )
    st = report.get("startup")
    if st:
        lines.append(
            f"startup: Monte Carlo worlds {st['first']}-{st['first'] + st['worlds'] - 1}, "
            f"first {st['duration_s']:g} s, "
            f"against radau5 at {st['reference']['dt']:g} s:"
        )
        for v in st["variants"]:
            lines.append(
                f"  {v['name']:28} dt {v['dt']:g}: position diff {v['position_diff_max_m']:.2e} m "
                f"(world {v['worst_world_position']}), attitude diff "
                f"{v['attitude_diff_max_deg']:.2e} deg (world {v['worst_world_attitude']}), "
                f"wall {v['wall_s']:.1f} s"
            )
    for r in report.get("montecarlo", []):
        same = r.get("rows_equal_one_thread")
        lines.append(
            f"montecarlo {r['worlds']} worlds x 2 cascades, chunks of {r['chunk']}, "
            f"{r['duration_s']:g} s, {r['how']} ({r['workers']} x {r['threads']} thread): "
            f"{r['wall_s']:.1f} s, {r['flights_per_s']:.2f} flights/s"
            + ("" if same is None else f", rows {'=' if same else '!='} the one-thread run's")
        )
    for r in report.get("radau_step", []):
        W = r["worlds"]
        batches = [q for q in r["rates"] if q["rows"] >= 3 * W]  # the Newton and Jacobian ones
        rates = ", ".join(
            f"{q['calls_a_step']:g} x {q['rows']} rows ({q['ms']:.2f} ms, {q['us_per_row']:.1f} us/row)"
            for q in batches
        )
        subsets = sum(q["calls_a_step"] for q in r["rates"] if q["rows"] < 3 * W)
        lines.append(
            f"radau step, {W} Monte Carlo worlds ({r['device']}, {r['threads']} "
            f"thread{'s' * (r['threads'] != 1)}), after {r['warmup_s']:g} s: {r['step_ms']:.1f} ms a "
            f"step, {r['world_step_us']:.0f} us a world-step, {r['step_operator_calls']} operator "
            f"calls, {100 * r['rates_share_of_step']:.0f} % in the rates: {rates}"
            + (f", {subsets:g} on world subsets" if subsets else "")
        )
    for k, v in report.get("ratios", {}).items():
        lines.append(f"ratio {k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    return "\n".join(lines)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m train.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--out", required=True, help="JSON file to write (a new one: never overwritten)"
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help="eager only, short timings (all sections ~1.5 min on a 2-core CPU; the closed "
        "loop on the first two --worlds)",
    )
    ap.add_argument(
        "--device", default=None, help="cpu, cuda or all (default: cpu, plus cuda when present)"
    )
    ap.add_argument(
        "--vehicles", default=None, help="comma-separated vehicle counts (default 1,64,4096,65536)"
    )
    ap.add_argument(
        "--worlds",
        default=None,
        help="closed loop: comma-separated world counts (default 1,64,1024,16384)",
    )
    ap.add_argument(
        "--checkpoint",
        default=None,
        help="the cascade the sections " + ", ".join(CHECKPOINT_SECTIONS) + " fly (default "
        "checkpoints/paper.pt; checkpoints/paper_faithful.pt: the paper's own channels)",
    )
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    ap.add_argument(
        "--sections",
        default=None,
        help="comma-separated subset of: "
        + ",".join(n for n, _ in SECTIONS)
        + " (default: all of them), or the opt-in "
        + ",".join(OPT_IN_SECTIONS),
    )
    return ap.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    refuse_existing(args.out)  # before minutes of timing, not after
    if args.device in (None, "all"):
        devices = ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)
    else:
        devices = (resolve_device(args.device),)
    cfg = BenchConfig(devices=devices)
    if args.quick:
        cfg.modes, cfg.min_time, cfg.repeats, cfg.quick = ("eager",), 0.05, 2, True
        cfg.threads = (torch.get_num_threads(),)
    if args.no_compile:
        cfg.modes = ("eager",)
    if args.vehicles is not None:
        cfg.vehicles = parse_counts(args.vehicles, "--vehicles")
    if args.worlds is not None:
        cfg.worlds = parse_counts(args.worlds, "--worlds")
    if args.sections is not None:
        cfg.sections = tuple(s.strip() for s in args.sections.split(","))
        try:
            check_sections(cfg.sections)
        except ValueError as exc:
            sys.exit(f"error: --{exc}")
    chosen = chosen_sections(cfg)
    for flag, used, by in (
        ("--checkpoint", args.checkpoint, CHECKPOINT_SECTIONS),
        ("--worlds", args.worlds, WORLDS_SECTIONS),
    ):
        if used is not None and not set(chosen) & set(by):
            print(f"warning: {flag}: none of the sections {','.join(chosen)} reads it (those "
                  f"that do: {','.join(by)})", file=sys.stderr)  # fmt: skip
    if args.checkpoint:
        cfg.checkpoint = args.checkpoint
    if set(chosen) & set(CHECKPOINT_SECTIONS):
        load_trained(cfg.checkpoint)  # a missing or broken file: before minutes of timing
    try:
        check_memory(cfg, available_memory())
    except ValueError as exc:
        sys.exit(f"error: --{exc}")
    report = run(cfg)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "x") as fh:  # "x": nor a file made during the timing
        json.dump(report, fh, indent=2)
    print(_format(report))
    print(f"[bench] wrote {args.out}")
    return report


if __name__ == "__main__":
    run_main(main)
