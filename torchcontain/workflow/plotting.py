"""The paper's figures (Figs. 2-5) and a containment plot, from the arrays of ``trajectories.npz``.

Every figure is drawn from the trajectory dictionary alone (see :mod:`torchcontain.workflow.metrics`
for the arrays), so the figures of a run are reproducible from its ``trajectories.npz``.

* :func:`make_paper_figures` returns ``{name: matplotlib.figure.Figure}`` (e.g. for
  ``SummaryWriter.add_figure``);
* :func:`save_figures` writes them as PNG;
* :func:`plot_paper_figures` does both: ``out_dir/figures/<name>.png``.

Figures are built with the object-oriented API (``matplotlib.figure.Figure``, rendered
by the Agg canvas): no pyplot state, no window, safe in headless runs and threads.
Claim thresholds are drawn as dashed black lines over the interval they apply to.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from torchcontain.workflow.metrics import (
    attitude_errors_deg,
    follower_hull_distance,
    position_errors,
    validate_trajectory,
)

__all__ = ["FIGURE_NAMES", "make_paper_figures", "plot_paper_figures", "save_figures"]

#: Names (and PNG file stems) of the figures, in order.
FIGURE_NAMES = (
    "fig2_trajectories_3d",
    "fig3_observer_errors",
    "fig4_position_errors",
    "fig5_attitude_errors",
    "containment",
)

_AXES = ("x", "y", "z")
_ANGLES = ("φ (roll)", "θ (pitch)", "ψ (yaw)")
_MAX_POINTS = 20000  # longer series are strided for drawing only (metrics use all samples)


def _new_figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _stride(T: int) -> int:
    return max(1, math.ceil(T / _MAX_POINTS))


def _follower_colors(n_f: int) -> list:
    return [f"C{i % 10}" for i in range(n_f)]


def _claim(ax, t0: float, t_end: float, y: float, text: str) -> None:
    """Dashed threshold line on [t0, t_end] with a dotted marker at t0."""
    if t_end < t0:
        return
    ax.hlines(y, t0, t_end, colors="k", linestyles="--", linewidth=1.2, zorder=5)
    lo, hi = ax.get_ylim()
    need = y * 5.0 if ax.get_yscale() in ("log", "symlog") else y * 1.25
    if hi < need:  # headroom for the label above the line
        ax.set_ylim(lo, need)
    ax.axvline(t0, color="0.5", linestyle=":", linewidth=1.0)
    ax.annotate(
        text,
        xy=(t_end, y),
        xytext=(-4, 3),
        textcoords="offset points",
        ha="right",
        va="bottom",
        fontsize=8,
    )


def _log_positive(a: np.ndarray) -> np.ndarray:
    """Zeros/negatives -> NaN for log axes (gaps are documented in the axis labels)."""
    a = np.asarray(a, dtype=float).copy()
    a[a <= 0] = np.nan
    return a


def _suptitle(fig: Figure, title: str, label: str | None) -> None:
    fig.suptitle(title if not label else f"{title} — {label}")


def _hull_faces(points: np.ndarray):
    """Triangles of the convex hull of ``points (n, 3)``; joggled if degenerate, None if impossible."""
    from scipy.spatial import ConvexHull, QhullError

    if points.shape[0] < 4:
        return None
    for opts in (None, "QJ"):
        try:
            h = ConvexHull(points, qhull_options=opts)
            return points[h.simplices]
        except (QhullError, ValueError):
            continue
    return None


def _fig_trajectories(traj, label, n_f, n_l) -> Figure:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    t = np.asarray(traj["t"], float)
    lp = np.asarray(traj["leader_pos"], float)
    fp = np.asarray(traj["follower_pos"], float)
    s = _stride(t.shape[0])
    cols = _follower_colors(n_f)
    lcols = [f"C{(n_f + v) % 10}" for v in range(n_l)]  # distinct from the followers; dashed
    faces = _hull_faces(lp[-1])

    fig = _new_figure(13.0, 7.0)
    ax_full = fig.add_subplot(1, 2, 1, projection="3d")
    ax_zoom = fig.add_subplot(1, 2, 2, projection="3d")
    # Right panel: the last 10 % of the flight around the final hull, where containment is judged.
    k0 = int(0.9 * (t.shape[0] - 1))
    for ax, sl, title in (
        (ax_full, slice(0, None, s), f"whole flight, 0–{t[-1]:.3g} s"),
        (ax_zoom, slice(k0, None, s), f"end of flight, {t[k0]:.3g}–{t[-1]:.3g} s"),
    ):
        for v in range(n_l):
            ax.plot(*lp[sl, v].T, color=lcols[v], linestyle="--", linewidth=1.2)
            ax.scatter(*lp[-1, v], color=lcols[v], marker="s", s=30)
        for i in range(n_f):
            ax.plot(*fp[sl, i].T, color=cols[i], linewidth=1.6)
            ax.scatter(*fp[-1, i], color=cols[i], marker="*", s=90, edgecolors="k", linewidths=0.5)
        if faces is not None:
            ax.add_collection3d(
                Poly3DCollection(
                    faces, facecolors="tab:gray", alpha=0.18, edgecolors="0.35", linewidths=0.6
                )
            )
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(title, fontsize=10)
        ax.set_box_aspect(None, zoom=0.88)  # room for the z label under the constrained layout
    for v in range(n_l):
        ax_full.scatter(*lp[0, v], color=lcols[v], marker="o", s=30)
    for i in range(n_f):
        ax_full.scatter(*fp[0, i], color=cols[i], marker="o", s=40, edgecolors="k", linewidths=0.5)
    # Zoomed view: limits from the final hull and the followers' last stretch.
    pts = np.concatenate((lp[-1], fp[k0:].reshape(-1, 3)))
    lo, hi = pts.min(0), pts.max(0)
    pad = 0.05 * np.maximum(hi - lo, 1e-3)
    ax_zoom.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax_zoom.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax_zoom.set_zlim(lo[2] - pad[2], hi[2] + pad[2])

    handles = [
        Line2D([], [], color=cols[i], linewidth=1.6, label=f"follower {i + 1}") for i in range(n_f)
    ]
    handles += [
        Line2D([], [], color=lcols[v], linestyle="--", label=f"leader {v + 1}") for v in range(n_l)
    ]
    handles += [
        Line2D([], [], color="k", marker="o", linestyle="", label="start"),
        Line2D([], [], color="k", marker="*", markersize=10, linestyle="", label="end (follower)"),
        Line2D([], [], color="k", marker="s", linestyle="", label="end (leader)"),
    ]
    if faces is not None:
        from matplotlib.patches import Patch

        handles.append(
            Patch(
                facecolor="tab:gray",
                alpha=0.3,
                edgecolor="0.35",
                label=f"leaders' convex hull at t = {t[-1]:.3g} s",
            )
        )
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 7), fontsize=8)
    _suptitle(fig, "Fig. 2: trajectories of leaders and followers", label)
    return fig


def _fig_observer(traj, label, n_f) -> Figure:
    t = np.asarray(traj["t"], float)
    e = np.asarray(traj["observer_error"], float)
    s = _stride(t.shape[0])
    cols = _follower_colors(n_f)
    fig = _new_figure(10.0, 6.5)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for i in range(n_f):
        ax1.plot(t[::s], e[::s, i], color=cols[i], label=f"observer {i + 1}")
        ax2.semilogy(t[::s], _log_positive(e[::s, i]), color=cols[i])
    ax1.set_ylabel("‖ε_oi‖ [SI: m, m/s]")
    ax1.set_title("linear scale", fontsize=10)
    ax2.set_ylabel("‖ε_oi‖ (log; 0 not drawn)")
    ax2.set_title("log scale", fontsize=10)
    ax2.set_xlabel("time t [s]")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=8, ncols=min(n_f, 4))
    _suptitle(
        fig, "Fig. 3: local estimation errors ‖ε_oi‖ of the containment observers, eq. (7)", label
    )
    return fig


def _fig_errors(
    t, per_axis, norm, label, n_f, threshold, t0, *, names, axis_ylabel, norm_ylabel, claim, title
) -> Figure:
    """Per-follower panels of the per-axis errors over a log panel of their norm (Figs. 4, 5)."""
    s = _stride(t.shape[0])
    cols = _follower_colors(n_f)
    fig = _new_figure(max(10.0, 3.2 * n_f), 7.5)
    gs = fig.add_gridspec(2, n_f, height_ratios=(1.0, 1.2))
    axes = [fig.add_subplot(gs[0, i]) for i in range(n_f)]
    for i, ax in enumerate(axes):
        for k in range(3):
            ax.plot(t[::s], per_axis[::s, i, k], label=names[k], color=f"C{k}", linewidth=1.1)
        ax.set_title(f"follower {i + 1}", fontsize=10)
        ax.set_xlabel("time t [s]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(axis_ylabel)
    axes[0].legend(fontsize=8)
    axn = fig.add_subplot(gs[1, :])
    for i in range(n_f):
        axn.semilogy(t[::s], _log_positive(norm[::s, i]), color=cols[i], label=f"follower {i + 1}")
    _claim(axn, t0, t[-1], threshold, claim)
    axn.set_xlabel("time t [s]")
    axn.set_ylabel(norm_ylabel)
    axn.grid(True, which="both", alpha=0.3)
    axn.legend(fontsize=8, ncols=min(n_f, 4), loc="best")
    _suptitle(fig, title, label)
    return fig


def _fig_position(traj, label, n_f, threshold, t0) -> Figure:
    t = np.asarray(traj["t"], float)
    d = np.asarray(traj["follower_pos"], float) - np.asarray(traj["follower_ref_pos"], float)
    return _fig_errors(
        t,
        d,
        position_errors(traj),
        label,
        n_f,
        threshold,
        t0,
        names=[f"δ_{a}" for a in _AXES],
        axis_ylabel="p − p̂_r per axis [m]",
        norm_ylabel="‖p − p̂_r‖ [m] (log)",
        claim=f"claim: < {threshold:g} m for t ≥ {t0:g} s",
        title="Fig. 4: position tracking errors δ_p = p − p̂_r",
    )


def _fig_attitude(traj, label, n_f, threshold, t0) -> Figure:
    t = np.asarray(traj["t"], float)
    e = attitude_errors_deg(traj)  # (T, n_f, 3)
    return _fig_errors(
        t,
        e,
        np.abs(e).max(-1),
        label,
        n_f,
        threshold,
        t0,
        names=_ANGLES,
        axis_ylabel="Θ − Θ_r per axis [deg]",
        norm_ylabel="max over axes |Θ − Θ_r| [deg] (log)",
        claim=f"claim: < {threshold:g}° for t ≥ {t0:g} s",
        title="Fig. 5: attitude tracking errors δ_Θ = Θ − Θ_r, Θ_r of eq. (20)",
    )


def _fig_containment(traj, label, n_f, threshold, t0) -> Figure:
    t = np.asarray(traj["t"], float)
    hd = (
        np.asarray(traj["hull_distance"], float)
        if "hull_distance" in traj
        else follower_hull_distance(traj["leader_pos"], traj["follower_pos"])
    )
    s = _stride(t.shape[0])
    cols = _follower_colors(n_f)
    fig = _new_figure(10.0, 5.0)
    ax = fig.subplots()
    lin = threshold * 1e-3
    for i in range(n_f):
        ax.plot(t[::s], hd[::s, i], color=cols[i], label=f"follower {i + 1}")
    # symlog: distance 0 (inside the hull) stays visible as the bottom line, unlike log.
    ax.set_yscale("symlog", linthresh=lin, linscale=0.3)
    ax.set_ylim(bottom=-0.3 * lin)  # keep the 0 line (inside the hull) off the spine
    _claim(ax, t0, t[-1], threshold, f"criterion: < {threshold:g} m for t ≥ {t0:g} s")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(f"distance to leaders' hull [m]\n(symlog, linear below {lin:g} m; 0 = inside)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncols=min(n_f, 4))
    _suptitle(
        fig, "Containment: distance of each follower to the convex hull of the leaders", label
    )
    return fig


def _fig_thrust(traj, label, n_f, t_end: float = 4.0) -> Figure:
    """The start-up: acceleration the raw command demands against the one the vehicle makes."""
    t = np.asarray(traj["t"], float)
    k = t <= t_end
    cols = _follower_colors(n_f)
    fig = _new_figure(10.0, 4.5)
    ax = fig.subplots()
    for i in range(n_f):
        ax.semilogy(
            t[k],
            _log_positive(np.asarray(traj["accel_demand"], float)[k, i]),
            color=cols[i],
            ls="--",
            label=f"follower {i + 1}: demanded ‖b̂_p u_p,raw − g e3‖",
        )
        ax.semilogy(
            t[k],
            _log_positive(np.asarray(traj["accel_measured"], float)[k, i]),
            color=cols[i],
            label=f"follower {i + 1}: measured ‖p̈‖",
        )
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("acceleration [m/s²]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncols=2)
    _suptitle(
        fig,
        "Start-up: acceleration demanded by the cascade vs achieved under the limits (D4-D6)",
        label,
    )
    return fig


def make_paper_figures(
    traj: Mapping[str, np.ndarray],
    *,
    label: str | None = None,
    position_claim: tuple[float, float] = (0.5, 7.0),
    attitude_claim_deg: tuple[float, float] = (0.2, 3.0),
    hull_claim: tuple[float, float] = (1e-3, 10.0),
) -> dict[str, Figure]:
    """Build the figures of one flight.

    Parameters
    ----------
    traj : mapping of numpy arrays
        The arrays of ``trajectories.npz`` (see :mod:`torchcontain.workflow.metrics`).
    label : str, optional
        Appended to every title (e.g. ``"learned cascade"``).
    position_claim : (threshold [m], from time [s])
        Drawn on Fig. 4; default the paper's ``(0.5 m, 7 s)``.
    attitude_claim_deg : (threshold [deg], from time [s])
        Drawn on Fig. 5; default the paper's ``(0.2 deg, 3 s)``.
    hull_claim : (threshold [m], from time [s])
        Drawn on the containment plot; default ``(1e-3 m, 10 s)``.

    Returns
    -------
    dict[str, matplotlib.figure.Figure]
        Keys :data:`FIGURE_NAMES`, plus ``thrust_demand`` when the trajectory has
        ``accel_demand`` and ``accel_measured``. The figures are not registered with pyplot; they are
        freed when no longer referenced.

    Notes
    -----
    Series longer than 20000 samples are strided for drawing (not for the metrics).
    Log-scale panels leave gaps where an error is exactly 0.
    """
    _, n_l, n_f = validate_trajectory(traj)
    for name, c in (
        ("position_claim", position_claim),
        ("attitude_claim_deg", attitude_claim_deg),
        ("hull_claim", hull_claim),
    ):
        if len(c) != 2 or not (c[0] > 0) or not math.isfinite(c[1]):
            raise ValueError(f"{name}: expected (threshold > 0, finite time), got {c!r}")
    figs = {
        "fig2_trajectories_3d": _fig_trajectories(traj, label, n_f, n_l),
        "fig3_observer_errors": _fig_observer(traj, label, n_f),
        "fig4_position_errors": _fig_position(traj, label, n_f, *position_claim),
        "fig5_attitude_errors": _fig_attitude(traj, label, n_f, *attitude_claim_deg),
        "containment": _fig_containment(traj, label, n_f, *hull_claim),
    }
    if "accel_demand" in traj and "accel_measured" in traj:
        figs["thrust_demand"] = _fig_thrust(traj, label, n_f)
    return figs


def save_figures(
    figures: Mapping[str, Figure], out_dir: str | Path, *, dpi: int = 130
) -> dict[str, Path]:
    """Write ``out_dir/<name>.png`` for every figure (creating ``out_dir``); return the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, fig in figures.items():
        if not isinstance(fig, Figure):
            raise TypeError(
                f"figures[{name!r}]: expected a matplotlib Figure, got {type(fig).__name__}"
            )
        p = out / f"{name}.png"
        fig.savefig(p, dpi=dpi)
        paths[name] = p
    return paths


