"""Typed, documented, strictly checked experiment configurations.

Every configuration is a :func:`dataclasses.dataclass` whose fields are declared with
:func:`param`, which stores a one-line description and the unit in the field metadata::

    @dataclass
    class SimConfig:
        dt: float = param(1e-3, "integration step", "s")

Generic machinery (works for any such dataclass, nested to any depth):

* :func:`to_dict` / :func:`from_dict` -- plain ``dict`` (JSON/YAML/``torch.load``-safe:
  only dicts, lists, str, int, float, bool, None) and back. :func:`from_dict` is strict:
  an unknown key raises :class:`ConfigError` naming the dotted key and listing the valid
  ones; a value of the wrong type raises :class:`ConfigTypeError` naming the field, the
  expected and the found type. Missing keys take their defaults, so files may be partial.
* :func:`load_config` -- YAML (``.yaml``/``.yml``) or JSON (``.json``) file plus dotted
  overrides ``"learner.position.gamma2=4"``, ``"sim.dt=1e-3"`` (values parsed as YAML,
  so ``[1, 2, 3]``, ``null``, ``true`` and ``1e-3`` work; quote strings that YAML would
  read otherwise, e.g. ``log.name='no'``), then ``validate()``. A ``*`` segment stands for
  every nested config at that level: ``learner.*.solver=adam`` sets both channels. A file's
  top-level ``base: OTHER_FILE`` extends that file (read first, this one laid over it).
* :func:`apply_overrides` -- the same overrides applied to an existing config (e.g. the
  one stored in a checkpoint).
* :func:`save_config` -- JSON, written atomically; :func:`saved_config` reads such a saved,
  complete configuration back as the version that wrote it meant it (a checkpoint's, a run's).
* :func:`config_table` -- markdown table ``field | value | unit | doc`` (TensorBoard text);
  :func:`config_help` -- plain-text list of every key with type, default, unit and doc.

Validators reused by the concrete configs, all raising :class:`ConfigError` (a
``ValueError``) whose message starts with the field name: :func:`check_spd`,
:func:`check_psd`, :func:`check_positive`, :func:`check_nonnegative`, :func:`check_range`,
:func:`check_multiple`.

Concrete configurations of this project: :class:`ExperimentConfig` gathers
:class:`ScenarioConfig`, :class:`SimConfig`, :class:`ControlConfig`, :class:`LearnerConfig`
(one :class:`ChannelLearnerConfig` per learned channel) and :class:`LogConfig`. Their
defaults are the paper's numbers where the paper gives them (Section IV: alpha = 0.04,
gamma_p^2 = 4, R_p = 2 I3, Q_p = 17 I6, Q_Theta = 90 I6, R_Theta = I3, gamma_Theta^2 = 6,
delta_T = 0.06 s) and documented choices elsewhere, among them integral action in both
learned channels (D38; ``integral_weight: null`` gives the paper's own channels).
``ExperimentConfig.validate()`` checks every single-field and cross-field rule; errors name
the dotted field, e.g.
``"learner.position.delta_T: expected an integer multiple of ..."``.
"""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import MISSING
from pathlib import Path
from typing import Any

import yaml

from torchcontain.workflow.experiment import (
    ChannelLearnerConfig,
    ControlConfig,
    ExperimentConfig,
    LearnerConfig,
    LogConfig,
    PlantConfig,
    RangesConfig,
    ScenarioConfig,
    SimConfig,
    VehicleConfig,
)
from torchcontain.workflow.schema import (
    ConfigError,
    ConfigTypeError,
    _flatten,
    _short,
    check_types,
    field_info,
    from_dict,
    param,
    to_dict,
)
from torchcontain.workflow.validators import (
    check_multiple,
    check_nonnegative,
    check_positive,
    check_psd,
    check_range,
    check_spd,
)

__all__ = [
    "ChannelLearnerConfig",
    "ConfigError",
    "ConfigTypeError",
    "ControlConfig",
    "ExperimentConfig",
    "LearnerConfig",
    "LogConfig",
    "PlantConfig",
    "RangesConfig",
    "ScenarioConfig",
    "VehicleConfig",
    "SimConfig",
    "apply_overrides",
    "check_multiple",
    "check_nonnegative",
    "check_positive",
    "check_psd",
    "check_range",
    "check_spd",
    "check_types",
    "config_help",
    "config_table",
    "field_info",
    "from_dict",
    "load_config",
    "param",
    "parse_override",
    "save_config",
    "saved_config",
    "to_dict",
]


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that reads ``1e-3`` as a float (YAML 1.1 wants ``1.0e-3``) and rejects
    duplicate keys instead of silently keeping the last one."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise ConfigError(f"duplicate key {key!r} at line {key_node.start_mark.line + 1}")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _yaml_load(text: str, what: str) -> Any:
    try:
        return yaml.load(text, Loader=_StrictLoader)
    except ConfigError as e:
        raise ConfigError(f"{what}: {e}") from None
    except yaml.YAMLError as e:  # one line: the problem and where (the parser's dump is many)
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{what}: not valid YAML: {problem}{at}") from None


