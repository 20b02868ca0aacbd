"""train.montecarlo: randomised worlds under both cascades, pass rates with Wilson intervals."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import shutil
from pathlib import Path

import pytest

from torchcontain.experiments.montecarlo import summarize, wilson_interval

#: The paper's channels: these tests check the machinery (chunks, seeds, merge, input checks),
#: not the design. The default's integral action (paper.pt, D38) makes the start-up of these
#: randomised worlds ~2.5x dearer in Radau halvings (2 worlds x 0.3 s: 178 s against 72 s,
#: the command in README "Monte Carlo"), and its Monte Carlo is in README.
CKPT = str(Path(__file__).resolve().parents[1] / "checkpoints" / "paper_faithful.pt")
Z = 1.959963984540054


def test_time_left_counts_rounds_of_chunks_flown_side_by_side():
    from train.montecarlo import time_left

    # 1024 worlds in chunks of 128 on two workers: 4 rounds of 100 s. Chunks 1 and 2 close the
    # first round at 100 s (3 rounds left), chunk 3 the second at 200 s.
    assert time_left(100.0, 128, 1024, 128, 2) == time_left(100.0, 256, 1024, 128, 2) == 300.0
    assert time_left(200.0, 384, 1024, 128, 2) == 200.0
    assert time_left(400.0, 1024, 1024, 128, 2) == 0.0
    # One worker: the worlds left at the rate so far (equal chunks; a short last one counts
    # as a chunk).
    assert time_left(50.0, 128, 512, 128, 1) == 50.0 * 384 / 128
    assert time_left(30.0, 300, 1000, 100, 1) == 30.0 * 7 / 3


def test_wilson_interval():
    # All passed: the lower bound is n / (n + z^2); none passed: the upper is z^2 / (n + z^2).
    assert wilson_interval(10, 10)[0] == pytest.approx(10 / (10 + Z * Z), rel=1e-12)
    assert wilson_interval(0, 10)[1] == pytest.approx(Z * Z / (10 + Z * Z), rel=1e-12)
    # 50 of 100: centre 0.5, half width z sqrt(0.25/100 + z^2/4e4) / (1 + z^2/100) = 0.0962.
    lo, hi = wilson_interval(50, 100)
    assert (lo + hi) / 2 == pytest.approx(0.5, abs=1e-12) and hi - lo == pytest.approx(
        2 * 0.09617, abs=1e-4
    )


def _row(k, pos, att, hull, failure=""):
    r = {"world": k}
    for c in ("learned", "model_based"):
        r |= {f"{c}/position_error_max_m_after_7s": pos, f"{c}/attitude_error_max_deg_after_3s": att,
              f"{c}/hull_distance_max_m_after_10s": hull, f"{c}/failure": failure}  # fmt: skip
    return r


def test_summary_counts_a_failed_flight_as_the_worst():
    rows = [_row(k, 0.1 * (k + 1), 0.05, 0.0) for k in range(4)]
    rows.append(_row(4, math.nan, math.nan, math.nan, "non_finite"))
    s = summarize(rows)["learned"]
    p = s["position_error_max_m_after_7s"]
    assert p["pass_fraction"] == 0.8  # 0.1 .. 0.4 pass, the NaN world fails
    assert p["p50"] == pytest.approx(0.3) and p["max"] == math.inf and p["p99"] == math.inf
    assert s["all_claims"]["pass_fraction"] == 0.8
    assert summarize(rows)["failures"]["learned"] == {
        "non_finite": 1,
        "flipped": 0,
        "outside_hull": 0,
    }


@pytest.mark.slow
def test_montecarlo_script_is_deterministic_per_world_and_checks_its_input(
    tmp_path, capsys, monkeypatch
):
    import torchcontain.experiments.montecarlo as mc
    from train.montecarlo import main

    def run(name, chunk, first=0, workers=1):  # chunk None: the default, auto
        out = tmp_path / name
        size = [] if chunk is None else ["--chunk", str(chunk)]
        s = main(["--checkpoint", CKPT, "--worlds", str(2 - first), *size,
                  "--duration", "0.3", "--out", str(out), "--seed", "4", "--quiet",
                  "--first", str(first), "--workers", str(workers)])  # fmt: skip
        with open(out / "worlds.csv") as f:
            return s, list(csv.DictReader(f)), out

    # Chunks of one world in two worker processes (the default chunk shares the two worlds
    # between the workers), then world 1 alone in this process: the same world, whichever
    # chunk and process flew it.
    s2, rows2, out = run("chunk1", None, workers=2)
    s3, rows3, _ = run("chunk2", 2)
    _, rows_first, _ = run("first1", 1, first=1)
    assert rows_first == rows2[1:]
    assert (s2["backend"], s2["workers"], s3["backend"]) == ("processes", 2, "serial")
    assert (s2["chunk"], s3["chunk"]) == (1, 2)
    assert s2["worlds"] == 2 and {"learned", "model_based", "failures"} <= set(s2)
    assert json.loads((out / "summary.json").read_text())["seed"] == 4
    # --duration is the flights' sim.duration, so config.json says how long they flew (and
    # --merge, which compares configs, refuses runs of other durations); the summary names
    # the checkpoint by its bytes too.
    assert json.loads((out / "config.json").read_text())["sim"]["duration"] == 0.3
    assert s2["duration_s"] == 0.3
    assert s2["checkpoint_sha256"] == hashlib.sha256(Path(CKPT).read_bytes()).hexdigest()
    assert (out / "figures" / "claims_ecdf.png").stat().st_size > 10_000
    assert (out / "figures" / "claims_paired.png").stat().st_size > 10_000
    # 0.3 s flights have no metric after 7 s: no p99 to compare, said so.
    assert s2["comparison"]["position_error_max_m_after_7s"]["verdict"] == "undefined"
    assert (out / "figures" / "worst_fig4_position_errors.png").is_file()
    for a, b in zip(rows2, rows3, strict=True):
        for key in a:
            if key.endswith("failure"):
                assert a[key] == b[key]
            elif "/" not in key:  # the draws: exact
                assert a[key] == b[key], key
            else:  # the flights: to rounding (D32; measured 2.3e-11 at most over both cascades)
                x, y = float(a[key]), float(b[key])
                assert (math.isnan(x) and math.isnan(y)) or abs(x - y) <= 3e-10 * max(
                    1.0, abs(x)
                ), key
    assert float(rows2[0]["mass_scale[0]"]) != float(rows2[1]["mass_scale[0]"])
    # A run stopped after its first chunk keeps that chunk's worlds (world 0) as a run of its
    # own, and without a terminal it reports one line a chunk.
    fly_chunk = mc._fly_chunk

    def stopped_at_world_1(*args, **kw):
        if args[-2] == 1:  # (start, n) of the second chunk
            raise KeyboardInterrupt
        return fly_chunk(*args, **kw)

    monkeypatch.setattr(mc, "_fly_chunk", stopped_at_world_1)
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:  # Ctrl-C: what is kept, and how to go on
        main(["--checkpoint", CKPT, "--worlds", "2", "--chunk", "1", "--duration", "0.3", "--out",
              str(tmp_path / "first0"), "--seed", "4"])  # fmt: skip
    err = capsys.readouterr().err
    assert stop.value.code == 130 and "worlds 1/2 flown" in err
    assert f"interrupted: 1 of 2 worlds kept in {tmp_path / 'first0'}" in err
    assert "--first 1 --worlds 1" in err
    # The warning of a flight too short for the claims (0.3 s: none is measured).
    assert "warning: 0.3 s flights end before these claims are measured" in err
    with open(tmp_path / "first0" / "worlds.csv") as f:
        assert list(csv.DictReader(f)) == rows2[:1]
    assert json.loads((tmp_path / "first0" / "summary.json").read_text())["worlds"] == 1
    # --merge: world 0 (the stopped run) and world 1 alone make the two-world run's files.
    merged = main(["--merge", str(tmp_path / "first0"), str(tmp_path / "first1"), "--out",
                   str(tmp_path / "merged"), "--quiet"])  # fmt: skip
    with open(tmp_path / "merged" / "worlds.csv") as f:
        assert list(csv.DictReader(f)) == rows2
    for c in ("learned", "model_based"):
        assert merged[c] == s2[c]
    assert json.dumps(merged["comparison"]) == json.dumps(s2["comparison"])  # NaN as "NaN"
    assert (tmp_path / "merged" / "figures" / "claims_ecdf.png").is_file()
    assert (merged["duration_s"], merged["checkpoint_sha256"]) == (0.3, s2["checkpoint_sha256"])
    # The checkpoint is compared by content: the same bytes at another path merge, other bytes
    # at the same path do not.
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "first1", moved)
    info = json.loads((moved / "summary.json").read_text())
    (moved / "summary.json").write_text(json.dumps({**info, "checkpoint": "/elsewhere/paper.pt"}))
    main(["--merge", str(tmp_path / "first0"), str(moved), "--out", str(tmp_path / "m2"),
          "--quiet"])  # fmt: skip
    (moved / "summary.json").write_text(json.dumps({**info, "checkpoint_sha256": "0" * 64}))
    with pytest.raises(SystemExit, match="has checkpoint_sha256 '0000"):
        main(["--merge", str(tmp_path / "first0"), str(moved), "--out", str(tmp_path / "m3")])
    del info["checkpoint_sha256"]  # a run from before the hash: its path is compared
    (moved / "summary.json").write_text(json.dumps({**info, "checkpoint": "/elsewhere/paper.pt"}))
    with pytest.raises(SystemExit, match="has checkpoint '/elsewhere/paper.pt'"):
        main(["--merge", str(tmp_path / "first0"), str(moved), "--out", str(tmp_path / "m3")])
    # A part from before the duration was recorded merges with a warning, and the merged
    # summary claims no duration or hash that not every part has.
    legacy = {k: v for k, v in info.items() if k != "duration_s"}
    (moved / "summary.json").write_text(json.dumps({**legacy, "checkpoint": CKPT}))
    capsys.readouterr()
    m4 = main(["--merge", str(tmp_path / "first0"), str(moved), "--out", str(tmp_path / "m4"),
               "--quiet"])  # fmt: skip
    assert f"{moved} predate the recorded flight duration" in capsys.readouterr().err
    assert "duration_s" not in m4 and "checkpoint_sha256" not in m4
    # A run written before a config field existed (here: its config.json without the
    # disturbance scales) merges with a newer one: both are compared as this version reads
    # them, the missing field at its default. Another value, or an unknown key, is an error.
    cfg_path = tmp_path / "first0" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["scenario"]["disturbance_force_scale"]
    cfg_path.write_text(json.dumps(cfg))
    again = main(["--merge", str(tmp_path / "first0"), str(tmp_path / "first1"), "--out",
                  str(tmp_path / "merged_old"), "--quiet"])  # fmt: skip
    assert again["learned"] == s2["learned"]
    cfg["scenario"]["disturbance_force_scale"] = 2.0
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(
        SystemExit, match=r"differ in config: scenario.disturbance_force_scale 2.0 -> 1.0"
    ):
        main(["--merge", str(tmp_path / "first0"), str(tmp_path / "first1"), "--out",
              str(tmp_path / "dup")])  # fmt: skip
    cfg["scenario"]["no_such_field"] = 1
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(SystemExit, match=r"first0/config.json: .*no_such_field"):
        main(["--merge", str(tmp_path / "first0"), str(tmp_path / "first1"), "--out",
              str(tmp_path / "dup")])  # fmt: skip
    with pytest.raises(SystemExit, match=f"world 1 is in {out} and in {tmp_path / 'first1'}"):
        main(["--merge", str(out), str(tmp_path / "first1"), "--out", str(tmp_path / "dup")])
    with pytest.raises(SystemExit, match="has no worlds.csv"):
        main(["--merge", str(tmp_path / "nothing"), "--out", str(tmp_path / "dup")])
    with pytest.raises(SystemExit, match="--first: expected an integer >= 0"):
        main(["--checkpoint", CKPT, "--worlds", "1", "--first", "-1", "--out", str(tmp_path / "b")])
    with pytest.raises(SystemExit, match="--worlds: expected an integer >= 1"):
        main(["--checkpoint", CKPT, "--worlds", "0", "--out", str(tmp_path / "bad")])
    with pytest.raises(
        SystemExit, match="--seed: expected an integer in \\[0, 2\\*\\*64 - 1\\], got -1"
    ):
        main(["--checkpoint", CKPT, "--worlds", "1", "--seed", "-1", "--out", str(tmp_path / "s")])
    for chunk in ("0", "-1", "big"):
        with pytest.raises(
            SystemExit, match=f"--chunk: expected an integer >= 1 or 'auto', got '{chunk}'"
        ):
            main(
                [
                    "--checkpoint",
                    CKPT,
                    "--worlds",
                    "1",
                    "--chunk",
                    chunk,
                    "--out",
                    str(tmp_path / "c"),
                ]
            )
    with pytest.raises(ValueError, match=r"^scenario\.n_followers: the \w+ policy is for 4"):
        main(["--checkpoint", CKPT, "--worlds", "2", "--out", str(tmp_path / "bad2"),
              "--set", "scenario.preset=random", "--set", "scenario.n_followers=8"])  # fmt: skip
    assert not (tmp_path / "bad2").exists()


def test_auto_chunk_shares_the_worlds_within_the_memory():
    from torchcontain.experiments.montecarlo import AUTO_CHUNK_MAX, auto_chunk

    # The acceptance's 1024 worlds on this project's 2 cores and ~23 GB: 2 chunks of 512.
    assert auto_chunk(1024, 2, 2001, 4, 23 * 10**9) == AUTO_CHUNK_MAX == 512
    assert auto_chunk(1024, 16, 2001, 4, None) == 64  # one chunk a worker
    assert auto_chunk(3, 2, 2001, 4, None) == 2
    # The fewest rounds of chunks of at most 512, shared evenly: 1200 worlds on 2 workers in
    # 4 chunks of 300 (not 512, 512 and 176, whose last round would leave a worker idle).
    assert auto_chunk(1200, 2, 2001, 4, None) == 300
    # Three quarters of the memory for the workers, 0.45e9 bytes a process and 1.3e3 a
    # follower-sample: 8e9 bytes on 2 workers leave 3e9 - 0.45e9 = 2.55e9 bytes a process,
    # 2.55e9 / (1.3e3 * 2001 * 4) = 245.07 worlds.
    assert auto_chunk(1024, 2, 2001, 4, 8 * 10**9) == 245
    assert auto_chunk(1024, 2, 2001, 4, 10**9) == 1  # never 0
    with pytest.raises(ValueError, match="auto_chunk: workers: expected an integer >= 1, got 0"):
        auto_chunk(8, 0, 2001, 4, None)


def test_a_run_that_cannot_fit_the_memory_is_refused():
    from torchcontain.experiments.montecarlo import check_memory, chunk_bytes

    # One paper world of 20 s at 10 ms: 0.45e9 + 1.3e3 * 2001 * 4 = 0.4604e9 bytes.
    assert chunk_bytes(1, 2001, 4) == pytest.approx(0.4604052e9)
    check_memory(1024, 2001, 4, 10**9)
    check_memory(10**12, 10**12, 4, None)  # no memory known: no check
    with pytest.raises(ValueError, match="one world's flight records 2e\\+05 samples of 4 "
                                         "followers: ~1.49 GB in its process, more than the 1 GB"):  # fmt: skip
        check_memory(1, 200_001, 4, 10**9)  # a 2000 s flight
    check_memory(1, 200_001, 4, 10**9, flights_here=False)  # on a cluster's machines, a GPU
    # train.evaluate's two cascades fly in one batch: 0.45e9 + 2 * 1.3e3 * 100_001 * 4 bytes.
    check_memory(1, 100_001, 4, 10**9)
    with pytest.raises(ValueError, match="^a batch of 2 worlds' flights records 1e\\+05 samples"):
        check_memory(1, 100_001, 4, 10**9, batch=2)
    # The rows stay here: 1.3e4 bytes a world, 1e6 worlds 13 GB.
    with pytest.raises(ValueError, match="the rows of 1e\\+06 worlds need ~13 GB in this process"):
        check_memory(10**6, 2001, 4, 10**10, flights_here=False)


def test_sensitivity_names_the_parameter_that_drives_a_metric():
    rows = []
    for k, (m, d) in enumerate([(0.8, 0.0), (0.9, 3.0), (1.0, 1.0), (1.1, 2.0), (1.2, 0.5)]):
        r = _row(k, 0.1 + abs(m - 1), 0.05 * d, 0.0)
        rows.append(r | {"mass_scale[0]": m, "disturbance_scale": d, "leader_velocity[0,0]": 0.0})
    s = summarize(rows)["sensitivity"]
    # Position error = 0.1 + |m - 1| exactly; attitude = 0.05 * disturbance scale exactly.
    assert s["position_error_max_m_after_7s"]["mass_scale"] == pytest.approx(1.0, abs=1e-12)
    assert s["attitude_error_max_deg_after_3s"]["disturbance_scale"] == pytest.approx(
        1.0, abs=1e-12
    )
    assert math.isnan(s["position_error_max_m_after_7s"]["leader_velocity"])  # not varied


def test_sensitivity_measures_a_phase_shift_on_the_circle():
    # A shift of 2 pi - 0.1 rad is 0.1 rad from the nominal phase: a metric that grows with
    # the circular distance correlates 1 with it (read as |x|, 0.046 with these shifts).
    shifts = [0.1, 2 * math.pi - 0.2, 0.3, 2 * math.pi - 0.4, math.pi]
    rows = []
    for k, x in enumerate(shifts):
        dist = abs(math.remainder(x, 2 * math.pi))
        rows.append(_row(k, 0.1 + dist, 0.05, 0.0) | {"disturbance_phase[0]": x})
    s = summarize(rows)["sensitivity"]["position_error_max_m_after_7s"]
    assert s["disturbance_phase"] == pytest.approx(1.0, abs=1e-12)


class _Asked(Exception):
    """Raised by a stand-in for the chunk flight once it has seen what a test asks."""


@pytest.mark.parametrize("threads", [1, 2])
def test_montecarlo_flies_on_the_configured_threads(tmp_path, monkeypatch, threads):
    """``sim.threads`` sets torch's CPU threads for the flights (it was once ignored here, so
    runs quoted at one thread ran on torch's default)."""
    import torch

    import torchcontain.experiments.montecarlo as mc
    from train.montecarlo import main

    seen = []

    def record(*args):
        seen.append(torch.get_num_threads())
        raise _Asked  # nothing flown: only the thread count is asked

    monkeypatch.setattr(mc, "_fly_chunk", record)
    before = torch.get_num_threads()
    try:
        with pytest.raises(_Asked):
            main(["--checkpoint", CKPT, "--worlds", "1", "--out", str(tmp_path / "t"), "--quiet",
                  "--set", f"sim.threads={threads}"])  # fmt: skip
    finally:
        torch.set_num_threads(before)
    assert seen == [threads]


