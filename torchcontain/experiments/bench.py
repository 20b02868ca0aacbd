"""Throughput benchmarks (a benchmark, not a test); ``python -m train.bench`` runs them.

Sections (each a function ``section(cfg, report) -> dict`` merged into the JSON; add
new ones to :data:`SECTIONS`):

* ``vehicles``   -- RK4 vehicle-steps/s of the follower model (eq. (1), held hover-ish
  commands, no disturbance) for 1, 64, 4096, 65536 vehicles, float32/float64,
  eager/compiled, per device and CPU thread count: ``results``.
* ``closed_loop`` -- what users run: the learned cascade of ``checkpoints/paper.pt`` (its
  observers, reference extraction with limits, exact reference rate) on the paper's team
  built by ``paper_scenario()``, integrated by the checkpoint's integrator (``radau5``) at
  the evaluation step, for 1, 64,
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
# ruff: noqa: B023  -- the timed lambdas are called within their own loop iteration.

from __future__ import annotations

import contextlib
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchcontain import paper
from torchcontain.experiments.cluster import available_memory
from torchcontain.sim.disturbances import PaperDisturbance
from torchcontain.sim.dynamics import follower_coefficients, follower_rk4_step
from torchcontain.sim.params import GRAVITY, QuadrotorParams
from torchcontain.sim.simulator import TeamSimulator, TeamState

DT = 1e-3


@dataclass
class BenchConfig:
    vehicles: tuple = (1, 64, 4096, 65536)
    dtypes: tuple = ("float32", "float64")
    modes: tuple = ("eager", "compiled")
    devices: tuple = ("cpu",)
    threads: tuple = ()  # CPU thread counts to time; () = (default, 1)
    min_time: float = 0.25  # seconds per timed repeat
    repeats: int = 3
    quick: bool = False
    sections: tuple = ()  # () = all
    notes: list = field(default_factory=list)
    #: Closed loop: the world counts flown in float64 eager.
    worlds: tuple = (1, 64, 1024, 16384)
    #: Closed loop beyond those: ``(worlds, dtype, mode, flown_s)`` records. In float32 Radau's
    #: float64-sized tolerances make a step of the start-up ~9x dearer (so 1 s flown). A
    #: compiled record, e.g. ``(1, "float64", "compiled", 20.0)`` (its step skips Radau's
    #: checks), is not among them: compiling the step took ~20 min on 2 CPU cores.
    closed_loop_extra: tuple = ((1, "float32", "eager", 1.0),)
    #: Closed loop: world-seconds of flight a record flies, at most the whole flight: up to
    #: 102 worlds the whole 20 s, 1024 worlds its first 2 s, 16384 the first 0.125 s (its wall
    #: time then extrapolated, an upper bound: the start-up's steps are the dearest).
    closed_loop_world_seconds: float = 2048.0
    checkpoint: str = str(Path(__file__).resolve().parents[2] / "checkpoints" / "paper.pt")


# ---------------------------------------------------------------------- timing helpers
def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def best_time(fn, device: str, min_time: float, repeats: int) -> float:
    """Seconds per call: the best mean over many short batches of calls.

    The budget is ``repeats * min_time`` seconds, split into batches of ~20 ms (at least
    one call each); the minimum over batches filters out the stalls of a shared machine
    (another process descheduling one of our threads stalls every OpenMP barrier).
    """
    fn()
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    one = max(time.perf_counter() - t0, 1e-7)
    per_batch = max(1, int(min(min_time, 0.02) / one))
    n_batches = max(repeats, int(repeats * min_time / (per_batch * one)))
    best = math.inf
    for _ in range(n_batches):
        t0 = time.perf_counter()
        for _ in range(per_batch):
            fn()
        _sync(device)
        best = min(best, (time.perf_counter() - t0) / per_batch)
    return best


def _compile(fn, device: str):
    # On CPU the C++ wrapper halves the per-call overhead of the generated code.
    opts = {"cpp_wrapper": True} if device == "cpu" else None
    return torch.compile(fn, dynamic=False, options=opts)


def _allow_recompiles() -> None:
    # Every size, dtype and CPU thread count is a separate compiled graph of the same code
    # object (dynamo guards on the thread count); past the default limit of 8, dynamo would
    # silently fall back to eager and "compiled" figures would be eager ones.
    torch._dynamo.config.recompile_limit = 1024
    torch._dynamo.config.accumulated_recompile_limit = 1 << 16


def _thread_counts(cfg: BenchConfig, device: str):
    if device != "cpu":
        return [torch.get_num_threads()]
    if cfg.threads:
        return list(cfg.threads)
    d = torch.get_num_threads()
    return [d] if d == 1 else [d, 1]


# ---------------------------------------------------------------------- sections
def bench_vehicles(cfg: BenchConfig, report: dict) -> dict:
    """RK4 vehicle-steps/s of the follower model, component-major state (see follower_rk4_step)."""
    results = []
    default_threads = torch.get_num_threads()
    for device in cfg.devices:
        for dtype_name in cfg.dtypes:
            dtype = getattr(torch, dtype_name)
            for N in cfg.vehicles:
                P = QuadrotorParams.paper(N, dtype=dtype, device=device)
                coeffs = follower_coefficients(P)
                g = torch.Generator(device=device).manual_seed(0)
                x = (0.1 * torch.randn(12, N, generator=g, dtype=dtype, device=device)).T
                u = P.hover_command() + 1e-3 * torch.randn(
                    N, 4, generator=g, dtype=dtype, device=device
                )
                step = lambda y: follower_rk4_step(y, u, None, None, coeffs, DT)
                for mode in cfg.modes:
                    fn = step if mode == "eager" else _compile(step, device)
                    try:
                        for nt in _thread_counts(cfg, device):
                            torch.set_num_threads(nt)
                            s = best_time(lambda: fn(x), device, cfg.min_time, cfg.repeats)
                            results.append(
                                {
                                    "vehicles": N,
                                    "dtype": dtype_name,
                                    "mode": mode,
                                    "device": device,
                                    "threads": nt,
                                    "vehicle_steps_per_s": N / s,
                                    "step_us": 1e6 * s,
                                }
                            )
                    finally:
                        torch.set_num_threads(default_threads)
    return {"results": results}


class CascadePD:
    """Model-based stand-in controller for timing: position PD on the observer reference
    with its acceleration fed forward, exact attitude reference (psi_r = 0) and attitude
    PD through the inverse rotational model."""

    def __init__(self, sim: TeamSimulator, kp=1.0, kd=2.0, ka=100.0, kad=20.0):
        self.sim, self.kp, self.kd, self.ka, self.kad = sim, kp, kd, ka, kad
        P = sim.params
        self.b_p, self.J_over_b = P.b_p.unsqueeze(-1), P.J / P.b_theta
        self.g = torch.tensor([0.0, 0.0, GRAVITY], dtype=P.dtype, device=P.device)

    def __call__(self, t, s: TeamState):
        f, ref = s.followers, s.observers
        a = (
            self.kp * (ref[..., :3] - f[..., :3])
            + self.kd * (ref[..., 3:] - f[..., 3:6])
            + self.sim.observer_rate(s)[..., 3:6]
            + self.g
        )
        n = a.norm(dim=-1, keepdim=True)
        z = a / n
        Th_r = torch.stack(
            [
                torch.asin(-z[..., 1]),
                torch.atan2(z[..., 0], z[..., 2]),
                torch.zeros_like(n[..., 0]),
            ],
            -1,
        )
        u_att = self.J_over_b * (self.ka * (Th_r - f[..., 6:9]) - self.kad * f[..., 9:12])
        return torch.cat([n / self.b_p, u_att], -1)


def paper_team(dtype=torch.float64, device="cpu", W=1, **kw):
    A = torch.zeros(4, 4, dtype=dtype, device=device)
    for i in range(4):
        A[i, (i + 1) % 4] = 1.0
    pin = torch.zeros(4, 5, dtype=dtype, device=device)
    for v in range(5):
        pin[v % 4, v] = 1.0
    sim = TeamSimulator(
        QuadrotorParams.paper(dtype=dtype, device=device),
        A,
        pin,
        disturbance=PaperDisturbance(torque_scale=1e-5),
        dt=DT,
        **kw,
    )
    lead = torch.zeros(5, 6, dtype=dtype, device=device)
    lead[:, :3] = torch.tensor(paper.LEADER_POSITIONS, dtype=dtype, device=device)
    fol = torch.zeros(4, 12, dtype=dtype, device=device)
    fol[:, :3] = torch.tensor(paper.FOLLOWER_POSITIONS, dtype=dtype, device=device)
    s0 = sim.initial_state(lead, fol, n_worlds=W)
    if W > 1:
        g = torch.Generator(device=device).manual_seed(1)
        s0 = s0._replace(
            followers=s0.followers
            + 0.1 * torch.randn(s0.followers.shape, generator=g, dtype=dtype, device=device)
        )
    return sim, s0, CascadePD(sim)


def bench_paper_team(cfg: BenchConfig, report: dict) -> dict:
    """Microseconds per step of one paper team (float64), for each integrator and mode."""
    out = {}
    device = cfg.devices[0]
    t = 0.0
    sim, s0, ctrl = paper_team(device=device)
    out["rk4_eager_step_call_us"] = 1e6 * best_time(
        lambda: sim.step(t, s0, ctrl), device, cfg.min_time, cfg.repeats
    )
    K = 20 if cfg.quick else 100
    out["rk4_eager_us"] = (
        1e6 * best_time(lambda: sim.advance(t, s0, ctrl, K), device, cfg.min_time, 1) / K
    )
    for name in ("ros2", "ros2w"):
        simr, s0r, ctrlr = paper_team(device=device, integrator=name)
        k = 3 if cfg.quick else 10
        out[f"{name}_eager_us"] = (
            1e6 * best_time(lambda: simr.advance(t, s0r, ctrlr, k), device, cfg.min_time, 1) / k
        )
    if "compiled" in cfg.modes:
        simc, s0c, ctrlc = paper_team(device=device, compile=True)
        out["rk4_compiled_step_call_us"] = 1e6 * best_time(
            lambda: simc.step(t, s0c, ctrlc), device, cfg.min_time, cfg.repeats
        )
        K = 1000
        out["rk4_compiled_us"] = (
            1e6
            * best_time(lambda: simc.advance(t, s0c, ctrlc, K), device, cfg.min_time, cfg.repeats)
            / K
        )
        out["rk4_compiled_steps_per_call"] = K
        for name in ("ros2", "ros2w"):
            simr, s0r, ctrlr = paper_team(device=device, integrator=name, compile=True)
            k = 20
            out[f"{name}_compiled_us"] = (
                1e6
                * best_time(
                    lambda: simr.advance(t, s0r, ctrlr, k), device, cfg.min_time, cfg.repeats
                )
                / k
            )
    best_rk4 = out.get("rk4_compiled_us", out["rk4_eager_us"])
    best = lambda name: min(
        v for k, v in out.items() if k in (f"{name}_eager_us", f"{name}_compiled_us")
    )
    return {
        "paper_team_step_us": best_rk4,
        "paper_team_ros2_step_us": best("ros2"),
        "paper_team_ros2w_step_us": best("ros2w"),
        "paper_team": out,
    }


def bench_teams(cfg: BenchConfig, report: dict) -> dict:
    """The whole team simulator (leaders, observers, controller, followers) at many worlds."""
    if cfg.quick:
        return {"team_results": []}
    res = []
    W = 16384
    device = cfg.devices[0]
    for dtype_name in ("float32",):
        dtype = getattr(torch, dtype_name)
        for mode in cfg.modes:
            sim, s0, ctrl = paper_team(
                dtype=dtype, device=device, W=W, compile=(mode == "compiled")
            )
            K = 2 if mode == "eager" else 5
            s = best_time(lambda: sim.advance(0.0, s0, ctrl, K), device, cfg.min_time, 2) / K
            res.append(
                {
                    "teams": W,
                    "followers": 4 * W,
                    "dtype": dtype_name,
                    "mode": mode,
                    "device": device,
                    "threads": torch.get_num_threads(),
                    "team_step_us": 1e6 * s,
                    "follower_steps_per_s": 4 * W / s,
                }
            )
    return {"team_results": res}


def _numpy_rhs(x, u, b_p, gyro, b_over_J):
    """The follower model of eq. (1) in numpy, vectorised over the trailing axis."""
    _, _, _, vx, vy, vz, phi, th, psi, wp, wq, wr = x
    sf, cf, st, ct, ss, cs = (
        np.sin(phi),
        np.cos(phi),
        np.sin(th),
        np.cos(th),
        np.sin(psi),
        np.cos(psi),
    )
    a = b_p * u[0]
    return np.stack(
        [
            vx,
            vy,
            vz,
            a * (cs * st * cf + ss * sf),
            a * (ss * st * cf - cs * sf),
            a * ct * cf - GRAVITY,
            wp,
            wq,
            wr,
            gyro[0] * wq * wr + b_over_J[0] * u[1],
            gyro[1] * wr * wp + b_over_J[1] * u[2],
            gyro[2] * wp * wq + b_over_J[2] * u[3],
        ]
    )


def bench_baselines(cfg: BenchConfig, report: dict) -> dict:
    """The same vehicle model in scipy's solve_ivp (per vehicle) and a numpy RK4 loop."""
    from scipy.integrate import solve_ivp

    P = QuadrotorParams.paper(1)
    J = P.J[0].numpy()
    gyro = np.array([(J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]])
    b_over_J = P.b_theta[0].numpy() / J
    u1 = np.array([GRAVITY, 1e-6, -1e-6, 1e-6])
    x0 = np.zeros(12)
    x0[6:9] = [0.05, -0.03, 0.02]
    # scipy: one vehicle, RK45 forced to the fixed step DT (tolerances never bind).
    T = 0.2 if cfg.quick else 1.0
    f = lambda t, y: _numpy_rhs(y, u1, 1.0, gyro, b_over_J)
    t0 = time.perf_counter()
    sol = solve_ivp(f, (0.0, T), x0, method="RK45", first_step=DT, max_step=DT, rtol=1e3, atol=1e3)
    scipy_s = time.perf_counter() - t0
    scipy_rate = (len(sol.t) - 1) / scipy_s
    # numpy: plain RK4 loop, vectorised over N vehicles.
    numpy_rates = {}
    for N in (1, 4096) if cfg.quick else (1, 4096, 65536):
        x = np.tile(x0[:, None], (1, N))
        u = np.tile(u1[:, None], (1, N))
        fN = lambda y: _numpy_rhs(y, u, 1.0, gyro[:, None], b_over_J[:, None])

        def rk4(y):
            k1 = fN(y)
            k2 = fN(y + 0.5 * DT * k1)
            k3 = fN(y + 0.5 * DT * k2)
            k4 = fN(y + DT * k3)
            return y + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        numpy_rates[str(N)] = N / best_time(lambda: rk4(x), "cpu", cfg.min_time, cfg.repeats)
    return {
        "baselines": {
            "scipy_solve_ivp_vehicle_steps_per_s": scipy_rate,
            "scipy_method": f"RK45, one vehicle, fixed step {DT} s ({len(sol.t) - 1} steps)",
            "numpy_rk4_vehicle_steps_per_s": max(numpy_rates.values()),
            "numpy_rk4_by_vehicles": numpy_rates,
            "numpy_dtype": "float64",
        }
    }