def parse_override(item: str) -> tuple[str, Any]:
    """Split ``"a.b.c=value"`` into ``("a.b.c", parsed_value)``; the value is parsed as YAML.

    An empty value (``"a.b="``) is ``None``, like ``"a.b=null"``.
    """
    if not isinstance(item, str) or "=" not in item:
        raise ConfigError(f"override {item!r}: expected 'dotted.key=value'")
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not part.strip() for part in key.split(".")):
        raise ConfigError(f"override {item!r}: empty key or key component")
    return key, _yaml_load(text, f"override {item!r}")


def _set_dotted(d: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = d
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        elif not isinstance(nxt, dict):
            raise ConfigError(
                f"override '{key}': '{'.'.join(parts[: i + 1])}' is a value, "
                f"not a section (found {_short(nxt)})"
            )
        node = nxt
    node[parts[-1]] = value


def _expand_wildcard(cls: type, key: str) -> list[str]:
    """``a.*.b`` -> ``a.x.b`` for every nested-config field ``x`` of ``a`` (e.g.
    ``learner.*.solver`` sets both channels); keys without ``*`` are returned as they are."""
    import dataclasses
    import typing

    if "*" not in key.split("."):
        return [key]
    out, parts = [], key.split(".")
    i = parts.index("*")
    tp = cls
    for name in parts[:i]:
        hints = typing.get_type_hints(tp) if dataclasses.is_dataclass(tp) else {}
        tp = hints.get(name)
        if tp is None:
            return [key]  # unknown path: from_dict names the bad key
    if not dataclasses.is_dataclass(tp):
        return [key]
    for name, sub_tp in typing.get_type_hints(tp).items():
        if isinstance(sub_tp, type) and dataclasses.is_dataclass(sub_tp):
            out += _expand_wildcard(cls, ".".join([*parts[:i], name, *parts[i + 1 :]]))
    return out


def _merge_overrides(d: dict, overrides: Iterable[str], cls: type | None = None) -> dict:
    if isinstance(overrides, str):
        raise ConfigTypeError(
            f"overrides: expected a sequence of 'key=value' strings, got the "
            f"single string {overrides!r}"
        )
    for item in overrides:
        key, value = parse_override(item)
        for k in [key] if cls is None else _expand_wildcard(cls, key):
            _set_dotted(d, k, value)
    return d


def _maybe_validate(cfg: Any, validate: bool) -> Any:
    if validate and hasattr(cfg, "validate"):
        cfg.validate()
    return cfg


def _deep_merge(base: dict, top: Mapping) -> dict:
    """``base`` with ``top`` laid over it: sections merge key by key, values replace."""
    out = copy.deepcopy(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _read_file(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict:
    """The nested mapping of a ``.yaml``/``.yml``/``.json`` config file (checked).

    A top-level ``base: OTHER_FILE`` (a path relative to this file's folder) reads that file
    first and lays this one over it, section by section, so a preset names the file it
    extends instead of copying its lines (``configs/team_8x4.yaml`` extends
    ``paper_faithful.yaml``). Bases may chain; a cycle is an error.
    """
    path = Path(path)
    if not path.is_file():
        where = f" (the base of {str(_chain[-1])!r})" if _chain else ""
        what = "is a directory" if path.is_dir() else "does not exist"
        raise ConfigError(f"config file {str(path)!r}{where} {what}")
    text = path.read_text()
    suffix = path.suffix.lower()
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not valid JSON: {e}") from None
    elif suffix in (".yaml", ".yml"):
        data = _yaml_load(text, str(path))
        data = {} if data is None else data
    else:
        raise ConfigError(
            f"config file {str(path)!r}: expected a .yaml, .yml or .json extension, got {suffix!r}"
        )
    if not isinstance(data, dict):
        raise ConfigTypeError(
            f"{path}: expected a mapping at the top level, got {type(data).__name__}"
        )
    if "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str) or not base:
        raise ConfigTypeError(f"{path}: 'base' must be a file name, got {_short(base)}")
    base_path = path.parent / base
    chain = (*_chain, path)
    if base_path.resolve() in {p.resolve() for p in chain}:
        cycle = " -> ".join(str(p) for p in (*chain, base_path))
        raise ConfigError(f"{path}: 'base' makes a cycle: {cycle}")
    return _deep_merge(_read_file(base_path, chain), data)


def load_config(
    cls: type, path: str | Path | None = None, overrides: Sequence[str] = (), validate: bool = True
) -> Any:
    """Load a config from an optional YAML/JSON file plus dotted overrides.

    Parameters
    ----------
    cls : dataclass type
        E.g. :class:`ExperimentConfig`.
    path : str or Path, optional
        ``.yaml``/``.yml`` or ``.json`` file holding a (partial) nested mapping; omitted
        keys take the defaults. ``None``: defaults only.
    overrides : sequence of str
        ``"dotted.key=value"`` items applied after the file, in order (later wins).
    validate : bool
        Call ``cfg.validate()`` when the class defines it (default True).
    """
    data: dict = {} if path is None else _read_file(path)
    data = _merge_overrides(data, overrides, cls)
    return _maybe_validate(from_dict(cls, data), validate)


#: Fields whose default changed after they were added, with the default they had then. A
#: saved configuration holds every field of the version that wrote it, so one without such a
#: field predates it and meant the old default (integral action became the default after D38
#: added it off).
DEFAULTS_WHEN_ADDED = {
    "learner.position.integral_weight": None,
    "learner.attitude.integral_weight": None,
    # An MLP value saved before D45's quadratic skip is the network alone.
    "learner.position.mlp_skip": False,
    "learner.attitude.mlp_skip": False,
}


def saved_config(data: Mapping[str, Any]) -> ExperimentConfig:
    """The :class:`ExperimentConfig` of a saved, complete configuration (a checkpoint's
    ``config``, a run's ``config.json``) as the version that wrote it meant it: a field added
    since takes its default, except the fields of :data:`DEFAULTS_WHEN_ADDED`, which take the
    default they had when they were added (a checkpoint written before integral action existed
    has the paper's channels, whatever today's default)."""
    data = copy.deepcopy(dict(data))
    for path, value in DEFAULTS_WHEN_ADDED.items():
        *parents, key = path.split(".")
        node = data
        for name in parents:
            node = node.get(name) if isinstance(node, Mapping) else None
        if isinstance(node, dict):
            node.setdefault(key, value)
    return from_dict(ExperimentConfig, data)


def apply_overrides(
    cfg: Any, overrides: Sequence[str], validate: bool = True, path: str | Path | None = None
) -> Any:
    """Return a new config equal to ``cfg`` with the (partial) file ``path``, then the dotted
    ``overrides`` applied (``cfg`` itself is not modified)."""
    data = _merge_overrides({} if path is None else _read_file(path), overrides, type(cfg))
    return _maybe_validate(from_dict(type(cfg), data, base=cfg), validate)


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write ``to_dict(cfg)`` as indented JSON, atomically; returns the path."""
    from torchcontain.workflow.checkpoint import (
        atomic_write_bytes,  # local: checkpoint does not import config
    )

    text = json.dumps(to_dict(cfg), indent=2, allow_nan=True) + "\n"
    path = Path(path)
    atomic_write_bytes(path, text.encode())
    return path


def _fmt_value(v: Any) -> str:
    if v is MISSING:
        return "(required)"
    return json.dumps(v) if not isinstance(v, str) else v


def config_table(cfg: Any) -> str:
    """Markdown table ``| field | value | unit | doc |`` of every leaf field (dotted names)."""
    info = field_info(cfg)
    values = _flatten(to_dict(cfg))

    def esc(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", " ")

    lines = ["| field | value | unit | doc |", "|---|---|---|---|"]
    for key, meta in info.items():
        val = values.get(key, {})  # an empty nested mapping has no leaves
        lines.append(
            f"| {esc(key)} | {esc(_fmt_value(val))} | {esc(meta['unit'])} | {esc(meta['doc'])} |"
        )
    return "\n".join(lines)


def config_help(cls: type) -> str:
    """Plain text, one line per key: ``key (type, default, [unit]): doc``."""
    lines = []
    for key, meta in field_info(cls).items():
        unit = f", [{meta['unit']}]" if meta["unit"] else ""
        lines.append(
            f"{key} ({meta['type']}, default {_fmt_value(meta['default'])}{unit}): {meta['doc']}"
        )
    return "\n".join(lines)
