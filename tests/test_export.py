"""Policy export: a JSON of gains that flies the same trajectory, an ONNX graph that computes the
same inputs under onnxruntime, the signal contract, and the errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontain.experiments.evaluation import fly
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.experiments.trainer import estimates_b_p_hat
from torchcontain.workflow.config import ControlConfig, from_dict
from torchcontain.workflow.export import ExportError, export_onnx, load_policy_json
from train import export as export_script
from train.common import load_policy_checkpoint

ROOT = Path(__file__).resolve().parents[1]
RELEASED = ROOT / "checkpoints" / "paper.pt"  # the default design: 9-state channels (D38)

pytestmark = pytest.mark.xdist_group("export")  # one module fixture per run


@pytest.fixture(scope="module")
def released():
    return load_policy_checkpoint(RELEASED, "cpu")


def test_json_policy_round_trips_bit_for_bit_and_flies_the_same_trajectory(tmp_path, released):
    payload, cfg, policies = released
    out = export_script.main(["--checkpoint", str(RELEASED), "--format", "json", "--out", str(tmp_path / "p.json")])  # fmt: skip
    loaded, b_p_hat, control = load_policy_json(out)
    for c in ("position", "attitude"):
        assert torch.equal(loaded[c].K, policies[c].K), c  # shortest round-trip floats
    b_ckpt = estimates_b_p_hat(payload["estimates"])
    assert torch.equal(b_p_hat, b_ckpt)
    control = from_dict(ControlConfig, control)
    assert control == cfg.control
    sc = scenario_from_config(cfg.scenario, plant=cfg.plant)
    args = (cfg.sim.duration, cfg.sim.dt, cfg.sim.integrator)
    duration = 0.3  # 60 Radau steps: the start-up, where the limits are active
    a = fly(
        sc, policies["position"], policies["attitude"], cfg.control, b_ckpt, duration, *args[1:]
    )
    b = fly(sc, loaded["position"], loaded["attitude"], control, b_p_hat, duration, *args[1:])
    for key in ("follower_pos", "follower_att", "follower_att_ref"):
        np.testing.assert_array_equal(a[0][key], b[0][key], err_msg=key)


def test_json_signal_contract_names_every_state_and_input(tmp_path):
    out = export_script.main(["--checkpoint", str(RELEASED), "--format", "json", "--out", str(tmp_path / "p.json")])  # fmt: skip
    obj = json.loads(out.read_text())
    sig = obj["signals"]["channels"]
    assert [s["name"] for s in sig["position"]["state"]][-3:] == ["eta_x", "eta_y", "eta_z"]
    assert [s["unit"] for s in sig["attitude"]["state"]] == ["rad"] * 3 + ["rad/s"] * 3 + [
        "rad s"
    ] * 3
    assert len(obj["channels"]["position"]["K"][0][0]) == len(sig["position"]["state"]) == 9
    assert "z-y-x" in obj["signals"]["angles"]


def test_onnx_policy_matches_the_torch_policy_under_onnxruntime(tmp_path, released):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    _, _, policies = released
    out = tmp_path / "p.onnx"
    export_script.main(["--checkpoint", str(RELEASED), "--format", "onnx", "--out", str(out)])
    sidecar = json.loads((tmp_path / "p.onnx.signals.json").read_text())
    assert len(sidecar["channels"]["position"]["state"]) == 9
    sess = ort.InferenceSession(str(out))
    assert [i.name for i in sess.get_inputs()] == ["delta_position", "delta_attitude"]
    assert [o.name for o in sess.get_outputs()] == ["nu_position", "u_attitude"]
    g = torch.Generator().manual_seed(0)
    for batch in (1, 7):  # the batch axis is dynamic
        dp = torch.randn(batch, 4, 9, generator=g, dtype=torch.float64)
        da = torch.randn(batch, 4, 9, generator=g, dtype=torch.float64)
        nu, u = sess.run(None, {"delta_position": dp.numpy(), "delta_attitude": da.numpy()})
        for got, pol, x in ((nu, policies["position"], dp), (u, policies["attitude"], da)):
            want = pol(x).numpy()
            # float64 dot products of 9 terms in another order: a few ulps of the largest term
            # (measured up to 3.0e-16 of it).
            scale = (pol.K.abs().unsqueeze(0) * x.abs().unsqueeze(-2)).amax().item()
            assert np.abs(got - want).max() <= 3e-15 * scale


def test_onnx_export_without_the_extra_is_a_clear_error(monkeypatch, released):
    import builtins

    real = builtins.__import__

    def no_onnx(name, *a, **k):
        if name in ("onnx", "onnxscript"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_onnx)
    with pytest.raises(ExportError, match=r"pip install -e '\.\[export\]'"):
        export_onnx(released[2], "unused.onnx")


def test_export_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "p.json"
    out.write_text("keep")
    with pytest.raises(SystemExit, match="exists"):
        export_script.main(["--checkpoint", str(RELEASED), "--format", "json", "--out", str(out)])
    assert out.read_text() == "keep"
    for fmt, name in (("onnx", "p2.json"), ("json", "p2.onnx")):
        with pytest.raises(SystemExit, match=f"p2.{name[3:]} is named for {name[3:]}, --format is"):
            export_script.main(["--checkpoint", str(RELEASED), "--format", fmt,
                                "--out", str(tmp_path / name)])  # fmt: skip
    assert not list(tmp_path.glob("p2*"))


@pytest.mark.parametrize(
    "content, match",
    [
        ("{not json", "not a JSON file"),
        ('{"format": "other"}', "not a torchcontain policy"),
        ('{"format": "torchcontain-policy", "format_version": 99}', "format_version 99"),
        (
            '{"format": "torchcontain-policy", "format_version": 1, '
            '"channels": {"position": {"K": [[[1, 2]]]}, "attitude": {"K": [[[1, 2]]]}}}',
            r"channels\.position\.K must have shape \(n_f, 3, 6\) or \(n_f, 3, 9\), got \(1, 1, 2\)",
        ),
    ],
)
def test_bad_policy_files_are_clear_errors(tmp_path, content, match):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(ExportError, match=match):
        load_policy_json(p)
    with pytest.raises(ExportError, match="no such file"):
        load_policy_json(tmp_path / "missing.json")


def test_the_writers_refuse_what_the_reader_would(tmp_path, released):
    # Once written and refused only on reading (a NaN b_p_hat as a bare NaN token, a gain
    # of 7 states), or failing deep in torch.export (channels of two team sizes).
    from torchcontain.control.policies import LinearPolicy
    from torchcontain.workflow.export import policy_json

    _, cfg, policies = released
    b = torch.ones(4, dtype=torch.float64)
    K_att = policies["attitude"].K
    for bad_b, match in ((b * float("nan"), "b_p_hat: expected finite values > 0"),
                         (-b, "b_p_hat: expected finite values > 0"),
                         (b[:3], "b_p_hat: expected 4 followers' estimates, got 3")):  # fmt: skip
        with pytest.raises(ExportError, match=match):
            policy_json(policies, bad_b, cfg.control, "test")
    seven = {**policies, "attitude": LinearPolicy(K_att[..., :7])}
    with pytest.raises(
        ExportError, match=r"attitude: only .* got LinearPolicy with K of shape \(4, 3, 7\)"
    ):
        policy_json(seven, b, cfg.control, "test")
    three = {**policies, "attitude": LinearPolicy(K_att[:3])}
    for write in (lambda: policy_json(three, b, cfg.control, "test"),
                  lambda: export_onnx(three, tmp_path / "p.onnx")):  # fmt: skip
        with pytest.raises(ExportError, match="disagree on the team size: position 4, attitude 3"):
            write()
    with pytest.raises(ExportError, match=r"missing \['attitude'\]"):
        policy_json({"position": policies["position"]}, b, cfg.control, "test")
    # A ControlConfig is taken as its dict; a directory is named as one.
    assert policy_json(policies, b, cfg.control, "test")["control"]["tilt_max_deg"] > 0
    with pytest.raises(ExportError, match="a directory, not a policy file"):
        load_policy_json(tmp_path)