# Operation counts of follower_rk4_step, read off torchcontain.sim.dynamics (no disturbance):
# one RHS = 26 multiply/add + 6 sin/cos; RK4 = 4 RHS + 3 stage updates x 12 x 2 + final 12 x 7.
RHS_FLOPS, RHS_TRIG = 26, 6
RK4_FLOPS = 4 * RHS_FLOPS + 3 * 12 * 2 + 12 * 7
RK4_TRIG = 4 * RHS_TRIG
RK4_WORDS = 12 + 4 + 12  # read x, u; write x_next


def bench_roofline(cfg: BenchConfig, report: dict) -> dict:
    """Measured peaks of simple fused elementwise kernels and the implied roof.

    Peaks: a chain of 64 dependent multiply-adds per element on an in-cache array (FLOP/s),
    ``sin + cos`` on the same array (transcendentals/s) and ``x + 1`` on an array the size of
    the largest benchmark's working set (bytes/s, read + write); each the best over the CPU
    thread counts timed. The roof for
    the RK4 vehicle step is ``1 / max(flops/peak + trig/peak_trig, bytes/bandwidth)``.
    """
    device = cfg.devices[0]
    out = {
        "flops_per_vehicle_step": RK4_FLOPS,
        "sin_cos_per_vehicle_step": RK4_TRIG,
        "bytes_per_vehicle_step": {"float32": 4 * RK4_WORDS, "float64": 8 * RK4_WORDS},
        "device": device,
        "op_counts": "per RHS 26 mul/add + 6 sin/cos; RK4 = 4 RHS + 72 stage + 84 final mul/add",
    }
    n_in_cache = 1 << 18
    # Bandwidth at the working set of the largest vehicle benchmark (x, u and x_next):
    # 65536 vehicles are 7-14 MB, i.e. cache-resident on most CPUs, not DRAM-bound.
    n_mem = max(RK4_WORDS * max(cfg.vehicles), 1 << 16)
    out["bandwidth_working_set_bytes"] = {"float32": 4 * n_mem, "float64": 8 * n_mem}
    compiled = "compiled" in cfg.modes
    default_threads = torch.get_num_threads()
    for dtype_name in cfg.dtypes:
        dtype = getattr(torch, dtype_name)
        x = torch.rand(n_in_cache, dtype=dtype, device=device)
        xm = torch.rand(n_mem, dtype=dtype, device=device)

        def fma_chain(y):
            for _ in range(32):
                y = y * 0.999 + 0.001
                y = y * 1.001 - 0.001
            return y

        trig = lambda y: torch.sin(y) + torch.cos(y)
        copy = lambda y: y + 1.0
        if compiled:
            fma_chain, trig, copy = (_compile(f, device) for f in (fma_chain, trig, copy))
        peak_flops = peak_trig = bw = 0.0
        try:
            for nt in _thread_counts(cfg, device):
                torch.set_num_threads(nt)
                peak_flops = max(
                    peak_flops,
                    128
                    * n_in_cache
                    / best_time(lambda: fma_chain(x), device, cfg.min_time, cfg.repeats),
                )
                peak_trig = max(
                    peak_trig,
                    2 * n_in_cache / best_time(lambda: trig(x), device, cfg.min_time, cfg.repeats),
                )
                bw = max(
                    bw,
                    2
                    * xm.element_size()
                    * n_mem
                    / best_time(lambda: copy(xm), device, cfg.min_time, cfg.repeats),
                )
        finally:
            torch.set_num_threads(default_threads)
        t_compute = RK4_FLOPS / peak_flops + RK4_TRIG / peak_trig
        t_memory = out["bytes_per_vehicle_step"][dtype_name] / bw
        roof = 1.0 / max(t_compute, t_memory)
        measured = [
            r["vehicle_steps_per_s"]
            for r in report.get("results", [])
            if r["dtype"] == dtype_name
            and r["device"] == device
            and r["vehicles"] == max(cfg.vehicles)
        ]
        best = max(measured) if measured else None
        out[dtype_name] = {
            "peak_fma_flops_per_s": peak_flops,
            "peak_sin_cos_per_s": peak_trig,
            "bandwidth_bytes_per_s": bw,
            "compute_s_per_vehicle_step": t_compute,
            "memory_s_per_vehicle_step": t_memory,
            "roof_vehicle_steps_per_s": roof,
            "bound": "compute" if t_compute >= t_memory else "memory",
            "best_measured_vehicle_steps_per_s": best,
            "fraction_of_roof": None if best is None else best / roof,
            "kernels": "compiled" if compiled else "eager",
        }
    return {"roofline": out}


