"""Checkpoint format: safe loading, atomic writes, clear errors, strict state-dict loading."""

from __future__ import annotations

import os
import random
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import torchcontain
from torchcontain.workflow import checkpoint as ckpt
from torchcontain.workflow.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    CheckpointManager,
    CheckpointNotFoundError,
    load_checkpoint,
    load_state_dict_strict,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchcontain.workflow.config import ExperimentConfig, from_dict, to_dict


def _policy(seed: int = 0) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    m = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.Tanh(), torch.nn.Linear(8, 3))
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    return m.double()


def _payload():
    pol = _policy(0)
    opt = torch.optim.Adam(pol.parameters(), lr=1e-2)
    pol(torch.randn(5, 6, dtype=torch.float64)).square().sum().backward()
    opt.step()
    return (
        pol,
        opt,
        {
            "config": to_dict(ExperimentConfig()),
            "counters": {"iteration": 3, "sim_steps": 12345, "converged": False},
            "policies": {"position": {"follower_0": pol.state_dict()}},
            "solver": {
                "optimizer": opt.state_dict(),
                "residuals": [1.0, 0.1, 1e-3],
                "P": torch.eye(6, dtype=torch.float64),
                "pair": (1, "a"),
                "none": None,
            },
            "rng": rng_state(),
        },
    )


def _assert_same(a, b):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


# ---------------------------------------------------------------- format


def test_round_trip_and_plain_weights_only_load(tmp_path):
    pol, opt, payload = _payload()
    path = save_checkpoint(tmp_path / "c.pt", payload, step=3)
    raw = torch.load(path, weights_only=True)  # the documented promise, without our loader
    assert raw["format_version"] == FORMAT_VERSION
    assert raw["library_version"] == torchcontain.__version__
    assert raw["torch_version"] == torch.__version__
    assert raw["created"].endswith("Z") and len(raw["created"]) == 20
    assert raw["step"] == 3
    loaded = load_checkpoint(path, expected_keys=payload.keys())
    for k in payload:
        _assert_same(payload[k], loaded[k])
    # The config comes back as an equal config.
    assert from_dict(ExperimentConfig, loaded["config"]) == ExperimentConfig()
    # Weights and optimizer state load into fresh objects.
    fresh = _policy(1)
    load_state_dict_strict(fresh, loaded["policies"]["position"]["follower_0"], "position")
    for p, q in zip(pol.parameters(), fresh.parameters(), strict=True):
        assert torch.equal(p, q)
    opt2 = torch.optim.Adam(fresh.parameters(), lr=1e-2)
    opt2.load_state_dict(loaded["solver"]["optimizer"])
    _assert_same(opt.state_dict()["state"], opt2.state_dict()["state"])


@pytest.mark.parametrize("map_location", ["cpu", torch.device("cpu"), "meta"])
def test_map_location(tmp_path, map_location):
    _, _, payload = _payload()
    path = save_checkpoint(tmp_path / "c.pt", payload)
    loaded = load_checkpoint(path, map_location=map_location)
    w = loaded["policies"]["position"]["follower_0"]["0.weight"]
    assert w.device.type == torch.device(map_location).type
    assert w.dtype == torch.float64 and w.shape == (8, 6)


def test_cuda_tensors_are_stored_on_cpu(tmp_path, cuda_device):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.ones(3, device="cuda")})
    assert torch.load(path, weights_only=True, map_location=None)["w"].device.type == "cpu"
    assert load_checkpoint(path, map_location="cuda")["w"].device.type == "cuda"


def test_views_do_not_drag_their_storage(tmp_path):
    big = torch.zeros(1_000_000, dtype=torch.float64)
    path = save_checkpoint(tmp_path / "c.pt", {"head": big[:10]})
    assert path.stat().st_size < 20_000  # 8 MB storage would otherwise be written
    assert torch.equal(load_checkpoint(path)["head"], torch.zeros(10, dtype=torch.float64))


