"""Monte Carlo over randomised worlds: the learned and the model-based cascade on ``N`` worlds
drawn from ``scenario.ranges`` (:func:`~torchcontain.experiments.randomize.draw_worlds`), flown
in chunks of batched rollouts, with per-world metrics and pass rates with Wilson intervals.

Both cascades use the nominal design: the learned policies of the checkpoint and the game-ARE
gains of the nominal plant, with the checkpoint's estimated ``b_p``; neither knows a world's
drawn plant. Nothing is written here (``train.montecarlo`` writes the files).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchcontain.checks import check_count
from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments.comparison import paired_percentile_difference, worst_first
from torchcontain.experiments.evaluation import check_team, fly, world_metrics
from torchcontain.experiments.gains import model_based_gains
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import Scenario
from torchcontain.workflow.metrics import CLAIMS, METRIC_KEYS
from torchcontain.workflow.validators import check_seed

__all__ = [
    "AUTO_CHUNK_BYTES_PER_PROCESS",
    "AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER",
    "AUTO_CHUNK_MAX",
    "CASCADES",
    "MonteCarloResult",
    "ROW_BYTES",
    "auto_chunk",
    "check_memory",
    "chunk_bytes",
    "merge_rows",
    "monte_carlo",
    "serial_map",
    "summarize",
    "wilson_interval",
]

CASCADES = ("learned", "model_based")
#: The default evaluation ranges (mass +-20 %, inertia +-30 %, starts in a 20 m cube,
#: disturbance x[0, 3] with random phases), laid over a checkpoint's config.
MONTE_CARLO_RANGES = Path(__file__).resolve().parents[2] / "configs" / "montecarlo.yaml"
_VEHICLE_SCALES = ("mass_scale", "inertia_scale", "k_omega_scale", "arm_scale", "k_tau_scale")
_PHASES = ("disturbance_phase",)


def wilson_interval(passed: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default ``z``)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = passed / n
    d = 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


@dataclass
class MonteCarloResult:
    """``rows``: one dict per world (its index, drawn values, both cascades' metrics and
    failure kinds); ``summary``: :func:`summarize`; ``worst``: ``(cascade, world, trajectory)``
    of the largest position error among the learned flights (None if every flight failed)."""

    rows: list[dict]
    summary: dict
    worst: tuple | None


def _failure(traj: dict, metrics: dict) -> str:
    """``non_finite``, ``flipped`` (|roll| or |pitch| beyond 90 deg), ``outside_hull`` (farther
    than the claim's 1e-3 m from the hull after 10 s), or ``""``."""
    if "nonfinite" in traj:
        return "non_finite"
    att = np.asarray(traj["follower_att"])[..., :2]
    if np.abs(att).max() > math.pi / 2:
        return "flipped"
    # A NaN metric of a finite flight is an interval the flight did not reach: not a failure
    # kind (the claim still counts as not met).
    if metrics["hull_distance_max_m_after_10s"] >= CLAIMS["hull_distance_max_m_after_10s"]:
        return "outside_hull"
    return ""


def _sensitivity(rows: list[dict]) -> dict:
    """Pearson correlation, over the worlds, of each learned claim metric with each drawn
    parameter's largest deviation from nominal (``max |x - 1|`` for a vehicle scale, the angle
    to the nominal phase on the circle for a phase shift [rad], so 2 pi - 0.1 lies 0.1 away;
    ``max |x|`` otherwise, e.g. the disturbance's amplitude scale; NaN where the parameter is
    not varied; failed flights left out)."""
    draws: dict[str, list[str]] = {}
    for key in rows[0] if rows else ():
        if "/" not in key and key != "world":
            draws.setdefault(key.split("[")[0], []).append(key)
    out = {}
    for metric in CLAIMS:
        y = np.array([r[f"learned/{metric}"] for r in rows], dtype=float)
        part = {}
        for name, cols in draws.items():
            neutral = 1.0 if name in _VEHICLE_SCALES else 0.0
            x = np.array([[float(r[c]) - neutral for c in cols] for r in rows])
            if name in _PHASES:
                x = np.angle(np.exp(1j * x))  # wrapped to [-pi, pi]
            x = np.abs(x).max(axis=1)
            ok = np.isfinite(y)
            valid = ok.sum() > 2 and np.ptp(x[ok]) > 0 and np.ptp(y[ok]) > 0
            part[name] = float(np.corrcoef(x[ok], y[ok])[0, 1]) if valid else math.nan
        out[metric] = part
    return out


def merge_rows(parts: list[list[dict]], names: list[str] | None = None) -> list[dict]:
    """The rows of several runs of one seed (e.g. ``--first`` extensions) as one run's, sorted
    by world; a world in two parts, or parts with different columns, is an error that names
    the parts (``names``, e.g. their run directories; default ``part 0``, ``part 1``, ...)."""
    names = names or [f"part {i}" for i in range(len(parts))]
    rows = [r for part in parts for r in part]
    if not rows:
        raise ValueError("merge: no rows")
    cols = list(rows[0])
    for i, part in enumerate(parts):
        if part and list(part[0]) != cols:
            raise ValueError(
                f"merge: {names[i]} has other columns than {names[0]} (another config?)"
            )
    seen: dict[int, int] = {}
    for i, part in enumerate(parts):
        for r in part:
            w = int(r["world"])
            if w in seen:
                raise ValueError(f"merge: world {w} is in {names[seen[w]]} and in {names[i]}")
            seen[w] = i
    return sorted(rows, key=lambda r: int(r["world"]))


def summarize(rows: list[dict], compare: bool = True) -> dict:
    """Pass fractions (95 % Wilson), percentiles and maxima of every claim metric, per cascade;
    with ``compare``, ``comparison``: per claim metric, the learned p99 minus the model-based one
    with its 95 % paired-bootstrap interval and the verdict on the learned cascade (``worse``,
    ``better``, ``indistinguishable``, ``undefined`` or ``too few worlds``:
    :func:`~torchcontain.experiments.comparison.paired_percentile_difference`; it costs
    ~0.1 s per claim at 1024 worlds and grows with them); ``sensitivity`` (:func:`_sensitivity`);
    ``failures`` by kind."""
    n = len(rows)
    out: dict = {"worlds": n}
    for c in CASCADES:
        part = {}
        ok_all = np.ones(n, dtype=bool)
        for key, limit in CLAIMS.items():
            v = np.array([r[f"{c}/{key}"] for r in rows], dtype=float)
            ok = v < limit  # NaN (a failed flight) fails
            ok_all &= ok
            lo, hi = wilson_interval(int(ok.sum()), n)
            worst = worst_first(v)
            pct = np.percentile(worst, [50, 90, 99], method="higher")
            part[key] = {
                "pass_fraction": float(ok.mean()), "wilson_low": lo, "wilson_high": hi,
                "p50": float(pct[0]), "p90": float(pct[1]), "p99": float(pct[2]),
                "max": float(worst.max()),
            }  # fmt: skip
        lo, hi = wilson_interval(int(ok_all.sum()), n)
        part["all_claims"] = {
            "pass_fraction": float(ok_all.mean()),
            "wilson_low": lo,
            "wilson_high": hi,
        }
        out[c] = part
    if compare:
        out["comparison"] = {
            key: paired_percentile_difference(
                [r[f"learned/{key}"] for r in rows], [r[f"model_based/{key}"] for r in rows]
            )
            for key in CLAIMS
        }
    out["sensitivity"] = _sensitivity(rows)
    out["failures"] = {
        c: {
            k: sum(r[f"{c}/failure"] == k for r in rows)
            for k in ("non_finite", "flipped", "outside_hull")
        }
        for c in CASCADES
    }
    return out


def _fly_chunk(cfg, nominal, designs, b_hat, seed, duration, start, c, report=None):
    """Worlds ``start .. start + c - 1`` under every design: ``(rows, worst)``, ``worst`` the
    ``(position error, (cascade, world, trajectory))`` of the chunk's worst learned flight or
    None; ``report(fraction)`` while the designs fly, one after the other. A module-level
    function of plain arguments, so a cluster worker can run it. Each design's flight is
    scored and released before the next one flies: a chunk holds one recording at a time."""
    worlds = draw_worlds(nominal, cfg.scenario.ranges, c, seed=seed, start=start)
    rows = [{"world": start + w, **_draw_columns(worlds.notes["draws"], w)} for w in range(c)]
    worst = None
    for i, name in enumerate(CASCADES):
        pp, pa = designs[name]
        flown = fly(worlds, pp, pa, cfg.control, b_hat, duration, cfg.sim.dt, cfg.sim.integrator,
                    record_dt=cfg.sim.sample_dt, n_worlds=c, strict=False,
                    sim_options={"compile": cfg.sim.compile, **cfg.sim.step_options()},
                    progress=report and (lambda f, i=i: report((i + f) / len(CASCADES))))  # fmt: skip
        for w, (row, traj) in enumerate(zip(rows, flown, strict=True)):
            m = world_metrics(traj)
            row.update({f"{name}/{k}": m[k] for k in METRIC_KEYS})
            row[f"{name}/failure"] = _failure(traj, m)
            err = m["position_error_max_m_after_7s"]
            err = err if np.isfinite(err) else math.inf
            if name == "learned" and "nonfinite" not in traj and (worst is None or err > worst[0]):
                worst = (err, w)
        if name == "learned" and worst is not None:  # a copy: views keep the recording alive
            err, w = worst
            worst = (err, (name, start + w, {k: np.array(v) for k, v in flown[w].items()}))
        del flown, traj  # the last world's views too
    return rows, worst


def _draw_columns(draws: dict, w: int) -> dict:
    """World ``w``'s drawn parameters as ``worlds.csv`` columns, one a scalar: e.g.
    ``inertia_scale[2,1]`` for follower 2, axis y (the graph's draws are not columns)."""
    row = {}
    for name, d in draws.items():
        if name in ("A", "pinning"):
            continue
        v = d[w].cpu().numpy()
        if v.ndim == 0:
            row[name] = float(v)
        else:
            row.update(
                {f"{name}[{','.join(map(str, i))}]": float(v[i]) for i in np.ndindex(v.shape)}
            )
    return row


def serial_map(fn, tasks, on_progress=None):
    """``fn(*task)`` for every task, in order, in this process (the default chunk map);
    with ``on_progress(k, fraction)``, ``fn`` takes ``report=`` for task ``k``'s progress."""
    for k, task in enumerate(tasks):
        if on_progress is None:
            yield fn(*task)
        else:
            yield fn(*task, report=functools.partial(on_progress, k))


#: The largest chunk :func:`auto_chunk` picks: on this project's 2-core CPU chunks of 512 worlds
#: took 9.3 % less time than chunks of 256 (both cascades, worlds 0-511, one thread each side by
#: side, 7941ba3's code: 488 s against 538 s), chunks of 256 15 % less than chunks of 128
#: (worlds 0-255, 360 s against 423 s), most of it in the start-up's world subsets (a smooth
#: step took 7 % less a world from 128 to 256 worlds: bound by its arithmetic;
#: ``step_profile.radau_step_profile(cfg, policies, b_p_hat, worlds=(128, 256), warmup_s=5.0)``
#: on ``load_trained("checkpoints/paper.pt")``). 512 flies the acceptance's 1024 worlds in one
#: round on 2 workers.
AUTO_CHUNK_MAX = 512
#: Peak memory [bytes] a world adds to a chunk's process, per recorded sample and follower,
#: and a process's own: peaks of 2.85e9 and 5.41e9 bytes for chunks of 256 and 512 worlds of
#: the paper's team (4 followers, 20 s at 10 ms: 2001 samples; since 4d30420 a chunk holds one
#: cascade's recording at a time, of the signals its reader uses) make 1.25e3 bytes a
#: follower-sample, rounded up; a process's own is a 16-world, 3 s run's peak, 0.45e9 bytes
#: (above the two peaks' 0.29e9 intercept: a margin).
AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER = 1.3e3
AUTO_CHUNK_BYTES_PER_PROCESS = 0.45e9
#: Memory [bytes] a flown world's row holds in the run's process until the run ends: 1.25e4
#: bytes a row of the paper's team (100 columns; 4 worlds' rows copied 50 times under
#: ``tracemalloc``), rounded up.
ROW_BYTES = 1.3e4


def auto_chunk(
    n_worlds: int, workers: int, samples: int, n_f: int, available_bytes: int | None
) -> int:
    """Worlds a chunk for ``n_worlds`` worlds on ``workers`` processes flying side by side.

    The fewest rounds of ``workers`` chunks of at most :data:`AUTO_CHUNK_MAX` worlds, the
    worlds shared evenly among their chunks; then no more than the workers' processes fit in
    three quarters of ``available_bytes`` (the rest for the machine's other work)
    (:func:`~torchcontain.experiments.cluster.available_memory`; None: no memory bound), each
    :data:`AUTO_CHUNK_BYTES_PER_PROCESS` and :data:`AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER`
    for each of a world's ``samples`` recorded samples and ``n_f`` followers. At least 1.
    """
    for name, v in (
        ("n_worlds", n_worlds),
        ("workers", workers),
        ("samples", samples),
        ("n_f", n_f),
    ):
        check_count(f"auto_chunk: {name}", v)
    rounds = math.ceil(n_worlds / (workers * AUTO_CHUNK_MAX))
    chunk = math.ceil(n_worlds / (workers * rounds))
    if available_bytes is not None:
        per_world = AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER * samples * n_f
        room = 0.75 * available_bytes / workers - AUTO_CHUNK_BYTES_PER_PROCESS
        chunk = min(chunk, int(room / per_world))
    return max(1, chunk)


def chunk_bytes(chunk: int, samples: int, n_f: int) -> float:
    """Peak memory [bytes] of a process flying chunks of ``chunk`` worlds of ``n_f`` followers
    and ``samples`` recorded samples (:data:`AUTO_CHUNK_BYTES_PER_PROCESS`,
    :data:`AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER`)."""
    per_world = AUTO_CHUNK_BYTES_PER_SAMPLE_AND_FOLLOWER * samples * n_f
    return AUTO_CHUNK_BYTES_PER_PROCESS + chunk * per_world


def check_memory(
    n_worlds: int,
    samples: int,
    n_f: int,
    available_bytes: int | None,
    flights_here: bool = True,
    batch: int = 1,
) -> None:
    """Raise ``ValueError`` where a run of ``n_worlds`` worlds cannot fit ``available_bytes``
    (None: no check) however it is chunked: the rows it keeps in this process
    (:data:`ROW_BYTES` a world) or, with ``flights_here`` (on this machine's CPU: not on a
    remote cluster, nor on a GPU), the smallest batch it flies, ``batch`` worlds whose
    recordings are held together (``train.evaluate``'s two cascades: 2), in a process of its
    own (:func:`chunk_bytes`)."""
    if available_bytes is None:
        return
    gb = available_bytes / 1e9
    rows = ROW_BYTES * n_worlds
    if rows > available_bytes:
        raise ValueError(
            f"the rows of {n_worlds:.3g} worlds need ~{rows / 1e9:.3g} GB in this process, more "
            f"than the {gb:.3g} GB available: fly fewer worlds a run (runs of consecutive first "
            "worlds merge into one)"
        )
    least = chunk_bytes(batch, samples, n_f)
    if flights_here and least > available_bytes:
        what = "one world's flight" if batch == 1 else f"a batch of {batch} worlds' flights"
        raise ValueError(
            f"{what} records {samples:.3g} samples of {n_f} followers: ~{least / 1e9:.3g} GB "
            f"in its process, more than the {gb:.3g} GB available: fly a shorter flight or "
            "record fewer samples (sim.duration, sim.record_every)"
        )


def monte_carlo(
    cfg,
    nominal: Scenario,
    policies: dict,
    estimates: dict,
    n_worlds: int,
    *,
    seed: int = 0,
    chunk: int = 64,
    duration: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    in_flight: Callable[[float, int], None] | None = None,
    map_chunks: Callable | None = None,
    first: int = 0,
    on_chunk: Callable[[list[dict]], None] | None = None,
) -> MonteCarloResult:
    """Fly worlds ``first .. first + n_worlds - 1`` of ``seed`` under both cascades.

    Parameters
    ----------
    cfg : ExperimentConfig
        ``scenario.ranges`` (the draws), ``control``, ``sim`` (step, integrator, duration).
    nominal : Scenario
        The scenario the ranges vary (and the model-based design's plant).
    policies, estimates
        The checkpoint's learned policies and its ``estimates`` (``b_p_hat``).
    chunk : int
        Worlds per batched rollout (memory); a world's result does not depend on its chunk
        beyond the integrator's accuracy (D32).
    progress : callable, optional
        ``progress(done, total)`` after every chunk.
    in_flight : callable, optional
        ``in_flight(worlds, total)`` while chunks fly: the worlds flown, those of the chunks
        under way counted by their flights' fraction done (:func:`serial_map`: at every
        record; ``ProcessBackend.map``: every half percent of a chunk's flights;
        ``RayBackend.map`` never calls it, its chunks count through ``progress``);
        ``map_chunks`` then gets ``on_progress``.
    on_chunk : callable, optional
        ``on_chunk(rows)`` after every chunk with the rows flown so far, in world order (e.g.
        to save them, so that a run stopped midway keeps its finished worlds).
    first : int
        Index of the first world (world ``k`` of a seed is the same world in any run, so
        ``first`` extends an earlier run or flies one world of it again).
    map_chunks : callable, optional
        ``map_chunks(fn, tasks[, on_progress])`` yields ``fn(*task)`` for every task in order
        (with ``on_progress(k, fraction)``, task ``k``'s progress); default
        :func:`serial_map` (this process). The ``map`` of
        :class:`~torchcontain.experiments.cluster.ProcessBackend` runs the chunks side by side
        in local processes, :class:`~torchcontain.experiments.cluster.RayBackend`'s on a Ray
        cluster's workers. The chunks and their seeds are the same
        either way, so the rows are too.
    """
    from torchcontain.experiments.trainer import estimates_b_p_hat

    for name, v in (("n_worlds", n_worlds), ("chunk", chunk)):
        check_count(name, v)
    check_count("first", first, least=0)
    check_seed("seed", seed)
    check_team(policies, nominal, cfg.learner)
    duration = cfg.sim.duration if duration is None else float(duration)
    kw = dict(dtype=nominal.followers0.dtype, device=nominal.followers0.device)
    b_hat = estimates_b_p_hat(estimates, **kw)
    K = model_based_gains(nominal, cfg.learner)
    designs = {
        "learned": (policies["position"], policies["attitude"]),
        "model_based": (LinearPolicy(K["position"]), LinearPolicy(K["attitude"])),
    }
    end = first + n_worlds
    tasks = [(start, min(chunk, end - start)) for start in range(first, end, chunk)]
    fn = functools.partial(_fly_chunk, cfg, nominal, designs, b_hat, seed, duration)
    rows, worst = [], None
    kw = {}
    if in_flight is not None:
        under_way: dict[int, float] = {}  # task -> fraction done

        handed = [0]  # chunks handed back, in task order: a late report of one is not counted

        def on_progress(k: int, fraction: float) -> None:
            if k < handed[0]:
                return
            under_way[k] = fraction
            flown = len(rows) + sum(f * tasks[j][1] for j, f in under_way.items())
            in_flight(min(flown, n_worlds), n_worlds)

        kw["on_progress"] = on_progress
    for k, (part, part_worst) in enumerate((map_chunks or serial_map)(fn, tasks, **kw)):
        if in_flight is not None:
            under_way.pop(k, None)
            handed[0] = k + 1
        rows.extend(part)
        if part_worst is not None and (worst is None or part_worst[0] > worst[0]):
            worst = part_worst
        if on_chunk:
            on_chunk(rows)
        if progress:
            progress(len(rows), n_worlds)
    return MonteCarloResult(rows, summarize(rows), None if worst is None else worst[1])
