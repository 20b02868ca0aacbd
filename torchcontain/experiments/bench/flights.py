"""The sections that fly what users run: the learned cascade's closed loop
(``closed_loop``), its accuracy and start-up (``accuracy``, ``startup``), the Monte Carlo
(``montecarlo``), a Radau step's profile (``radau_step``), the environment (``env``), and,
not what users run, the learner's stand-in (``learner``: the 6-state LQ position channel on
synthetic data, :mod:`~torchcontain.experiments.learner_bench`)."""
# ruff: noqa: B023  -- the timed lambdas are called within their own loop iteration.

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import torch

from torchcontain.checks import check_real
from torchcontain.experiments.bench.timing import (
    BenchConfig,
    _allow_recompiles,
    _sync,
    torch_threads,
)


def bench_learner_section(cfg: BenchConfig, report: dict) -> dict:
    """A stand-in's policy iteration (the 6-state LQ position channel with ``b_p = I`` on
    synthetic data, not the default 9-state channel on recorded flights; ``train.paper``'s
    train time is that one's) for 4 and for 1024 followers at once, least squares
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
    """Time the learned cascade of ``checkpoint`` flying ``worlds`` copies of its world.

    Flies what ``train.evaluate`` flies: the checkpoint's world (``scenario`` and ``plant``:
    the paper's team for the released checkpoints; rotor dynamics, wind, sensors and packet
    loss where its config has them), its policies and estimated ``b_p``, ``make_cascade`` with
    the config's limits and reference scheme, the config's integrator at its ``sim.dt``, as it
    flies it: one rollout from ``t = 0``, the start-up and its Radau halvings included,
    recorded every ``sim.record_every`` steps with the signals
    :func:`~torchcontain.experiments.evaluation.fly` reads (its per-world scoring aside).
    ``flown_s`` [s] of the config's ``sim.duration`` flight are flown (whole steps, at least
    one); ``flight_wall_s`` is their wall time, scaled to the whole flight where they are
    fewer (``extrapolated``: then an upper bound, the start-up's steps being the dearest). A
    2-step rollout before it pays any compilation (``warmup_s``). ``peak_rss_mb`` is this
    process's peak resident memory (run each record in a fresh process to attribute it, as
    :func:`bench_closed_loop` does).
    ``threads``: torch's CPU threads, by default the checkpoint config's ``sim.threads``
    (as ``train.evaluate`` sets them; 0 keeps torch's default).
    """
    import resource

    from torchcontain.experiments import (
        builders,
        initial_state,
        load_trained,
        make_cascade,
        make_simulator,
        scenario_from_config,
    )
    from torchcontain.experiments.evaluation import flight_signals

    flown_s = check_real("flown_s", flown_s, above=0, unit="s")
    _allow_recompiles()
    dt_ = getattr(torch, dtype)
    cfg, pol, b_hat, _ = load_trained(checkpoint, dt_, device)
    threads = cfg.sim.threads if threads is None else threads
    integrator, dt, duration = cfg.sim.integrator, cfg.sim.dt, cfg.sim.duration
    n_steps = max(1, math.floor(min(flown_s, duration) / dt + 1e-9))
    sc = scenario_from_config(cfg.scenario, dt_, device, plant=cfg.plant)
    sim = make_simulator(
        sc, dt, integrator, compile=(mode == "compiled"),
        **cfg.sim.step_options(),
    )  # fmt: skip
    cascade = make_cascade(sim, pol["position"], pol["attitude"], cfg.control, b_hat)
    ctrl = builders.plant_controller(sc, cascade)
    kw = dict(record_every=cfg.sim.record_every, signals=flight_signals(cfg.control))

    def flight(duration):
        t0 = time.perf_counter()
        traj = sim.rollout(initial_state(sim, sc, ctrl, n_worlds=worlds), ctrl, duration, **kw)
        _sync(device)
        return traj, time.perf_counter() - t0

    with torch_threads(threads), torch.no_grad():
        warmup = flight(2 * dt)[1]
        traj, wall = flight(n_steps * dt)
        threads = torch.get_num_threads()
    n_f = sc.n_followers
    return {
        "worlds": worlds,
        "followers": n_f,
        "dtype": dtype,
        "mode": mode,
        "device": device,
        "integrator": integrator,
        "dt": dt,
        "duration_s": duration,
        "flown_s": n_steps * dt,
        "extrapolated": n_steps < round(duration / dt),
        "flight_wall_s": wall * duration / (n_steps * dt),
        "step_ms": 1e3 * wall / n_steps,
        "follower_steps_per_s": worlds * n_f * n_steps / wall,
        "warmup_s": warmup,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "threads": threads,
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
    from torchcontain.experiments import fly, load_trained, scenario_from_config
    from torchcontain.experiments.evaluation import world_metrics

    c, pol, b_hat, _ = load_trained(cfg.checkpoint)
    world = scenario_from_config(c.scenario, plant=c.plant)  # the world train.evaluate flies
    if world.sensors is not None:
        raise ValueError(
            "accuracy: the checkpoint's plant has sensors (plant.*_noise_std, plant.delay), "
            "sampled and held once a simulator step: flights at different steps measure "
            "different signals, so their difference would not be the integrator's"
        )
    duration = 2.0 if cfg.quick else FLIGHT_S
    claims = ("position_error_max_m_after_7s", "attitude_error_max_deg_after_3s")

    def flight(integrator, dt, options=None):
        t0 = time.perf_counter()
        with torch.no_grad():
            tr = fly(
                world,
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
        t0 = time.perf_counter()
        with (
            torch_threads(threads),
            ProcessBackend(workers) if workers > 1 else contextlib.nullcontext() as backend,
        ):
            res = monte_carlo(c, nominal, pol, payload["estimates"], n, chunk=chunk,
                              duration=duration, map_chunks=backend and backend.map)  # fmt: skip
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