def test_unloadable_payload_rejected_with_path(tmp_path):
    cases = [
        (
            {"solver": {"arr": np.zeros(3)}},
            r"payload\['solver'\]\['arr'\]: numpy.ndarray .*torch.as_tensor",
        ),
        (
            {"counters": {"best": np.float64(1.0)}},
            r"payload\['counters'\]\['best'\]: numpy.float64",
        ),
        ({"f": [1, lambda x: x]}, r"payload\['f'\]\[1\]: .*function"),
        ({"s": {1.5: 1}}, r"payload\['s'\]: dict keys must be str or int"),
        ({"sp": torch.eye(3).to_sparse()}, r"payload\['sp'\]: only strided"),
        ({1: 2}, r"top-level keys must be str"),
        ({"config": ExperimentConfig()}, r"payload\['config'\]: .*ExperimentConfig.*to_dict"),
    ]
    for payload, pattern in cases:
        with pytest.raises(TypeError, match=pattern):
            save_checkpoint(tmp_path / "c.pt", payload)
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(tmp_path / "c.pt", {"format_version": 2})
    with pytest.raises(ValueError, match=r"^step: expected an integer >= 0"):
        save_checkpoint(tmp_path / "c.pt", {}, step=-1)
    assert not any(tmp_path.iterdir())  # nothing written on a rejected payload


# ---------------------------------------------------------------- load errors


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointNotFoundError, match="does not exist") as e:
        load_checkpoint(tmp_path / "nope.pt")
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, CheckpointError)
    with pytest.raises(CheckpointNotFoundError, match="is a directory"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.99])
def test_truncated_file_gives_clear_error(tmp_path, fraction):
    _, _, payload = _payload()
    path = save_checkpoint(tmp_path / "c.pt", payload)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert str(path) in msg and "truncated or corrupted" in msg and "latest.pt" in msg


def test_corrupted_tensor_data_detected(tmp_path):
    # torch.load alone would return silently wrong weights here: the CRC check catches it.
    w = torch.arange(4096, dtype=torch.float64)
    path = save_checkpoint(tmp_path / "c.pt", {"w": w})
    data = bytearray(path.read_bytes())
    start = bytes(data).find(w.numpy().tobytes()[:64])  # the tensor's bytes are stored as is
    assert start > 0
    data[start + 1000] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"fails its CRC check.*truncated or corrupted"):
        load_checkpoint(path)


def test_garbage_and_foreign_files(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(2048))
    with pytest.raises(CheckpointError, match="cannot be read as a torch.save zip archive"):
        load_checkpoint(garbage)
    not_dict = tmp_path / "list.pt"
    torch.save([1, 2], not_dict)
    with pytest.raises(CheckpointError, match="not a torchcontain checkpoint"):
        load_checkpoint(not_dict)
    foreign = tmp_path / "foreign.pt"
    torch.save({"format_version": 1, "obj": zipfile.ZipInfo("x")}, foreign)
    with pytest.raises(CheckpointError, match="weights_only=True\\) refuses"):
        load_checkpoint(foreign)


def test_format_version_mismatch(tmp_path):
    newer = tmp_path / "newer.pt"
    torch.save({"format_version": FORMAT_VERSION + 1, "library_version": "9.9"}, newer)
    with pytest.raises(
        CheckpointError,
        match=rf"format_version {FORMAT_VERSION + 1}, written by "
        rf"torchcontain 9\.9.*upgrade",
    ):
        load_checkpoint(newer)
    bad = tmp_path / "bad.pt"
    torch.save({"format_version": "1"}, bad)
    with pytest.raises(CheckpointError, match="format_version must be an int"):
        load_checkpoint(bad)


def test_changed_key_gives_clear_error(tmp_path):
    _, _, payload = _payload()
    expected = list(payload)
    payload["policy"] = payload.pop("policies")  # an older/other layout
    path = save_checkpoint(tmp_path / "c.pt", payload)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path, expected_keys=expected)
    msg = str(e.value)
    assert "missing keys ['policies']" in msg and "unexpected keys ['policy']" in msg
    assert "renamed? 'policy' -> 'policies'" in msg and str(path) in msg
    # Without expected_keys the file itself is fine.
    assert "policy" in load_checkpoint(path)