def bench_learner_section(cfg: BenchConfig, report: dict) -> dict:
    """Position-channel policy iteration for 4 and for 1024 followers at once, least squares
    and the gradient learner (Adam), wall time per iteration and to convergence (targets on this CPU:
    4 followers <= 0.5 s, 1024 followers <= 10 s)."""
    from torchcontain.experiments.learner_bench import bench_learner

    out = []
    sizes = (4, 64) if cfg.quick else (4, 1024)
    for device in cfg.devices:
        # float64 only: the attitude-scale problems need it (float32 is rank deficient there).
        out.append(bench_learner(device=device, dtype=torch.float64, n_followers=sizes))
    targets = {}
    for r in out:
        for e in r["results"]:
            limit = 0.5 if e["n_followers"] <= 4 else 10.0
            targets[f"{r['device']}_{e['solver']}_{e['n_followers']}_to_convergence_s"] = e[
                "to_convergence_s"
            ]
            targets[f"{r['device']}_{e['solver']}_{e['n_followers']}_target_met"] = (
                e["to_convergence_s"] <= limit
            )
    return {"learner": out, "learner_targets": targets}


#: Evaluation step and flight of the paper's claims (``sim.dt``, ``sim.duration`` defaults).
FLIGHT_DT, FLIGHT_S = 5e-3, 20.0


