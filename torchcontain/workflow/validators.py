"""Field validators of the concrete configs, each raising :class:`ConfigError` (a
``ValueError``) whose message starts with the dotted field name."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

from torchcontain import checks
from torchcontain.checks import check_symmetric, is_real
from torchcontain.workflow.schema import ConfigError, ConfigTypeError, _short


def check_spd(
    name: str,
    M: Any,
    n: int | None = None,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """A config field that is a symmetric positive-definite matrix, as a tensor (n, n).

    A number ``q`` means ``q * I_n``; a flat list ``diag(list)``; a nested list or 2-D tensor
    is the full matrix. Raises :class:`ConfigError` naming the field (tolerances:
    :mod:`torchcontain.checks`).
    """
    return check_symmetric(
        name, M, n, definite=True, shorthand=True, dtype=dtype, device=device, error=ConfigError
    )


def check_psd(
    name: str,
    M: Any,
    n: int | None = None,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Like :func:`check_spd` for a symmetric positive *semi*-definite matrix."""
    return check_symmetric(
        name, M, n, definite=False, shorthand=True, dtype=dtype, device=device, error=ConfigError
    )


def _values(name: str, x: Any) -> list[float]:
    if isinstance(x, bool):
        raise ConfigTypeError(f"{name}: expected a number, got bool ({x})")
    if is_real(x):
        return [float(x)]
    if isinstance(x, torch.Tensor):
        return [float(v) for v in x.detach().reshape(-1).tolist()]
    if isinstance(x, (list, tuple)):
        out = []
        for v in x:
            out.extend(_values(name, v))
        return out
    raise ConfigTypeError(
        f"{name}: expected a number or a sequence of numbers, got {type(x).__name__} ({_short(x)})"
    )


def check_seed(name: str, seed: Any) -> None:
    """``seed`` an integer in ``[0, SEED_MAX]`` (:func:`torchcontain.checks.check_seed`),
    else a ``ConfigError``."""
    checks.check_seed(name, seed, error=ConfigError)


def check_positive(name: str, x: Any) -> None:
    """Every entry of ``x`` (number or nested sequence) is finite and > 0."""
    for v in _values(name, x):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{name}: expected a finite value > 0, got {_short(x)}")


def check_nonnegative(name: str, x: Any) -> None:
    """Every entry of ``x`` is finite and >= 0."""
    for v in _values(name, x):
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{name}: expected a finite value >= 0, got {_short(x)}")


def check_range(
    name: str,
    x: float,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """``lo <= x <= hi`` (``<`` on a side marked open); ``None`` leaves a side unbounded."""
    v = _values(name, x)[0]
    ok = math.isfinite(v)
    if lo is not None:
        ok = ok and (v > lo if lo_open else v >= lo)
    if hi is not None:
        ok = ok and (v < hi if hi_open else v <= hi)
    if not ok:
        left = "-inf" if lo is None else f"{lo:g}"
        right = "inf" if hi is None else f"{hi:g}"
        interval = (
            f"{'(' if lo_open or lo is None else '['}{left}, {right}"
            f"{')' if hi_open or hi is None else ']'}"
        )
        raise ConfigError(f"{name}: expected a value in {interval}, got {_short(x)}")


def check_multiple(
    name: str, value: float, step: float, step_name: str = "the step", rtol: float = 1e-9
) -> int:
    """Check that ``value`` is a positive integer multiple of ``step`` and return the ratio.

    ``value / step`` must be within ``rtol`` (relative) of an integer >= 1, so that e.g.
    ``0.06 / 1e-3`` (= 59.99999999999999 in floating point) is accepted as 60.
    """
    check_positive(name, value)
    check_positive(step_name, step)
    ratio = value / step
    k = round(ratio) if math.isfinite(ratio) else 0  # e.g. 1e308 / 1e-3: no whole count
    if k < 1 or abs(ratio - k) > rtol * max(1.0, abs(ratio)):
        raise ConfigError(
            f"{name}: expected an integer multiple of {step_name} = {step:g}, "
            f"got {value:g} ({value:g} / {step:g} = {ratio:.6g})"
        )
    return int(k)


def _check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    if value not in choices:
        raise ConfigError(
            f"{name}: expected one of {', '.join(map(repr, choices))}, got {_short(value)}"
        )


def _check_points(name: str, pts: Any, dim: int) -> int | None:
    """``pts`` is None or a non-empty list of finite ``dim``-vectors; returns their count."""
    if pts is None:
        return None
    if len(pts) == 0:
        raise ConfigError(f"{name}: expected a non-empty list of {dim}-vectors or null, got []")
    for i, p in enumerate(pts):
        if len(p) != dim:
            raise ConfigError(f"{name}[{i}]: expected {dim} entries, got {len(p)}")
        if not all(math.isfinite(v) for v in p):
            raise ConfigError(f"{name}[{i}]: expected finite entries, got {_short(p)}")
    return len(pts)