def plot_paper_figures(
    traj: Mapping[str, np.ndarray],
    out_dir: str | Path,
    *,
    subdir: str = "figures",
    dpi: int = 130,
    **kwargs,
) -> dict[str, Path]:
    """Make the figures of one flight and write them to ``out_dir/subdir/<name>.png``.

    ``kwargs`` go to :func:`make_paper_figures` (``label``, claim thresholds). Returns
    ``{name: path}`` for :data:`FIGURE_NAMES`.
    """
    figs = make_paper_figures(traj, **kwargs)
    return save_figures(figs, Path(out_dir) / subdir, dpi=dpi)


def _paired_figure(rows: list[dict], claims: dict) -> Figure:
    from torchcontain.workflow.metrics import CLAIM_LABELS

    fig = _new_figure(4.2 * len(claims), 3.6)
    for ax, key in zip(fig.subplots(1, len(claims)), claims, strict=True):
        a = np.array([r[f"learned/{key}"] for r in rows], dtype=float)
        b = np.array([r[f"model_based/{key}"] for r in rows], dtype=float)
        ok = np.isfinite(a) & np.isfinite(b)  # a failed flight has no difference to show
        ax.plot(b[ok], a[ok] - b[ok], ".", ms=3)
        ax.axhline(0.0, color="k", lw=0.8)
        p99 = np.percentile(np.where(np.isfinite(b), b, np.inf), 99, method="higher")
        if np.isfinite(p99):  # a failed flight at the p99 has no place on the axis
            ax.axvline(p99, color="k", lw=0.8, ls=":", label="model-based p99")
            ax.legend(fontsize=8)
        words, unit = CLAIM_LABELS[key]
        ax.set_xlabel(f"model-based: {words} [{unit}]", fontsize=8)
        ax.set_ylabel(f"learned minus model-based [{unit}]")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Paired differences over {len(rows)} worlds (the same world under both cascades)")
    return fig


