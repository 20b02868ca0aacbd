"""Radau's accuracy on randomised start-ups (the bench's opt-in ``startup`` section, D29).

The Monte Carlo's first seconds are where Radau halves its steps: followers up to 10 m off
the paper's starts turn hard while the observers converge. :func:`startup_accuracy` flies
worlds of the default Monte Carlo ranges (``configs/montecarlo.yaml``, seed 0) under a
checkpoint's learned cascade, once with Radau at a quarter of the checkpoint's evaluation
step ``sim.dt`` (the reference) and once per variant of :data:`STARTUP_VARIANTS` (a step and
the simulator options that select a halving check), and reports each variant's largest
difference from the reference at any 10 ms sample, its worst world and its wall time.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from torchcontain.experiments.evaluation import fly
from torchcontain.experiments.montecarlo import MONTE_CARLO_RANGES
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.workflow.config import apply_overrides

#: (name, step as a fraction of ``sim.dt``, simulator options): D29's halving checks, D46's
#: reused Jacobians and D47's extrapolated starting values.
STARTUP_VARIANTS = (
    ("default", 1.0, {}),
    ("default at half the step", 0.5, {}),
    ("estimate at 1e-6", 1.0, {"local_tol": 1e-6}),
    ("iterations on, no estimate", 1.0, {"local_tol": None}),
    ("convergence check only", 1.0, {"max_newton_iterations": 1, "local_tol": None}),
    ("fresh Jacobians every step", 1.0, {"jacobian_reuse": 1}),
    ("Newton from zero every step", 1.0, {"extrapolated_iterations": 0}),
)


def startup_accuracy(
    cfg,
    policies,
    b_p_hat,
    n_worlds: int = 16,
    duration: float = 1.5,
    variants=STARTUP_VARIANTS,
    first: int = 0,
) -> dict:
    """Fly the first ``duration`` seconds [s] of Monte Carlo worlds ``first`` to
    ``first + n_worlds - 1`` (one batch, the learned cascade of ``policies`` under the
    checkpoint's config ``cfg``) under each of ``variants`` (default :data:`STARTUP_VARIANTS`)
    and the reference (Radau at ``cfg.sim.dt / 4``, fresh Jacobians and iterations from zero at
    every step).

    Returns
    -------
    dict
        ``first``, ``worlds``, ``duration_s``, ``reference`` (``dt``, ``wall_s``) and
        ``variants``: one dict each with ``name``, ``dt`` [s], ``options``, ``wall_s``,
        ``position_diff_max_m`` [m] and ``attitude_diff_max_deg`` [deg] (largest over worlds,
        followers, axes and samples), ``worst_world_position`` and ``worst_world_attitude``
        (Monte Carlo world numbers).
    """
    cfg = apply_overrides(cfg, [], path=MONTE_CARLO_RANGES)
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    worlds = draw_worlds(nominal, cfg.scenario.ranges, n_worlds, seed=0, start=first)

    def flight(dt, options):
        t0 = time.perf_counter()
        with torch.no_grad():
            tr = fly(worlds, policies["position"], policies["attitude"], cfg.control, b_p_hat,
                     duration, dt, "radau5", n_worlds=n_worlds, strict=False,
                     sim_options=options)  # fmt: skip
        wall = time.perf_counter() - t0
        pos = np.stack([w["follower_pos"] for w in tr])  # (worlds, T, n_f, 3)
        return pos, np.stack([w["follower_att"] for w in tr]), wall

    dt = cfg.sim.dt
    ref_pos, ref_att, wall = flight(dt / 4, {"jacobian_reuse": 1, "extrapolated_iterations": 0})
    out = {
        "first": first,
        "worlds": n_worlds,
        "duration_s": duration,
        "reference": {"integrator": "radau5", "dt": dt / 4, "wall_s": wall},
        "variants": [],
    }
    for name, fraction, options in variants:
        # The checkpoint's own Radau options unless the variant sets them (D46, D47).
        options = {**cfg.sim.step_options(), **options}
        pos, att, wall = flight(fraction * dt, options)
        dp = np.abs(pos - ref_pos).max(axis=(1, 2, 3))  # per world; NaN (a lost world) stays
        da = np.degrees(np.abs(att - ref_att).max(axis=(1, 2, 3)))
        out["variants"].append(
            {
                "name": name,
                "dt": fraction * dt,
                "options": dict(options),
                "wall_s": wall,
                "position_diff_max_m": float(np.max(dp)),
                "attitude_diff_max_deg": float(np.max(da)),
                "worst_world_position": first + int(np.nanargmax(dp)),
                "worst_world_attitude": first + int(np.nanargmax(da)),
            }
        )
    return out
