"""Benchmark of the learner: the paper's position channel learned by many followers at once.

:func:`bench_learner` records data of system (i) (the position error channel, double
integrator per axis, ``b_p = I``; ``Q = 17 I6``, ``R = 2 I3``, ``gamma2 = 4``, ``alpha = 0.04``)
for ``n`` independent followers, then times Algorithm 1 with both solvers, batched over the
followers. Data recording is timed separately (it is the simulator's job, not the learner's).
"""

from __future__ import annotations

import dataclasses
import time

import torch

from torchcontain.control.game import solve_game_are
from torchcontain.control.linear import position_channel, record
from torchcontain.irl.approximators import LinearApproximator
from torchcontain.irl.bases import PolynomialFeatures
from torchcontain.irl.buffer import IntervalBuffer
from torchcontain.irl.gradient import Gradient
from torchcontain.irl.policy_iteration import PolicyIteration
from torchcontain.irl.solvers import LeastSquares

__all__ = ["bench_learner"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _optim_first_use_s() -> float:
    """Wall time of the process's first ``torch.optim`` optimizer: its constructor imports
    ``torch._dynamo`` once (measured ~1.1 s here). Paid before the timed runs, reported apart,
    so that the first timed size does not carry it (0 if it was already paid)."""
    t0 = time.perf_counter()
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    return time.perf_counter() - t0


def bench_learner(
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float64,
    n_followers: tuple[int, ...] = (4, 1024),
    n_intervals: int = 100,
    dt: float = 2e-3,
    delta_T: float = 0.06,
    max_iter: int = 20,
    seed: int = 0,
    adam: Gradient | None = None,
) -> dict:
    """Wall time of policy iteration for ``n`` followers learning the position channel at once.

    Parameters
    ----------
    device, dtype
        Where and in which precision everything runs.
    n_followers : tuple of int
        Batch sizes to time (default: the paper's 4 followers, and 1024).
    n_intervals : int
        Intervals of ``delta_T`` per follower (independent short episodes from random initial
        states, exploration on ``u`` and on ``Delta``).
    dt : float
        Sample step of the recorded data [s] (``delta_T / dt`` even).
    max_iter : int
        Iteration cap of each run.
    adam : Gradient, optional
        Gradient-learner settings (default ``Gradient()``: Adam, whitened).

    Returns
    -------
    dict
        ``{"system", "device", "dtype", "threads", "dt", "delta_T", "n_intervals",
        "optim_first_use_s", "results": [...]}``
        with one entry per (n_followers, solver): ``record_s`` (data, not the learner),
        ``setup_s`` (building the learner: normalisation, moments), ``run_s`` (policy iteration
        to convergence), ``to_convergence_s = setup_s + run_s``, ``per_iteration_s`` (mean),
        ``iterations``, ``converged``, and the worst follower's relative Frobenius errors
        ``rel_error_P``, ``rel_error_K`` against the game ARE.
    """
    device = torch.device(device)
    system = dataclasses.replace(position_channel(), dt=dt)
    sol = solve_game_are(
        system.A,
        system.B,
        system.D,
        system.Q,
        system.R,
        system.gamma2,
        system.alpha,
        dtype=dtype,
        device=device,
    )
    n, m, q = system.dims
    adam = Gradient() if adam is None else adam
    solvers = {"lstsq": (LeastSquares(), 1e-6, 1e-6), "adam": (adam, 1e-6, 1e-6)}
    out = {
        "system": "position channel (i): double integrator per axis, b_p = I, Q = 17 I6, R = 2 I3, "
        "gamma2 = 4, alpha = 0.04",
        "device": str(device),
        "dtype": str(dtype).replace("torch.", ""),
        "threads": torch.get_num_threads(),
        "dt": dt,
        "delta_T": delta_T,
        "n_intervals": n_intervals,
        "optim_first_use_s": _optim_first_use_s(),
        "results": [],
    }
    for nf in n_followers:
        gen = torch.Generator(device=device).manual_seed(seed)
        _sync(device)
        t0 = time.perf_counter()
        traj = record(
            system,
            nf,
            episodes=n_intervals,
            intervals_per_episode=1,
            delta_T=delta_T,
            n_terms=4,
            generator=gen,
            dtype=dtype,
            device=device,
        )
        buf = IntervalBuffer(dt, delta_T)
        buf.append(traj.x, traj.u, traj.Delta)
        _sync(device)
        record_s = time.perf_counter() - t0
        del traj
        for name, (solver, eps_u, eps_d) in solvers.items():
            kw = dict(dtype=dtype, device=device)
            value = LinearApproximator(PolynomialFeatures(n), 1, nf, **kw)
            actor = LinearApproximator(
                PolynomialFeatures(n, quadratic=False, linear=True), m, nf, **kw
            )
            dist = LinearApproximator(
                PolynomialFeatures(n, quadratic=False, linear=True), q, nf, **kw
            )
            _sync(device)
            t0 = time.perf_counter()
            pi = PolicyIteration(
                buf,
                value,
                actor,
                dist,
                Q=system.Q,
                R=system.R,
                gamma2=system.gamma2,
                alpha=system.alpha,
                initial_policy=system.behaviour_gain.to(**kw),
                solver=solver,
                eps_u=eps_u,
                eps_delta=eps_d,
                seed=seed,
            )
            _sync(device)
            t1 = time.perf_counter()
            res = pi.run(max_iter)
            _sync(device)
            t2 = time.perf_counter()
            s = pi.solution()
            eP = ((s["P"] - sol.P).flatten(1).norm(dim=1) / sol.P.norm()).max()
            eK = ((s["K"] - sol.K).flatten(1).norm(dim=1) / sol.K.norm()).max()
            out["results"].append(
                {
                    "n_followers": nf,
                    "solver": name,
                    "record_s": record_s,
                    "setup_s": t1 - t0,
                    "run_s": t2 - t1,
                    "to_convergence_s": t2 - t0,
                    "per_iteration_s": (t2 - t1) / max(res.iterations, 1),
                    "iterations": res.iterations,
                    "converged": res.converged,
                    "rel_error_P": float(eP),
                    "rel_error_K": float(eK),
                }
            )
            del pi, value, actor, dist
        del buf
    return out
