"""Smoke test of the benchmark script (tiny sizes, eager only; the numbers are not checked)."""

import json

import pytest

from train import bench  # the script; its sections live in torchcontain.experiments.bench


def test_bench_writes_the_documented_json(tmp_path):
    out = tmp_path / "bench.json"
    report = bench.main(
        [
            "--out",
            str(out),
            "--quick",
            "--vehicles",
            "1,8",
            "--device",
            "cpu",
            "--worlds",
            "1",
            "--sections",
            "closed_loop,vehicles,paper_team,baselines,roofline",
        ]
    )
    data = json.loads(out.read_text())
    assert data.keys() >= {
        "results",
        "paper_team_step_us",
        "paper_team_ros2_step_us",
        "baselines",
        "roofline",
        "ratios",
        "machine",
    }
    assert {(r["vehicles"], r["dtype"], r["mode"]) for r in data["results"]} == {
        (n, d, "eager") for n in (1, 8) for d in ("float32", "float64")
    }
    for r in data["results"]:
        assert r.keys() >= {"vehicles", "dtype", "mode", "device", "vehicle_steps_per_s"}
        assert r["device"] == "cpu" and r["vehicle_steps_per_s"] > 0
    assert data["baselines"]["scipy_solve_ivp_vehicle_steps_per_s"] > 0
    assert data["baselines"]["numpy_rk4_vehicle_steps_per_s"] > 0
    assert data["paper_team_step_us"] > 0 and data["paper_team_ros2_step_us"] > 0
    assert data["roofline"]["float32"]["roof_vehicle_steps_per_s"] > 0
    assert report["ratios"] == data["ratios"]
    assert [name for name, _ in bench.SECTIONS][:3] == ["closed_loop", "vehicles", "paper_team"]
    # The closed loop: the learned cascade of the released checkpoint, as users fly it.
    keys = {
        "worlds",
        "dtype",
        "mode",
        "device",
        "integrator",
        "flight_wall_s",
        "flown_s",
        "extrapolated",
        "follower_steps_per_s",
        "peak_rss_mb",
    }
    assert {(r["worlds"], r["dtype"]) for r in data["closed_loop"]} == {
        (1, d) for d in ("float64", "float32")
    }
    for r in data["closed_loop"]:
        assert r.keys() >= keys and r["finite"] and r["integrator"] == "radau5"
        assert r["flight_wall_s"] > 0 and r["peak_rss_mb"] > 0
        # Quick: the flight's first 0.1 s (20 steps), its wall time scaled to the 20 s.
        assert r["flown_s"] == pytest.approx(0.1) and r["extrapolated"]
        assert r["threads"] == 1  # the checkpoint's sim.threads, as train.evaluate flies it
    # The headline ratios lead with the real cascade's target, the kernel's roof after it.
    (one,) = [r for r in data["closed_loop"] if r["dtype"] == "float64"]
    ratios = data["ratios"]
    assert next(iter(ratios)) == "closed_loop_cpu_eager_1_worlds_flight_wall_s"
    met = ratios["closed_loop_cpu_eager_1_worlds_target_1s_flight_met"]
    assert met is (one["flight_wall_s"] <= 1)
    # A compiled record keeps its own key; a flight other than the paper's 20 s has no target.
    from torchcontain.experiments.bench import ratios

    compiled = {**one, "mode": "compiled", "flight_wall_s": 5.0}
    other = {**one, "worlds": 1024, "duration_s": 4.0}
    r = ratios({"closed_loop": [one, compiled, other]})
    assert r["closed_loop_cpu_eager_1_worlds_flight_wall_s"] == one["flight_wall_s"]
    assert r["closed_loop_cpu_compiled_1_worlds_flight_wall_s"] == 5.0
    assert not any(k.startswith("closed_loop_cpu_eager_1024_worlds_target") for k in r)


