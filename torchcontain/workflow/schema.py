"""The dataclass-config schema: documented fields, plain-dict round trip, strict types.

A configuration is a :func:`dataclasses.dataclass` whose fields are declared with
:func:`param` (default, one-line description, unit). :func:`to_dict` / :func:`from_dict`
convert to and from plain dicts (JSON/YAML/``torch.load``-safe); :func:`from_dict` is strict:
an unknown key raises :class:`ConfigError` naming the dotted key and listing the valid ones, a
value of the wrong type raises :class:`ConfigTypeError`. Missing keys take their defaults.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import types
import typing
from collections.abc import Mapping
from dataclasses import MISSING, field
from typing import Any, Literal, Union

from torchcontain.checks import is_real


class ConfigError(ValueError):
    """A configuration value is invalid; the message starts with the dotted field name."""


class ConfigTypeError(ConfigError, TypeError):
    """A configuration value has the wrong type (also a ``TypeError``)."""


# --------------------------------------------------------------------------------------
# Field declaration
# --------------------------------------------------------------------------------------


def param(default: Any, doc: str, unit: str = "") -> Any:
    """Declare a documented configuration field.

    Parameters
    ----------
    default : object
        Default value. Lists, dicts and dataclass instances are deep-copied for every new
        config (a ``default_factory``), so instances never share mutable defaults; a nested
        section is declared with an instance, e.g. ``param(SimConfig(), "simulation")``.
    doc : str
        One-line description (shown by :func:`config_table` and :func:`config_help`).
    unit : str, optional
        SI unit of the value, ``""`` for dimensionless, strings, flags and counts.
    """
    if not isinstance(doc, str) or not doc.strip():
        raise ValueError(f"param: doc must be a non-empty string, got {doc!r}")
    meta = {"doc": doc, "unit": unit}
    if isinstance(default, (list, dict, set)) or dataclasses.is_dataclass(default):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=default, metadata=meta)


def _field_default(f: dataclasses.Field):
    """A dataclass field's default value (a fresh one from its factory), or ``MISSING``."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def field_info(cls_or_cfg: Any) -> dict[str, dict[str, Any]]:
    """``{dotted_name: {"type", "default", "unit", "doc"}}`` for every leaf field (recursive)."""
    cls = cls_or_cfg if isinstance(cls_or_cfg, type) else type(cls_or_cfg)
    out: dict[str, dict[str, Any]] = {}
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints[f.name]
        default = _field_default(f)
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            for k, v in field_info(tp).items():
                out[f"{f.name}.{k}"] = v
            # A nested default may differ from the nested class' own defaults
            # (e.g. the attitude channel's Q): report the actual defaults.
            if dataclasses.is_dataclass(default):
                for k, v in _flatten(to_dict(default)).items():
                    out[f"{f.name}.{k}"]["default"] = v
            continue
        out[f.name] = {
            "type": _type_name(tp),
            "default": to_dict(default) if default is not MISSING else MISSING,
            "unit": f.metadata.get("unit", ""),
            "doc": f.metadata.get("doc", ""),
        }
    return out


# --------------------------------------------------------------------------------------
# dict <-> dataclass
# --------------------------------------------------------------------------------------


def to_dict(cfg: Any) -> Any:
    """Recursively convert a config to plain dicts/lists/scalars (tuples become lists)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, Mapping):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def from_dict(cls: type, d: Mapping[str, Any], prefix: str = "", base: Any = None) -> Any:
    """Build a ``cls`` instance from a (possibly partial) nested mapping, strictly.

    Parameters
    ----------
    cls : dataclass type
    d : Mapping
        Keys are field names; nested dataclass fields take nested mappings. Missing keys,
        at any depth, keep the value of ``base``.
    prefix : str, optional
        Dotted path of ``d`` inside a larger config, used in error messages.
    base : cls instance, optional
        Values for the missing keys; default ``cls()`` with its field defaults. Nested
        sections are merged key by key with the *section's own default*, so
        ``{"learner": {"attitude": {"gamma2": 5}}}`` keeps the attitude channel's ``Q``
        (which differs from the class default of :class:`ChannelLearnerConfig`).

    Raises
    ------
    ConfigError
        Unknown key (the message lists the valid keys and the closest match), missing
        required key, value outside a ``Literal`` set.
    ConfigTypeError
        Value of the wrong type; the message names the field, the expected and found type.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"from_dict: cls must be a dataclass type, got {cls!r}")
    where = prefix.rstrip(".") or "<top level>"
    if dataclasses.is_dataclass(d) and isinstance(d, cls):
        d = to_dict(d)
    if not isinstance(d, Mapping):
        raise ConfigTypeError(
            f"{where}: expected a mapping of {cls.__name__} fields, "
            f"got {type(d).__name__} ({_short(d)})"
        )
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in d:
        if not isinstance(key, str) or key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean '{prefix}{close[0]}'?)" if close else ""
            raise ConfigError(
                f"unknown key '{prefix}{key}'{hint}; valid keys of {where}: {', '.join(fields)}"
            )
    if base is not None and not isinstance(base, cls):
        raise TypeError(f"from_dict: base must be a {cls.__name__}, got {type(base).__name__}")
    kwargs = {}
    for name, f in fields.items():
        sub_base = getattr(base, name) if base is not None else _field_default(f)
        if name in d:
            kwargs[name] = _coerce(
                d[name], hints[name], f"{prefix}{name}", None if sub_base is MISSING else sub_base
            )
        elif sub_base is MISSING:
            raise ConfigError(f"missing required key '{prefix}{name}' of {where}")
        else:
            kwargs[name] = copy.deepcopy(sub_base)
    return cls(**kwargs)