@pytest.mark.parametrize("compile_, reuse, extrapolated", [(False, None, None), (True, 2, 0)])
def test_montecarlo_flies_with_the_configured_simulator_options(
    tmp_path, monkeypatch, compile_, reuse, extrapolated
):
    """``sim.compile``, ``sim.jacobian_reuse`` and ``sim.extrapolated_iterations`` reach the
    flights' simulator (compile was once ignored here: a compiled Monte Carlo flew eager, bit
    for bit the eager run)."""
    import torchcontain.experiments.montecarlo as mc
    from train.montecarlo import main

    seen = []

    def record(*args, sim_options=None, **kwargs):
        seen.append(sim_options)
        raise _Asked  # nothing flown: only the simulator's options are asked

    monkeypatch.setattr(mc, "fly", record)
    sets = ["--set", f"sim.compile={str(compile_).lower()}"]
    if reuse is not None:
        sets += ["--set", f"sim.jacobian_reuse={reuse}"]
    if extrapolated is not None:
        sets += ["--set", f"sim.extrapolated_iterations={extrapolated}"]
    with pytest.raises(_Asked):
        main(["--checkpoint", CKPT, "--worlds", "1", "--out", str(tmp_path / "t"), "--quiet",
              *sets])  # fmt: skip
    assert seen == [{"compile": compile_, "jacobian_reuse": 16 if reuse is None else reuse,
                     "extrapolated_iterations": 2 if extrapolated is None else extrapolated}]  # fmt: skip