def test_config_of_an_earlier_version_loads_without_its_retired_learner_keys(tmp_path):
    """A checkpoint written before the torch.optim gradient learner carries the hand-written
    Adam's settings (learner.*.adam_lr, ...); its config still loads, without them."""
    _, _, payload = _payload()
    old = to_dict(ExperimentConfig())
    for channel in old["learner"].values():
        if isinstance(channel, dict):
            channel.update(adam_lr=1e-2, adam_steps=2000, adam_freeze_rcond=1e-4)
    payload["config"] = old
    path = save_checkpoint(tmp_path / "old.pt", payload)
    cfg = from_dict(ExperimentConfig, load_checkpoint(path)["config"])
    assert cfg == ExperimentConfig()
    with pytest.raises(Exception, match="unknown key 'learner.position.adam_lr'"):
        from_dict(ExperimentConfig, old)  # only checkpoints are migrated, not user configs


# ---------------------------------------------------------------- strict state-dict loading


def test_load_state_dict_strict_shape_mismatch_leaves_module_untouched():
    src = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.Tanh(), torch.nn.Linear(8, 4))
    dst = _policy(3)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    sd = src.state_dict()
    # The first entries fit: a naive loader would copy them before failing.
    assert sd["0.weight"].shape == dst.state_dict()["0.weight"].shape
    with pytest.raises(
        CheckpointError,
        match=r"^position: '2\.weight': expected shape \(3, 8\), "
        r"found \(4, 8\)$",
    ):
        load_state_dict_strict(dst, sd, "position")
    for k, v in dst.state_dict().items():
        assert torch.equal(v, before[k])


def test_load_state_dict_strict_keys_values_dtypes():
    dst = _policy(0)
    sd = _policy(1).state_dict()
    missing = {k: v for k, v in sd.items() if k != "2.bias"}
    with pytest.raises(CheckpointError, match=r"missing keys \['2\.bias'\], unexpected keys \[\]"):
        load_state_dict_strict(dst, missing, "p")
    extra = dict(sd, **{"3.weight": torch.zeros(1)})
    with pytest.raises(CheckpointError, match=r"unexpected keys \['3\.weight'\]"):
        load_state_dict_strict(dst, extra, "p")
    nan = dict(sd)
    nan["0.bias"] = sd["0.bias"].clone()
    nan["0.bias"][2] = float("nan")
    with pytest.raises(CheckpointError, match=r"'0\.bias' contains NaN or Inf"):
        load_state_dict_strict(dst, nan, "p")
    wrong = dict(sd, **{"0.bias": 3})
    with pytest.raises(
        CheckpointError,
        match=r"'0\.bias': expected a tensor of shape \(8,\), "
        r"found int",
    ):
        load_state_dict_strict(dst, wrong, "p")
    ints = dict(sd, **{"0.bias": torch.zeros(8, dtype=torch.int64)})
    with pytest.raises(CheckpointError, match=r"'0\.bias': expected dtype torch.float64"):
        load_state_dict_strict(dst, ints, "p")
    # float32 weights load into a float64 module (values converted, dtype kept).
    f32 = {k: v.float() for k, v in sd.items()}
    load_state_dict_strict(dst, f32, "p")
    assert dst[0].weight.dtype == torch.float64
    assert torch.equal(dst[0].weight, sd["0.weight"].float().double())


# ---------------------------------------------------------------- atomicity and manager


