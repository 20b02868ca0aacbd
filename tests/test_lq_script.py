"""``python -m train.lq --out FILE``: the JSON document of the LQ verification."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torchcontain.control.game import solve_game_are

ROOT = Path(__file__).resolve().parents[1]
KEYS = {
    "P",
    "K",
    "rel_error_P",
    "rel_error_K",
    "iterations",
    "condition_number",
    "condition_number_max",
    "wall_s",
}
# Measured (python -m train.lq): P and K within 2.7e-11, 9.7e-12 (least squares) and 2.8e-9,
# 2.1e-9 (Adam) of the game ARE.
TOL = {
    ("position", "lstsq"): 3e-10,
    ("f16", "lstsq"): 1e-10,
    ("position", "adam"): 3e-8,
    ("f16", "adam"): 3e-8,
}
MAX_ITER = {"position": 8, "f16": 8}


pytestmark = pytest.mark.usefixtures("one_thread")


def test_lq_script_writes_the_documented_json(tmp_path):
    from train.lq import main

    out = tmp_path / "sub" / "lq.json"
    # The attitude system (20 s of Adam) is learned by tests/test_irl.py.
    main(["--out", str(out), "--systems", "position", "f16"])
    doc = json.loads(out.read_text())
    names = [s["name"] for s in doc["systems"]]
    assert names == ["position", "f16"]
    for s in doc["systems"]:
        assert {"name", "A", "B", "D", "Q", "R", "gamma2", "alpha", "P_star", "results"} <= set(s)
        A, B, D, Q, R = (np.array(s[k]) for k in "ABDQR")
        sol = solve_game_are(A, B, D, Q, R, s["gamma2"], s["alpha"])
        np.testing.assert_allclose(np.array(s["P_star"]), sol.P.numpy(), rtol=1e-12)
        for solver in ("lstsq", "adam"):
            r = s["results"][solver]
            assert KEYS <= set(r)
            P, K = np.array(r["P"]), np.array(r["K"])
            assert P.shape == A.shape and K.shape == (B.shape[1], A.shape[0])
            # the reported errors are the errors of the reported matrices (K as in u = K x)
            assert r["rel_error_P"] == pytest.approx(
                np.linalg.norm(P - sol.P.numpy()) / np.linalg.norm(sol.P.numpy()),
                rel=1e-6,
                abs=1e-15,
            )
            assert r["rel_error_K"] == pytest.approx(
                np.linalg.norm(K - sol.K.numpy()) / np.linalg.norm(sol.K.numpy()),
                rel=1e-6,
                abs=1e-15,
            )
            assert (
                r["rel_error_P"] <= TOL[s["name"], solver]
                and r["rel_error_K"] <= TOL[s["name"], solver]
            )
            assert 1 <= r["iterations"] <= MAX_ITER[s["name"]] and r["converged"]
            assert r["condition_number_max"] >= r["condition_number"] >= 1 and r["wall_s"] > 0


def test_lq_script_cli_needs_out():
    proc = subprocess.run(
        [sys.executable, "-m", "train.lq"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2 and "--out" in proc.stderr


@pytest.mark.parametrize("script", ["train.lq", "train.bench"])
def test_an_existing_report_is_never_overwritten(tmp_path, script):
    import importlib

    out = tmp_path / "report.json"
    out.write_text("{}")
    with pytest.raises(SystemExit, match="report.json exists; choose another name"):
        importlib.import_module(script).main(["--out", str(out)])
    assert out.read_text() == "{}"