def make_montecarlo_figures(rows: list[dict], worst=None) -> dict[str, Figure]:
    """The Monte Carlo figures: ``claims_ecdf`` (the empirical CDF of every claim metric over
    the worlds, learned against model-based, the claim's limit dashed; a failed flight counts
    as beyond every value), ``claims_paired`` (each world's learned minus model-based metric
    against its model-based one, the model-based p99 dotted: where the two cascades differ, and
    whether the tail does) and, when ``worst = (cascade, world, traj)`` is given, the paper's
    figures of that flight, names prefixed ``worst_``."""
    from torchcontain.workflow.metrics import CLAIM_LABELS, CLAIMS

    fig = _new_figure(4.2 * len(CLAIMS), 3.6)
    axes = fig.subplots(1, len(CLAIMS))
    n = len(rows)
    for ax, (key, limit) in zip(axes, CLAIMS.items(), strict=True):
        for c, style in (("learned", "-"), ("model_based", "--")):
            v = np.array([r[f"{c}/{key}"] for r in rows], dtype=float)
            v = np.sort(np.where(np.isfinite(v), v, np.inf))
            ax.step(v, np.arange(1, n + 1) / n, style, where="post", label=c.replace("_", "-"))
        words, unit = CLAIM_LABELS[key]
        ax.axvline(limit, color="k", lw=0.8, ls=":", label=f"claim < {limit:g} {unit}")
        ax.set_xscale("log")
        ax.set_xlabel(f"{words} [{unit}]", fontsize=8)
        ax.set_ylabel("fraction of worlds")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"Claim metrics over {n} randomised worlds (empirical CDF)")
    figs = {"claims_ecdf": fig, "claims_paired": _paired_figure(rows, CLAIMS)}
    if worst is not None:
        cascade, world, traj = worst
        label = f"{cascade.replace('_', '-')} cascade, world {world} (largest position error)"
        figs.update({f"worst_{k}": f for k, f in make_paper_figures(traj, label=label).items()})
    return figs
