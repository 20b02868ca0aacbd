"""Acceptance tests of the training and evaluation workflow, through the scripts.

Everything runs ``python -m train.paper`` / ``python -m train.evaluate`` in subprocesses on a
tiny configuration (:data:`TINY`: the paper's channels and the smallest data sets their 57 unknowns per learner allow, a
1 s evaluation flight), so the tests check the workflow, not the quality of what is learned.

Runs (module fixture :func:`workflow`, started concurrently, one thread each):

* ``A``  uninterrupted, seed 0: the reference;
* ``A`` again (same seed, same ``--out``): must land in ``A-1``; its weights must equal A's;
* ``C``  uninterrupted, seed 1: its weights must differ from A's;
* ``B``  seed 0, SIGKILLed in the middle of the position channel's policy iteration, then
  ``--resume``d to completion: at most the last policy iteration is redone, and the final
  weights equal A's bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain.workflow.checkpoint import (
    METADATA_KEYS,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("workflow")]

REPO = Path(__file__).resolve().parents[1]
PAPER = [sys.executable, "-m", "train.paper"]
EVALUATE = [sys.executable, "-m", "train.evaluate"]

#: Position iterations of the tiny config; the kill must land strictly before the last one.
POSITION_ITERATIONS = 8
#: Tiny configuration: the paper's channels (``integral_weight=null``: 6 states, 57 unknowns
#: per learner, where the default's integral action has 99), 60 position intervals and 64
#: attitude intervals, position data at 4 ms steps in 4 parallel episodes (290 steps), a 1 s evaluation flight sampled
#: every 0.01 s. eps = 0 so that the position channel always runs POSITION_ITERATIONS
#: iterations (a wide window for the kill, independent of how fast it converges).
_TINY_SETTINGS = (
    "learner.position.integral_weight=null",
    "learner.attitude.integral_weight=null",
    "sim.position_dt=0.004",
    "learner.position.delta_T=0.064",
    "learner.position.n_intervals=60",
    "learner.position.episodes=4",
    "learner.position.warmup_s=0.2",
    f"learner.position.max_iterations={POSITION_ITERATIONS}",
    "learner.position.eps_u=0",
    "learner.position.eps_delta=0",
    "learner.attitude.n_intervals=64",
    "learner.attitude.episodes=16",
    "learner.attitude.max_iterations=6",
    "sim.duration=1.0",
    "sim.dt=0.01",
    "sim.record_every=1",
)
TINY = [a for kv in _TINY_SETTINGS for a in ("--set", kv)]
DURATION = 1.0
SAMPLE_DT = 0.01
CHANNELS = ("attitude", "position")
APPROXIMATORS = ("actor", "value", "disturbance")
KILL_CHANNEL = "position"
KILL_AFTER = 2  # kill once this many policy iterations of KILL_CHANNEL are checkpointed
TIMEOUT_S = 600

#: metrics.json keys of the paper's claims (flight metrics also under "model_based").
FLIGHT_KEYS = (
    "position_error_max_m_after_7s",
    "attitude_error_max_deg_after_3s",
    "observer_error_max_final",
    "hull_distance_max_m_final",
    "hull_distance_max_m_after_10s",
    "min_follower_separation_m_final",
)
#: Flight metrics that are NaN exactly when the flight ends before the time in their name.
WINDOWED = {
    "position_error_max_m_after_7s": 7.0,
    "attitude_error_max_deg_after_3s": 3.0,
    "hull_distance_max_m_after_10s": 10.0,
}
FIGURES = (
    "fig2_trajectories_3d",
    "fig3_observer_errors",
    "fig4_position_errors",
    "fig5_attitude_errors",
    "containment",
)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ITERATION_LINE = re.compile(r"^\[(attitude|position)\] iteration (\d+):")

# One thread per process: the runs go concurrently on a 2-core machine, and OpenMP threads of
# several processes fighting for the cores make each of them several times slower.
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# --------------------------------------------------------------------------- helpers
def _start(cmd, log: Path) -> subprocess.Popen:
    f = open(log, "w")  # noqa: SIM115 - stays open while the process runs; closed in _finish
    p = subprocess.Popen(
        [str(c) for c in cmd], cwd=REPO, env=ENV, stdout=f, stderr=subprocess.STDOUT
    )
    p.log_file, p.log_path = f, log
    return p


def _finish(p: subprocess.Popen) -> tuple[int, str]:
    try:
        rc = p.wait(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        rc = p.wait()
    p.log_file.close()
    return rc, p.log_path.read_text()


def _run(cmd, timeout=TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(c) for c in cmd],
        check=False,
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _latest(run_dir: Path) -> Path:
    return run_dir / "checkpoints" / "latest.pt"


def _counters(path: Path, attempts: int = 1) -> dict | None:
    """Counters of a checkpoint, ``None`` if there is none yet (retried while it is written)."""
    for i in range(attempts):
        try:
            return load_checkpoint(path)["counters"]
        except CheckpointError:  # missing, or (should not happen: atomic writes) being written
            if i + 1 < attempts:
                time.sleep(0.05)
    return None


def _weights(run_dir: Path) -> dict[tuple[str, str], torch.Tensor]:
    pols = load_checkpoint(_latest(run_dir))["policies"]
    return {(c, a): pols[c][a]["weight"] for c in CHANNELS for a in APPROXIMATORS}


def _iterations(stdout: str) -> dict[str, list[int]]:
    out = {c: [] for c in CHANNELS}
    for line in stdout.splitlines():
        m = ITERATION_LINE.match(line)
        if m:
            out[m.group(1)].append(int(m.group(2)))
    return out


def _kill_mid_training(run_dir: Path) -> dict:
    """Start B, SIGKILL it once KILL_AFTER iterations of KILL_CHANNEL are checkpointed.

    The trigger is either a polled ``latest.pt`` showing the counters or the script printing
    iteration KILL_AFTER + 1 (it prints an iteration before checkpointing it, so iteration
    KILL_AFTER is on disk then). The process is stopped (SIGSTOP) first, so that the counters
    read next are exactly those at the kill.
    """
    proc = subprocess.Popen(
        [str(c) for c in PAPER + ["--out", run_dir, "--seed", "0", *TINY]],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    trigger = threading.Event()

    def reader():
        for line in proc.stdout:
            lines.append(line)
            m = ITERATION_LINE.match(line)
            if m and m.group(1) == KILL_CHANNEL and int(m.group(2)) > KILL_AFTER:
                trigger.set()
        trigger.set()  # EOF: the run ended by itself (too late) or crashed

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    deadline = time.monotonic() + TIMEOUT_S
    while not trigger.is_set() and time.monotonic() < deadline:
        c = _counters(_latest(run_dir))
        if c is not None and c[f"iterations_{KILL_CHANNEL}"] >= KILL_AFTER:
            break
        trigger.wait(0.1)
    before = None
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGSTOP)
        before = _counters(_latest(run_dir), attempts=20)
        os.kill(proc.pid, signal.SIGKILL)
    rc = proc.wait()
    thread.join(timeout=30)
    after = _counters(_latest(run_dir), attempts=20)
    return {
        "rc": rc,
        "stdout": "".join(lines),
        "before": before,
        "after": after,
        "metrics_written": (run_dir / "metrics.json").exists(),
    }


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def workflow(tmp_path_factory):
    base = tmp_path_factory.mktemp("workflow")
    t0 = time.perf_counter()
    a = _start(PAPER + ["--out", base / "A", "--seed", "0", "--quiet", *TINY], base / "A.log")
    # The second seed-0 run must find A's directory already claimed.
    while not (base / "A").is_dir() and a.poll() is None:
        time.sleep(0.05)
    d = _start(PAPER + ["--out", base / "A", "--seed", "0", "--quiet", *TINY], base / "D.log")
    c = _start(PAPER + ["--out", base / "C", "--seed", "1", "--quiet", *TINY], base / "C.log")
    killed = _kill_mid_training(base / "B")
    resumed = _run(PAPER + ["--out", base / "B", "--seed", "0", "--resume", *TINY])
    out = {
        "base": base,
        "A": base / "A",
        "A-1": base / "A-1",
        "B": base / "B",
        "C": base / "C",
        "killed": killed,
        "resumed": resumed,
    }
    for name, p in (("A", a), ("D", d), ("C", c)):
        out[f"{name}_rc"], out[f"{name}_log"] = _finish(p)
    out["wall_s"] = time.perf_counter() - t0
    return out


def _require(wf, name):
    rc, log = wf[f"{name}_rc"], wf[f"{name}_log"]
    assert rc == 0, f"run {name} failed (exit {rc}):\n{log[-4000:]}"


def _require_resume(wf):
    r = wf["resumed"]
    assert r.returncode == 0, (
        f"resumed run failed (exit {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    )


@pytest.fixture(scope="module")
def evaluations(workflow, tmp_path_factory):
    """``train.evaluate`` on A's checkpoint: default device and ``--device cpu``, concurrently."""
    _require(workflow, "A")
    base = tmp_path_factory.mktemp("evaluate")
    ckpt = _latest(workflow["A"])
    procs = {
        "default": _start(
            EVALUATE
            + ["--checkpoint", ckpt, "--out", base / "default", "--duration", DURATION, "--quiet"],
            base / "default.log",
        ),
        "cpu": _start(
            EVALUATE
            + [
                "--checkpoint",
                ckpt,
                "--out",
                base / "cpu",
                "--duration",
                DURATION,
                "--device",
                "cpu",
                "--quiet",
            ],
            base / "cpu.log",
        ),
    }
    out = {}
    for k, p in procs.items():
        rc, log = _finish(p)
        out[k] = {"rc": rc, "log": log, "dir": base / k}
    return out


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def _events(run_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    ea.Reload()
    return ea


def _same(x: float, y: float) -> bool:
    return (math.isnan(x) and math.isnan(y)) or x == y


# --------------------------------------------------------------------------- 1. kill and resume
def test_kill_lands_in_the_middle_of_policy_iteration(workflow):
    k = workflow["killed"]
    assert k["rc"] == -signal.SIGKILL, (
        f"the run was not killed (exit {k['rc']}):\n{k['stdout'][-3000:]}"
    )
    assert k["before"] is not None and k["after"] is not None, k["stdout"][-3000:]
    # SIGSTOP then SIGKILL: nothing was written between the two reads.
    assert k["after"] == k["before"]
    c = k["after"]
    assert c["stage"] == KILL_CHANNEL, (
        f"killed at stage {c['stage']!r}, expected {KILL_CHANNEL!r}: {c}"
    )
    assert KILL_AFTER <= c[f"iterations_{KILL_CHANNEL}"] < POSITION_ITERATIONS, (
        f"the kill did not land inside the {KILL_CHANNEL} policy iteration: {c}"
    )
    assert not k["metrics_written"]


def test_resume_continues_from_the_checkpoint_counters(workflow):
    _require_resume(workflow)
    k, out = workflow["killed"], workflow["resumed"].stdout
    assert f"run directory: {workflow['B']} (resuming)" in out, out[-2000:]
    saved = k["after"][f"iterations_{KILL_CHANNEL}"]
    done_before_kill = max(_iterations(k["stdout"])[KILL_CHANNEL])  # printed before its checkpoint
    its = _iterations(out)
    # The attitude channel was finished before the kill: nothing of it is redone.
    assert its["attitude"] == [], f"the resumed run redid attitude iterations {its['attitude']}"
    assert its[KILL_CHANNEL], f"the resumed run printed no {KILL_CHANNEL} iteration:\n{out[-2000:]}"
    first = its[KILL_CHANNEL][0]
    # Every checkpointed iteration is kept; at most the one in flight at the kill is redone.
    assert first == saved + 1, (
        f"resumed at {KILL_CHANNEL} iteration {first}, checkpoint held {saved}"
    )
    assert 0 <= done_before_kill - saved <= 1, (done_before_kill, saved)
    assert its[KILL_CHANNEL] == list(range(first, POSITION_ITERATIONS + 1))
    final = load_checkpoint(_latest(workflow["B"]))["counters"]
    _require(workflow, "A")
    assert final == load_checkpoint(_latest(workflow["A"]))["counters"]
    # A writer killed mid-write leaves at most a temporary file, removed on resume.
    assert not list((workflow["B"] / "checkpoints").glob(".*tmp*"))


def test_resumed_weights_equal_uninterrupted_run(workflow):
    _require(workflow, "A")
    _require_resume(workflow)
    wa, wb = _weights(workflow["A"]), _weights(workflow["B"])
    differ = {k: float((wa[k] - wb[k]).abs().max()) for k in wa if not torch.equal(wa[k], wb[k])}
    assert not differ, (
        f"killed+resumed run differs from the uninterrupted one (max abs diff): {differ}"
    )


def test_a_finished_run_resumes_with_other_display_settings(workflow, tmp_path):
    # A finished run (A, written with --quiet) resumed without --quiet: nothing is relearned,
    # the policies stay bit for bit, and its evaluation flies again. Both once failed: the
    # finished stage was looked up among the channels, and log.quiet counted as configuration.
    _require(workflow, "A")
    run = tmp_path / "A"
    shutil.copytree(workflow["A"], run)
    res = _run(PAPER + ["--out", run, "--seed", "0", "--resume", *TINY])
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"run directory: {run} (resuming)" in res.stdout
    assert _iterations(res.stdout) == {c: [] for c in CHANNELS}
    wa, wr = _weights(workflow["A"]), _weights(run)
    assert all(torch.equal(wa[k], wr[k]) for k in wa)
    assert json.loads((run / "metrics.json").read_text())["policy_iterations_position"] == (
        POSITION_ITERATIONS
    )


# --------------------------------------------------------------------------- 2. determinism
def test_same_seed_gives_identical_weights(workflow):
    _require(workflow, "A")
    _require(workflow, "D")
    wa, wd = _weights(workflow["A"]), _weights(workflow["A-1"])
    for k, w in wa.items():
        assert torch.isfinite(w).all(), k
    differ = {k: float((wa[k] - wd[k]).abs().max()) for k in wa if not torch.equal(wa[k], wd[k])}
    assert not differ, f"two seed-0 runs differ (max abs diff per approximator): {differ}"


def test_different_seed_gives_different_weights(workflow):
    _require(workflow, "A")
    _require(workflow, "C")
    wa, wc = _weights(workflow["A"]), _weights(workflow["C"])
    same = [k for k in wa if torch.equal(wa[k], wc[k])]
    assert not same, f"seeds 0 and 1 learned identical weights for {same}"


# --------------------------------------------------------------------------- 3. TensorBoard
def _train_tags():
    return [
        f"train/{q}/{c}"
        for q in ("bellman_residual", "policy_change_u", "policy_change_delta", "condition_number")
        for c in CHANNELS
    ]


def _expected_steps(counters: dict) -> dict[str, list[int]]:
    # Scalars are logged at the global iteration counter: attitude first, then position.
    n_a, n_p = counters["iterations_attitude"], counters["iterations_position"]
    return {"attitude": list(range(1, n_a + 1)), "position": list(range(n_a + 1, n_a + n_p + 1))}


def test_tensorboard_events(workflow):
    _require(workflow, "A")
    run = workflow["A"]
    ea = _events(run)
    tags = ea.Tags()
    counters = load_checkpoint(_latest(run))["counters"]
    steps = _expected_steps(counters)
    for tag in _train_tags():
        assert tag in tags["scalars"], f"missing scalar {tag}; found {tags['scalars']}"
        ev = ea.Scalars(tag)
        assert [e.step for e in ev] == steps[tag.rsplit("/", 1)[1]], tag
        assert all(math.isfinite(e.value) for e in ev), (tag, [e.value for e in ev])
    with open(run / "metrics.json") as f:
        metrics = json.load(f)
    final = counters["global_step"]
    claims = (
        ("eval/position_error_max_m", "position_error_max_m_after_7s"),
        ("eval/attitude_error_max_deg", "attitude_error_max_deg_after_3s"),
        ("eval/hull_distance_max_m", "hull_distance_max_m_after_10s"),
    )
    # A claim whose window the flight ends before is NaN in metrics.json and not logged
    # (tests/test_script_input.py has the flown ones of both cascades).
    unflown = [(t, k) for t, k in claims if metrics["t_final_s"] < WINDOWED[k]]
    for tag, key in unflown:
        assert math.isnan(metrics[key]) and tag not in tags["scalars"], tag
    for tag, key in (
        *(c for c in claims if c not in unflown),
        ("eval/observer_error_max_final", "observer_error_max_final"),
        ("time/sim_steps_per_s", "eval_sim_steps_per_s"),
        *((f"eval/gain_rel_error/{c}", f"gain_rel_error_{c}_max") for c in CHANNELS),
        *(
            (f"eval/value_hessian_rel_error/{c}", f"value_hessian_rel_error_{c}_max")
            for c in CHANNELS
        ),
    ):
        assert tag in tags["scalars"], f"missing scalar {tag}"
        (ev,) = ea.Scalars(tag)
        assert ev.step == final
        # TensorBoard stores float32.
        assert _same(ev.value, float(np.float32(metrics[key]))), (tag, ev.value, metrics[key])
        # The "after X s" claims are NaN for a flight shorter than X (flight_metrics' rule);
        # every value whose window was flown must be finite.
        if metrics["t_final_s"] >= WINDOWED.get(key, 0.0):
            assert math.isfinite(ev.value), (tag, ev.value)
    data_rates = [t for t in tags["scalars"] if t.startswith("time/sim_steps_per_s/")]
    assert set(data_rates) >= {f"time/sim_steps_per_s/{c}_data" for c in CHANNELS}, data_rates
    for tag in data_rates:
        assert all(math.isfinite(e.value) and e.value > 0 for e in ea.Scalars(tag)), tag
    # Hyperparameters as a markdown table, with the values actually used.
    (hp,) = [t for t in tags["tensors"] if t.startswith("config/hparams")]
    text = ea.Tensors(hp)[0].tensor_proto.string_val[0].decode()
    assert "| field | value | unit | doc |" in text
    assert re.search(r"\|\s*learner\.position\.n_intervals\s*\|\s*60\s*\|", text), text[:2000]
    assert re.search(r"\|\s*sim\.position_dt\s*\|\s*0\.004\s*\|", text)
    # The evaluation figures as images.
    for name in FIGURES:
        tag = f"eval/{name}"
        assert tag in tags["images"], f"missing image {tag}; found {tags['images']}"
        (img,) = ea.Images(tag)
        assert img.encoded_image_string.startswith(PNG_MAGIC) and img.width > 50 and img.height > 50


def test_tensorboard_resume_does_not_duplicate_steps(workflow):
    _require_resume(workflow)
    ea = _events(workflow["B"])
    tags = ea.Tags()
    assert len(list(workflow["B"].glob("events.out.tfevents.*"))) == 2  # killed run + resumed run
    for tag in tags["scalars"]:
        s = [e.step for e in ea.Scalars(tag)]
        assert s == sorted(set(s)), f"{tag}: steps {s} duplicated or out of order after the resume"
    for tag in tags["images"]:
        s = [e.step for e in ea.Images(tag)]
        assert len(s) == len(set(s)), (tag, s)
    assert [t for t in tags["tensors"] if t.startswith("config/hparams")], (
        "hparams text lost on resume"
    )


def test_tensorboard_resume_continues_the_curves(workflow):
    """One point per policy iteration, none lost at the kill: the curves continue."""
    _require_resume(workflow)
    ea = _events(workflow["B"])
    steps = _expected_steps(load_checkpoint(_latest(workflow["B"]))["counters"])
    for tag in _train_tags():
        s = [e.step for e in ea.Scalars(tag)] if tag in ea.Tags()["scalars"] else []
        want = steps[tag.rsplit("/", 1)[1]]
        missing = sorted(set(want) - set(s))
        assert s == want, (
            f"{tag}: steps {s} after kill + resume, expected {want} (missing {missing})"
        )


# --------------------------------------------------------------------------- 4. outputs
def test_metrics_json(workflow):
    _require(workflow, "A")
    run = workflow["A"]
    with open(run / "metrics.json") as f:
        m = json.load(f)
    traj = _npz(run / "trajectories.npz")
    counters = load_checkpoint(_latest(run))["counters"]
    t_final = float(traj["t"][-1])

    def check_flight(d, where):
        for k in FLIGHT_KEYS:
            assert k in d, f"{where}: missing {k}; found {sorted(d)}"
            assert type(d[k]) is float, f"{where}.{k}: expected float, got {type(d[k]).__name__}"
            if k in WINDOWED and t_final < WINDOWED[k]:
                assert math.isnan(d[k]), f"{where}.{k} = {d[k]} for a {t_final} s flight"
            else:
                assert math.isfinite(d[k]), f"{where}.{k} = {d[k]}"

    check_flight(m, "metrics")
    assert isinstance(m.get("model_based"), dict), "metrics: missing the model_based section"
    check_flight(m["model_based"], "metrics.model_based")
    for c in CHANNELS:
        k = f"policy_iterations_{c}"
        assert type(m[k]) is int and m[k] == counters[f"iterations_{c}"], (k, m[k], counters)
    for k in ("train_wall_s", "eval_wall_s"):
        assert type(m[k]) is float and math.isfinite(m[k]) and m[k] > 0, (k, m[k])
    # The flight metrics are those of trajectories.npz.
    assert m["t_final_s"] == t_final
    assert m["observer_error_max_final"] == pytest.approx(
        float(traj["observer_error"][-1].max()), rel=1e-12
    )
    p = traj["follower_pos"][-1]
    sep = min(np.linalg.norm(p[i] - p[j]) for i in range(len(p)) for j in range(i + 1, len(p)))
    assert m["min_follower_separation_m_final"] == pytest.approx(float(sep), rel=1e-12)
    if "hull_distance" in traj:
        assert m["hull_distance_max_m_final"] == pytest.approx(
            float(traj["hull_distance"][-1].max()), rel=1e-12, abs=1e-15
        )


def test_trajectories_npz(workflow):
    _require(workflow, "A")
    traj = _npz(workflow["A"] / "trajectories.npz")
    t = traj["t"]
    assert t.ndim == 1 and t.shape[0] >= 2
    T = t.shape[0]
    shapes = {
        "leader_pos": (T, 5, 3),
        "follower_pos": (T, 4, 3),
        "follower_ref_pos": (T, 4, 3),
        "follower_att": (T, 4, 3),
        "follower_att_ref": (T, 4, 3),
        "observer_error": (T, 4),
    }
    for k, shape in shapes.items():
        assert k in traj, f"trajectories.npz: missing {k}; found {sorted(traj)}"
        assert traj[k].shape == shape, (k, traj[k].shape, shape)
        assert np.issubdtype(traj[k].dtype, np.floating) and np.isfinite(traj[k]).all(), k
    assert t[0] == 0.0 and abs(t[-1] - DURATION) <= 1e-9
    dt = np.diff(t)
    assert (dt > 0).all() and dt.max() <= SAMPLE_DT * (1 + 1e-9), dt.max()
    # Angles in radians, observer error a norm.
    assert np.abs(traj["follower_att_ref"]).max() < math.pi
    assert (traj["observer_error"] >= 0).all()


def test_figures(workflow):
    _require(workflow, "A")
    import matplotlib.image

    for name in FIGURES:
        p = workflow["A"] / "figures" / f"{name}.png"
        assert p.is_file(), f"missing {p}"
        with open(p, "rb") as f:
            assert f.read(8) == PNG_MAGIC, p
        img = matplotlib.image.imread(p)
        assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50, (p, img.shape)
        assert np.ptp(img) > 0, f"{p} is blank"
    # log.animation (default on): the learned flight, 1 s at 2x speed and 10 fps = 6 frames.
    from PIL import Image

    with Image.open(workflow["A"] / "figures" / "animation.gif") as gif:
        assert gif.n_frames == 6


# --------------------------------------------------------------------------- 5. errors, run dirs
def test_existing_run_directory_is_never_overwritten(workflow):
    _require(workflow, "A")
    _require(workflow, "D")
    a, a1 = workflow["A"], workflow["A-1"]
    assert f"run directory: {a1}" in workflow["D_log"], workflow["D_log"][-2000:]
    for run in (a, a1):
        assert (
            _latest(run).is_file()
            and (run / "metrics.json").is_file()
            and (run / "config.json").is_file()
        )
        # One event file each: the second run wrote nothing into A.
        assert len(list(run.glob("events.out.tfevents.*"))) == 1, sorted(
            p.name for p in run.iterdir()
        )
    assert not (workflow["base"] / "A-2").exists()


def _bad_checkpoints(good: Path, tmp: Path) -> dict[str, Path]:
    truncated = tmp / "truncated.pt"
    data = good.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    renamed = tmp / "renamed_key.pt"
    payload = {k: v for k, v in load_checkpoint(good).items() if k not in METADATA_KEYS}
    payload["policy"] = payload.pop("policies")
    save_checkpoint(renamed, payload)
    return {"truncated": truncated, "renamed_key": renamed}


@pytest.mark.parametrize("kind", ["truncated", "renamed_key"])
def test_evaluate_rejects_a_bad_checkpoint(workflow, tmp_path, kind):
    _require(workflow, "A")
    bad = _bad_checkpoints(_latest(workflow["A"]), tmp_path)[kind]
    out = tmp_path / "eval"
    r = _run(EVALUATE + ["--checkpoint", bad, "--out", out, "--duration", DURATION, "--quiet"])
    assert r.returncode != 0, f"train.evaluate accepted a {kind} checkpoint:\n{r.stdout}"
    msg = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
    assert bad.name in msg or str(bad) in msg, f"the error does not name the file: {msg!r}"
    if kind == "truncated":
        assert re.search(r"truncat|corrupt", msg), msg
    else:
        # Names the key that is there and the one that is expected.
        assert re.search(r"""['"]policy['"]""", msg) and "policies" in msg, msg
    assert not list(tmp_path.glob("eval*/metrics.json")), "metrics written from a bad checkpoint"
    assert not list(tmp_path.glob("eval*/trajectories.npz"))


def _check_eval_outputs(ev: dict, reference: Path):
    assert ev["rc"] == 0, f"train.evaluate failed (exit {ev['rc']}):\n{ev['log'][-3000:]}"
    run = ev["dir"]
    with open(run / "metrics.json") as f:
        m = json.load(f)
    assert m["t_final_s"] == pytest.approx(DURATION)
    for name in FIGURES:
        assert (run / "figures" / f"{name}.png").stat().st_size > 0
    # Same policies, scenario and flight as the training run's own evaluation: same trajectories.
    mine, ref = _npz(run / "trajectories.npz"), _npz(reference / "trajectories.npz")
    assert sorted(mine) == sorted(ref)
    for k in ref:
        assert np.array_equal(mine[k], ref[k]), k
    return m


def test_evaluate_good_checkpoint(workflow, evaluations):
    m = _check_eval_outputs(evaluations["default"], workflow["A"])
    with open(workflow["A"] / "metrics.json") as f:
        ref = json.load(f)
    for k in FLIGHT_KEYS:
        assert _same(m[k], ref[k]), (k, m[k], ref[k])
        assert _same(m["model_based"][k], ref["model_based"][k]), k
    assert (evaluations["default"]["dir"] / "config.json").is_file()


# --------------------------------------------------------------------------- 6. devices
def test_evaluate_device_cpu_explicit(workflow, evaluations):
    _check_eval_outputs(evaluations["cpu"], workflow["A"])
    cfg = json.loads((evaluations["cpu"]["dir"] / "config.json").read_text())
    assert cfg["sim"]["device"] == "cpu"


def test_evaluate_device_cuda(workflow, evaluations, tmp_path, cuda_device):
    _require(workflow, "A")
    r = _run(
        EVALUATE
        + [
            "--checkpoint",
            _latest(workflow["A"]),
            "--out",
            tmp_path / "cuda",
            "--duration",
            DURATION,
            "--device",
            "cuda",
            "--quiet",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    mine, ref = (
        _npz(tmp_path / "cuda" / "trajectories.npz"),
        _npz(evaluations["cpu"]["dir"] / "trajectories.npz"),
    )
    for k in ("follower_pos", "follower_att", "observer_error"):
        np.testing.assert_allclose(mine[k], ref[k], rtol=1e-6, atol=1e-8, err_msg=k)


def test_best_checkpoint_holds_the_finished_policies(workflow):
    _require(workflow, "A")
    best = workflow["A"] / "checkpoints" / "best.pt"
    assert best.is_file(), "checkpoints/best.pt missing after a finished run"
    payload = load_checkpoint(best)
    assert payload["counters"]["stage"] == "done"
    latest = load_checkpoint(_latest(workflow["A"]))
    for c in ("attitude", "position"):
        assert torch.equal(
            payload["policies"][c]["actor"]["weight"], latest["policies"][c]["actor"]["weight"]
        )


@pytest.mark.parametrize(
    "script, args, message",
    [
        ("evaluate", ["--device", "gpu"], "error: --device gpu: not a torch device"),
        ("montecarlo", ["--worlds", "0"], "error: --worlds: expected an integer >= 1, got 0"),
        ("montecarlo", ["--worlds", "2", "--duration", "-1"], "error: sim.duration:"),
    ],
)
def test_script_errors_are_one_line_exit_2_and_write_nothing(
    tmp_path, capsys, script, args, message
):
    # The scripts' own checks exit as the library's errors do (status 2, through run_main as
    # `python -m` runs them), before a run directory exists; a bad device is not reported as
    # a corrupted checkpoint.
    import importlib

    from train.common import run_main

    out = tmp_path / "run"
    main = importlib.import_module(f"train.{script}").main
    with pytest.raises(SystemExit) as stop:
        run_main(main, ["--checkpoint", str(REPO / "checkpoints/paper.pt"), "--out", str(out),
                        *args])  # fmt: skip
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.strip().startswith(message), err[-2000:]
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_library_errors_are_one_line_and_exit_2(tmp_path):
    """A bad --set value: one line naming the field, exit status 2, no traceback."""
    r = subprocess.run(
        PAPER + ["--out", str(tmp_path / "bad"), "--quiet", "--set", "learner.position.gamma2=-1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert (
        r.stderr.strip().startswith("error: learner.position.gamma2:")
        and "Traceback" not in r.stderr
    )
