""".ci/device, the GPU checks prepared for the device tool, runs its stages here on the CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_device_script_runs_its_stages_and_refuses_an_unknown_one(tmp_path):
    # One Monte Carlo world for 0.1 s on the CPU: the stage's command, its limit, its two
    # result files in OUT; then a stage it does not know is an error (rc 2), after the others.
    env = {**os.environ, "OUT": str(tmp_path), "DEVICE": "cpu", "WORLDS": "1",
           "DURATION": "0.1", "PYTHON": sys.executable, "TMPDIR": str(tmp_path)}  # fmt: skip
    done = subprocess.run([str(REPO / ".ci" / "device"), "montecarlo", "bogus"], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    stages = (tmp_path / "stages.txt").read_text().splitlines()
    assert stages[0].startswith("torch ") and "cuda False" in stages[0]
    assert stages[1].startswith("montecarlo: rc 0, ") and stages[1].endswith("(limit 540 s)")
    assert stages[2] == "unknown stage bogus (tests, bench, montecarlo)"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["worlds"] == 1 and summary["checkpoint"] == "checkpoints/paper.pt"
    assert len((tmp_path / "worlds.csv").read_text().splitlines()) == 2  # header and world 0
