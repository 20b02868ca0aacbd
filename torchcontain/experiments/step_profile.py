"""Where a Radau step of the Monte Carlo's flights spends its time (a benchmark, not a test;
``python -m train.bench --sections radau_step``).

The Monte Carlo's wall time is its Radau steps (README, "Wall time"). For batches of ``W``
randomised worlds (worlds ``0 .. W - 1`` of the default ranges, seed 0, the checkpoint's learned
cascade), after ``warmup_s`` of flight, :func:`radau_step_profile` measures

* the step: milliseconds per step and microseconds per world-step (the best of ``repeats``
  runs of ``steps`` consecutive steps, halvings included where the flight needs them), and the
  PyTorch operator calls of one step;
* one evaluation of the followers' closed-loop rates at each batch a step evaluates: ``W``
  worlds (the error estimate's refinement), ``3 W`` (a Newton iteration: the three stages
  stacked) and ``(13 + n_c) W`` (the finite-difference Jacobian blocks, D27): milliseconds,
  operator calls and microseconds per row.

Where the time per world-step stops falling as ``W`` grows, a step is bound by its arithmetic,
not by the cost of issuing its operators, and larger chunks no longer help.
"""

from __future__ import annotations

import math
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from torchcontain.experiments import builders
from torchcontain.experiments.montecarlo import MONTE_CARLO_RANGES
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.sim.state import shared_exogenous
from torchcontain.workflow.config import apply_overrides

__all__ = ["radau_step_profile"]


class _OperatorCount(TorchDispatchMode):
    """Counts the ATen operator calls made inside it (views and copies included)."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.calls += 1
        return func(*args, **(kwargs or {}))


def _best_s(fn, repeats: int, device: torch.device) -> float:
    """Seconds of the fastest of ``repeats`` calls (the machine may be shared)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return best


def radau_step_profile(
    cfg,
    policies,
    b_p_hat,
    worlds=(16, 64, 256, 1024),
    warmup_s: float = 2.0,
    steps: int = 8,
    repeats: int = 3,
    threads: int | None = 1,
) -> list[dict]:
    """Profile the Radau step of ``W`` Monte Carlo worlds for each ``W`` in ``worlds``.

    ``cfg`` is the checkpoint's config (its ``sim.dt`` and ``control``), flown with the default
    Monte Carlo ranges laid over it as ``train.montecarlo`` flies it; ``policies`` and
    ``b_p_hat`` as :func:`~torchcontain.experiments.load_trained` gives them, on the device to
    profile. ``warmup_s`` [s] of flight precede the timed ``steps`` (the best of ``repeats``);
    ``threads``: torch's CPU threads meanwhile (default 1, as each ``train.montecarlo``
    worker process flies; None: as they are), restored afterwards.

    Returns
    -------
    list of dict
        One a batch: ``worlds``, ``n_c``, ``dt`` [s], ``warmup_s`` [s], ``steps``, ``threads``,
        ``device``, ``step_ms``, ``world_step_us``, ``step_operator_calls`` and ``rates``: one
        dict each for ``copies`` 1, 3 and ``13 + n_c`` with ``rows`` (``copies * W``), ``ms``,
        ``operator_calls`` and ``us_per_row``.
    """
    if cfg.sim.integrator != "radau5":
        raise ValueError(
            f"radau_step_profile: needs sim.integrator radau5, got {cfg.sim.integrator!r}"
        )
    cfg = apply_overrides(cfg, [], path=MONTE_CARLO_RANGES)
    nominal = scenario_from_config(cfg.scenario, device=b_p_hat.device, plant=cfg.plant)
    n_warm = round(warmup_s / cfg.sim.dt)
    before = torch.get_num_threads()
    try:
        if threads is not None:
            torch.set_num_threads(threads)
        with torch.no_grad():
            return [
                _profile_batch(cfg, nominal, policies, b_p_hat, W, n_warm, steps, repeats)
                for W in worlds
            ]
    finally:
        torch.set_num_threads(before)


def _profile_batch(cfg, nominal, policies, b_p_hat, W, n_warm, steps, repeats) -> dict:
    scenario = draw_worlds(nominal, cfg.scenario.ranges, W, seed=0)
    dt = cfg.sim.dt
    sim = builders.make_simulator(scenario, dt, cfg.sim.integrator)
    cascade = builders.make_cascade(
        sim, policies["position"], policies["attitude"], cfg.control, b_p_hat
    )
    ctrl = builders.plant_controller(scenario, cascade)
    state = builders.initial_state(sim, scenario, ctrl, n_worlds=W)
    flight = {"state": sim.advance(0.0, state, ctrl, n_warm), "k": n_warm}

    def advance(n):  # the next n steps of the flight
        flight["state"] = sim.advance(flight["k"] * dt, flight["state"], ctrl, n)
        flight["k"] += n

    step_s = _best_s(lambda: advance(steps), repeats, sim.device) / steps
    with _OperatorCount() as count:
        advance(1)
    x, n_c = flight["state"].pack(), flight["state"].ctrl.shape[-1]
    t = torch.tensor(flight["k"] * dt, dtype=x.dtype, device=x.device)
    rates = [_rates_cost(sim, ctrl, t, x, n_c, k, max(repeats, 3)) for k in (1, 3, 13 + n_c)]
    return {"worlds": W, "n_c": n_c, "dt": dt, "warmup_s": n_warm * dt, "steps": steps,
            "threads": torch.get_num_threads(), "device": str(sim.device),
            "step_ms": 1e3 * step_s, "world_step_us": 1e6 * step_s / W,
            "step_operator_calls": count.calls, "rates": rates}  # fmt: skip


def _rates_cost(sim, ctrl, t, x, n_c: int, copies: int, repeats: int) -> dict:
    """One evaluation of the followers' rates on ``copies`` copies of the batch ``x``, as a
    step evaluates them: their own rates only, what the leaders and observers alone determine
    computed on one copy (``shared_exogenous``)."""
    X = x.repeat(copies, 1)

    def evaluate():
        with shared_exogenous(repeats=copies):
            sim._derivative(t, X, ctrl, n_c, exogenous=False)

    evaluate()
    s = _best_s(evaluate, repeats, sim.device)
    with _OperatorCount() as count:
        evaluate()
    return {"copies": copies, "rows": copies * x.shape[0], "ms": 1e3 * s,
            "operator_calls": count.calls, "us_per_row": 1e6 * s / X.shape[0]}  # fmt: skip