def test_crash_mid_write_keeps_old_latest(tmp_path, monkeypatch):
    mgr = CheckpointManager(tmp_path)
    mgr.save({"w": torch.full((1000,), 1.0)}, step=1)

    def crash(fd, data):  # write half, then die as a killed process would
        os.write(fd, data[: len(data) // 2])
        raise OSError("simulated crash")

    monkeypatch.setattr(ckpt, "_write_all", crash)
    with pytest.raises(OSError, match="simulated crash"):
        mgr.save({"w": torch.full((1000,), 2.0)}, step=2)
    monkeypatch.undo()
    got = load_checkpoint(mgr.latest())
    assert got["step"] == 1 and torch.equal(got["w"], torch.full((1000,), 1.0))
    assert sorted(p.name for p in mgr.directory.iterdir()) == ["latest.pt"]


def test_crash_before_rename_keeps_old_latest(tmp_path, monkeypatch):
    mgr = CheckpointManager(tmp_path)
    mgr.save({"w": torch.ones(3)}, step=1)

    def no_replace(src, dst):
        raise KeyboardInterrupt  # even BaseException leaves no temp file behind

    monkeypatch.setattr(ckpt.os, "replace", no_replace)
    with pytest.raises(KeyboardInterrupt):
        mgr.save({"w": torch.zeros(3)}, step=2)
    monkeypatch.undo()
    assert load_checkpoint(mgr.latest())["step"] == 1
    assert sorted(p.name for p in mgr.directory.iterdir()) == ["latest.pt"]


def test_stale_temp_files_removed_by_manager(tmp_path):
    d = tmp_path / "checkpoints"
    d.mkdir()
    (d / ".latest.pt.tmp-abc123").write_bytes(b"partial")
    (d / "notes.txt").write_text("keep me")
    CheckpointManager(tmp_path)
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt"]


def test_manager_latest_best_steps_resume(tmp_path):
    mgr = CheckpointManager(tmp_path, keep_steps=True)
    assert mgr.latest() is None and mgr.best() is None and mgr.resume_payload() is None
    mgr.save({"v": torch.tensor(1.0)}, step=1, is_best=True)
    mgr.save({"v": torch.tensor(2.0)}, step=2)
    mgr.save({"v": torch.tensor(3.0)}, step=10, is_best=True)
    mgr.save({"v": torch.tensor(4.0)}, step=11)
    assert load_checkpoint(mgr.best())["step"] == 10
    assert [p.name for p in mgr.steps()] == [
        "step_000001.pt",
        "step_000002.pt",
        "step_000010.pt",
        "step_000011.pt",
    ]
    res = mgr.resume_payload(map_location="cpu", expected_keys=["v"])
    assert res["step"] == 11 and res["v"].item() == 4.0
    # A damaged latest.pt is an error, not a silent fallback to an older file.
    mgr.latest().write_bytes(mgr.latest().read_bytes()[:100])
    with pytest.raises(CheckpointError, match="latest.pt"):
        mgr.resume_payload()
    assert not CheckpointManager(tmp_path / "other").keep_steps


# ---------------------------------------------------------------- RNG states


def _draw():
    return (
        torch.rand(5),
        torch.randn(3, dtype=torch.float64),
        np.random.rand(4),
        np.random.normal(),
        random.random(),
        random.gauss(0.0, 1.0),
    )


def test_rng_state_round_trip_through_checkpoint(tmp_path):
    torch.manual_seed(123)
    np.random.seed(7)
    random.seed(9)
    np.random.normal()  # leaves a cached Gaussian (has_gauss = 1) in numpy's state
    random.gauss(0, 1)  # and in Python's (gauss_next)
    path = save_checkpoint(tmp_path / "rng.pt", {"rng": rng_state()})
    first = _draw()
    set_rng_state(load_checkpoint(path)["rng"])
    second = _draw()
    for a, b in zip(first, second, strict=True):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b)
        else:
            assert np.array_equal(a, b)
    # And the state really changes draws (the test can fail).
    assert not torch.equal(_draw()[0], first[0])


def test_set_rng_state_rejects_bad_input():
    with pytest.raises(ValueError, match="missing key 'numpy'"):
        set_rng_state({"torch": torch.get_rng_state(), "python": {}})
    st = rng_state()
    st["numpy"] = {"bit_generator": "MT19937"}
    with pytest.raises(ValueError, match="not a valid rng_state"):
        set_rng_state(st)


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path, umask):
    # mkstemp's temporary file is 0o600: renamed as it is, a run's config.json and
    # checkpoints would be private among files that open() made shareable.
    old = os.umask(umask)
    try:
        (tmp_path / "plain.txt").write_text("x")
        ckpt.atomic_write_bytes(tmp_path / "atomic.txt", b"x")
    finally:
        os.umask(old)
    mode = lambda name: stat.S_IMODE((tmp_path / name).stat().st_mode)  # noqa: E731
    assert mode("atomic.txt") == mode("plain.txt") == 0o666 & ~umask


