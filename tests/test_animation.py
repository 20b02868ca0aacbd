"""Flight animations: frames, the hull polytope, the files, the script and its errors."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from torchcontain.workflow.animation import AnimationError, animate, save_animation
from train import animate as animate_script
from train import common


def _flight(T: int = 41, dt: float = 0.05) -> dict:
    """Four leaders at the corners of a tetrahedron drifting in x, two followers flying in."""
    t = np.arange(T) * dt
    corners = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4]], float)
    lp = corners[None] + np.stack([t, 0 * t, 0 * t], -1)[:, None]
    start = np.array([[10, 10, 10], [-8, 6, 2]], float)
    centre = lp.mean(1, keepdims=True)
    w = np.exp(-t / 0.5)[:, None, None]
    fp = w * start[None] + (1 - w) * centre
    return {
        "t": t,
        "leader_pos": lp,
        "follower_pos": fp,
        "follower_ref_pos": np.repeat(centre, 2, 1),
    }


def _frames(path: Path) -> list[np.ndarray]:
    with Image.open(path) as im:
        out = []
        for k in range(im.n_frames):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB"), dtype=float))
    return out


def test_gif_has_one_frame_per_tick_and_shows_the_motion(tmp_path):
    traj = _flight()  # 2 s of flight
    out = save_animation(animate(traj, fps=5, speed=1.0), tmp_path / "a.gif")
    frames = _frames(out)
    assert len(frames) == 11  # t = 0, 0.2, ..., 2.0 s
    assert frames[0].shape == (480, 560, 3)
    moved = [np.abs(b - a).mean() for a, b in zip(frames[:-1], frames[1:], strict=True)]
    assert min(moved) > 0, "two consecutive frames are identical"


def test_hull_polytope_is_drawn(tmp_path):
    traj = _flight(T=3)
    with_hull = _frames(save_animation(animate(traj, fps=1, speed=1.0), tmp_path / "h.gif"))[0]
    flat = {**traj, "leader_pos": traj["leader_pos"][:, :2]}  # two leaders: no hull
    without = _frames(save_animation(animate(flat, fps=1, speed=1.0), tmp_path / "n.gif"))[0]
    # The translucent polytope darkens the pixels it covers.
    assert (with_hull.sum(-1) < without.sum(-1) - 30).mean() > 0.01


def test_script_writes_the_default_file_and_never_overwrites(tmp_path):
    np.savez(tmp_path / "trajectories.npz", **_flight())
    out = animate_script.main([str(tmp_path), "--fps", "5", "--speed", "2"])
    assert out == tmp_path / "figures" / "animation.gif"
    assert len(_frames(out)) == 6
    before = out.read_bytes()
    # Again (as after train.paper, which wrote animation.gif): the next free name.
    assert animate_script.main([str(tmp_path), "--fps", "1"]) == out.with_name("animation-1.gif")
    assert out.read_bytes() == before
    with pytest.raises(SystemExit, match="exists"):  # a file asked for by name is never replaced
        animate_script.main([str(tmp_path), "--out", str(out)])
    assert out.read_bytes() == before
    np.savez(tmp_path / "trajectories_model_based.npz", **_flight(T=3))
    mb = animate_script.main([str(tmp_path), "--model-based", "--fps", "1"])
    assert mb == tmp_path / "figures" / "animation_model_based.gif"
    # The .npz file itself reads as its run directory's (it once looked for
    # trajectories.npz/trajectories.npz).
    src = tmp_path / "trajectories_model_based.npz"
    assert animate_script.main([str(src), "--fps", "1"]) == mb.with_name(f"{mb.stem}-1.gif")
    with pytest.raises(SystemExit, match="--model-based: name the run directory"):
        animate_script.main([str(src), "--model-based"])
    with pytest.raises(SystemExit, match=r"none.npz: no such file$"):
        animate_script.main([str(tmp_path / "none.npz")])


@pytest.mark.parametrize(
    "args, match",
    [
        (["--out", "x.avi"], "no encoder for '.avi'"),
        (["--speed", "0"], "speed: expected a finite number > 0"),
        (["--model-based"], "trajectories_model_based.npz: no such file"),
        # 0.1 s of flight at 1e-9 s a second: 1e9 frames of 3 samples, refused before counted.
        (["--speed", "1e-9"], r"make 10000000\d\d frames, more than 100000"),
        (["--out", "/proc/x.gif"], "cannot write in /proc"),
    ],
)
def test_script_errors(tmp_path, args, match):
    np.savez(tmp_path / "trajectories.npz", **_flight(T=3))
    args = [a if a != "x.avi" else str(tmp_path / a) for a in args]
    with pytest.raises(SystemExit, match=match):
        animate_script.main([str(tmp_path), *args])


def test_a_file_that_is_not_a_trajectory_is_one_line(tmp_path):
    (tmp_path / "trajectories.npz").write_bytes(b"not a zip file")
    with pytest.raises(SystemExit, match="trajectories.npz: not a trajectories file"):
        animate_script.main([str(tmp_path)])


def test_bad_trajectory_is_a_clear_error():
    bad = {**_flight(), "follower_ref_pos": np.zeros((5, 2, 3))}
    with pytest.raises(AnimationError, match=r"follower_ref_pos \(5, 2, 3\)"):
        animate(bad)
    with pytest.raises(AnimationError, match="missing array 'leader_pos'"):
        animate({"t": np.zeros(3)})


def test_flying_scripts_skip_the_animation_with_a_message_without_encoder(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr("torchcontain.workflow.animation.encoder_available", lambda path: False)
    assert common.write_animation(_flight(T=3), tmp_path / "a.gif", label="x") is None
    assert "animation skipped: no encoder for .gif" in capsys.readouterr().err
    assert not (tmp_path / "a.gif").exists()
