"""The scripts' input checks: bad output paths, seeds, counts, devices and flag combinations
are one line ``error: ...`` before any work, and nothing is written over."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain.experiments.cluster import available_cpus, available_memory
from torchcontain.workflow.config import ConfigError
from train import bench, common, evaluate, lq, montecarlo, paper

ROOT = Path(__file__).resolve().parents[1]
CKPT = str(ROOT / "checkpoints" / "paper.pt")


def test_output_files_are_checked_before_the_work(tmp_path):
    (tmp_path / "there.json").write_text("{}")
    with pytest.raises(SystemExit, match="--out: .*there.json exists"):
        common.refuse_existing(tmp_path / "there.json")
    with pytest.raises(SystemExit, match="--export: expected a file name, got '.'"):
        common.refuse_existing("", flag="--export")
    with pytest.raises(SystemExit, match="--out: cannot write in /proc "):
        common.refuse_existing("/proc/none/x.json")
    with pytest.raises(SystemExit, match="--out: .*there.json is a file, not a directory"):
        common.refuse_existing(tmp_path / "there.json" / "x.json")
    common.refuse_existing(tmp_path / "new" / "x.json")  # nothing made: the writer makes it
    assert not (tmp_path / "new").exists()
    with pytest.raises(SystemExit, match="--out: cannot make the run directory /proc/x"):
        common.output_run_dir("/proc/x")
    with pytest.raises(SystemExit, match="there.json' exists and is not a directory"):
        common.output_run_dir(tmp_path / "there.json", resume=True)


def test_train_paper_refuses_an_existing_export_and_a_foreign_run_before_training(tmp_path):
    (tmp_path / "policy.pt").write_bytes(b"keep")
    with pytest.raises(SystemExit, match="--export: .*policy.pt exists"):
        paper.main(["--export", str(tmp_path / "policy.pt"), "--out", str(tmp_path / "run")])
    assert (tmp_path / "policy.pt").read_bytes() == b"keep" and not (tmp_path / "run").exists()
    mc = tmp_path / "mc"  # a Monte Carlo run: --resume must not train into it
    mc.mkdir()
    for name in ("worlds.csv", "summary.json", "config.json"):
        (mc / name).write_text("kept")
    with pytest.raises(SystemExit, match=r"--resume: .*mc is not a train.paper run to resume "
                                         r"\(it holds summary.json, worlds.csv and no "
                                         r"checkpoints/latest.pt\)"):  # fmt: skip
        paper.main(["--resume", "--out", str(mc)])
    assert sorted(p.name for p in mc.iterdir()) == ["config.json", "summary.json", "worlds.csv"]
    assert (mc / "config.json").read_text() == "kept"
    cpus = available_cpus()
    with pytest.raises(SystemExit, match=f"sim.threads: expected at most the {cpus} CPUs"):
        paper.main(["--set", f"sim.threads={cpus + 1}", "--out", str(tmp_path / "t")])
    assert not (tmp_path / "t").exists()
    with pytest.raises(
        ConfigError, match=r"learner.seed: expected an integer in \[0, 2\*\*64 - 1\]"
    ):
        paper.main(["--seed", str(10**23), "--out", str(tmp_path / "s")])
    # A flight that is no whole number of steps once failed after the training.
    with pytest.raises(ConfigError, match=r"sim.duration: expected an integer multiple of sim.dt"):
        paper.main(["--set", "sim.duration=0.0123", "--out", str(tmp_path / "d")])
    assert not (tmp_path / "d").exists()


def test_a_run_killed_before_its_first_checkpoint_resumes(tmp_path):
    run = tmp_path / "run"  # what train.paper writes before its first checkpoint
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "events.out.tfevents.1.vm.1.0").write_bytes(b"")
    (run / ".config.json.tmp-1").write_text("")  # a write killed midway
    paper.refuse_foreign_run(run)  # no exit
    (run / "worlds.csv").write_text("")
    with pytest.raises(SystemExit, match="holds worlds.csv and no checkpoints/latest.pt"):
        paper.refuse_foreign_run(run)


def test_threads_beyond_the_machines_cpus_are_an_error():
    class Sim:
        threads = available_cpus() + 1

    class Cfg:
        sim = Sim

    with pytest.raises(SystemExit, match=f"sim.threads: expected at most the {Sim.threads - 1} "):
        common.set_threads(Cfg)


@pytest.mark.parametrize(
    "args, match",
    [
        (["--set", "sim.device=cuda"], "--set sim.device: use --device"),
        (["--duration", "nan"], "--duration: expected a finite number of seconds, got nan"),
        (["--duration", "inf"], "--duration: expected a finite number of seconds, got inf"),
        (["--seed", str(2**64)], r"--seed: expected an integer in \[0, 2\*\*64 - 1\]"),
        (["--seed", "-5"], r"--seed: expected an integer in \[0, 2\*\*64 - 1\], got -5"),
        (
            ["--duration", "0.0123"],
            r"sim.duration: expected an integer multiple of sim.dt = "
            r"0.005, got 0.0123 \(0.0123 / 0.005 = 2.46\)",
        ),
        (["--duration", "1e308"], r"sim.duration: .* \(1e\+308 / 0.005 = inf\)"),
    ],
)
def test_evaluate_checks_its_flags_before_flying(tmp_path, args, match):
    # SystemExit or ConfigError: the script's entry point prints both as one line.
    with pytest.raises((SystemExit, ConfigError), match=match):
        evaluate.main(["--checkpoint", CKPT, "--out", str(tmp_path / "ev"), *args])
    assert not (tmp_path / "ev").exists()


def test_montecarlo_merge_takes_finished_runs_only(tmp_path):
    with pytest.raises(SystemExit, match="--merge joins runs as they were flown: --worlds, "
                                         "--set, --seed do not apply"):  # fmt: skip
        montecarlo.main(["--merge", str(tmp_path), "--worlds", "3", "--seed", "7",
                         "--set", "sim.dt=abc"])  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    (run / "worlds.csv").write_text("world,learned/failure\n")  # the header alone
    (run / "summary.json").write_text("{}")
    (run / "config.json").write_text("{}")
    with pytest.raises(SystemExit, match="run/worlds.csv holds no worlds"):
        montecarlo.main(["--merge", str(run)])
    (run / "worlds.csv").write_text("world,learned/failure\n0,\n")
    (run / "summary.json").write_text("[]")
    with pytest.raises(SystemExit, match="run/summary.json is not a run's summary"):
        montecarlo.main(["--merge", str(run)])
    (run / "summary.json").write_text("{not json")
    with pytest.raises(SystemExit, match="run: worlds.csv or summary.json is not a run's"):
        montecarlo.main(["--merge", str(run)])
    with pytest.raises(SystemExit, match=r"--seed: expected an integer in \[0, 2\*\*64 - 1\]"):
        montecarlo.main(["--checkpoint", CKPT, "--worlds", "1", "--seed", "-1",
                         "--out", str(tmp_path / "s")])  # fmt: skip


@pytest.mark.parametrize(
    "args, match",
    [
        (["--worlds", "1", "--duration", "1e300"], "one world's flight records 1e\\+302 samples"),
        (["--worlds", str(10**12)], "the rows of 1e\\+12 worlds need ~1.3e\\+07 GB"),
    ],
)
@pytest.mark.skipif(available_memory() is None, reason="the OS does not say its memory")
def test_montecarlo_refuses_a_run_beyond_the_memory_before_flying(
    tmp_path, monkeypatch, args, match
):
    from torchcontain.experiments import montecarlo as mc

    monkeypatch.setattr(mc, "_fly_chunk", lambda *a, **kw: pytest.fail("flew"))
    with pytest.raises(SystemExit, match=match):
        montecarlo.main(["--checkpoint", CKPT, "--out", str(tmp_path / "m"), "--quiet", *args])
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize(
    "args, match",
    [
        (["--worlds", "-1"], "--worlds: expected comma-separated integers >= 1, got '-1'"),
        (["--vehicles", "0"], "--vehicles: expected comma-separated integers >= 1, got '0'"),
        (["--vehicles", "1,abc"], "--vehicles: expected comma-separated integers >= 1"),
        (["--sections", "vehicles,bogus"], "--sections: unknown 'bogus'; expected some of "),
        (["--device", "potato"], "--device potato: not a torch device"),
    ],
)
def test_bench_checks_its_flags_before_timing(tmp_path, args, match):
    with pytest.raises(SystemExit, match=match):
        bench.main(["--out", str(tmp_path / "b.json"), "--quick", *args])
    assert not (tmp_path / "b.json").exists()


def test_bench_checks_its_checkpoint_before_timing_and_names_unread_flags(tmp_path, capsys):
    # A bad --checkpoint once failed only at the section that flies it, the earlier sections'
    # timings lost; a flag no chosen section reads was silently ignored.
    from torchcontain.workflow.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="'/nonexistent.pt' does not exist"):
        bench.main(["--out", str(tmp_path / "b.json"), "--quick", "--vehicles", "1",
                    "--sections", "vehicles,env", "--checkpoint", "/nonexistent.pt"])  # fmt: skip
    said = capsys.readouterr()
    assert not (tmp_path / "b.json").exists() and "[bench] vehicles" not in said.out + said.err
    bench.main(["--out", str(tmp_path / "b.json"), "--quick", "--vehicles", "1",
                "--sections", "vehicles", "--worlds", "5"])  # fmt: skip
    assert "warning: --worlds: none of the sections vehicles reads it (those that do: " in (
        capsys.readouterr().err
    )


def test_lq_checks_its_device_and_seed_before_learning(tmp_path):
    # --systems with no name once ran all three (~1 min) instead of saying so.
    with pytest.raises(SystemExit):
        lq.main(["--out", str(tmp_path / "lq.json"), "--systems"])
    with pytest.raises(SystemExit, match="--device potato: not a torch device"):
        lq.main(["--out", str(tmp_path / "lq.json"), "--device", "potato"])
    with pytest.raises(SystemExit, match=r"--seed: expected an integer in \[0, 2\*\*64 - 1\]"):
        lq.main(["--out", str(tmp_path / "lq.json"), "--seed", "-1"])
    assert not (tmp_path / "lq.json").exists()


@pytest.mark.skipif(available_memory() is None, reason="the OS does not say its memory")
def test_a_bench_record_beyond_the_memory_is_refused_before_timing(tmp_path):
    with pytest.raises(SystemExit, match=r"--vehicles: the vehicles record of 1e\+12 vehicles "
                                         r"needs ~1.1e\+06 GB"):  # fmt: skip
        bench.main(["--out", str(tmp_path / "b.json"), "--quick", "--vehicles", str(10**12)])
    assert not (tmp_path / "b.json").exists()


def test_montecarlo_warns_of_chunks_beyond_three_quarters_of_the_memory(
    tmp_path, monkeypatch, capsys
):
    from torchcontain.experiments import cluster

    class Flying(Exception):
        pass

    def fly(*a, **kw):
        raise Flying

    # 2 GB: one 20 s world (0.46 GB) fits, two processes of 2 worlds (2 x 0.47 GB) fit three
    # quarters, two processes of 64 worlds (2 x 1.12 GB) do not.
    monkeypatch.setattr(cluster, "available_memory", lambda: 2 * 10**9)
    monkeypatch.setattr(montecarlo, "monte_carlo", fly)
    args = ["--checkpoint", CKPT, "--worlds", "128", "--workers", "2", "--quiet"]
    with pytest.raises(Flying):
        montecarlo.main([*args, "--chunk", "64", "--out", str(tmp_path / "a")])
    assert ("warning: chunks of 64 worlds on 2 processes need ~2.23 GB, 112% of the 2 GB "
            "available; fewer --workers or a smaller --chunk") in capsys.readouterr().err  # fmt: skip
    with pytest.raises(Flying):
        montecarlo.main([*args, "--chunk", "2", "--out", str(tmp_path / "b")])
    assert "warning: chunks" not in capsys.readouterr().err


@pytest.mark.skipif(available_memory() is None, reason="the OS does not say its memory")
def test_a_flight_beyond_the_memory_is_refused_before_training_or_flying(tmp_path):
    # 1e300 s at 10 ms: 1e302 samples of 4 followers, beyond any machine.
    with pytest.raises(
        SystemExit, match="a batch of 2 worlds' flights records 1e\\+302 samples of 4"
    ):
        paper.main(["--set", "sim.duration=1e300", "--out", str(tmp_path / "run")])
    with pytest.raises(
        SystemExit, match="a batch of 2 worlds' flights records 1e\\+302 samples of 4"
    ):
        evaluate.main(["--checkpoint", CKPT, "--duration", "1e300", "--out", str(tmp_path / "e")])
    assert not (tmp_path / "run").exists() and not (tmp_path / "e").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_train_paper_checks_a_configured_device_before_the_run_directory(tmp_path):
    with pytest.raises(SystemExit, match="sim.device cuda: CUDA is not available"):
        paper.main(["--set", "sim.device=cuda", "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


def test_a_checkpoint_is_read_with_this_commands_display_and_its_stage_said(tmp_path, capsys):
    """A checkpoint of ``train.paper --quiet`` once made every later evaluation of it silent
    (the released paper_faithful.pt among them); one written mid-training flew without a word;
    an exported policy read as a corrupted checkpoint."""
    payload = torch.load(CKPT, weights_only=True)
    payload["config"]["log"].update(quiet=True, progress=False)
    payload["counters"].update(stage="position", iterations_position=3)
    mid = tmp_path / "mid.pt"
    torch.save(payload, mid)
    _, cfg, _ = common.load_policy_checkpoint(mid, "cpu")
    assert (cfg.log.quiet, cfg.log.progress) == (False, True)  # LogConfig's defaults
    err = capsys.readouterr().err
    assert "mid.pt was written mid-training (stage 'position', 3 position and 3 attitude" in err
    common.load_policy_checkpoint(CKPT, "cpu")
    assert capsys.readouterr().err == ""  # a finished run's checkpoint: no warning
    from train import export

    exported = tmp_path / "policy.json"
    export.main(["--checkpoint", CKPT, "--format", "json", "--out", str(exported)])
    with pytest.raises(SystemExit, match=r"policy.json' is an exported JSON policy \(train.export"):
        common.load_policy_checkpoint(exported, "cpu")


def test_ctrl_c_is_one_line_and_status_130(capsys):
    def main(argv):
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        common.run_main(main, interrupted="interrupted: kept what it had")
    assert e.value.code == 130 and capsys.readouterr().err == "interrupted: kept what it had\n"


def test_the_evaluation_logs_each_cascades_flown_claims_only(tmp_path):
    """Both cascades' claim scalars, the model-based one under ``eval/model_based/``; a claim
    whose window the flight ends before (NaN) is not logged (it once was, with a raw warning
    after the script's own one-line note); a flight gone non-finite logs its NaN."""
    from types import SimpleNamespace

    from torchcontain.workflow.metrics import METRIC_KEYS

    nan = float("nan")
    # An 8 s flight (the hull's window, t >= 10 s, not reached) whose learned cascade was
    # lost: world_metrics gives it NaN in every metric, its recording runs to the end.
    lost = dict.fromkeys(METRIC_KEYS, nan)
    flown = {
        **lost,
        "position_error_max_m_after_7s": 0.3,
        "attitude_error_max_deg_after_3s": 0.4,
        "t_final_s": 8.0,
    }
    t = np.linspace(0.0, 8.0, 5)
    ev = SimpleNamespace(
        metrics={**lost, "eval_sim_steps_per_s": 100.0, "model_based": flown},
        trajectories={"learned": {"t": t}, "model_based": {"t": t}},
        figures={},
    )
    logged = {}
    logger = SimpleNamespace(
        scalars=lambda values, step: logged.update(values), image=lambda *a: None
    )
    common.write_evaluation(ev, tmp_path, logger=logger)
    for tag in ("position_error_max_m", "attitude_error_max_deg", "observer_error_max_final"):
        assert math.isnan(logged.pop(f"eval/{tag}")), tag  # lost: its NaN, logged
    assert logged == {
        "eval/model_based/position_error_max_m": 0.3,
        "eval/model_based/attitude_error_max_deg": 0.4,
        "time/sim_steps_per_s": 100.0,
    }