def test_resume_with_another_configuration_names_what_differs():
    from torchcontain import experiments as tr
    from torchcontain.experiments.scenarios import paper_scenario
    from torchcontain.experiments.trainer import check_resumable

    trainer = tr.CascadeTrainer(ExperimentConfig(), paper_scenario())
    other = to_dict(ExperimentConfig())
    other["learner"]["position"]["gamma2"] = 7.0
    with pytest.raises(CheckpointError, match=r"\(learner\.position\.gamma2 7\.0 -> .*\); resume"):
        trainer.load_payload({"config": other, "counters": {"stage": "attitude"}})
    # A field added since the checkpoint reads as the version that wrote it meant it: integral
    # action's weight as the paper's channels (None), not today's default ...
    del other["learner"]["position"]["integral_weight"]
    with pytest.raises(CheckpointError) as err:
        trainer.load_payload({"config": other, "counters": {"stage": "attitude"}})
    msg = str(err.value)
    assert msg.index("gamma2 7.0") < msg.index("learner.position.integral_weight None -> ")
    # ... and one whose default is today's (the accelerometer's noise) stops no resume: a
    # library update alone once refused every run written before it.
    same = to_dict(ExperimentConfig())
    del same["plant"]["accelerometer_noise_std"]
    check_resumable({"config": same}, to_dict(ExperimentConfig()))


def test_the_umask_is_read_without_proc_too(monkeypatch):
    # Where /proc/self/status is absent (macOS) the mask is read by setting and restoring it.
    real_open = open

    def no_proc(path, *a, **k):
        if str(path) == "/proc/self/status":
            raise FileNotFoundError(path)
        return real_open(path, *a, **k)

    old = os.umask(0o027)
    try:
        monkeypatch.setattr("builtins.open", no_proc)
        assert ckpt._umask() == 0o027
        assert os.umask(0o027) == 0o027  # left as it was
    finally:
        os.umask(old)


def test_a_checkpoint_whose_config_does_not_read_is_named_as_the_bad_file(tmp_path):
    # Once reported as "unknown key 'sim.foo'", which reads as if the command line were wrong.
    from torchcontain.experiments import load_trained

    released = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"
    payload = torch.load(released, weights_only=True)
    payload["config"]["sim"]["foo"] = 1
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"bad.pt': its config: unknown key 'sim.foo'"):
        load_trained(tmp_path / "bad.pt")


def test_a_device_that_does_not_exist_is_the_arguments_fault_not_the_files(tmp_path):
    # Once reported as a truncated or corrupted file ("copy the file again").
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.zeros(2)})
    bad = ["gpu"] + ([] if torch.cuda.is_available() else ["cuda"])
    for device in bad:
        with pytest.raises(ValueError, match="^map_location: "):
            load_checkpoint(path, map_location=device)
    assert torch.equal(load_checkpoint(path, map_location="cpu")["w"], torch.zeros(2))


def test_load_trained_names_a_bad_dtype_or_device():
    from torchcontain.experiments import load_trained

    released = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"
    for dtype in (torch.int64, "float32"):
        with pytest.raises(ValueError, match="^dtype: expected torch.float64 or torch.float32"):
            load_trained(released, dtype=dtype)
    with pytest.raises(ValueError, match="^map_location: expected a torch device"):
        load_trained(released, device="gpu")


def test_an_unreadable_checkpoint_is_one_line(tmp_path, monkeypatch):
    path = tmp_path / "x.pt"
    path.write_bytes(b"PK")
    real_open = open

    def refuse(p, *a, **k):
        if str(p) == str(path):
            raise PermissionError(13, "Permission denied", str(p))
        return real_open(p, *a, **k)

    monkeypatch.setattr("builtins.open", refuse)
    with pytest.raises(CheckpointError, match=r"x.pt' cannot be read \(\[Errno 13\] Permission"):
        load_checkpoint(path)