def test_a_config_without_ranges_is_named_before_the_flights(tmp_path, monkeypatch, capsys):
    # --config replaces the acceptance's ranges; a file that sets none flies N copies of the
    # nominal world, which the run now says before flying.
    import torchcontain.experiments.montecarlo as mc
    from train.montecarlo import main

    def record(*args, **kwargs):
        raise _Asked

    monkeypatch.setattr(mc, "_fly_chunk", record)
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    for config, warned in ((str(empty), True), (str(mc.MONTE_CARLO_RANGES), False)):
        with pytest.raises(_Asked):
            main(["--checkpoint", CKPT, "--worlds", "1", "--out", str(tmp_path / "t"), "--quiet",
                  "--config", config])  # fmt: skip
        said = capsys.readouterr().err
        assert ("warning: no scenario.ranges are set (--config " in said) == warned, said


def test_more_workers_than_cpus_are_named_before_the_flights(tmp_path, monkeypatch, capsys):
    import torchcontain.experiments.cluster as cluster
    from train.montecarlo import main

    def backend(*args, **kwargs):
        raise _Asked  # no process started: only the warning before it is asked

    monkeypatch.setattr(cluster, "ProcessBackend", backend)
    n = cluster.available_cpus() + 1
    with pytest.raises(_Asked):
        main(["--checkpoint", CKPT, "--worlds", str(n), "--workers", str(n), "--out",
              str(tmp_path / "t"), "--quiet"])  # fmt: skip
    assert f"warning: --workers {n} on the {n - 1} CPUs this process may run on" in (
        capsys.readouterr().err
    )