def check_types(cfg: Any, prefix: str = "") -> None:
    """Check that every field of an existing config instance has its declared type.

    Useful for configs built directly in Python (which bypasses :func:`from_dict`).
    """
    from_dict(type(cfg), to_dict(cfg), prefix)


_NoneType = type(None)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _short(v: Any, n: int = 60) -> str:
    s = repr(v)
    return s if len(s) <= n else s[: n - 3] + "..."


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is _NoneType:
        return "None"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in args)
    if origin in (list, tuple, dict):
        inner = ", ".join("..." if a is Ellipsis else _type_name(a) for a in args)
        return f"{origin.__name__}[{inner}]"
    if isinstance(tp, type):
        return tp.__name__
    return str(tp)


_NON_FINITE = ("inf", "+inf", "-inf", "infinity", "+infinity", "-infinity", "nan", "+nan", "-nan")


def _coerce(value: Any, tp: Any, key: str, base: Any = None) -> Any:
    """Check ``value`` against the annotation ``tp`` and return the canonical value.

    ``base``: the current value of the field, used for missing keys of a section.
    """
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_dict(tp, value, key + ".", base if isinstance(base, tp) else None)
    if origin in (Union, types.UnionType):
        if value is None and _NoneType in args:
            return None
        errors = []
        for a in args:
            if a is _NoneType:
                continue
            try:
                return _coerce(value, a, key, base)
            except ConfigError as e:  # try the next alternative
                errors.append(e)
        # A single non-None alternative: its own (more precise) message is the best one.
        if len([a for a in args if a is not _NoneType]) == 1:
            raise errors[0]
        raise ConfigTypeError(
            f"{key}: expected {_type_name(tp)}, got {type(value).__name__} ({_short(value)})"
        )
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {_short(value)}")
    if tp is bool:
        if type(value) is bool:
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return int(value)
    elif tp is float:
        # ints are exact floats; bools are not numbers here. "inf" and "nan" are floats as
        # YAML's ".inf" and ".nan" are (the field's own check then says whether they may be).
        if is_real(value):
            return float(value)
        if isinstance(value, str) and value.strip().lower() in _NON_FINITE:
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is _NoneType:
        if value is None:
            return None
    elif origin in (list, tuple):
        if isinstance(value, (list, tuple)):
            if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
                if len(value) != len(args):
                    raise ConfigError(
                        f"{key}: expected {len(args)} entries ({_type_name(tp)}), got {len(value)}"
                    )
                return tuple(
                    _coerce(v, a, f"{key}[{i}]")
                    for i, (v, a) in enumerate(zip(value, args, strict=True))
                )
            elem = args[0] if args else Any
            items = [_coerce(v, elem, f"{key}[{i}]") for i, v in enumerate(value)]
            return tuple(items) if origin is tuple else items
    elif origin is dict:
        if isinstance(value, Mapping):
            kt, vt = args if args else (Any, Any)
            return {
                _coerce(k, kt, f"{key} (key)"): _coerce(v, vt, f"{key}.{k}")
                for k, v in value.items()
            }
    else:
        raise TypeError(f"{key}: unsupported annotation {tp!r} in a config dataclass")
    raise ConfigTypeError(
        f"{key}: expected {_type_name(tp)}, got {type(value).__name__} ({_short(value)})"
    )


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any], limit: int = 5) -> str:
    """The leaves in which two nested config dicts differ, ``"key a -> b; ..."`` (``""`` when
    none): the fields both have first, then those only one has (``(absent)``), at most
    ``limit`` of them and ``...`` for the rest."""
    fa, fb = _flatten(a), _flatten(b)
    absent = object()
    keys = sorted(fa.keys() | fb.keys(), key=lambda k: (k not in fa or k not in fb, k))
    shown = lambda v: "(absent)" if v is absent else repr(v)  # noqa: E731
    items = [f"{k} {shown(fa.get(k, absent))} -> {shown(fb.get(k, absent))}"
             for k in keys if fa.get(k, absent) != fb.get(k, absent)]  # fmt: skip
    return "; ".join(items[:limit]) + ("; ..." if len(items) > limit else "")
