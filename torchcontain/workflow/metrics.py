"""Flight metrics of a containment run, from the arrays of ``trajectories.npz``.

The claims of the paper's Section IV are checked on these numbers: position tracking error
< 0.5 m for t >= 7 s, attitude tracking error < 0.2 deg for t >= 3 s; and the project's
containment criteria: every follower within 1e-3 m of the leaders' convex hull from
t = 10 s on, followers at least 0.5 m apart at the end.

Trajectory dictionary (numpy arrays, SI units, angles in rad)
-------------------------------------------------------------
``t`` (T,) [s], strictly increasing; ``leader_pos`` (T, n_l, 3) [m]; ``follower_pos``
(T, n_f, 3) [m]; ``follower_ref_pos`` (T, n_f, 3) [m] (the observers' position
estimates, the position reference); ``follower_att`` (T, n_f, 3) and ``follower_att_ref``
(T, n_f, 3) [rad] (the attitude and ``Theta_r`` of eq. (20), the reference of the paper's
attitude claim);
``observer_error`` (T, n_f) (norm of each observer's local estimation error
``eps_oi`` of eq. (7)); optional ``hull_distance`` (T, n_f) [m] (computed with
:func:`torchcontain.sim.hull.hull_distance` when absent); optional ``follower_att_ref_tracked``
(T, n_f, 3) [rad], the smoothed reference the attitude loop tracks when it does not track
``Theta_r`` itself (the prefilter variant); optional ``follower_ref_pos_tracked`` (T, n_f, 3) [m],
the filtered position reference the position loop tracks when it does not track the observer
itself (``control.position_reference=filtered``, D42).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

from torchcontain.checks import check_real

__all__ = [
    "CLAIMS",
    "CLAIM_START_S",
    "TRAJECTORY_KEYS",
    "attitude_errors_deg",
    "flight_metrics",
    "follower_hull_distance",
    "position_errors",
    "validate_trajectory",
    "wrap_angle",
]

#: Arrays required in a trajectory dictionary (``hull_distance`` is optional).
TRAJECTORY_KEYS = (
    "t",
    "leader_pos",
    "follower_pos",
    "follower_ref_pos",
    "follower_att",
    "follower_att_ref",
    "observer_error",
)


def validate_trajectory(traj: Mapping[str, np.ndarray]) -> tuple[int, int, int]:
    """Check keys, shapes and finiteness of a trajectory dictionary; return ``(T, n_l, n_f)``.

    Raises
    ------
    TypeError
        If ``traj`` is not a mapping.
    ValueError
        Naming the offending array: missing key, wrong shape, non-finite values, or a time
        axis that is not strictly increasing.
    """
    if not isinstance(traj, Mapping) and not hasattr(traj, "files"):  # NpzFile is mapping-like
        raise TypeError(f"traj: expected a mapping of numpy arrays, got {type(traj).__name__}")
    missing = [k for k in TRAJECTORY_KEYS if k not in traj]
    if missing:
        raise ValueError(f"traj: missing arrays {missing}; required: {list(TRAJECTORY_KEYS)}")
    t = np.asarray(traj["t"])
    if t.ndim != 1 or t.shape[0] < 1:
        raise ValueError(f"traj['t']: expected shape (T,) with T >= 1, got {t.shape}")
    T = t.shape[0]
    lp, fp = np.asarray(traj["leader_pos"]), np.asarray(traj["follower_pos"])
    if lp.ndim != 3 or lp.shape[0] != T or lp.shape[2] != 3:
        raise ValueError(f"traj['leader_pos']: expected shape ({T}, n_l, 3), got {lp.shape}")
    if fp.ndim != 3 or fp.shape[0] != T or fp.shape[2] != 3:
        raise ValueError(f"traj['follower_pos']: expected shape ({T}, n_f, 3), got {fp.shape}")
    n_l, n_f = lp.shape[1], fp.shape[1]
    expected = {
        "follower_ref_pos": (T, n_f, 3),
        "follower_att": (T, n_f, 3),
        "follower_att_ref": (T, n_f, 3),
        "observer_error": (T, n_f),
    }
    for k, shape in (
        ("hull_distance", (T, n_f)),
        ("follower_att_ref_tracked", (T, n_f, 3)),
        ("follower_ref_pos_tracked", (T, n_f, 3)),
    ):
        if k in traj:
            expected[k] = shape
    for k, shape in expected.items():
        a = np.asarray(traj[k])
        if a.shape != shape:
            raise ValueError(f"traj[{k!r}]: expected shape {shape}, got {a.shape}")
    for k in ("t", "leader_pos", "follower_pos", *expected):
        a = np.asarray(traj[k])
        if not np.issubdtype(a.dtype, np.number):
            raise TypeError(f"traj[{k!r}]: expected a numeric array, got dtype {a.dtype}")
        if not np.isfinite(a).all():
            raise ValueError(
                f"traj[{k!r}]: contains NaN or Inf (first at index "
                f"{np.argwhere(~np.isfinite(a))[0].tolist()})"
            )
    if T > 1 and not (np.diff(t) > 0).all():
        raise ValueError("traj['t']: must be strictly increasing")
    return T, n_l, n_f


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to ``(-pi, pi]``."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def follower_hull_distance(leader_pos: np.ndarray, follower_pos: np.ndarray) -> np.ndarray:
    """Distance [m] of each follower to the convex hull of the leaders, shape ``(T, n_f)``.

    Exact (:func:`torchcontain.sim.hull.hull_distance`, computed in float64); 0 inside.
    """
    import torch

    from torchcontain.sim.hull import hull_distance

    d = hull_distance(
        torch.as_tensor(np.asarray(follower_pos, dtype=np.float64)),
        torch.as_tensor(np.asarray(leader_pos, dtype=np.float64)),
    )
    return d.numpy()


def _difference(traj: Mapping[str, np.ndarray], key: str, ref: str) -> np.ndarray:
    """``traj[key] - traj[ref]`` of two ``(..., 3)`` arrays of the same shape, e.g. ``(T, n_f,
    3)`` (numpy would broadcast, or fail in its own words, without naming them)."""
    a, b = np.asarray(traj[key], float), np.asarray(traj[ref], float)
    if a.shape != b.shape or a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(
            f"traj[{key!r}], traj[{ref!r}]: expected two arrays of one shape (..., 3), got "
            f"{a.shape} and {b.shape}"
        )
    return a - b


def position_errors(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    """``|p - p_ref|`` [m] per time and follower, shape ``(T, n_f)`` (any leading axes: those
    of the arrays)."""
    return np.linalg.norm(_difference(traj, "follower_pos", "follower_ref_pos"), axis=-1)


def attitude_errors_deg(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    """``Theta - Theta_ref`` wrapped to ``(-180, 180]`` deg, shape ``(T, n_f, 3)``."""
    return np.degrees(wrap_angle(_difference(traj, "follower_att", "follower_att_ref")))


def _min_separation(p: np.ndarray) -> float:
    n = p.shape[0]
    if n < 2:
        return math.nan
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    return float(d[np.triu_indices(n, 1)].min())


def _fmt(x: float) -> str:
    return f"{x:g}"


#: The pass criteria of a flight: the paper's two claims and ending inside the leaders' hull
#: (metric key -> the value it must stay strictly below).
CLAIMS = {
    "position_error_max_m_after_7s": 0.5,
    "attitude_error_max_deg_after_3s": 0.2,
    "hull_distance_max_m_after_10s": 1e-3,
}
#: Each claim's words and unit, for axes and legends.
CLAIM_LABELS = {
    "position_error_max_m_after_7s": ("largest position error, t >= 7 s", "m"),
    "attitude_error_max_deg_after_3s": ("largest attitude error, t >= 3 s", "deg"),
    "hull_distance_max_m_after_10s": ("largest distance outside the hull, t >= 10 s", "m"),
}
#: The time [s] from which each claim of :data:`CLAIMS` is measured, read from its key.
CLAIM_START_S = {k: float(re.search(r"_after_([\d.]+)s$", k).group(1)) for k in CLAIMS}


#: The keys of :func:`flight_metrics` with its default thresholds (a world that went
#: non-finite reports each as NaN).
METRIC_KEYS = (
    "position_error_max_m_after_7s",
    "attitude_error_max_deg_after_3s",
    "observer_error_max_final",
    "hull_distance_max_m_final",
    "hull_distance_max_m_after_10s",
    "min_follower_separation_m_final",
    "position_error_max_m",
    "attitude_error_max_deg",
    "t_final_s",
)


def flight_metrics(
    traj: Mapping[str, np.ndarray],
    *,
    position_after: float = 7.0,
    attitude_after: float = 3.0,
    hull_after: float = 10.0,
) -> dict[str, float]:
    """Scalar metrics of one flight (one world) for ``metrics.json``.

    Parameters
    ----------
    traj : mapping of numpy arrays
        See the module docstring (the contents of ``trajectories.npz``).
    position_after, attitude_after, hull_after : float
        Time thresholds [s] of the claims (defaults 7, 3, 10 as in the paper). They
        appear in the key names (``..._after_{value:g}s``).

    Returns
    -------
    dict[str, float]
        With the default thresholds:

        * ``position_error_max_m_after_7s``: max over followers and ``t >= 7 s`` of
          ``|p - p_ref|`` [m];
        * ``attitude_error_max_deg_after_3s``: max over followers, axes and ``t >= 3 s`` of
          ``|Theta - Theta_ref|`` [deg], differences wrapped to ``(-180, 180]``;
        * ``observer_error_max_final``: max over followers of ``observer_error`` at the last
          sample (units of that array);
        * ``hull_distance_max_m_final``, ``hull_distance_max_m_after_10s``: max distance of a
          follower to the leaders' convex hull [m] at the last sample / for ``t >= 10 s``;
        * ``min_follower_separation_m_final``: smallest pairwise follower distance at the
          last sample [m] (NaN for a single follower);
        * ``position_error_max_m``, ``attitude_error_max_deg``: the same maxima over the
          whole run;
        * ``t_final_s``: the last sample time [s];
        * only if ``traj`` has ``follower_att_ref_tracked``:
          ``attitude_error_to_tracked_ref_max_deg_after_3s``, the same maximum against the
          smoothed reference the loop tracks (a favourable variant, under its own name);
        * only if ``traj`` has ``follower_ref_pos_tracked``:
          ``position_error_to_tracked_ref_max_m_after_7s``, likewise for the position.

        A metric "after X s" is NaN when the run ends before X (``t[-1] < X``): a claim
        about an interval that was not flown is not evaluated (note: ``json.dump`` writes NaN
        as the non-standard token ``NaN``). Sample times within ``1e-9 max(1, X)`` below X
        count as ``>= X``, so that a grid like ``k * 0.01`` hits the threshold despite
        rounding.
    """
    validate_trajectory(traj)
    for name, v in (
        ("position_after", position_after),
        ("attitude_after", attitude_after),
        ("hull_after", hull_after),
    ):
        check_real(name, v, unit="s")
    t = np.asarray(traj["t"], dtype=float)
    e_p = position_errors(traj)  # (T, n_f)
    e_att = np.abs(attitude_errors_deg(traj)).max(axis=-1)  # (T, n_f)
    hull = (
        np.asarray(traj["hull_distance"], float)
        if "hull_distance" in traj
        else follower_hull_distance(traj["leader_pos"], traj["follower_pos"])
    )
    obs = np.asarray(traj["observer_error"], float)

    def after(e: np.ndarray, t0: float) -> float:
        if t[-1] < t0:
            return math.nan
        mask = t >= t0 - 1e-9 * max(1.0, abs(t0))
        return float(e[mask].max())

    out = {
        f"position_error_max_m_after_{_fmt(position_after)}s": after(e_p, position_after),
        f"attitude_error_max_deg_after_{_fmt(attitude_after)}s": after(e_att, attitude_after),
        "observer_error_max_final": float(obs[-1].max()),
        "hull_distance_max_m_final": float(hull[-1].max()),
        f"hull_distance_max_m_after_{_fmt(hull_after)}s": after(hull, hull_after),
        "min_follower_separation_m_final": _min_separation(
            np.asarray(traj["follower_pos"], float)[-1]
        ),
        "position_error_max_m": float(e_p.max()),
        "attitude_error_max_deg": float(e_att.max()),
        "t_final_s": float(t[-1]),
    }
    if "follower_att_ref_tracked" in traj:
        trk = {
            "follower_att": traj["follower_att"],
            "follower_att_ref": traj["follower_att_ref_tracked"],
        }
        e_trk = np.abs(attitude_errors_deg(trk)).max(axis=-1)
        out[f"attitude_error_to_tracked_ref_max_deg_after_{_fmt(attitude_after)}s"] = after(
            e_trk, attitude_after
        )
    if "follower_ref_pos_tracked" in traj:
        e_trk = position_errors(
            {
                "follower_pos": traj["follower_pos"],
                "follower_ref_pos": traj["follower_ref_pos_tracked"],
            }
        )
        out[f"position_error_to_tracked_ref_max_m_after_{_fmt(position_after)}s"] = after(
            e_trk, position_after
        )
    return out
