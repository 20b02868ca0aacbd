"""Throughput benchmarks (a benchmark, not a test); ``python -m train.bench`` runs them.

Sections (each a function ``section(cfg, report) -> dict`` merged into the JSON; add
new ones to :data:`SECTIONS`): those that fly what users run in :mod:`.flights`, the bare
kernels beside them in :mod:`.kernels`, the configuration and timing in :mod:`.timing`.

* ``vehicles``   -- RK4 vehicle-steps/s of the follower model (eq. (1), held hover-ish
  commands, no disturbance) for 1, 64, 4096, 65536 vehicles, float32/float64,
  eager/compiled, per device and CPU thread count: ``results``.
* ``closed_loop`` -- what users run: the learned cascade of ``checkpoints/paper.pt`` (its
  observers, reference extraction with limits, exact reference rate) on the checkpoint's
  world (the paper's team; another checkpoint's scenario and plant where it has them),
  integrated by the checkpoint's integrator (``radau5``) at its step, for 1, 64,
  1024 and 16384 worlds in float64 and one world in float32, per device: the wall
  time of a 20 s flight, flown from its start (up to 102 worlds the whole flight; more worlds
  its first seconds, scaled), follower-steps/s and peak resident memory (each record in its
  own process): ``closed_loop``.
* ``paper_team`` -- kernel-level stand-in, not the paper's controller: a team of the
  paper's vehicles with a ring graph, a model-based PD cascade and a scaled disturbance: microseconds per RK4 step (eager,
  compiled; compiled RK4 runs 1000 steps per call) and per ROS2 / ROS2-W step:
  ``paper_team_step_us``, ``paper_team_ros2_step_us``, ``paper_team_ros2w_step_us``,
  ``paper_team`` (all variants).
* ``teams``      -- the whole team simulator at 16384 teams (65536 followers): ``team_results``.
* ``baselines``  -- the same vehicle model in ``scipy.integrate.solve_ivp`` (one vehicle,
  RK45 at the same fixed step) and in a plain vectorised numpy RK4 loop: ``baselines``.
* ``roofline``   -- FLOPs and bytes per vehicle-step against the measured peak of simple
  fused elementwise kernels on this machine: ``roofline``.

Opt-in sections (by name in ``--sections``): ``accuracy`` (the paper's 20 s flight per
integrator against a quarter step, D27), ``startup`` (Radau's halving checks on randomised
start-ups, D29), ``montecarlo`` (what ``train.montecarlo`` costs), ``radau_step`` (where a
Radau step of its flights spends its time) and ``env`` (the Gymnasium environment's steps/s).

Timings are the best of a few repeats (the machine may be shared); the CPU thread count
of every record is stored with it.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict

import numpy as np
import torch

from torchcontain.experiments.bench.flights import (
    ACCURACY_REFERENCE,
    ACCURACY_REFERENCE_OPTIONS,
    ACCURACY_VARIANTS,
    FLIGHT_DT,
    FLIGHT_S,
    _flown_worlds,
    bench_accuracy,
    bench_closed_loop,
    bench_env,
    bench_learner_section,
    bench_montecarlo,
    bench_radau_step,
    bench_startup,
    closed_loop_flown_s,
    closed_loop_record,
)
from torchcontain.experiments.bench.kernels import (
    CascadePD,
    bench_baselines,
    bench_paper_team,
    bench_roofline,
    bench_teams,
    bench_vehicles,
    paper_team,
)
from torchcontain.experiments.bench.timing import BenchConfig, _allow_recompiles, best_time
from torchcontain.experiments.cluster import available_memory

__all__ = [
    "ACCURACY_REFERENCE",
    "ACCURACY_REFERENCE_OPTIONS",
    "ACCURACY_VARIANTS",
    "CLOSED_LOOP_WORLD_BYTES",
    "FLIGHT_DT",
    "FLIGHT_S",
    "OPT_IN_SECTIONS",
    "SECTIONS",
    "PROCESS_BYTES",
    "VEHICLE_BYTES",
    "BenchConfig",
    "CascadePD",
    "best_time",
    "check_memory",
    "CHECKPOINT_SECTIONS",
    "WORLDS_SECTIONS",
    "check_sections",
    "chosen_sections",
    "closed_loop_flown_s",
    "closed_loop_record",
    "paper_team",
    "ratios",
    "record_bytes",
    "run",
]

#: (name, function) pairs run in order; each returns a dict merged into the report.
SECTIONS = [
    ("closed_loop", bench_closed_loop),
    ("vehicles", bench_vehicles),
    ("paper_team", bench_paper_team),
    ("teams", bench_teams),
    ("baselines", bench_baselines),
    ("roofline", bench_roofline),
    ("learner", bench_learner_section),
]


#: Sections run only when asked for by name (``--sections``).
OPT_IN_SECTIONS = {
    "accuracy": bench_accuracy,
    "startup": bench_startup,
    "montecarlo": bench_montecarlo,
    "radau_step": bench_radau_step,
    "env": bench_env,
}


#: The sections that fly ``BenchConfig.checkpoint``, and those that read ``BenchConfig.worlds``.
CHECKPOINT_SECTIONS = ("closed_loop", "accuracy", "startup", "montecarlo", "radau_step", "env")
WORLDS_SECTIONS = ("closed_loop",)


def check_sections(sections) -> None:
    """Raise ``ValueError`` naming any of ``sections`` that is not a section's name."""
    known = [n for n, _ in SECTIONS] + list(OPT_IN_SECTIONS)
    unknown = [s for s in sections if s not in known]
    if unknown:
        raise ValueError(
            f"sections: unknown {', '.join(map(repr, unknown))}; expected some of "
            f"{', '.join(known)}"
        )


