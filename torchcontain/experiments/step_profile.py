"""Where a Radau step of the Monte Carlo's flights spends its time (a benchmark, not a test;
``python -m train.bench --sections radau_step``).

The Monte Carlo's wall time is its Radau steps (README, "Wall time"). For batches of ``W``
randomised worlds (worlds ``0 .. W - 1`` of the default ranges, seed 0, the checkpoint's learned
cascade), after ``warmup_s`` of flight, :func:`radau_step_profile` measures

* the step: milliseconds per step and microseconds per world-step (the best of ``repeats``
  runs of ``steps`` consecutive steps, halvings included where the flight needs them), and the
  PyTorch operator calls of one step;
* every evaluation of the closed-loop rates the steps make (``TeamSimulator._derivative``,
  timed where the steps call it), by its batch of rows: ``(13 + n_c) W`` for the
  finite-difference Jacobian blocks (D27), at one step in ``sim.jacobian_reuse`` (D46), ``3 W``
  for each Newton iteration (the three stages stacked), ``4 W`` for the first at the other steps
  (the step's start stacked on them: the error estimate's rates there), fewer for the worlds
  that iterate on or halve their step (D29): calls a step,
  milliseconds a call, microseconds a row and operator calls a call.

Where the time per world-step stops falling as ``W`` grows, a step is bound by its arithmetic,
not by the cost of issuing its operators, and larger chunks no longer help.
"""

from __future__ import annotations

import math
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from torchcontain.experiments import builders
from torchcontain.experiments.bench.timing import _sync, torch_threads
from torchcontain.experiments.montecarlo import MONTE_CARLO_RANGES
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import scenario_from_config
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


def _best_s(fn, repeats: int, device: str) -> float:
    """Seconds of the fastest of ``repeats`` calls. Not :func:`.bench.best_time`: its untimed
    calls would fly the flight on past the steps the profile means."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best


def radau_step_profile(
    cfg,
    policies,
    b_p_hat,
    worlds=(16, 64, 256, 1024),
    warmup_s: float = 2.0,
    steps: int | None = None,
    repeats: int = 3,
    threads: int | None = 1,
) -> list[dict]:
    """Profile the Radau step of ``W`` Monte Carlo worlds for each ``W`` in ``worlds``.

    ``cfg`` is the checkpoint's config (its ``sim.dt`` and ``control``), flown with the default
    Monte Carlo ranges laid over it as ``train.montecarlo`` flies it; ``policies`` and
    ``b_p_hat`` as :func:`~torchcontain.experiments.load_trained` gives them, on the device to
    profile. ``warmup_s`` [s] of flight precede the timed ``steps`` (the best of ``repeats``).
    ``steps`` defaults to ``sim.jacobian_reuse``, one renewal period of the Jacobian blocks
    (D46): any that many consecutive steps hold one renewal; after a warm-up of whole periods
    the one step counted for its operators after them renews too.
    ``threads``: torch's CPU threads meanwhile (default 1, as each ``train.montecarlo``
    worker process flies; None: as they are), restored afterwards.

    Returns
    -------
    list of dict
        One a batch: ``worlds``, ``n_c``, ``dt`` [s], ``warmup_s`` [s], ``steps``, ``threads``,
        ``device``, ``step_ms``, ``world_step_us``, ``step_operator_calls`` (of one step),
        ``rates_share_of_step`` (the rates' part of the time of the steps that timed them) and
        ``rates``: one dict a batch of rows the steps evaluated the rates on, with ``rows``,
        ``calls_a_step``, ``ms`` (a call), ``us_per_row`` and ``operator_calls`` (a call, in one
        more step, counted; None where that step made no call of these rows).
    """
    if cfg.sim.integrator != "radau5":
        raise ValueError(
            f"radau_step_profile: needs sim.integrator radau5, got {cfg.sim.integrator!r}"
        )
    cfg = apply_overrides(cfg, [], path=MONTE_CARLO_RANGES)
    nominal = scenario_from_config(cfg.scenario, device=b_p_hat.device, plant=cfg.plant)
    n_warm = round(warmup_s / cfg.sim.dt)
    steps = cfg.sim.jacobian_reuse if steps is None else steps
    with torch_threads(threads), torch.no_grad():
        return [
            _profile_batch(cfg, nominal, policies, b_p_hat, W, n_warm, steps, repeats)
            for W in worlds
        ]


def _profile_batch(cfg, nominal, policies, b_p_hat, W, n_warm, steps, repeats) -> dict:
    """One batch of ``W`` worlds: see :func:`radau_step_profile`."""
    scenario = draw_worlds(nominal, cfg.scenario.ranges, W, seed=0)
    dt = cfg.sim.dt
    sim = builders.make_simulator(scenario, dt, cfg.sim.integrator, **cfg.sim.step_options())
    cascade = builders.make_cascade(
        sim, policies["position"], policies["attitude"], cfg.control, b_p_hat
    )
    ctrl = builders.plant_controller(scenario, cascade)
    # One flight from the warm-up on: its steps reuse Jacobians as a rollout's do (D46),
    # on the flight's own schedule, not anew at each timed call.
    with sim._radau_flight():
        state = builders.initial_state(sim, scenario, ctrl, n_worlds=W)
        flight = {"state": sim.advance(0.0, state, ctrl, n_warm), "k": n_warm}

        def advance(n):  # the next n steps of the flight
            flight["state"] = sim.advance(flight["k"] * dt, flight["state"], ctrl, n)
            flight["k"] += n

        device = str(sim.device)
        step_s = _best_s(lambda: advance(steps), repeats, device) / steps
        # The rates as the steps evaluate them: the simulator's own calls, timed where they are
        # made (an instance attribute shadows the method of this one simulator).
        log, counter = {}, []  # log: rows -> [calls, seconds, operator calls]
        inner = sim._derivative

        def timed(t, X, *args, **kwargs):
            _sync(device)
            c0, t0 = counter[0].calls if counter else 0, time.perf_counter()
            out = inner(t, X, *args, **kwargs)
            _sync(device)
            entry = log.setdefault(X.shape[0], [0, 0.0, 0])
            entry[0] += 1
            entry[1] += time.perf_counter() - t0
            entry[2] += counter[0].calls - c0 if counter else 0
            return out

        sim._derivative = timed
        t0 = time.perf_counter()
        advance(steps)
        timed_s = (time.perf_counter() - t0) / steps  # these steps, with the rates timed
        timed_log, log = log, {}
        with _OperatorCount() as count:
            counter.append(count)
            advance(1)
        del sim._derivative
    rates = [
        {"rows": rows, "calls_a_step": n / steps, "ms": 1e3 * sec / n,
         "us_per_row": 1e6 * sec / (n * rows),
         "operator_calls": log[rows][2] // log[rows][0] if rows in log else None}
        for rows, (n, sec, _) in sorted(timed_log.items())
    ]  # fmt: skip
    rates_s = sum(sec for n, sec, _ in timed_log.values()) / steps
    return {"worlds": W, "n_c": flight["state"].ctrl.shape[-1], "dt": dt,
            "warmup_s": n_warm * dt, "steps": steps, "threads": torch.get_num_threads(),
            "device": device, "step_ms": 1e3 * step_s, "world_step_us": 1e6 * step_s / W,
            "step_operator_calls": count.calls, "rates_share_of_step": rates_s / timed_s,
            "rates": rates}  # fmt: skip