def closed_loop_record(
    checkpoint: str,
    worlds: int,
    dtype: str,
    mode: str,
    device: str,
    flown_s: float = FLIGHT_S,
    threads: int | None = None,
) -> dict:
    """Time the learned cascade of ``checkpoint`` flying ``worlds`` copies of the paper's team.

    Flies what ``train.evaluate`` flies (the checkpoint's policies and its estimated ``b_p``,
    ``make_cascade`` with the config's limits and reference scheme, the config's integrator
    at ``FLIGHT_DT``), as it flies it: one rollout from ``t = 0``, the start-up and its Radau
    halvings included, recorded every ``sim.record_every`` steps with the signals
    :func:`~torchcontain.experiments.evaluation.fly` reads (its per-world scoring aside).
    ``flown_s`` [s] of the ``FLIGHT_S`` flight are flown; ``flight_wall_s`` is their wall
    time, scaled to the whole flight where ``flown_s < FLIGHT_S`` (``extrapolated``: then an
    upper bound, the start-up's steps being the dearest). A 2-step rollout before it pays any
    compilation (``warmup_s``). ``peak_rss_mb`` is this process's peak resident memory (run
    each record in a fresh process to attribute it, as :func:`bench_closed_loop` does).
    ``threads``: torch's CPU threads, by default the checkpoint config's ``sim.threads``
    (as ``train.evaluate`` sets them; 0 keeps torch's default).
    """
    import resource

    from torchcontain.experiments import (
        initial_state,
        load_trained,
        make_cascade,
        make_simulator,
        paper_scenario,
    )
    from torchcontain.experiments.evaluation import flight_signals

    n_steps = round(flown_s / FLIGHT_DT)
    if n_steps < 1 or abs(n_steps * FLIGHT_DT - flown_s) > 1e-9 * flown_s:
        raise ValueError(f"flown_s: expected a multiple of {FLIGHT_DT} s, got {flown_s!r}")
    _allow_recompiles()
    dt_ = getattr(torch, dtype)
    cfg, pol, b_hat, _ = load_trained(checkpoint, dt_, device)
    threads = cfg.sim.threads if threads is None else threads
    if threads:
        torch.set_num_threads(threads)
    integrator = cfg.sim.integrator
    sc = paper_scenario(dtype=dt_, device=device)
    sim = make_simulator(
        sc, FLIGHT_DT, integrator, compile=(mode == "compiled"),
        **cfg.sim.step_options(),
    )  # fmt: skip
    ctrl = make_cascade(sim, pol["position"], pol["attitude"], cfg.control, b_hat)
    kw = dict(record_every=cfg.sim.record_every, signals=flight_signals(cfg.control))

    def flight(duration):
        t0 = time.perf_counter()
        traj = sim.rollout(initial_state(sim, sc, ctrl, n_worlds=worlds), ctrl, duration, **kw)
        _sync(device)
        return traj, time.perf_counter() - t0

    with torch.no_grad():
        warmup = flight(2 * FLIGHT_DT)[1]
        traj, wall = flight(n_steps * FLIGHT_DT)
    n_f = sc.n_followers
    return {
        "worlds": worlds,
        "dtype": dtype,
        "mode": mode,
        "device": device,
        "integrator": integrator,
        "dt": FLIGHT_DT,
        "flown_s": n_steps * FLIGHT_DT,
        "extrapolated": n_steps < round(FLIGHT_S / FLIGHT_DT),
        "flight_wall_s": wall * FLIGHT_S / (n_steps * FLIGHT_DT),
        "step_ms": 1e3 * wall / n_steps,
        "follower_steps_per_s": worlds * n_f * n_steps / wall,
        "warmup_s": warmup,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "threads": torch.get_num_threads(),
        "finite": bool(torch.isfinite(traj.followers[-1]).all()),
    }


