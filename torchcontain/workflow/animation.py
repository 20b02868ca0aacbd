"""Flight animations from the arrays of ``trajectories.npz``.

:func:`animate` builds a :class:`FlightAnimation` of the 3D team: the leaders (squares) and
the translucent polytope of their convex hull, every follower (dot) with its trail, its
observer's reference ``p_hat_r`` (cross, same colour), and the time.
:func:`save_animation` writes it as GIF (Pillow, which matplotlib always brings) or MP4
(needs ``ffmpeg`` on the PATH; :func:`encoder_available` says), drawing each frame once;
:meth:`FlightAnimation.to_matplotlib` gives a ``FuncAnimation`` for notebooks. Like the
figures, an animation is drawn from the trajectory dictionary alone, with no pyplot state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import animation as mpl_animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from torchcontain.checks import is_real
from torchcontain.workflow.plotting import _follower_colors, _hull_faces

__all__ = ["AnimationError", "FlightAnimation", "animate", "encoder_available", "save_animation"]

_WRITERS = {".gif": "pillow", ".mp4": "ffmpeg"}


class AnimationError(ValueError):
    """An animation that cannot be built or written (bad arrays, no encoder for the format)."""


def encoder_available(path) -> bool:
    """Whether an encoder for ``path``'s format (``.gif``: Pillow, ``.mp4``: ffmpeg) is present."""
    name = _WRITERS.get(Path(path).suffix.lower())
    return name is not None and mpl_animation.writers.is_available(name)


@dataclass
class FlightAnimation:
    """``figure`` shows frame ``k`` after ``update(k)``, ``k < n_frames``, played at ``fps``."""

    figure: Figure
    update: Callable[[int], None]
    n_frames: int
    fps: float

    def to_matplotlib(self) -> mpl_animation.FuncAnimation:
        """A ``FuncAnimation`` of the frames (e.g. ``IPython.display.HTML(a.to_jshtml())``)."""
        return mpl_animation.FuncAnimation(
            self.figure, self.update, frames=self.n_frames, interval=1000.0 / self.fps
        )


#: The most frames an animation draws (slow motion repeats samples; a tiny ``speed`` would
#: ask for billions, each drawn and held in memory).
MAX_FRAMES = 100_000


def _frames(t: np.ndarray, fps: float, speed: float) -> np.ndarray:
    """Sample indices of the frames: one every ``speed / fps`` seconds of flight (at most
    :data:`MAX_FRAMES`, counted before they are made)."""
    n = math.floor((t[-1] - t[0]) * fps / speed + 1e-9) + 1
    if n > MAX_FRAMES:
        raise AnimationError(
            f"fps / speed: {fps:g} frames/s at {speed:g} s of flight a second make {n} frames, "
            f"more than {MAX_FRAMES}: lower fps or raise speed"
        )
    times = np.arange(t[0], t[-1] + 1e-9, speed / fps)
    return np.minimum(np.searchsorted(t, times - 1e-9), t.shape[0] - 1)


