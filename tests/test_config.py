"""Typed configs: strict parsing, overrides, files, validators, cross-field rules."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
import yaml

from torchcontain.workflow.config import (
    ChannelLearnerConfig,
    ConfigError,
    ConfigTypeError,
    ExperimentConfig,
    LearnerConfig,
    ScenarioConfig,
    SimConfig,
    apply_overrides,
    check_multiple,
    check_positive,
    check_psd,
    check_range,
    check_spd,
    check_types,
    config_help,
    config_table,
    field_info,
    from_dict,
    load_config,
    param,
    parse_override,
    save_config,
    saved_config,
    to_dict,
)


def _all_config_classes():
    seen, todo = [], [ExperimentConfig]
    while todo:
        cls = todo.pop()
        if cls in seen:
            continue
        seen.append(cls)
        for f in dataclasses.fields(cls):
            tp = __import__("typing").get_type_hints(cls)[f.name]
            if isinstance(tp, type) and dataclasses.is_dataclass(tp):
                todo.append(tp)
    return seen


# ---------------------------------------------------------------- declarations, defaults


def test_every_field_documented_with_unit():
    classes = _all_config_classes()
    assert {c.__name__ for c in classes} >= {
        "ExperimentConfig",
        "ScenarioConfig",
        "SimConfig",
        "ControlConfig",
        "LearnerConfig",
        "ChannelLearnerConfig",
        "LogConfig",
    }
    for cls in classes:
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc", "").strip(), f"{cls.__name__}.{f.name} has no doc"
            assert "unit" in f.metadata, f"{cls.__name__}.{f.name} has no unit entry"


def test_defaults_are_paper_numbers_and_valid():
    cfg = ExperimentConfig().validate()
    p, a = cfg.learner.position, cfg.learner.attitude
    # Paper, Section IV.
    assert p.alpha == a.alpha == 0.04 and p.delta_T == a.delta_T == 0.06
    assert p.gamma2 == 4.0 and a.gamma2 == 6.0
    assert p.Q == [17.0] * 6 and a.Q == [90.0] * 6
    assert torch.equal(p.R_matrix(), 2.0 * torch.eye(3, dtype=torch.float64))
    assert torch.equal(a.R_matrix(), torch.eye(3, dtype=torch.float64))
    # The default design's integral action (D38): blockdiag(Q, w I3), w = 17 and 900.
    eye = torch.eye(3, dtype=torch.float64)
    Qp = torch.block_diag(17.0 * torch.eye(6, dtype=torch.float64), 17.0 * eye)
    Qa = torch.block_diag(90.0 * torch.eye(6, dtype=torch.float64), 900.0 * eye)
    assert torch.equal(p.Q_matrix(), Qp) and torch.equal(a.Q_matrix(), Qa)
    assert p.n_state == a.n_state == 9


def test_paper_faithful_config_is_the_papers_channels():
    cfg = load_config(
        ExperimentConfig, Path(__file__).parents[1] / "configs" / "paper_faithful.yaml"
    )
    p, a = cfg.learner.position, cfg.learner.attitude
    assert p.integral_weight is None and a.integral_weight is None
    assert torch.equal(p.Q_matrix(), 17.0 * torch.eye(6, dtype=torch.float64))
    assert torch.equal(a.Q_matrix(), 90.0 * torch.eye(6, dtype=torch.float64))
    assert (p.n_intervals, p.episodes, a.n_intervals) == (80, 1, 96)


#: Presets whose README figures were measured with the paper's channels: they extend
#: configs/paper_faithful.yaml through its ``base`` key.
EXTENDS_PAPER_FAITHFUL = ("crazyflie", "harsh", "paper_literal", "team_16x6", "team_8x4")


@pytest.mark.parametrize("name", EXTENDS_PAPER_FAITHFUL)
def test_presets_measured_with_the_papers_channels_extend_paper_faithful(name):
    """The base's channels and data sizes arrive; the preset's own lines win over them
    (harsh's attitude R and position data, D43; crazyflie's per-channel weights; each preset's
    log name)."""
    root = Path(__file__).parents[1] / "configs"
    assert yaml.safe_load((root / f"{name}.yaml").read_text())["base"] == "paper_faithful.yaml"
    cfg = load_config(ExperimentConfig, root / f"{name}.yaml")
    p, a = cfg.learner.position, cfg.learner.attitude
    assert p.integral_weight is None and a.integral_weight is None
    sizes = (p.n_intervals, p.episodes, a.n_intervals)
    assert sizes == ((160, 8, 96) if name == "harsh" else (80, 1, 96))
    assert cfg.log.name == name


def test_base_key_lays_the_file_over_its_base_section_by_section(tmp_path):
    (tmp_path / "a.yaml").write_text(
        "learner:\n  position: {gamma2: 5.0, n_intervals: 40}\nlog: {name: a}\n"
    )
    (tmp_path / "sub").mkdir()
    # Relative to the including file's folder; bases chain (c -> b -> a).
    (tmp_path / "sub" / "b.json").write_text(
        json.dumps({"base": "../a.yaml", "learner": {"position": {"gamma2": 6.0}}})
    )
    (tmp_path / "c.yaml").write_text("base: sub/b.json\nsim: {dt: 0.002}\n")
    cfg = load_config(ExperimentConfig, tmp_path / "c.yaml", ["log.name=c"])
    assert cfg.learner.position.gamma2 == 6.0  # b over a
    assert cfg.learner.position.n_intervals == 40  # a's, kept beside b's gamma2
    assert cfg.sim.dt == 0.002 and cfg.log.name == "c"  # the file's own, then the override
    assert cfg.learner.attitude == ExperimentConfig().learner.attitude  # untouched: default


def test_base_key_errors_name_the_file(tmp_path):
    (tmp_path / "x.yaml").write_text("base: y.yaml\n")
    (tmp_path / "y.yaml").write_text("base: x.yaml\n")
    with pytest.raises(ConfigError, match=r"'base' makes a cycle: .*x\.yaml -> .*y\.yaml -> .*x"):
        load_config(ExperimentConfig, tmp_path / "x.yaml")
    (tmp_path / "m.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(ConfigError, match=r"missing\.yaml' \(the base of .*m\.yaml'\) does not"):
        load_config(ExperimentConfig, tmp_path / "m.yaml")
    (tmp_path / "n.yaml").write_text("base: [a.yaml]\n")
    with pytest.raises(ConfigTypeError, match=r"n\.yaml: 'base' must be a file name"):
        load_config(ExperimentConfig, tmp_path / "n.yaml")


def test_mutable_defaults_not_shared():
    c1, c2 = ExperimentConfig(), ExperimentConfig()
    c1.learner.position.Q[0] = 1.0
    assert c2.learner.position.Q[0] == 17.0
    assert ChannelLearnerConfig().Q[0] == 17.0


# ---------------------------------------------------------------- dict / file round trips


def _nondefault() -> ExperimentConfig:
    cfg = ExperimentConfig()
    cfg.learner.position.Q = [
        [2.0, 0.5, 0, 0, 0, 0],
        [0.5, 2.0, 0, 0, 0, 0],
        [0, 0, 1, 0, 0, 0],
        [0, 0, 0, 1, 0, 0],
        [0, 0, 0, 0, 1, 0],
        [0, 0, 0, 0, 0, 1],
    ]
    cfg.learner.attitude.R = 3.0
    cfg.scenario.preset, cfg.scenario.n_leaders, cfg.scenario.graph = "random", 2, "complete"
    cfg.scenario.leader_positions = [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    cfg.scenario.vehicle.preset, cfg.scenario.vehicle.m = "crazyflie", [0.03, 0.031, 0.029, 0.03]
    cfg.sim.dt = 5e-4
    cfg.sim.integrator = "rk4"
    cfg.log.quiet = True
    return cfg.validate()


def test_dict_round_trip_is_identity():
    cfg = _nondefault()
    d = to_dict(cfg)
    assert json.loads(json.dumps(d)) == d  # plain JSON types only
    assert from_dict(ExperimentConfig, d) == cfg


def test_json_round_trip(tmp_path):
    cfg = _nondefault()
    path = save_config(cfg, tmp_path / "cfg.json")
    assert json.loads(path.read_text()) == to_dict(cfg)
    assert load_config(ExperimentConfig, path) == cfg


def test_yaml_round_trip_and_partial_file(tmp_path):
    cfg = _nondefault()
    full = tmp_path / "full.yaml"
    full.write_text(yaml.safe_dump(to_dict(cfg)))
    assert load_config(ExperimentConfig, full) == cfg
    partial = tmp_path / "partial.yml"
    partial.write_text("learner:\n  position:\n    gamma2: 3\nsim:\n  dt: 1e-4\n")
    got = load_config(ExperimentConfig, partial)
    expect = ExperimentConfig()
    expect.learner.position.gamma2 = 3.0
    expect.sim.dt = 1e-4
    assert got == expect
    assert type(got.learner.position.gamma2) is float and type(got.sim.dt) is float


def test_partial_section_keeps_that_sections_defaults(tmp_path):
    # The attitude channel's defaults (Q = 90 I) differ from ChannelLearnerConfig's (17 I):
    # setting one attitude key must not reset the others to the class defaults.
    f = tmp_path / "c.yaml"
    f.write_text("learner:\n  attitude:\n    gamma2: 5\n")
    for cfg in (
        load_config(ExperimentConfig, f),
        load_config(ExperimentConfig, None, ["learner.attitude.gamma2=5"]),
        from_dict(ExperimentConfig, {"learner": {"attitude": {"gamma2": 5}}}),
    ):
        expect = ExperimentConfig()
        expect.learner.attitude.gamma2 = 5.0
        assert cfg == expect
        assert cfg.learner.attitude.Q == [90.0] * 6 and cfg.learner.attitude.k0_pos == 1e-3
    base = _nondefault()
    got = from_dict(ExperimentConfig, {"sim": {"duration": 5}}, base=base)
    assert got.sim.duration == 5.0 and got.sim.dt == base.sim.dt == 5e-4
    assert got.learner == base.learner and got.learner is not base.learner
    with pytest.raises(TypeError, match="base must be a ExperimentConfig"):
        from_dict(ExperimentConfig, {}, base=SimConfig())


def test_overrides_parse_and_apply(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("learner: {position: {gamma2: 3.0}}\n")
    cfg = load_config(
        ExperimentConfig,
        f,
        [
            "learner.position.gamma2=4.5",  # overrides the file
            "sim.dt=1e-3",  # YAML 1.1 would read this as a string
            "learner.attitude.Q=[1, 2, 3, 4, 5, 6]",
            "scenario.preset=random",
            "scenario.n_leaders=2",
            "scenario.leader_positions=[[0, 0, 0], [1, 2, 3]]",
            "log.quiet=true",
            "log.name=my run",
            "learner.seed=7",
        ],
    )
    assert cfg.learner.position.gamma2 == 4.5
    assert cfg.sim.dt == 1e-3 and type(cfg.sim.dt) is float
    assert cfg.learner.attitude.Q == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert cfg.scenario.leader_positions == [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]
    assert cfg.log.quiet is True and cfg.log.name == "my run" and cfg.learner.seed == 7
    # Later overrides win; null resets an Optional.
    cfg2 = apply_overrides(
        cfg, ["learner.seed=8", "learner.seed=9", "scenario.leader_positions=null"]
    )
    assert cfg2.learner.seed == 9 and cfg2.scenario.leader_positions is None
    assert cfg.learner.seed == 7  # the original is untouched
    assert cfg2.scenario.leader_positions is None and cfg.scenario.leader_positions is not None
    # null disables the optional controller limits (the paper-literal reading).
    cfg3 = apply_overrides(cfg, ["control.tilt_max_deg=null", "control.min_thrust_fraction=~"])
    assert cfg3.control.tilt_max_deg is None and cfg3.control.min_thrust_fraction is None
    with pytest.raises(ConfigTypeError, match=r"^control\.tilt_max_deg: expected float, got str"):
        apply_overrides(cfg, ["control.tilt_max_deg=big"])


def test_parse_override_forms():
    assert parse_override("a.b=1e-3") == ("a.b", 1e-3)
    assert parse_override("a.b=-2.5E+2") == ("a.b", -250.0)
    assert parse_override("a = x=y") == ("a", "x=y")  # split at the first '='
    assert parse_override("a=") == ("a", None)
    for bad in ("no_equals", "=3", "a..b=1", "a=[1, 2"):
        with pytest.raises(ConfigError):
            parse_override(bad)
    with pytest.raises(ConfigTypeError, match="single string"):
        load_config(ExperimentConfig, None, "sim.dt=1")


# ---------------------------------------------------------------- strictness


def test_unknown_key_names_dotted_key_and_valid_keys():
    with pytest.raises(ConfigError) as e:
        load_config(ExperimentConfig, None, ["learner.position.gama2=4"])
    msg = str(e.value)
    assert "'learner.position.gama2'" in msg and "did you mean 'learner.position.gamma2'" in msg
    assert "valid keys of learner.position" in msg and "delta_T" in msg and "k0_vel" in msg
    with pytest.raises(
        ConfigError,
        match=r"unknown key 'simulation'.*valid keys of <top level>: "
        r"scenario, plant, sim, control, learner, log",
    ):
        from_dict(ExperimentConfig, {"simulation": {}})


def test_unknown_key_in_file(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"sim": {"dt": 1e-3, "stepsize": 2}}))
    with pytest.raises(ConfigError, match=r"unknown key 'sim\.stepsize'"):
        load_config(ExperimentConfig, f)


@pytest.mark.parametrize(
    "override, field, expected, found",
    [
        ("learner.position.n_intervals=abc", "learner.position.n_intervals", "int", "str"),
        ("learner.position.n_intervals=300.5", "learner.position.n_intervals", "int", "float"),
        ("learner.position.gamma2=true", "learner.position.gamma2", "float", "bool"),
        ("log.quiet=1", "log.quiet", "bool", "int"),
        ("log.name=3", "log.name", "str", "int"),
        ("sim=3", "sim", "a mapping of SimConfig fields", "int"),
        (
            "learner.position.Q=abc",
            "learner.position.Q",
            "float | list[float] | list[list[float]]",
            "str",
        ),
        (
            "scenario.leader_positions=[[0, 0, x]]",
            "scenario.leader_positions[0][2]",
            "float",
            "str",
        ),
    ],
)
def test_wrong_type_names_field_expected_and_found(override, field, expected, found):
    with pytest.raises(ConfigTypeError) as e:
        load_config(ExperimentConfig, None, [override])
    msg = str(e.value)
    assert msg.startswith(f"{field}: expected {expected}"), msg
    assert f"got {found}" in msg, msg
    assert isinstance(e.value, TypeError)


def test_wildcard_override_sets_every_channel():
    cfg = load_config(ExperimentConfig, None, ["learner.*.value=mlp", "learner.*.solver=adam"])
    for c in (cfg.learner.position, cfg.learner.attitude):
        assert c.value == "mlp" and c.solver == "adam"
    with pytest.raises(ConfigError, match=r"unknown key 'learner\.position\.valu'"):
        load_config(ExperimentConfig, None, ["learner.*.valu=mlp"])
    with pytest.raises(ConfigError, match=r"learner\.position\.value: 'mlp' is nonlinear"):
        load_config(ExperimentConfig, None, ["learner.*.value=mlp"])  # least squares cannot


def test_literal_choice_error():
    with pytest.raises(
        ConfigError,
        match=r"^sim\.integrator: expected one of 'rk4', 'ros2', "
        r"'ros2w', 'exp2', 'radau5', got 'rk5'",
    ):
        load_config(ExperimentConfig, None, ["sim.integrator=rk5"])


def test_validate_catches_wrong_types_of_python_built_configs():
    cfg = ExperimentConfig(sim=SimConfig(dt="0.001"))
    with pytest.raises(ConfigTypeError, match=r"^sim\.dt: expected float, got str"):
        cfg.validate()


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(ExperimentConfig, tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match=f"config file '{tmp_path}' is a directory$"):
        load_config(ExperimentConfig, tmp_path)
    broken = tmp_path / "broken.yaml"
    broken.write_text("sim:\n  dt: [1, 2\n  x: 3\n")
    # One line: the parser's problem and where, not its multi-line dump.
    with pytest.raises(ConfigError, match=r"broken.yaml: not valid YAML: expected ',' or '\]', "
                                          r"but got ':' at line 3, column 4$"):  # fmt: skip
        load_config(ExperimentConfig, broken)
    bad_ext = tmp_path / "c.toml"
    bad_ext.write_text("")
    with pytest.raises(ConfigError, match="extension"):
        load_config(ExperimentConfig, bad_ext)
    dup = tmp_path / "dup.yaml"
    dup.write_text("sim:\n  dt: 1.0e-3\n  dt: 2.0e-3\n")
    with pytest.raises(ConfigError, match="duplicate key 'dt' at line 3"):
        load_config(ExperimentConfig, dup)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigTypeError, match="mapping at the top level"):
        load_config(ExperimentConfig, lst)
    badjson = tmp_path / "bad.json"
    badjson.write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(ExperimentConfig, badjson)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config(ExperimentConfig, empty) == ExperimentConfig()


# ---------------------------------------------------------------- generic machinery


@dataclass
class _Sub:
    k: int = param(1, "an int")


@dataclass
class _Generic:
    pair: tuple[float, float] = param((0.0, 1.0), "a pair", "m")
    many: tuple[float, ...] = param((1.0,), "a tuple of floats", "s")
    mixed: tuple[int, str] = param((1, "a"), "an int and a str")
    sub: _Sub | None = param(None, "optional section")
    table: dict[str, float] = param({}, "a mapping", "kg")


def test_generic_tuples_optional_sections_and_dicts():
    g = from_dict(
        _Generic,
        {
            "pair": [2, 3.5],
            "many": [1, 2, 3],
            "mixed": [4, "b"],
            "sub": {"k": 5},
            "table": {"a": 1},
        },
    )
    assert g == _Generic(
        pair=(2.0, 3.5), many=(1.0, 2.0, 3.0), mixed=(4, "b"), sub=_Sub(5), table={"a": 1.0}
    )
    assert to_dict(g) == {
        "pair": [2.0, 3.5],
        "many": [1.0, 2.0, 3.0],
        "mixed": [4, "b"],
        "sub": {"k": 5},
        "table": {"a": 1.0},
    }
    assert from_dict(_Generic, to_dict(g)) == g
    with pytest.raises(ConfigError, match=r"^pair: expected 2 entries"):
        from_dict(_Generic, {"pair": [1, 2, 3]})
    with pytest.raises(ConfigTypeError, match=r"^mixed\[1\]: expected str, got int"):
        from_dict(_Generic, {"mixed": [1, 2]})
    with pytest.raises(ConfigError, match=r"unknown key 'sub\.j'"):
        from_dict(_Generic, {"sub": {"j": 1}})
    with pytest.raises(ConfigTypeError, match=r"^table\.a: expected float, got str"):
        from_dict(_Generic, {"table": {"a": "x"}})
    info = field_info(_Generic)
    assert info["pair"] == {
        "type": "tuple[float, float]",
        "default": [0.0, 1.0],
        "unit": "m",
        "doc": "a pair",
    }


def test_config_table_and_help():
    cfg = ExperimentConfig()
    table = config_table(cfg)
    lines = table.splitlines()
    assert lines[0] == "| field | value | unit | doc |"
    info = field_info(cfg)
    assert len(lines) == 2 + len(info)
    assert "| learner.position.gamma2 | 4.0 |  |" in table
    assert "| learner.attitude.gamma2 | 6.0 |  |" in table
    assert "| learner.position.alpha | 0.04 | 1/s |" in table
    assert "| sim.dt | 0.005 | s |" in table
    # Pipes in values or docs must not break the table.
    for line in lines:
        assert line.replace("\\|", "").count("|") == 5
    helptext = config_help(ExperimentConfig)
    assert "learner.attitude.Q (float | list[float] | list[list[float]], default [90.0" in helptext
    assert len(helptext.splitlines()) == len(info)


# ---------------------------------------------------------------- validators


def test_check_spd_forms():
    expect = torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert torch.equal(check_spd("M", [1, 2, 3]), expect)
    assert torch.equal(check_spd("M", 2.5, 3), 2.5 * torch.eye(3, dtype=torch.float64))
    full = [[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 2.0]]  # eigenvalues 2 -+ sqrt(2), 2
    assert torch.equal(check_spd("M", full, 3), torch.tensor(full, dtype=torch.float64))
    out = check_spd("M", full, dtype=torch.float32)
    assert out.dtype == torch.float32
    with pytest.raises(
        ConfigError,
        match=r"^M: expected a symmetric positive-definite matrix of "
        r"shape \(3, 3\), got shape \(2, 2\)",
    ):
        check_spd("M", [1, 2], 3)
    with pytest.raises(ConfigError, match="needs the dimension"):
        check_spd("M", 1.0)
    with pytest.raises(ConfigError, match="NaN or Inf"):
        check_spd("M", [1.0, math.nan])
    with pytest.raises(ConfigError, match=r"got shape \(1, 1, 1\)"):
        check_spd("M", [[[1.0]]])
    # PSD accepts a zero eigenvalue that SPD rejects.
    assert torch.equal(
        check_psd("M", [1.0, 0.0]), torch.diag(torch.tensor([1.0, 0.0], dtype=torch.float64))
    )
    with pytest.raises(ConfigError, match="smallest eigenvalue 0"):
        check_spd("M", [1.0, 0.0])
    with pytest.raises(ConfigError, match="semidefinite.*smallest eigenvalue -1"):
        check_psd("M", [1.0, -1.0])


def test_non_symmetric_Q_names_field():
    Q = [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
    Q[0][1] = 0.3
    with pytest.raises(ConfigError) as e:
        load_config(ExperimentConfig, None, [f"learner.position.Q={json.dumps(Q)}"])
    assert str(e.value).startswith(
        "learner.position.Q: expected a symmetric positive-definite "
        "matrix, got a non-symmetric one (learner.position.Q[0,1] = 0.3"
    )


def test_non_pd_R_names_field():
    with pytest.raises(
        ConfigError,
        match=r"^learner\.attitude\.R: expected a symmetric "
        r"positive-definite matrix, got smallest "
        r"eigenvalue -1",
    ):
        load_config(ExperimentConfig, None, ["learner.attitude.R=[1, 0.5, -1]"])
    # Symmetric but indefinite full matrix: eigenvalues 3 and -1.
    with pytest.raises(ConfigError, match=r"^learner\.position\.R: .*smallest eigenvalue -1"):
        load_config(
            ExperimentConfig, None, ["learner.position.R=[[1, 2, 0], [2, 1, 0], [0, 0, 1]]"]
        )
    with pytest.raises(
        ConfigError,
        match=r"^learner\.position\.Q: expected .* matrix of shape \(6, 6\), "
        r"got shape \(3, 3\)",
    ):
        load_config(ExperimentConfig, None, ["learner.position.Q=[1, 1, 1]"])


# "inf" and "nan" are floats too, as YAML's .inf: they once read as strings ("expected float").
@pytest.mark.parametrize("value", ["0", "-1", ".nan", ".inf", "inf", "nan", "-Infinity"])
def test_gamma2_must_be_positive(value):
    with pytest.raises(
        ConfigError,
        match=r"^learner\.attitude\.gamma2: expected a finite "
        r"value > 0",
    ):
        load_config(ExperimentConfig, None, [f"learner.attitude.gamma2={value}"])


def test_delta_T_must_be_multiple_of_sample_step():
    # 0.06 / 1e-3 is 59.99999999999999 in floating point: accepted as 60.
    assert check_multiple("x", 0.06, 1e-3) == 60
    assert check_multiple("x", 0.06, 1e-4) == 600
    assert check_multiple("x", 0.06, 0.06) == 1
    with pytest.raises(
        ConfigError,
        match=r"^learner\.position\.delta_T: expected an integer "
        r"multiple of the sample step sim\.position_dt "
        r"= 0\.002, got 0\.0605",
    ):
        load_config(ExperimentConfig, None, ["learner.position.delta_T=0.0605"])
    # Each channel's data step: the attitude channel is recorded at sim.attitude_dt.
    with pytest.raises(ConfigError, match=r"^learner\.attitude\.delta_T: .* = 0\.007"):
        load_config(ExperimentConfig, None, ["sim.attitude_dt=0.007"])
    load_config(ExperimentConfig, None, ["sim.attitude_dt=0.005"])  # 0.06/0.005 = 12: fine
    # Simpson's rule needs an even number of steps per interval: 0.06/0.004 = 15.
    with pytest.raises(
        ConfigError, match=r"^learner\.position\.delta_T: Simpson's rule needs an even"
    ):
        load_config(ExperimentConfig, None, ["sim.position_dt=0.004"])
    with pytest.raises(ConfigError, match=r"^learner\.attitude\.delta_T: .*got 0\.0003"):
        load_config(ExperimentConfig, None, ["learner.attitude.delta_T=3e-4"])  # ratio 1.2


def test_other_field_rules_name_their_field():
    cases = {
        "sim.dt=0": r"^sim\.dt: expected a finite value > 0",
        "sim.dt=30": r"^sim\.dt: expected dt <= sim\.duration",
        "sim.device=gpu0": r"^sim\.device: expected a torch device",
        "learner.position.exploration_w_max=0.1": r"^learner\.position\.exploration_w_max: "
        r"expected a value in \(0\.5, inf\)",
        "learner.position.exploration_w_max=4000": r"^learner\.position\.exploration_w_max: "
        r"expected < the Nyquist",
        "learner.attitude.k0_vel=0": r"^learner\.attitude\.k0_vel: expected a finite value > 0",
        "learner.position.max_iterations=0": r"^learner\.position\.max_iterations: expected a "
        r"value in \[1, inf\)",
        "control.tilt_max_deg=90": r"^control\.tilt_max_deg: expected a value in \(0, 90\)",
        "control.min_thrust_fraction=1": r"^control\.min_thrust_fraction: expected a value in "
        r"\[0, 1\)",
        "log.name=a/b": r"^log\.name: expected a non-empty directory name",
        "learner.seed=-1": r"^learner\.seed: expected an integer in \[0, 2\*\*64 - 1\], got -1",
    }
    for override, pattern in cases.items():
        with pytest.raises(ConfigError, match=pattern):
            load_config(ExperimentConfig, None, [override])


def test_scenario_point_lists():
    with pytest.raises(
        ConfigError,
        match=r"^scenario\.follower_positions\[1\]: expected 3 "
        r"entries, got 2",
    ):
        load_config(ExperimentConfig, None, ["scenario.follower_positions=[[0, 0, 0], [1, 2]]"])
    with pytest.raises(
        ConfigError,
        match=r"^scenario\.leader_velocities: expected 2 entries \(2 leaders\), got 1",
    ):
        load_config(
            ExperimentConfig,
            None,
            [
                "scenario.preset=random",
                "scenario.n_leaders=2",
                "scenario.leader_positions=[[0, 0, 0], [1, 2, 3]]",
                "scenario.leader_velocities=[[0, 0, 0]]",
            ],
        )
    with pytest.raises(
        ConfigError, match=r"^scenario\.leader_positions: expected 5 entries \(5 leaders\), got 2"
    ):
        load_config(ExperimentConfig, None, ["scenario.leader_positions=[[0, 0, 0], [1, 2, 3]]"])


def test_scalar_validators():
    check_positive("a", [1, 2.5])
    with pytest.raises(ConfigError, match=r"^a: expected a finite value > 0, got \[1, 0\]"):
        check_positive("a", [1, 0])
    with pytest.raises(ConfigTypeError, match=r"^a: expected a number"):
        check_positive("a", "1")
    with pytest.raises(ConfigTypeError, match=r"^a: expected a number, got bool"):
        check_positive("a", True)
    check_range("r", 1.0, 0.0, 1.0)
    with pytest.raises(ConfigError, match=r"^r: expected a value in \[0, 1\)"):
        check_range("r", 1.0, 0.0, 1.0, hi_open=True)


def test_check_types_and_learner_nested_defaults():
    lc = LearnerConfig()
    check_types(lc, "learner.")
    assert lc.attitude.Q == [90.0] * 6 and lc.position.Q == [17.0] * 6
    info = field_info(ExperimentConfig)
    assert info["learner.attitude.gamma2"]["default"] == 6.0
    assert info["learner.position.gamma2"]["default"] == 4.0
    assert info["scenario.leader_positions"]["type"] == "list[list[float]] | None"
    assert ScenarioConfig().validate("scenario.") is None


def test_thrust_bound_must_leave_hover_below_the_vertical_cap():
    # The soft vertical cap starts at max_thrust_fraction * limit_knee: 1.2 * 0.8 = 0.96 < 1,
    # the vehicle could not hold altitude; 1.3 * 0.8 = 1.04 is fine.
    with pytest.raises(ConfigError, match=r"^control\.max_thrust_fraction: the vertical cap"):
        load_config(ExperimentConfig, None, ["control.max_thrust_fraction=1.2"])
    load_config(ExperimentConfig, None, ["control.max_thrust_fraction=1.3"])


@pytest.mark.parametrize(
    "name", sorted(p.name for p in (Path(__file__).parents[1] / "configs").glob("*.yaml"))
)
def test_every_shipped_config_loads_and_validates(name):
    """A config in configs/ that no longer matches the dataclasses (a renamed key, a value
    out of range) fails here rather than in a user's run. montecarlo.yaml holds ranges for a
    checkpoint's config and loads the same way."""
    cfg = load_config(ExperimentConfig, Path(__file__).parents[1] / "configs" / name, [])
    assert isinstance(cfg, ExperimentConfig)