def test_the_closed_loop_flies_the_whole_flight_where_its_world_seconds_allow():
    from torchcontain.experiments.bench import FLIGHT_S, BenchConfig, closed_loop_flown_s

    cfg = BenchConfig()  # 2048 world-seconds a record
    assert [closed_loop_flown_s(cfg, w) for w in (1, 64, 102)] == [FLIGHT_S] * 3
    # 2048 / 300 = 6.83 s: 1365 whole steps.
    assert closed_loop_flown_s(cfg, 300) == pytest.approx(1365 * 0.005, rel=1e-12)
    assert closed_loop_flown_s(cfg, 1024) == 2.0
    assert closed_loop_flown_s(cfg, 16384) == 0.125  # 25 steps of 5 ms
    assert closed_loop_flown_s(cfg, 10**7) == 0.05  # never under 10 steps
    assert closed_loop_flown_s(BenchConfig(quick=True), 1) == 0.1


def test_an_unknown_section_is_an_error_before_any_timing():
    from torchcontain.experiments.bench import BenchConfig, run

    with pytest.raises(
        ValueError, match="^sections: unknown 'bogus'; expected some of closed_loop"
    ):
        run(BenchConfig(sections=("vehicles", "bogus")), log=None)  # log=None: nothing may run


def test_a_count_beyond_the_memory_is_an_error_before_any_timing():
    from torchcontain.experiments.bench import BenchConfig, check_memory, record_bytes

    # 0.36e9 bytes a process, 1.1e3 a vehicle; a closed-loop world 1.95e5 and its recording,
    # 4 followers x 1.3e3 bytes a sample every 10 ms: 16384 worlds fly 0.125 s, 13 samples.
    need = record_bytes(BenchConfig())
    assert need["vehicles"] == (65536, pytest.approx(0.36e9 + 65536 * 1.1e3))
    assert need["closed_loop"] == (16384, pytest.approx(0.36e9 + 16384 * (1.95e5 + 13 * 5.2e3)))
    check_memory(BenchConfig(), 6 * 10**9)  # the defaults run on a machine of 8 GB
    with pytest.raises(ValueError, match=r"^worlds: the closed_loop record of 16384 worlds "
                                         r"needs ~4.66 GB, more than the 4 GB available"):  # fmt: skip
        check_memory(BenchConfig(), 4 * 10**9)
    with pytest.raises(ValueError, match=r"^vehicles: the vehicles record of 1e\+07 vehicles"):
        check_memory(BenchConfig(vehicles=(1, 10**7)), 10**10)
    # Only the chosen sections count, quick flies the first two world counts only, and a GPU's
    # records are not this machine's memory.
    check_memory(BenchConfig(worlds=(1, 10**5), sections=("vehicles",)), 10**10)
    check_memory(BenchConfig(worlds=(1, 2, 10**5), quick=True), 10**10)
    check_memory(BenchConfig(worlds=(1, 10**5), devices=("cuda",)), 10**10)


def test_the_closed_loop_flies_the_checkpoints_own_world(tmp_path, monkeypatch):
    """A checkpoint learned on another plant is timed on that plant, at its own step and
    flight length (it used to be flown on the paper's plant at 5 ms, whatever it was)."""
    from pathlib import Path

    import torch

    from torchcontain.experiments import builders
    from torchcontain.experiments.bench import closed_loop_record
    from torchcontain.sim.actuators import RotorLag

    src = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"
    payload = torch.load(src, weights_only=True)
    payload["config"]["plant"]["rotor_tau"] = 0.02
    payload["config"]["sim"].update(dt=0.001, duration=4.0, record_every=1)
    ckpt = tmp_path / "lagged.pt"
    torch.save(payload, ckpt)
    flown = []
    real = builders.plant_controller

    def spy(scenario, controller):
        flown.append(real(scenario, controller))
        return flown[-1]

    monkeypatch.setattr(builders, "plant_controller", spy)
    r = closed_loop_record(str(ckpt), 1, "float64", "eager", "cpu", flown_s=0.003)
    assert isinstance(flown[0], RotorLag) and flown[0].tau == 0.02
    assert (r["dt"], r["duration_s"], r["flown_s"]) == (0.001, 4.0, 0.003)
    assert r["extrapolated"] and r["integrator"] == "radau5"