#: Peak memory [bytes] of a benchmark process before its batch, and what a vehicle adds to the
#: ``vehicles`` section: peaks of 0.33e9, 1.16e9 and 4.31e9 bytes at 1, 1e6 and 4e6 vehicles
#: (``python -m train.bench --sections vehicles --vehicles N --quick``, ``/usr/bin/time``)
#: make 1.05e3 bytes a vehicle, rounded up.
PROCESS_BYTES = 0.36e9
VEHICLE_BYTES = 1.1e3
#: Peak memory [bytes] a world adds to a ``closed_loop`` record besides its recording (the
#: start-up's Jacobian blocks and Newton systems): 16384 worlds' 0.125 s record peaked at
#: 4.64e9 bytes (at 7c3fc2b), less :data:`PROCESS_BYTES` and the recording's 13 samples of 4
#: followers at ``montecarlo.AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER``: 1.94e5, rounded up.
#: (Against the records' other peaks, 0.91e9 for 64 worlds of 20 s and 1.39e9 for 1024 of 2 s,
#: the estimate is 14 % and 17 % high.)
CLOSED_LOOP_WORLD_BYTES = 1.95e5


def record_bytes(cfg: BenchConfig) -> dict[str, tuple[int, float]]:
    """``{section: (count, bytes)}``: the largest ``vehicles`` and closed-loop ``worlds``
    records of ``cfg`` and their estimated peak memory [bytes] (the closed loop's for the paper
    team's 4 followers, recorded every 10 ms)."""
    from torchcontain.experiments.montecarlo import AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER

    out = {}
    if cfg.vehicles:
        n = max(cfg.vehicles)
        out["vehicles"] = (n, PROCESS_BYTES + n * VEHICLE_BYTES)
    for w in _flown_worlds(cfg):
        samples = round(closed_loop_flown_s(cfg, w) / 0.01) + 1
        per = CLOSED_LOOP_WORLD_BYTES + 4 * samples * AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER
        b = PROCESS_BYTES + w * per
        if b > out.get("closed_loop", (0, 0.0))[1]:
            out["closed_loop"] = (w, b)
    return out


def chosen_sections(cfg: BenchConfig) -> list[str]:
    """The sections a run of ``cfg`` times: ``cfg.sections``, or every default one."""
    return list(cfg.sections) or [n for n, _ in SECTIONS]


