"""The bare-kernel sections: the follower model alone (``vehicles``), a stand-in team
(``paper_team``, ``teams``), numpy and scipy (``baselines``) and the machine's peak
(``roofline``): the roof beside what users run."""
# ruff: noqa: B023  -- the timed lambdas are called within their own loop iteration.

from __future__ import annotations

import time

import numpy as np
import torch

from torchcontain import paper
from torchcontain.experiments.bench.timing import (
    DT,
    BenchConfig,
    _compile,
    _thread_counts,
    best_time,
)
from torchcontain.sim.disturbances import PaperDisturbance
from torchcontain.sim.dynamics import follower_coefficients, follower_rk4_step
from torchcontain.sim.params import GRAVITY, QuadrotorParams
from torchcontain.sim.simulator import TeamSimulator, TeamState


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
