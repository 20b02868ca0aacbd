"""The newcomer's examples run and do what they say."""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(name: str, argv: list[str]) -> dict:
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module.main(argv)


def test_bare_simulator_rollout():
    out = _run("01_simulate_team", ["--duration", "3"])
    # The observers start at their followers, 35 m of eq.-(7) error away; after 3 s they are
    # inside the hull.
    assert out["observer_error_end"] < 5.0
    assert out["hull_distance_end"] < 1e-9
    # The vertical PD's double pole at -2 1/s leaves (1 + 2t) exp(-2t) = 1.7e-2 m at 3 s.
    assert out["altitude_error_end"] == pytest.approx(1.735e-2, rel=0.1)


def test_learn_one_channel_from_a_buffer():
    out = _run("02_learn_one_channel", [])
    assert out["converged"]
    assert out["gain_error"] < 1e-9  # measured 2.6e-11


@pytest.mark.slow
def test_fly_the_released_policy():
    # 4 s into the flight the followers are still converging onto their references: measured
    # 0.297 m with the default's integral action (1.011 m with checkpoints/paper_faithful.pt);
    # the paper's claim (< 0.5 m for t >= 7 s) is tests/test_released_checkpoint.py.
    out = _run("03_fly_released_policy", ["--duration", "4"])
    assert out["position_error_end"] < 0.5


def test_ppo_baseline_runs_on_the_gymnasium_env(tmp_path):
    pytest.importorskip("gymnasium")
    # 2 worlds x 2 updates of 32 control periods, 0.4 s episodes (20 periods): 3 episodes per
    # world end, each with a finite return, and the TensorBoard events are written.
    out = _run(
        "04_ppo_baseline",
        ["--total-steps", "128", "--num-envs", "2", "--num-steps", "32", "--episode-s", "0.4",
         "--log-dir", str(tmp_path / "ppo")],
    )  # fmt: skip
    assert out["steps"] == 128 and out["episodes"] == 6
    # The discount defaults to the env's: the paper's e^(-alpha_p T), alpha_p = 0.04, T = 20 ms.
    assert out["gamma"] == pytest.approx(math.exp(-0.04 * 0.02), rel=1e-15)
    assert np.isfinite(out["return_first_half"]) and np.isfinite(out["return_second_half"])
    assert out["log_dir"] == str(tmp_path / "ppo")
    assert list((tmp_path / "ppo").glob("events.out.tfevents.*"))


def test_the_examples_refuse_bad_arguments_in_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        _run("03_fly_released_policy", ["--checkpoint", "/nonexistent/paper.pt"])
    assert (
        stop.value.code == 2 and "'/nonexistent/paper.pt' does not exist" in capsys.readouterr().err
    )
    pytest.importorskip("gymnasium")
    for argv, message in [
        (["--num-envs", "0"], "--num-envs: expected an integer >= 1, got 0"),
        (["--hidden", "0"], "--hidden: expected an integer >= 1, got 0"),
        (["--total-steps", "100"], "--total-steps: expected at least one batch, --num-envs x "
         "--num-steps = 512, got 100"),
        (["--learning-rate", "-1"], "--learning-rate: expected a finite number > 0, got -1.0"),
        (["--episode-s", "0"], "--episode-s: expected at least one 20 ms control period, got 0.0"),
        (["--seed", "-1"], "--seed: expected an integer in [0, 2**32), got -1"),
        (["--gamma", "1.5"], "--gamma: expected a discount in (0, 1], got 1.5"),
        (["--checkpoint", "/nonexistent/paper.pt"], "'/nonexistent/paper.pt' does not exist"),
    ]:  # fmt: skip
        with pytest.raises(SystemExit) as stop:
            _run("04_ppo_baseline", argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err
    for name, argv, message in [
        ("01_simulate_team", ["--duration", "-1"], "--duration: expected a finite value > 0"),
        ("01_simulate_team", ["--duration", "0.0015"], "--duration: expected an integer multiple "
         "of the simulator step dt [s] = 0.001, got 0.0015"),
        ("03_fly_released_policy", ["--duration", "nan"], "--duration: expected a finite value > 0"),
        ("03_fly_released_policy", ["--duration", "0.001"], "--duration: expected an integer "
         "multiple of the checkpoint's step sim.dt [s] = 0.005, got 0.001"),
    ]:  # fmt: skip
        with pytest.raises(SystemExit) as stop:
            _run(name, argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err