def _record_in_subprocess(kwargs: dict) -> dict:
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(closed_loop_record, (), kwargs)


def closed_loop_flown_s(cfg: BenchConfig, worlds: int) -> float:
    """Seconds of the flight that ``worlds`` fly in the closed-loop section: the whole
    ``FLIGHT_S`` up to ``cfg.closed_loop_world_seconds / worlds``, at least 10 steps, in whole
    steps (quick: 0.1 s)."""
    if cfg.quick:
        return 20 * FLIGHT_DT
    s = min(FLIGHT_S, cfg.closed_loop_world_seconds / worlds)
    return max(10, math.floor(s / FLIGHT_DT + 1e-9)) * FLIGHT_DT


def _flown_worlds(cfg: BenchConfig) -> tuple:
    """The closed-loop section's float64 world counts (quick: the first two)."""
    return cfg.worlds[:2] if cfg.quick else cfg.worlds


def bench_closed_loop(cfg: BenchConfig, report: dict) -> dict:
    """The learned cascade on the paper's team, as users fly it (see :func:`closed_loop_record`):
    float64 eager at every world count, then ``cfg.closed_loop_extra``'s records (quick: eager
    ones only)."""
    records = [(w, "float64", "eager", closed_loop_flown_s(cfg, w)) for w in _flown_worlds(cfg)]
    for w, dtype, mode, flown_s in cfg.closed_loop_extra:
        if mode in cfg.modes:
            records.append((w, dtype, mode, closed_loop_flown_s(cfg, w) if cfg.quick else flown_s))
    res = []
    for device in cfg.devices:
        for w, dtype, mode, flown_s in records:
            kw = dict(checkpoint=cfg.checkpoint, worlds=w, dtype=dtype, mode=mode, device=device,
                      flown_s=flown_s)  # fmt: skip
            res.append(_record_in_subprocess(kw))
    return {"closed_loop": res}


