"""The parallel backends of the Monte Carlo: 2 local worker processes and a local Ray instance
with 2 workers give the single-process rows; bad worker counts, a missing extra or a cluster
address that does not answer are clear errors before any flight."""

from __future__ import annotations

import builtins
import math
from pathlib import Path

import numpy as np
import pytest

from torchcontain.experiments.cluster import ClusterError, ProcessBackend, RayBackend
from torchcontain.experiments.montecarlo import monte_carlo
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.workflow.config import apply_overrides
from train.common import load_policy_checkpoint

ROOT = Path(__file__).resolve().parents[1]
#: The paper's channels: the test checks the backend, not the design (the default's integral
#: action makes these worlds' start-up ~2.5x dearer in Radau halvings: tests/test_montecarlo.py).
CKPT = str(ROOT / "checkpoints" / "paper_faithful.pt")

pytestmark = pytest.mark.xdist_group("ray")


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    return a == b


@pytest.fixture(scope="module")
def single_process():
    """4 worlds of seed 3 in chunks of 2, 0.2 s, flown in this process: ``(fly, result)``,
    ``fly(map_chunks, progress)`` the same run through another chunk map."""
    payload, cfg, policies = load_policy_checkpoint(CKPT, "cpu")
    cfg = apply_overrides(cfg, [], path=ROOT / "configs" / "montecarlo.yaml")
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)

    def fly(map_chunks=None, progress=None, in_flight=None):
        return monte_carlo(cfg, nominal, policies, payload["estimates"], 4, seed=3, chunk=2,
                           duration=0.2, map_chunks=map_chunks, progress=progress,
                           in_flight=in_flight)  # fmt: skip

    return fly, fly()


def _check_in_flight(seen):
    """The worlds flown while chunks fly: fractions of the 4 worlds, never more, rising."""
    worlds = [w for w, total in seen]
    assert {total for _, total in seen} == {4}
    assert any(0 < w < 2 for w in worlds) and any(2 < w < 4 for w in worlds), worlds
    assert max(worlds) <= 4 and worlds == sorted(worlds)


def test_the_serial_map_reports_the_flights_under_way(single_process):
    fly, alone = single_process
    seen = []
    res = fly(in_flight=lambda w, total: seen.append((w, total)))
    _check_in_flight(seen)
    # A chunk's two flights (learned, then model-based) each report their own half.
    assert any(0.9 < w < 1.1 for w, _ in seen)
    assert [r["world"] for r in res.rows] == [r["world"] for r in alone.rows]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["processes", "ray"])
def test_parallel_workers_give_the_single_process_rows(single_process, backend):
    fly, alone = single_process
    if backend == "ray":
        pytest.importorskip("ray")
    seen = []
    with ProcessBackend(2) if backend == "processes" else RayBackend(None, num_cpus=2) as b:
        assert b.workers == 2
        flying = []
        merged = fly(b.map, lambda done, total: seen.append(done),
                     lambda w, total: flying.append((w, total)))  # fmt: skip
    assert seen == [2, 4]
    if backend == "processes":  # Ray's tasks report when they return
        _check_in_flight(flying)
        assert any(0 < w < 4 and w not in (2, 4) for w, _ in flying), flying
    else:
        assert flying == []
    assert [r["world"] for r in merged.rows] == [0, 1, 2, 3]
    # The same chunks fly the same worlds with the same code: equal rows, bit for bit.
    for a, b in zip(alone.rows, merged.rows, strict=True):
        assert a.keys() == b.keys()
        bad = [k for k in a if not _same(a[k], b[k])]
        assert not bad, {k: (a[k], b[k]) for k in bad}
    assert merged.worst[1] == alone.worst[1]


def _fills_the_report_pipe(n):
    """A task whose reports (~150 kB) nobody reads: more than the pipe holds."""
    from torchcontain.experiments import cluster

    for _ in range(n):
        cluster._PROGRESS.put((0, 0, 0.5))
    return n


def _fails(n, report):
    for i in range(n):
        report(i / n)
    raise TimeoutError("a task's own timeout")  # what concurrent.futures also calls its own


@pytest.mark.slow
def test_a_backend_whose_reports_went_unread_still_closes_and_a_failed_task_raises():
    import threading

    b = ProcessBackend(1)
    assert list(b.map(_fills_the_report_pipe, [(5000,)])) == [5000]
    closing = threading.Thread(target=b.close, daemon=True)
    closing.start()
    closing.join(60)  # the worker's exit waited for its unread reports before the fix
    assert not closing.is_alive()
    seen = []
    with ProcessBackend(1) as b, pytest.raises(TimeoutError, match="a task's own timeout"):
        list(b.map(_fails, [(1000,)], on_progress=lambda k, f: seen.append(f)))


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_a_bad_worker_count_is_refused(workers):
    with pytest.raises(ValueError, match="ProcessBackend: workers: expected an integer >= 1"):
        ProcessBackend(workers)


def test_the_script_refuses_bad_workers_before_any_flight(tmp_path):
    from train.montecarlo import main

    out = tmp_path / "mc"
    for argv, msg in (
        (["--workers", "0"], r"--workers: expected an integer >= 1 or 'auto', got '0'"),
        (["--workers", "two"], r"--workers: expected an integer >= 1 or 'auto', got 'two'"),
        (["--workers", "2", "--ray"], r"--ray and --workers: choose one"),
    ):
        with pytest.raises(SystemExit, match=msg):
            main(["--checkpoint", CKPT, "--worlds", "2", "--out", str(out), *argv])
    assert not out.exists()


def test_an_address_that_does_not_answer_fails_before_any_flight(tmp_path):
    pytest.importorskip("ray")
    from train.montecarlo import main

    out = tmp_path / "mc"
    with pytest.raises(ClusterError, match=r"Ray address 127\.0\.0\.1:9 does not answer within"):
        main(["--checkpoint", CKPT, "--worlds", "2", "--out", str(out), "--ray", "127.0.0.1:9"])
    assert not out.exists()
    with pytest.raises(ClusterError, match="expected HOST:PORT"):
        RayBackend("nowhere")


def test_without_the_extra_the_backend_says_how_to_install_it(monkeypatch):
    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ClusterError, match=r"pip install -e '\.\[ray\]'"):
        RayBackend()


def test_available_memory_counts_the_cgroups_working_set(tmp_path):
    from torchcontain.experiments.cluster import available_memory

    (tmp_path / "meminfo").write_text("MemTotal: 100 kB\nMemAvailable: 8000000 kB\n")
    cg = tmp_path / "cg"
    cg.mkdir()
    assert available_memory(tmp_path / "meminfo", cg) == 8_192_000_000  # no cgroup limit read
    (cg / "memory.max").write_text("max\n")
    assert available_memory(tmp_path / "meminfo", cg) == 8_192_000_000
    # A 4 GB limit, 3 GB used of which 2 GB reclaimable page cache: 3 GB available.
    (cg / "memory.max").write_text("4000000000\n")
    (cg / "memory.current").write_text("3000000000\n")
    assert available_memory(tmp_path / "meminfo", cg) == 1_000_000_000  # no memory.stat
    (cg / "memory.stat").write_text("anon 1000000000\ninactive_file 2000000000\n")
    assert available_memory(tmp_path / "meminfo", cg) == 3_000_000_000
    assert available_memory(tmp_path / "none", tmp_path / "none") is None
