"""The LQ verification experiments: learn systems (i)-(iii) and compare with the game ARE.

Library side of ``python -m train.lq`` and of the acceptance tests. For each system of
:mod:`torchcontain.control.linear` a :class:`LQSetup` fixes how data are recorded, which initial
admissible policy each solver starts from, the tolerances and the iteration cap;
:func:`learn_lq` runs one (system, solver) pair and :func:`lq_report` all of them, in the JSON
layout of ``train.lq``.

Initial policies (``LQSetup.initial``), all admissible and none from the true model:

* ``"behaviour"`` -- the behaviour gain that recorded the data (model-free).
* ``"identified"`` -- the game-ARE gain of a linear model identified from the same data
  (:func:`~torchcontain.irl.initial.initial_gain_from_data`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import torch

from torchcontain.control.game import solve_game_are
from torchcontain.control.linear import (
    LQSystem,
    attitude_channel,
    f16_short_period,
    position_channel,
    record,
)
from torchcontain.irl.approximators import LinearApproximator
from torchcontain.irl.bases import PolynomialFeatures
from torchcontain.irl.buffer import IntervalBuffer
from torchcontain.irl.gradient import Gradient
from torchcontain.irl.initial import initial_gain_from_data
from torchcontain.irl.policy_iteration import PIResult, PolicyIteration
from torchcontain.irl.solvers import LeastSquares

__all__ = ["LQSetup", "SolverSetup", "learn_lq", "lq_report", "lq_setups", "record_buffer"]


@dataclass
class SolverSetup:
    """How one solver is run on one system."""

    solver: LeastSquares | Gradient
    initial: str = "behaviour"
    eps_u: float = 1e-8
    eps_delta: float = 1e-8
    max_iter: int = 8


@dataclass
class LQSetup:
    """A system with its data recipe and the solver setups used for it."""

    system: LQSystem
    episodes: int = 300
    intervals_per_episode: int = 1
    delta_T: float = 0.06
    solvers: dict[str, SolverSetup] = field(default_factory=dict)


def lq_setups() -> dict[str, LQSetup]:
    """The three verification systems of the learner.

    Both solvers start from the behaviour policy with the same tolerances. (ii), the attitude
    channel, then needs 24 iterations (the Kleinman overshoot-and-halve phase from a gain 3e-4
    times the optimum, whose equations have condition numbers up to 3.1e11,
    ``condition_number_max``: the gradient learner's whitening is what lets it through, D28).
    Its ``eps_delta`` is looser because the worst-case attitude disturbance is ~1e-6 of the
    recorded one (its changes are noise).
    """
    return {
        "position": LQSetup(
            position_channel(),
            solvers={
                "lstsq": SolverSetup(LeastSquares(), "behaviour", 1e-8, 1e-8, 8),
                "adam": SolverSetup(Gradient(), "behaviour", 1e-8, 1e-8, 8),
            },
        ),
        "attitude": LQSetup(
            attitude_channel(),
            solvers={
                "lstsq": SolverSetup(LeastSquares(), "behaviour", 1e-8, 1e-6, 30),
                "lstsq_identified_start": SolverSetup(LeastSquares(), "identified", 1e-8, 1e-6, 30),
                "adam": SolverSetup(Gradient(), "behaviour", 1e-8, 1e-6, 30),
            },
        ),
        "f16": LQSetup(
            f16_short_period(),
            solvers={
                "lstsq": SolverSetup(LeastSquares(), "behaviour", 1e-8, 1e-8, 8),
                "adam": SolverSetup(Gradient(), "behaviour", 1e-8, 1e-8, 8),
            },
        ),
    }


def record_buffer(
    setup: LQSetup,
    n_learners: int = 1,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> tuple[IntervalBuffer, float]:
    """Record the setup's data for ``n_learners`` learners; returns (buffer, wall time [s])."""
    t0 = time.perf_counter()
    gen = torch.Generator(device=device).manual_seed(seed)
    traj = record(
        setup.system,
        n_learners,
        setup.episodes,
        setup.intervals_per_episode,
        setup.delta_T,
        generator=gen,
        dtype=dtype,
        device=device,
    )
    buf = IntervalBuffer(setup.system.dt, setup.delta_T)
    buf.append(traj.x, traj.u, traj.Delta)
    return buf, time.perf_counter() - t0


def _initial_gain(setup: LQSetup, how: str, buf: IntervalBuffer) -> torch.Tensor:
    S = setup.system
    Z = buf.data().Z
    if how == "behaviour":
        return S.behaviour_gain.to(dtype=Z.dtype, device=Z.device)
    if how == "identified":
        return initial_gain_from_data(buf, S.Q.to(Z.dtype), S.R.to(Z.dtype), S.gamma2, S.alpha)
    raise ValueError(f"initial: expected 'behaviour' or 'identified', got {how!r}")


def learn_lq(
    setup: LQSetup, solver: str, buf: IntervalBuffer, seed: int = 0
) -> tuple[PolicyIteration, PIResult, float]:
    """Run Algorithm 1 with ``setup.solvers[solver]`` on ``buf``: (learner, result, wall [s]).

    The wall time covers choosing the initial policy, building the learner and iterating.
    """
    S = setup.system
    ss = setup.solvers[solver]
    Z = buf.data().Z
    B, kw = Z.shape[0], dict(dtype=Z.dtype, device=Z.device)
    n, m, q = S.dims
    t0 = time.perf_counter()
    K0 = _initial_gain(setup, ss.initial, buf)
    value = LinearApproximator(PolynomialFeatures(n), 1, B, **kw)
    actor = LinearApproximator(PolynomialFeatures(n, quadratic=False, linear=True), m, B, **kw)
    dist = LinearApproximator(PolynomialFeatures(n, quadratic=False, linear=True), q, B, **kw)
    pi = PolicyIteration(
        buf,
        value,
        actor,
        dist,
        Q=S.Q.to(**kw),
        R=S.R.to(**kw),
        gamma2=S.gamma2,
        alpha=S.alpha,
        initial_policy=K0,
        solver=dataclasses.replace(ss.solver),
        eps_u=ss.eps_u,
        eps_delta=ss.eps_delta,
        seed=seed,
    )
    res = pi.run(ss.max_iter)
    return pi, res, time.perf_counter() - t0


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def lq_report(
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    systems: tuple[str, ...] | None = None,
) -> dict:
    """All systems, all solvers: the JSON document of ``train.lq`` (matrices as nested lists).

    ``{"systems": [{"name", "A", "B", "D", "Q", "R", "gamma2", "alpha", "P_star", "K_star",
    "record_s", "results": {solver: {"P", "K", "rel_error_P", "rel_error_K", "rel_error_L",
    "iterations", "converged", "condition_number", "condition_number_max", "initial_policy",
    "wall_s"}}}]}``; ``P`` and ``K`` in the coordinates of ``A`` with ``u = K x``;
    ``condition_number`` is the last iteration's (of the columns of (18)),
    ``condition_number_max`` the largest over the iterations.
    """
    out = {"seed": seed, "dtype": str(dtype).replace("torch.", ""), "systems": []}
    for name, setup in lq_setups().items():
        if systems is not None and name not in systems:
            continue
        S = setup.system
        sol = solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)
        buf, rec_s = record_buffer(setup, 1, seed, dtype, device)
        entry = {
            "name": name,
            "A": S.A.tolist(),
            "B": S.B.tolist(),
            "D": S.D.tolist(),
            "Q": S.Q.tolist(),
            "R": S.R.tolist(),
            "gamma2": S.gamma2,
            "alpha": S.alpha,
            "P_star": sol.P.tolist(),
            "K_star": sol.K.tolist(),
            "record_s": rec_s,
            "results": {},
        }
        for solver in setup.solvers:
            pi, res, wall = learn_lq(setup, solver, buf, seed)
            s = {k: v[0].detach().to(torch.float64).cpu() for k, v in pi.solution().items()}
            entry["results"][solver] = {
                "P": s["P"].tolist(),
                "K": s["K"].tolist(),
                "rel_error_P": _rel(s["P"], sol.P),
                "rel_error_K": _rel(s["K"], sol.K),
                "rel_error_L": _rel(s["L"], sol.L),
                "iterations": res.iterations,
                "converged": res.converged,
                "condition_number": res.last.condition_number if res.last else float("nan"),
                "condition_number_max": max(
                    (r.condition_number for r in res.reports), default=float("nan")
                ),
                "initial_policy": setup.solvers[solver].initial,
                "wall_s": wall,
            }
        out["systems"].append(entry)
    return out
