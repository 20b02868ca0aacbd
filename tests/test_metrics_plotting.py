"""Tests of torchcontain.workflow.metrics and torchcontain.workflow.plotting on synthetic trajectories with known errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.figure import Figure

from torchcontain.workflow.metrics import (
    attitude_errors_deg,
    flight_metrics,
    follower_hull_distance,
    position_errors,
    validate_trajectory,
    wrap_angle,
)
from torchcontain.workflow.plotting import FIGURE_NAMES, make_paper_figures, plot_paper_figures

# Decay rates and amplitudes of the synthetic errors (closed forms checked below).
LAM_P, LAM_A, LAM_O = 0.8, 2.0, 1.5
A_P = np.array([6.0, 4.0, 3.0, 5.0])  # initial position-error norms [m]
A_A = np.radians([20.0, 10.0, 15.0, 5.0])  # initial attitude-error amplitudes [rad]
A_O = np.array([3.0, 2.0, 1.0, 4.0])
# Targets of the followers as convex combinations of the 5 leaders (distinct, interior).
WEIGHTS = np.array(
    [
        [0.4, 0.2, 0.2, 0.1, 0.1],
        [0.1, 0.4, 0.2, 0.2, 0.1],
        [0.1, 0.1, 0.4, 0.2, 0.2],
        [0.2, 0.1, 0.1, 0.2, 0.4],
    ]
)
LEADER0 = np.array(
    [[-0.5, -0.4, -8.7], [-7.7, -4.8, -0.2], [-0.1, 0.2, 0.0], [-0.5, 9.0, -0.5], [-7.3, 5.0, 1.0]]
)  # the paper's initial leader positions


def synthetic_traj(t_end: float = 20.0, dt: float = 0.01) -> dict[str, np.ndarray]:
    t = np.arange(round(t_end / dt) + 1) * dt
    drift = np.stack((2.0 * t**1.5, 0.5 * np.sin(0.5 * t), 0.2 * t), -1)  # common leader motion
    leader = (
        LEADER0[None] + drift[:, None, :] + 0.3 * np.sin(t)[:, None, None] * LEADER0[None] / 9.0
    )
    ref = np.einsum("fl,tlk->tfk", WEIGHTS, leader)
    direction = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8], [0.0, 0.0, -1.0], [0.6, -0.8, 0.0]])
    err = A_P[None, :, None] * np.exp(-LAM_P * t)[:, None, None] * direction[None]
    follower = ref + err
    att_ref = 0.1 * np.stack((np.sin(t), np.cos(t), 0 * t), -1)[:, None, :].repeat(4, 1)
    att_err = A_A[None, :, None] * np.exp(-LAM_A * t)[:, None, None] * np.array([1.0, -0.5, 0.25])
    att = att_ref + att_err
    att[:, 1, 2] += 2 * np.pi  # a yaw that went once around: the metric must wrap it
    obs = A_O[None] * np.exp(-LAM_O * t)[:, None]
    return {
        "t": t,
        "leader_pos": leader,
        "follower_pos": follower,
        "follower_ref_pos": ref,
        "follower_att": att,
        "follower_att_ref": att_ref,
        "observer_error": obs,
    }


def test_wrap_angle():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 2 * np.pi + 0.1, -0.1 - 4 * np.pi])
    np.testing.assert_allclose(
        wrap_angle(a), [0.0, np.pi, np.pi, np.pi, 0.1, -0.1], rtol=0, atol=1e-12
    )


def test_error_helpers_name_arrays_that_differ_in_shape():
    # numpy's "operands could not be broadcast" named neither array, and (T, 1, 3) against
    # (T, 4, 3) broadcast without a word.
    a, b = np.zeros((10, 4, 3)), np.zeros((10, 1, 3))
    with pytest.raises(ValueError, match=r"^traj\['follower_pos'\], traj\['follower_ref_pos'\]: "):
        position_errors({"follower_pos": a, "follower_ref_pos": b})
    with pytest.raises(ValueError, match=r"got \(10, 4, 3\) and \(10, 1, 3\)$"):
        attitude_errors_deg({"follower_att": a, "follower_att_ref": b})
    e = position_errors({"follower_pos": a + [3.0, 4.0, 0.0], "follower_ref_pos": a})
    assert e.shape == (10, 4) and (e == 5.0).all()


def test_flight_metrics_closed_forms():
    traj = synthetic_traj()
    m = flight_metrics(traj)
    np.testing.assert_allclose(
        m["position_error_max_m_after_7s"], A_P.max() * math.exp(-LAM_P * 7), rtol=1e-12
    )
    np.testing.assert_allclose(m["position_error_max_m"], A_P.max(), rtol=1e-12)
    np.testing.assert_allclose(
        m["attitude_error_max_deg_after_3s"],
        math.degrees(A_A.max() * math.exp(-LAM_A * 3)),
        rtol=1e-9,
    )
    np.testing.assert_allclose(m["attitude_error_max_deg"], math.degrees(A_A.max()), rtol=1e-12)
    np.testing.assert_allclose(
        m["observer_error_max_final"], A_O.max() * math.exp(-LAM_O * 20), rtol=1e-12
    )
    # Final separation of the targets (the position errors have decayed to ~1e-6 m by then).
    p = traj["follower_pos"][-1]
    sep = min(np.linalg.norm(p[i] - p[j]) for i in range(4) for j in range(i + 1, 4))
    np.testing.assert_allclose(m["min_follower_separation_m_final"], sep, rtol=1e-14)
    # Interior targets: with the error decayed the followers are inside, distance exactly ~0.
    assert m["hull_distance_max_m_final"] < 1e-9
    assert m["hull_distance_max_m_after_10s"] < 1e-9
    assert m["t_final_s"] == pytest.approx(20.0, abs=1e-12)
    # Early on follower 1 (error 6 m along +x) is outside the hull: the metric sees it.
    assert follower_hull_distance(traj["leader_pos"][:1], traj["follower_pos"][:1]).max() > 0.1


def test_flight_metrics_uses_given_hull_distance_and_thresholds():
    traj = synthetic_traj(t_end=12.0)
    t = traj["t"]
    traj["hull_distance"] = np.stack([np.exp(-t) * (i + 1) for i in range(4)], -1)
    m = flight_metrics(traj, position_after=5.0, attitude_after=2.5, hull_after=11.0)
    assert set(m) == {
        "position_error_max_m_after_5s",
        "attitude_error_max_deg_after_2.5s",
        "observer_error_max_final",
        "hull_distance_max_m_final",
        "hull_distance_max_m_after_11s",
        "min_follower_separation_m_final",
        "position_error_max_m",
        "attitude_error_max_deg",
        "t_final_s",
    }
    np.testing.assert_allclose(m["hull_distance_max_m_after_11s"], 4 * math.exp(-11.0), rtol=1e-12)
    np.testing.assert_allclose(m["hull_distance_max_m_final"], 4 * math.exp(-12.0), rtol=1e-12)
    np.testing.assert_allclose(
        m["position_error_max_m_after_5s"], A_P.max() * math.exp(-LAM_P * 5), rtol=1e-12
    )


def test_flight_metrics_tracked_reference_optional():
    traj = synthetic_traj(t_end=6.0)
    lag = np.radians(0.5) * np.exp(-traj["t"])[:, None, None] * np.ones((1, 4, 3))
    traj["follower_att_ref_tracked"] = traj["follower_att_ref"] + lag
    m = flight_metrics(traj)
    # Error to the tracked (smoothed) reference = att_err - lag; its max after 3 s is at t = 3 s.
    t3 = 3.0
    expected = max(
        abs(A_A[i] * math.exp(-LAM_A * t3) * w - math.radians(0.5) * math.exp(-t3))
        for i in range(4)
        for w in (1.0, -0.5, 0.25)
    )
    np.testing.assert_allclose(
        m["attitude_error_to_tracked_ref_max_deg_after_3s"], math.degrees(expected), rtol=1e-9
    )
    assert "attitude_error_to_tracked_ref_max_deg_after_3s" not in flight_metrics(
        synthetic_traj(t_end=6.0)
    )


def test_flight_metrics_tracked_position_reference_optional():
    traj = synthetic_traj(t_end=9.0)
    # The tracked reference sits at the follower minus 0.3 m in x from 8 s on, so the error
    # to it after 7 s is 0.3 m exactly, whatever the error to the observer.
    trk = traj["follower_pos"].copy()
    trk[traj["t"] >= 8.0, :, 0] -= 0.3
    traj["follower_ref_pos_tracked"] = trk
    m = flight_metrics(traj)
    np.testing.assert_allclose(m["position_error_to_tracked_ref_max_m_after_7s"], 0.3, rtol=1e-12)
    assert (
        m["position_error_max_m_after_7s"]
        == flight_metrics(synthetic_traj(t_end=9.0))["position_error_max_m_after_7s"]
    )
    traj["follower_ref_pos_tracked"] = trk[:, :2]
    with pytest.raises(ValueError, match="follower_ref_pos_tracked"):
        flight_metrics(traj)


def test_flight_metrics_nan_for_unflown_interval():
    m = flight_metrics(synthetic_traj(t_end=5.0))
    assert math.isnan(m["position_error_max_m_after_7s"])
    assert math.isnan(m["hull_distance_max_m_after_10s"])
    assert not math.isnan(m["attitude_error_max_deg_after_3s"])


def test_a_nonfinite_world_reports_every_metric_as_nan():
    from torchcontain.experiments.evaluation import world_metrics
    from torchcontain.workflow.metrics import METRIC_KEYS

    traj = synthetic_traj()
    assert set(METRIC_KEYS) == set(flight_metrics(traj))  # the NaN report has every key
    traj["follower_pos"][500:] = np.nan
    traj["nonfinite"] = np.array("non-finite state at t = 5 s in world 0, follower 1")
    m = world_metrics(traj)
    assert all(math.isnan(m[k]) for k in METRIC_KEYS)
    assert m["nonfinite"].startswith("non-finite state at t = 5 s")


def test_follower_hull_distance_exact_outside_a_box():
    cube = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 2.0) for z in (0.0, 3.0)])
    pts = np.array([[0.5, 1.0, 1.5], [1.5, 1.0, 1.5], [2.0, 3.0, 3.0], [0.5, -0.25, 4.0]])
    d = follower_hull_distance(cube[None], pts[None])[0]
    np.testing.assert_allclose(
        d, [0.0, 0.5, math.sqrt(2.0), math.hypot(0.25, 1.0)], rtol=0, atol=1e-13
    )


def test_validate_trajectory_errors():
    traj = synthetic_traj(t_end=1.0)
    assert validate_trajectory(traj) == (101, 5, 4)
    bad = dict(traj)
    del bad["observer_error"]
    with pytest.raises(ValueError, match="observer_error"):
        flight_metrics(bad)
    bad = dict(traj, follower_att=traj["follower_att"][:, :3])
    with pytest.raises(ValueError, match="follower_att"):
        flight_metrics(bad)
    bad = dict(traj, t=traj["t"][::-1].copy())
    with pytest.raises(ValueError, match="increasing"):
        flight_metrics(bad)
    bad = dict(traj)
    bad["follower_pos"] = traj["follower_pos"].copy()
    bad["follower_pos"][3, 1, 2] = np.nan
    with pytest.raises(ValueError, match="follower_pos"):
        flight_metrics(bad)
    with pytest.raises(TypeError, match="traj"):
        flight_metrics([1, 2, 3])


def test_make_paper_figures_content():
    traj = synthetic_traj()
    figs = make_paper_figures(traj, label="synthetic")
    assert tuple(figs) == FIGURE_NAMES
    assert all(isinstance(f, Figure) for f in figs.values())
    # Fig. 4: 4 per-follower panels + the norm panel with the claim line 0.5 m on [7 s, 20 s].
    ax_norm = figs["fig4_position_errors"].axes[-1]
    assert ax_norm.get_yscale() == "log"
    segs = [s for c in ax_norm.collections for s in c.get_segments()]
    assert any(np.allclose(s, [[7.0, 0.5], [20.0, 0.5]]) for s in segs)
    ax_att = figs["fig5_attitude_errors"].axes[-1]
    segs = [s for c in ax_att.collections for s in c.get_segments()]
    assert any(np.allclose(s, [[3.0, 0.2], [20.0, 0.2]]) for s in segs)
    # Attitude panels in degrees, wrapped: the 2*pi yaw offset of follower 2 is gone.
    y = figs["fig5_attitude_errors"].axes[1].lines[2].get_ydata()
    assert np.abs(y).max() < 10.0
    ax_c = figs["containment"].axes[0]
    segs = [s for c in ax_c.collections for s in c.get_segments()]
    assert any(np.allclose(s, [[10.0, 1e-3], [20.0, 1e-3]]) for s in segs)
    # Fig. 2: two 3-D panels, the final hull drawn as a polytope in each.
    f2 = figs["fig2_trajectories_3d"]
    assert [a.name for a in f2.axes] == ["3d", "3d"]
    assert all(any(type(c).__name__ == "Poly3DCollection" for c in a.collections) for a in f2.axes)


def test_plot_paper_figures_writes_pngs(tmp_path):
    paths = plot_paper_figures(synthetic_traj(t_end=8.0, dt=0.02), tmp_path)
    assert set(paths) == set(FIGURE_NAMES)
    for name, p in paths.items():
        assert p == tmp_path / "figures" / f"{name}.png"
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_the_monte_carlo_figures_name_each_claim_with_its_unit():
    """The axes once read the raw metric keys and the limit "claim < 0.5" without a unit."""
    from torchcontain.workflow.metrics import CLAIM_LABELS, CLAIMS
    from torchcontain.workflow.plotting import make_montecarlo_figures

    assert CLAIM_LABELS.keys() == CLAIMS.keys()
    rows = [
        {f"{c}/{k}": v * (1 + w) for c in ("learned", "model_based") for k, v in CLAIMS.items()}
        for w in range(3)
    ]
    figs = make_montecarlo_figures(rows)
    ecdf, paired = figs["claims_ecdf"].axes, figs["claims_paired"].axes
    assert [a.get_xlabel() for a in ecdf] == [
        "largest position error, t >= 7 s [m]",
        "largest attitude error, t >= 3 s [deg]",
        "largest distance outside the hull, t >= 10 s [m]",
    ]
    assert ecdf[1].get_legend().get_texts()[-1].get_text() == "claim < 0.2 deg"
    assert paired[0].get_ylabel() == "learned minus model-based [m]"