def test_paper_yaml_is_the_default_written_out():
    """configs/paper.yaml says it is train.paper's default configuration: it must stay so (its
    vehicle entries write out the paper preset's numbers, which the default leaves unset)."""
    from torchcontain import paper

    cfg = to_dict(
        load_config(ExperimentConfig, Path(__file__).parents[1] / "configs" / "paper.yaml")
    )
    assert cfg["scenario"].pop("vehicle") == {
        **to_dict(ExperimentConfig())["scenario"]["vehicle"],
        "m": paper.MASS,
        "k_omega": paper.K_OMEGA,
    }
    default = to_dict(ExperimentConfig())
    del default["scenario"]["vehicle"]
    assert cfg == default


def test_a_saved_config_without_a_later_field_means_what_its_version_meant():
    """integral_weight came after the first checkpoints, off; it is on by default now. A saved
    config without it (written before it existed) is the paper's channels; one with it keeps
    its value; a field whose default never changed takes today's."""
    saved = to_dict(ExperimentConfig())
    for c in ("position", "attitude"):
        del saved["learner"][c]["integral_weight"]
    del saved["control"]["integral_band_m"]
    cfg = saved_config(saved)
    assert cfg.learner.position.integral_weight is None
    assert cfg.learner.attitude.integral_weight is None
    assert cfg.control.integral_band_m == ExperimentConfig().control.integral_band_m
    assert to_dict(saved_config(to_dict(ExperimentConfig()))) == to_dict(ExperimentConfig())
    # An MLP value saved before the quadratic skip (D45) is the network alone.
    saved = to_dict(ExperimentConfig())
    del saved["learner"]["attitude"]["mlp_skip"]
    assert ExperimentConfig().learner.attitude.mlp_skip
    assert saved_config(saved).learner.attitude.mlp_skip is False