#: The accuracy section's reference: Radau IIA at FLIGHT_DT / 4 with fresh Jacobian blocks at
#: every step, each step's iteration from zero (its own error, measured from the 2.5 ms
#: variant's order, is ~1e-8 m / 1e-7 deg; D27, D46, D47). The variants fly the simulator's
#: defaults.
ACCURACY_REFERENCE = ("radau5", FLIGHT_DT / 4)
ACCURACY_REFERENCE_OPTIONS = {"jacobian_reuse": 1, "extrapolated_iterations": 0}
#: (integrator, step) pairs of the accuracy section, each against the reference.
ACCURACY_VARIANTS = (
    ("radau5", FLIGHT_DT),
    ("radau5", FLIGHT_DT / 2),
    ("ros2w", FLIGHT_DT),
    ("exp2", FLIGHT_DT),
)


def bench_accuracy(cfg: BenchConfig, report: dict) -> dict:
    """Per-sample agreement of a 20 s flight of the released cascade with a small-step
    reference (:data:`ACCURACY_REFERENCE`), and the claims each variant reports (D27).

    Slow (the reference alone is 16000 Radau steps, ~10 min on one CPU core): not in the
    default sections; ``python -m train.bench --sections accuracy``.
    """
    from torchcontain.experiments import fly, load_trained, paper_scenario
    from torchcontain.experiments.evaluation import world_metrics

    c, pol, b_hat, _ = load_trained(cfg.checkpoint)
    duration = 2.0 if cfg.quick else FLIGHT_S
    claims = ("position_error_max_m_after_7s", "attitude_error_max_deg_after_3s")

    def flight(integrator, dt, options=None):
        t0 = time.perf_counter()
        with torch.no_grad():
            tr = fly(
                paper_scenario(),
                pol["position"],
                pol["attitude"],
                c.control,
                b_hat,
                duration,
                dt,
                integrator,
                record_dt=0.01,
                sim_options=options,
            )[0]
        return tr, time.perf_counter() - t0

    ref, wall = flight(*ACCURACY_REFERENCE, ACCURACY_REFERENCE_OPTIONS)
    out = {
        "duration_s": duration,
        "reference": {
            "integrator": ACCURACY_REFERENCE[0],
            "dt": ACCURACY_REFERENCE[1],
            "options": dict(ACCURACY_REFERENCE_OPTIONS),
            "wall_s": wall,
            **{k: world_metrics(ref)[k] for k in claims},
        },
        "variants": [],
    }
    late = ref["t"] >= 3.0
    for integrator, dt in ACCURACY_VARIANTS:
        tr, wall = flight(integrator, dt)
        dp = np.abs(tr["follower_pos"] - ref["follower_pos"]).max(axis=(1, 2))
        da = np.degrees(np.abs(tr["follower_att"] - ref["follower_att"]).max(axis=(1, 2)))
        m = world_metrics(tr)
        out["variants"].append(
            {
                "integrator": integrator,
                "dt": dt,
                "wall_s": wall,
                "position_diff_max_m": float(dp.max()),
                "attitude_diff_max_deg": float(da.max()),
                "position_diff_max_m_after_3s": float(dp[late].max()) if late.any() else math.nan,
                "attitude_diff_max_deg_after_3s": float(da[late].max()) if late.any() else math.nan,
                **{k: m[k] for k in claims},
            }
        )
    return {"accuracy": out}


