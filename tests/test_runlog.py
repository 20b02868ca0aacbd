"""Run directories, TensorBoard events (read back with EventAccumulator), progress bars."""

from __future__ import annotations

import io
import math
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchcontain.workflow.config import ExperimentConfig, config_table
from torchcontain.workflow.runlog import RunLogger, make_run_dir, run_paths
from train.common import progress

# The tags the training workflow must write (TensorBoard monitoring, README).
ISSUE_TAGS = [
    "train/bellman_residual/position",
    "train/bellman_residual/attitude",
    "train/policy_change_u/position",
    "train/policy_change_u/attitude",
    "train/policy_change_delta/position",
    "train/policy_change_delta/attitude",
    "train/condition_number/position",
    "train/condition_number/attitude",
    "eval/position_error_max_m",
    "eval/attitude_error_max_deg",
    "eval/hull_distance_max_m",
    "time/sim_steps_per_s",
]


def _events(run_dir) -> EventAccumulator:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    return acc


# ---------------------------------------------------------------- run directories


def test_make_run_dir_never_overwrites(tmp_path):
    a = make_run_dir(tmp_path / "runs", "paper")
    assert a == tmp_path / "runs" / "paper" and a.is_dir()
    (a / "config.json").write_text("{}")
    b = make_run_dir(tmp_path / "runs", "paper")
    c = make_run_dir(tmp_path / "runs", "paper")
    assert (b.name, c.name) == ("paper-1", "paper-2")
    assert (a / "config.json").read_text() == "{}"
    # Resume reuses the exact directory (and creates it when absent).
    assert make_run_dir(tmp_path / "runs", "paper", resume=True) == a
    assert make_run_dir(tmp_path / "runs", "fresh", resume=True).is_dir()
    for bad in ("", ".", "..", "a/b"):
        with pytest.raises(ValueError, match="name: expected a non-empty directory name"):
            make_run_dir(tmp_path / "runs", bad)
    (tmp_path / "runs" / "afile").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        make_run_dir(tmp_path / "runs", "afile", resume=True)
    p = run_paths(a)
    assert p.config == a / "config.json" and p.checkpoints == a / "checkpoints"
    assert p.metrics.name == "metrics.json" and p.trajectories.name == "trajectories.npz"


# ---------------------------------------------------------------- TensorBoard


def test_events_contain_namespaced_tags_with_values(tmp_path):
    values = {tag: 0.5 + i for i, tag in enumerate(ISSUE_TAGS)}
    with RunLogger(tmp_path) as log:
        for step in range(3):
            log.scalars(
                {
                    tag: torch.tensor(v * (step + 1))
                    if i % 3 == 0
                    else (np.float64(v * (step + 1)) if i % 3 == 1 else v * (step + 1))
                    for i, (tag, v) in enumerate(values.items())
                },
                step,
            )
        log.hparams_table(ExperimentConfig())
        log.text("config/notes", "**bold**")
        fig, ax = plt.subplots()
        ax.plot([0, 1], [1, 0])
        log.figure("eval/positions", fig, step=2)
    assert not plt.fignum_exists(fig.number)  # closed after logging
    acc = _events(tmp_path)
    tags = acc.Tags()
    assert set(tags["scalars"]) == set(ISSUE_TAGS)
    for tag, v in values.items():
        ev = acc.Scalars(tag)
        assert [e.step for e in ev] == [0, 1, 2]
        got = np.array([e.value for e in ev])
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, v * np.arange(1, 4), rtol=1e-6)  # float32 on disk
    assert "eval/positions" in tags["images"]
    img = acc.Images("eval/positions")[0]
    assert img.step == 2 and img.width > 0 and img.encoded_image_string[:4] == b"\x89PNG"
    assert {"config/hparams/text_summary", "config/notes/text_summary"} <= set(tags["tensors"])
    text = acc.Tensors("config/hparams/text_summary")[0].tensor_proto.string_val[0].decode()
    assert text == config_table(ExperimentConfig())


def test_resume_with_purge_step_continues_curves(tmp_path):
    with RunLogger(tmp_path) as log:
        for step in range(7):  # checkpoint after step 4, killed after logging step 6
            log.scalar("train/bellman_residual/position", 10.0 + step, step)
    with RunLogger(tmp_path, purge_step=5) as log:
        for step in range(5, 10):
            log.scalar("train/bellman_residual/position", 100.0 + step, step)
    ev = _events(tmp_path).Scalars("train/bellman_residual/position")
    assert [e.step for e in ev] == list(range(10))
    assert [e.value for e in ev] == [10.0 + s for s in range(5)] + [100.0 + s for s in range(5, 10)]