def test_an_interrupted_run_says_what_it_kept_and_how_to_go_on(tmp_path):
    from train.montecarlo import _interrupted

    assert "no world was flown to the end" in _interrupted(0, 8, 0, tmp_path)
    # All 8 flown (stopped in the final comparison): --merge of the one run finishes it.
    assert f"--merge {tmp_path} writes" in _interrupted(8, 8, 0, tmp_path)
    # 3 of worlds 16..23 kept: the rest are worlds 19..23.
    assert "fly the other 5 with --first 19 --worlds 5" in _interrupted(3, 8, 16, tmp_path)


def test_a_chunk_releases_each_cascades_recording_before_the_next_flies(monkeypatch):
    """A chunk's recording is its memory: the learned cascade's flights, whose per-world
    arrays are views of one batch, are scored and dropped before the model-based cascade
    flies (once both were held to the chunk's end, twice the recordings), all but a copy of
    the worst world's arrays."""
    import gc
    import weakref

    import numpy as np

    import torchcontain.experiments.montecarlo as mc
    from torchcontain.experiments import load_trained, scenario_from_config
    from torchcontain.workflow.config import apply_overrides

    class Flights(list):  # plain lists and dicts take no weak references
        pass

    class Flight(dict):
        pass

    fly, alive = mc.fly, []

    def watched(*args, **kwargs):
        gc.collect()
        alive.append(sum(r() is not None for r in refs))  # earlier flights' objects still live
        out = Flights(Flight(traj) for traj in fly(*args, **kwargs))
        arrays = [v for traj in out for v in traj.values() if isinstance(v, np.ndarray)]
        assert len(arrays) > 20
        refs.extend(map(weakref.ref, [out, *out, *arrays]))
        return out

    refs = []
    monkeypatch.setattr(mc, "fly", watched)
    cfg, policies, b_hat, _ = load_trained(CKPT)
    cfg = apply_overrides(cfg, [], path=mc.MONTE_CARLO_RANGES)
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    designs = {
        "learned": (policies["position"], policies["attitude"]),
        "model_based": (policies["position"], policies["attitude"]),
    }
    rows, worst = mc._fly_chunk(cfg, nominal, designs, b_hat, 0, 0.1, 5, 2)  # worlds 5, 6
    assert alive == [0, 0]  # when the second flew, nothing of the first was left
    # 0.1 s flights have no error after 7 s (NaN, ranked infinite): the first world stands.
    assert [r["world"] for r in rows] == [5, 6] and worst[1][:2] == ("learned", 5)
    kept = [v for v in worst[1][2].values() if isinstance(v, np.ndarray)]
    assert kept and all(v.base is None for v in kept)  # copies, not views of the batch