def bench_startup(cfg: BenchConfig, report: dict) -> dict:
    """Radau's halving checks on randomised start-ups: Monte Carlo worlds 0-15, the first
    1.5 s (quick: worlds 0-3, 0.3 s), against a quarter step
    (:func:`~torchcontain.experiments.startup_accuracy.startup_accuracy`; D29). ~5 min on this
    project's 2-core CPU; ``python -m train.bench --sections startup``."""
    from torchcontain.experiments import load_trained
    from torchcontain.experiments.startup_accuracy import startup_accuracy

    c, pol, b_hat, _ = load_trained(cfg.checkpoint)
    n, duration = (4, 0.3) if cfg.quick else (16, 1.5)
    return {"startup": startup_accuracy(c, pol, b_hat, n_worlds=n, duration=duration)}


def bench_montecarlo(cfg: BenchConfig, report: dict) -> dict:
    """What ``train.montecarlo`` costs, flown as it flies: worlds 0-63 of the default ranges
    (seed 0) under both cascades of the checkpoint, in chunks of 16, for 1 s (quick: 4 worlds
    in chunks of 2, 0.2 s), once in this process on one torch thread, once on every thread,
    and once in :class:`~torchcontain.experiments.cluster.ProcessBackend` processes of one
    thread (one a CPU, at most one a chunk; ``--workers auto``, spawning included). Each
    record: ``wall_s`` and ``flights_per_s``; the last two say whether their rows equal the
    one-thread run's bit for bit (``rows_equal_one_thread``). ``python -m train.bench
    --sections montecarlo`` (~6.5 min on this project's 2-core CPU)."""
    from torchcontain.experiments import load_trained, scenario_from_config
    from torchcontain.experiments.cluster import ProcessBackend, available_cpus
    from torchcontain.experiments.montecarlo import MONTE_CARLO_RANGES, monte_carlo
    from torchcontain.workflow.config import apply_overrides

    c, pol, _, payload = load_trained(cfg.checkpoint)
    c = apply_overrides(c, [], path=MONTE_CARLO_RANGES)
    nominal = scenario_from_config(c.scenario, plant=c.plant)
    n, chunk, duration = (4, 2, 0.2) if cfg.quick else (64, 16, 1.0)
    default_threads = torch.get_num_threads()

    def flight(threads, workers=1):
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        try:
            with ProcessBackend(workers) if workers > 1 else contextlib.nullcontext() as backend:
                res = monte_carlo(c, nominal, pol, payload["estimates"], n, chunk=chunk,
                                  duration=duration, map_chunks=backend and backend.map)  # fmt: skip
        finally:
            torch.set_num_threads(default_threads)
        wall = time.perf_counter() - t0
        return res.rows, {"how": "processes" if workers > 1 else "serial", "threads": threads,
                          "workers": workers, "worlds": n, "chunk": chunk,
                          "duration_s": duration, "wall_s": wall, "flights_per_s": 2 * n / wall}  # fmt: skip

    ref, one = flight(1)
    out = [one]
    for threads, workers in ((default_threads, 1), (1, min(available_cpus(), n // chunk))):
        rows, rec = flight(threads, workers)
        out.append({**rec, "rows_equal_one_thread": _same_rows(rows, ref)})
    return {"montecarlo": out}


def _same_rows(a: list[dict], b: list[dict]) -> bool:
    """Monte Carlo rows equal, NaN equal to NaN."""
    same = lambda x, y: x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))  # noqa: E731
    return len(a) == len(b) and all(
        r.keys() == s.keys() and all(same(r[k], s[k]) for k in r) for r, s in zip(a, b, strict=True)
    )


def bench_radau_step(cfg: BenchConfig, report: dict) -> dict:
    """Where a Radau step of the Monte Carlo's flights spends its time, per device of
    ``--device``: batches of 16, 64, 256 and 1024 worlds (quick: 2 and 4) after 2 s of flight
    (:func:`~torchcontain.experiments.step_profile.radau_step_profile`). ``python -m
    train.bench --sections radau_step`` (~6 min on this project's 2-core CPU)."""
    from torchcontain.experiments import load_trained
    from torchcontain.experiments.step_profile import radau_step_profile

    kw = dict(worlds=(2, 4), warmup_s=0.02, repeats=1) if cfg.quick else {}
    out = []
    for device in cfg.devices:
        c, pol, b_hat, _ = load_trained(cfg.checkpoint, device=device)
        out += radau_step_profile(c, pol, b_hat, **kw)
    return {"radau_step": out}


def bench_env(cfg: BenchConfig, report: dict) -> dict:
    """The Gymnasium environment as an agent flies it: 8 paper worlds, the released attitude
    loop inside, 50 control periods of seeded Gaussian actions (standard deviation 0.2), for
    each attitude reference the env can track (D39). Needs the gym extra."""
    from torchcontain.envs import ContainmentVectorEnv

    out = []
    for ref in ("prefilter", "exact"):
        env = ContainmentVectorEnv(
            8, checkpoint=cfg.checkpoint, episode_s=2.0, attitude_reference=ref
        )
        env.reset(seed=0)
        gen = np.random.default_rng(0)
        t0, ret, ended = time.perf_counter(), np.zeros(8), 0
        for _ in range(50):
            a = np.clip(gen.normal(0.0, 0.2, size=env.action_space.shape), -1, 1)
            a = a.astype(np.float32)
            _, r, term, _, _ = env.step(a)
            ret, ended = ret + r, ended + int(term.sum())
        wall = time.perf_counter() - t0
        out.append({"attitude_reference": ref, "worlds": 8, "control_periods": 50,
                    "wall_s": wall, "env_steps_per_s": 8 * 50 / wall,
                    "mean_return": float(ret.mean()), "terminated": ended})  # fmt: skip
    return {"env": out}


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


def check_sections(sections) -> None:
    """Raise ``ValueError`` naming any of ``sections`` that is not a section's name."""
    known = [n for n, _ in SECTIONS] + list(OPT_IN_SECTIONS)
    unknown = [s for s in sections if s not in known]
    if unknown:
        raise ValueError(
            f"sections: unknown {', '.join(map(repr, unknown))}; expected some of "
            f"{', '.join(known)}"
        )


#: Peak memory [bytes] a vehicle adds to the ``vehicles`` section: peaks of 1.16e9 and 4.31e9
#: bytes at 1e6 and 4e6 vehicles (``python -m train.bench --sections vehicles --vehicles N
#: --quick``, ``/usr/bin/time``) make 1.05e3, rounded up.
VEHICLE_BYTES = 1.1e3
#: Peak memory [bytes] a world adds to a ``closed_loop`` record at least (the start-up's
#: Jacobian blocks and Newton systems; a longer flight's recording adds to it): 16384 worlds'
#: 0.125 s record peaked at 4.64e9 bytes against one world's 0.36e9 (at 7c3fc2b): 2.6e5.
CLOSED_LOOP_WORLD_BYTES = 2.6e5


def check_memory(cfg: BenchConfig, available_bytes: int | None) -> None:
    """Raise ``ValueError`` where the largest ``vehicles`` or ``worlds`` count of the chosen
    sections needs more than ``available_bytes`` (None: no check), by :data:`VEHICLE_BYTES`
    and :data:`CLOSED_LOOP_WORLD_BYTES`."""
    if available_bytes is None:
        return
    chosen = cfg.sections or [n for n, _ in SECTIONS]
    sizes = [
        ("vehicles", "vehicles", cfg.vehicles, VEHICLE_BYTES),
        ("closed_loop", "worlds", _flown_worlds(cfg), CLOSED_LOOP_WORLD_BYTES),
    ]
    for section, name, counts, per in sizes:
        n = max(counts, default=0)
        if section in chosen and n * per > available_bytes:
            raise ValueError(
                f"{name}: {n:.3g} {name} need ~{n * per / 1e9:.3g} GB in the {section} section, "
                f"more than the {available_bytes / 1e9:.3g} GB available"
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
    """Headline ratios: best torch figure at the largest size against the baselines and target."""
    out = {}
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