def check_memory(cfg: BenchConfig, available_bytes: int | None) -> None:
    """Raise ``ValueError`` where a record of the chosen sections on the CPU
    (:func:`record_bytes`) needs more than ``available_bytes`` (None: no check; records on a
    GPU are not checked)."""
    if available_bytes is None or "cpu" not in cfg.devices:
        return
    chosen = chosen_sections(cfg)
    names = {"vehicles": "vehicles", "closed_loop": "worlds"}
    for section, (n, need) in record_bytes(cfg).items():
        if section in chosen and need > available_bytes:
            count = f"{n}" if n < 1e6 else f"{n:.3g}"
            raise ValueError(
                f"{names[section]}: the {section} record of {count} {names[section]} needs "
                f"~{need / 1e9:.3g} GB, more than the {available_bytes / 1e9:.3g} GB available: "
                f"set fewer {names[section]}, or leave the section out"
            )


def run(cfg: BenchConfig, log=print) -> dict:
    check_sections(cfg.sections)  # before any timing, not silently skipped
    check_memory(cfg, available_memory())
    _allow_recompiles()
    report = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "numpy": np.__version__,
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "loadavg_start": os.getloadavg(),
        },
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "section_seconds": {},
    }
    chosen = SECTIONS + [(n, f) for n, f in OPT_IN_SECTIONS.items() if n in cfg.sections]
    for name, fn in chosen:
        if cfg.sections and name not in cfg.sections:
            continue
        t0 = time.perf_counter()
        log(f"[bench] {name} ...")
        report.update(fn(cfg, report))
        report["section_seconds"][name] = time.perf_counter() - t0
    report["machine"]["loadavg_end"] = os.getloadavg()
    report["ratios"] = ratios(report)
    return report


def ratios(report: dict) -> dict:
    """Headline figures: the learned cascade's closed loop against its targets, then the best
    kernel figure at the largest size against the baselines and its target (the roof)."""
    out = {}
    for r in report.get("closed_loop", []):
        if r["dtype"] != "float64":
            continue
        key = f"closed_loop_{r['device']}_{r['mode']}_{r['worlds']}_worlds"
        out[f"{key}_flight_wall_s"] = r["flight_wall_s"]
        out[f"{key}_follower_steps_per_s"] = r["follower_steps_per_s"]
        target = CLOSED_LOOP_TARGETS.get((r["worlds"], r["mode"]))
        paper_flight = r["duration_s"] == FLIGHT_S and r["followers"] == 4
        if target is not None and paper_flight:  # the targets are the paper team's 20 s flight
            name, met = target
            out[f"{key}_target_{name}_met"] = met(r)
    res = report.get("results", [])
    base = report.get("baselines", {})
    for dtype_name in ("float32", "float64"):
        for mode in ("eager", "compiled"):
            rs = [r for r in res if r["dtype"] == dtype_name and r["mode"] == mode]
            if not rs:
                continue
            big = max(r["vehicles"] for r in rs)
            best = max(r["vehicle_steps_per_s"] for r in rs if r["vehicles"] == big)
            key = f"torch_{mode}_{dtype_name}_{big}"
            out[key] = best
            if base:
                out[f"{key}_over_numpy_rk4"] = best / base["numpy_rk4_vehicle_steps_per_s"]
                out[f"{key}_over_scipy_solve_ivp"] = (
                    best / base["scipy_solve_ivp_vehicle_steps_per_s"]
                )
    if "torch_compiled_float32_65536" in out:
        out["target_2e7_vehicle_steps_per_s_met"] = out["torch_compiled_float32_65536"] >= 2e7
    if "paper_team_step_us" in report:
        out["target_50us_paper_team_step_met"] = report["paper_team_step_us"] <= 50.0
    out.update(report.get("learner_targets", {}))
    return out


#: The closed loop's targets (README "Benchmarks"), keyed by (worlds, mode): a name for the
#: ratios' key and a test of a ``closed_loop`` record of the paper team's 20 s flight.
CLOSED_LOOP_TARGETS = {
    (1, "eager"): ("1s_flight", lambda r: r["flight_wall_s"] <= 1.0),
    (1024, "eager"): ("60s_flight", lambda r: r["flight_wall_s"] <= 60.0),
    (16384, "eager"): ("1e7_follower_steps_per_s", lambda r: r["follower_steps_per_s"] >= 1e7),
}