def test_tag_and_value_checks(tmp_path):
    log = RunLogger(tmp_path)
    for bad in ("loss", "bellman/residual", "/train/x", "train/", "train//x", "train/a b", 3):
        with pytest.raises(ValueError, match="tag"):
            log.scalar(bad, 1.0, 0)
    with pytest.raises(ValueError, match="tag"):
        log.text("notes", "x")
    with pytest.raises(ValueError, match=r"^step: expected an integer >= 0, got -1$"):
        log.scalar("train/x", 1.0, -1)
    with pytest.raises(ValueError, match="step"):
        log.scalar("train/x", 1.0, 1.5)
    with RunLogger(tmp_path / "numpy_step") as other:  # numpy's integers are steps (refused before)
        other.scalar("train/x", 1.0, np.int64(3))
    with pytest.raises(TypeError, match="got bool"):
        log.scalar("train/x", True, 0)
    with pytest.raises(TypeError, match="expected a real number"):
        log.scalar("train/x", torch.ones(2), 0)
    with pytest.raises(TypeError, match="matplotlib Figure"):
        log.figure("eval/fig", object(), 0)
    # A bad tag in a dict is caught before anything of the dict is written.
    with pytest.raises(ValueError, match="tag"):
        log.scalars({"train/ok": 1.0, "bad": 2.0}, 0)
    with pytest.warns(RuntimeWarning, match="non-finite value inf for 'train/cond'"):
        log.scalar("train/cond", math.inf, 0)
    log.close()
    acc = _events(tmp_path)
    assert acc.Tags()["scalars"] == ["train/cond"]
    assert acc.Scalars("train/cond")[0].value == math.inf
    # Custom namespaces.
    with RunLogger(tmp_path / "ns", namespaces=("debug",)) as log2:
        log2.scalar("debug/x", 1.0, 0)
        with pytest.raises(ValueError, match="debug/"):
            log2.scalar("train/x", 1.0, 0)


def test_a_saved_figure_is_logged_with_the_pixels_of_its_file(tmp_path):
    from PIL import Image

    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1], [1, 0], color="tab:red")
    png = tmp_path / "fig.png"
    fig.savefig(png, dpi=50)
    plt.close(fig)
    with RunLogger(tmp_path / "run") as log:
        log.image("eval/fig", png, step=3)
        (tmp_path / "not.png").write_bytes(b"GIF89a")
        with pytest.raises(ValueError, match=r"png: expected a PNG file, got '.*not\.png'"):
            log.image("eval/other", tmp_path / "not.png")
        with pytest.raises(FileNotFoundError, match="missing.png"):
            log.image("eval/other", tmp_path / "missing.png")
        with pytest.raises(ValueError, match="tag"):
            log.image("fig", png)
    (event,) = _events(tmp_path / "run").Images("eval/fig")
    with Image.open(io.BytesIO(event.encoded_image_string)) as got, Image.open(png) as want:
        assert event.step == 3 and (event.width, event.height) == want.size == (150, 100)
        assert np.array_equal(np.asarray(got.convert("RGB")), np.asarray(want.convert("RGB")))


def test_disabled_logger_writes_nothing_but_checks(tmp_path):
    run = tmp_path / "quiet"
    with RunLogger(run, enabled=False) as log:
        log.scalar("train/x", 1.0, 0)
        log.hparams_table(ExperimentConfig())
        fig = plt.figure()
        log.figure("eval/fig", fig, 0)
        assert not plt.fignum_exists(fig.number)
        with pytest.raises(ValueError):
            log.scalar("x", 1.0, 0)
    assert not run.exists()


# ---------------------------------------------------------------- progress bars


class _TTY(io.StringIO):
    def isatty(self):
        return True


def test_progress_enabled_only_on_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    bar = progress(range(5), desc="x")
    assert bar.disable and list(bar) == [0, 1, 2, 3, 4]
    tty = _TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    bar = progress(range(3), desc="iterations")
    assert not bar.disable and list(bar) == [0, 1, 2]
    bar.close()
    assert "iterations" in tty.getvalue()
    assert progress(range(3), enabled=False).disable
    with progress(10, desc="steps") as bar:  # an int is the total of a manual bar
        assert bar.total == 10 and not bar.disable
        bar.update(10)
    assert bar.n == 10


def test_progress_without_a_terminal_is_a_line_each_quarter(capsys):
    # pytest's captured stderr is no terminal: a long flight logged to a file says how far it is.
    from train.common import progress_factory

    update = progress_factory(True)("flight")
    for k in range(1, 101):
        update(k / 100)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(" after ")[0] for line in lines] == [
        f"flight: {q} %" for q in (25, 50, 75, 100)
    ]