def test_monte_carlo_checks_its_counts_and_seed_before_any_chunk_flies():
    from torchcontain.experiments.montecarlo import monte_carlo
    from torchcontain.experiments.scenarios import scenario_from_config
    from torchcontain.workflow.config import apply_overrides
    from train.common import load_policy_checkpoint

    payload, cfg, policies = load_policy_checkpoint(CKPT, "cpu")
    cfg = apply_overrides(cfg, [], path=Path(CKPT).parents[1] / "configs" / "montecarlo.yaml")
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    flown = []

    def map_chunks(fn, tasks):
        flown.extend(tasks)
        return []

    cases = [({"seed": -1}, r"seed: expected an integer in \[0, 2\*\*64 - 1\], got -1"),
             ({"seed": 2.0}, r"seed: expected an integer in \[0, 2\*\*64 - 1\], got 2.0"),
             ({"first": -3}, "first: expected an integer >= 0, got -3"),
             ({"n_worlds": 0}, "n_worlds: expected an integer >= 1, got 0"),
             ({"chunk": 0}, "chunk: expected an integer >= 1, got 0")]  # fmt: skip
    for kw, match in cases:
        args = {"n_worlds": 2, **kw}
        n = args.pop("n_worlds")
        with pytest.raises(ValueError, match=f"^{match}$"):
            monte_carlo(cfg, nominal, policies, payload["estimates"], n, map_chunks=map_chunks,
                        duration=0.1, **args)  # fmt: skip
    assert flown == []


def test_merge_names_the_worlds_missing_between_its_runs():
    from torchcontain.experiments.montecarlo_runs import world_gaps as _gaps

    assert _gaps([0, 1, 2]) == ""
    assert _gaps([0, 1, 5]) == "2-4"
    assert _gaps([0, 2, 3, 9, 10]) == "1, 4-8"