def animate(
    traj, *, fps: float = 10.0, speed: float = 1.0, trail_s: float = 2.0, label: str | None = None
) -> FlightAnimation:
    """Animation of a flight.

    Parameters
    ----------
    traj : mapping
        The arrays of ``trajectories.npz``: ``t`` (T,) [s], ``leader_pos`` (T, n_l, 3),
        ``follower_pos`` and ``follower_ref_pos`` (T, n_f, 3) [m].
    fps : float
        Frames per second of the file.
    speed : float
        Seconds of flight per second of animation (1: real time).
    trail_s : float
        Length of each follower's trail [s of flight].
    label : str, optional
        Shown in the title (e.g. ``"learned cascade"``).
    """
    for name, v in (("fps", fps), ("speed", speed), ("trail_s", trail_s)):
        if not (is_real(v) and np.isfinite(v) and v > 0):
            raise AnimationError(f"{name}: expected a finite number > 0, got {v!r}")
    try:
        t = np.asarray(traj["t"], float)
        lp, fp, rp = (
            np.asarray(traj[k], float) for k in ("leader_pos", "follower_pos", "follower_ref_pos")
        )
    except KeyError as e:
        raise AnimationError(f"trajectory: missing array {e.args[0]!r}") from None
    T, n_f = t.shape[0], fp.shape[1]
    if T < 2 or lp.shape[0] != T or fp.shape != (T, n_f, 3) or rp.shape != fp.shape:
        raise AnimationError(
            f"trajectory: expected t (T >= 2,), leader_pos (T, n_l, 3) and follower_pos, "
            f"follower_ref_pos (T, n_f, 3); got t {t.shape}, leader_pos {lp.shape}, "
            f"follower_pos {fp.shape}, follower_ref_pos {rp.shape}"
        )
    idx = _frames(t, fps, speed)
    cols = _follower_colors(n_f)
    # No layout engine: it would rerun on every frame (a third of the drawing time).
    fig = Figure(figsize=(7.0, 6.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    fig.subplots_adjust(left=0.02, right=0.95, bottom=0.04, top=0.94)
    # Fixed limits over the whole flight (finite samples), so motion reads as motion.
    pts = np.concatenate((lp.reshape(-1, 3), fp.reshape(-1, 3)))
    pts = pts[np.isfinite(pts).all(1)]
    lo, hi = (pts.min(0), pts.max(0)) if pts.size else (-np.ones(3), np.ones(3))
    pad = 0.05 * np.maximum(hi - lo, 1.0)
    ax.set(xlim=(lo[0] - pad[0], hi[0] + pad[0]), ylim=(lo[1] - pad[1], hi[1] + pad[1]),
           zlim=(lo[2] - pad[2], hi[2] + pad[2]), xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")  # fmt: skip
    ax.set_title("containment flight" + (f" — {label}" if label else ""), fontsize=10)
    leaders = ax.plot([], [], [], "s", color="0.25", markersize=6)[0]
    followers = [ax.plot([], [], [], "o", color=c, markersize=6)[0] for c in cols]
    refs = [ax.plot([], [], [], "x", color=c, markersize=6)[0] for c in cols]
    trails = [ax.plot([], [], [], "-", color=c, linewidth=1.2)[0] for c in cols]
    stamp = ax.text2D(0.02, 0.95, "", transform=ax.transAxes, fontsize=10)
    handles = [
        Line2D([], [], color="0.25", marker="s", linestyle="", label="leaders"),
        Line2D([], [], color="k", marker="o", linestyle="", label="followers"),
        Line2D([], [], color="k", marker="x", linestyle="", label="observer reference"),
    ]
    ax.legend(handles=handles, loc="upper right", fontsize=8)
    hull = [None]
    n_trail = max(1, int(round(trail_s / max(float(np.median(np.diff(t))), 1e-12))))

    def update(frame: int) -> None:
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        k = idx[frame]
        leaders.set_data_3d(*lp[k].T)
        for i in range(n_f):
            followers[i].set_data_3d(*fp[k, i, :, None])
            refs[i].set_data_3d(*rp[k, i, :, None])
            trails[i].set_data_3d(*fp[max(0, k - n_trail) : k + 1, i].T)
        if hull[0] is not None:
            hull[0].remove()
            hull[0] = None
        faces = _hull_faces(lp[k]) if np.isfinite(lp[k]).all() else None
        if faces is not None:
            hull[0] = Poly3DCollection(
                faces, facecolors="tab:gray", alpha=0.2, edgecolors="0.4", linewidths=0.5
            )
            ax.add_collection3d(hull[0])
        stamp.set_text(f"t = {t[k]:5.2f} s")

    return FlightAnimation(fig, update, len(idx), float(fps))


def save_animation(anim: FlightAnimation, path, dpi: float = 80.0) -> Path:
    """Write ``anim`` to ``path`` (``.gif`` or ``.mp4``); :class:`AnimationError` when the format
    is unknown or its encoder is missing."""
    path = Path(path)
    name = _WRITERS.get(path.suffix.lower())
    if name is None:
        raise AnimationError(f"{path}: unknown animation format; use .gif or .mp4")
    if not mpl_animation.writers.is_available(name):
        raise AnimationError(
            f"{path}: no {name} encoder on this machine"
            + ("; install ffmpeg or write a .gif" if name == "ffmpeg" else "")
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = mpl_animation.writers[name](fps=anim.fps)
    with writer.saving(anim.figure, str(path), dpi):
        for k in range(anim.n_frames):
            anim.update(k)
            writer.grab_frame()
    return path
