"""Input checks shared across layers: symmetric (semi)definite matrices (the config, the game
and the learner), tensors that must share dtype and device, counts, real numbers (any real
type, not a bool or a string), seeds and real tensors. Imports nothing from the package.

Tolerances (relative, so that units do not matter):

* symmetric: ``max |M - M^T| <= 1e-12 max |M|`` (the matrix is then symmetrised);
* positive-definite: smallest eigenvalue ``> 1e-14 max |lambda|`` (an eigenvalue at rounding
  level of the largest one is numerically zero);
* positive-semidefinite: smallest eigenvalue ``>= -1e-12 max |lambda|``.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
import torch

__all__ = [
    "as_real_tensor",
    "check_batches_broadcast",
    "check_count",
    "check_real",
    "check_same_dtype_device",
    "check_seed",
    "check_step",
    "check_symmetric",
    "is_real",
]

SYMMETRY_RTOL = 1e-12
DEFINITE_RTOL = 1e-14
SEMIDEFINITE_RTOL = 1e-12

#: The largest seed: torch's generators take seeds in [0, 2**64 - 1].
SEED_MAX = 2**64 - 1


def check_symmetric(
    name: str,
    M: Any,
    n: int | None = None,
    *,
    definite: bool = True,
    batch: int | None = None,
    shorthand: bool = False,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    error: type[Exception] = ValueError,
) -> torch.Tensor:
    """Check that ``M`` is a symmetric positive-(semi)definite matrix; return it as a tensor.

    Parameters
    ----------
    name : str
        The matrix's name in the error message (e.g. ``"learner.position.Q"``).
    M : array-like or tensor, shape (n, n), or (batch, n, n) / (1, n, n) when ``batch`` is given
        A 0-d value is accepted for ``n = 1``.
    n : int, optional
        Required size (needed for the ``shorthand`` scalar form).
    definite : bool
        Positive-definite (True) or positive-semidefinite (False).
    batch : int, optional
        Also accept a stack of ``batch`` matrices (one per learner); the result has shape
        ``(1 or batch, n, n)``.
    shorthand : bool
        Configuration forms: a number ``q`` means ``q I_n``, a flat list ``diag(list)``.
    dtype, device : optional
        Of the returned tensor (the checks run in float64 on the CPU).
    error : exception class
        Raised on failure (e.g. ``ConfigError`` for configuration fields).

    Returns
    -------
    torch.Tensor
        The symmetrised matrix (or stack).
    """
    what = "symmetric positive-" + ("definite" if definite else "semidefinite")
    size = f"({n}, {n})" if n is not None else "(n, n)"
    expect = size if batch is None else f"{size} or ({batch}, {size[1:]}"
    try:
        A = torch.as_tensor(
            M.detach() if isinstance(M, torch.Tensor) else M, dtype=torch.float64
        ).cpu()
    except (TypeError, ValueError, RuntimeError):
        raise error(
            f"{name}: expected a {what} matrix of shape {expect}, got {type(M).__name__} "
            f"{str(M)[:60]}"
        ) from None
    if shorthand and A.ndim == 0:
        if n is None:
            raise error(f"{name}: a number needs the dimension n to mean number * I")
        A = A * torch.eye(n, dtype=torch.float64)
    elif shorthand and A.ndim == 1:
        A = torch.diag(A)
    elif A.ndim == 0 and n == 1:
        A = A.reshape(1, 1)
    ok_ndim = A.ndim == 2 or (batch is not None and A.ndim == 3 and A.shape[0] in (1, batch))
    k = A.shape[-1] if A.ndim else 0
    if not ok_ndim or A.shape[-2] != k or (n is not None and k != n):
        raise error(
            f"{name}: expected a {what} matrix of shape {expect}, got shape {tuple(A.shape)}"
        )
    if not bool(torch.isfinite(A).all()):
        raise error(f"{name}: expected a {what} matrix, got NaN or Inf entries")
    D = (A - A.mT).abs()
    if float(D.max()) > SYMMETRY_RTOL * max(float(A.abs().max()), 1e-300):
        b = int(D.flatten(1).amax(1).argmax()) if A.ndim == 3 else None
        B, Db = (A, D) if b is None else (A[b], D[b])
        i, j = divmod(int(Db.argmax()), k)
        raise error(
            f"{name}: expected a {what} matrix, got a non-symmetric one "
            f"({name}[{i},{j}] = {float(B[i, j]):g} != {name}[{j},{i}] = {float(B[j, i]):g})"
        )
    A = 0.5 * (A + A.mT)
    lam = torch.linalg.eigvalsh(A)
    lo, scale = float(lam.min()), max(float(lam.abs().max()), 1e-300)
    if (definite and lo <= DEFINITE_RTOL * scale) or (
        not definite and lo < -SEMIDEFINITE_RTOL * scale
    ):
        raise error(f"{name}: expected a {what} matrix, got smallest eigenvalue {lo:.6g}")
    return A.to(dtype=dtype, device=device)


def check_same_dtype_device(names: str, a: torch.Tensor, b: torch.Tensor) -> None:
    """``a`` and ``b`` share dtype (else ``TypeError``) and device (else ``ValueError``);
    ``names`` is how the message calls them, e.g. ``"points, vertices"``."""
    if a.dtype != b.dtype:
        raise TypeError(f"{names}: expected the same dtype, got {a.dtype} and {b.dtype}")
    if a.device != b.device:
        raise ValueError(f"{names}: expected the same device, got {a.device} and {b.device}")


def check_batches_broadcast(names: str, a: torch.Tensor, b: torch.Tensor, core: int = 2):
    """The broadcast of ``a``'s and ``b``'s leading (batch) axes, all but their last ``core``,
    else a ``ValueError``; ``names`` is how the message calls them, e.g. ``"p_f, p_l"``."""
    try:
        return torch.broadcast_shapes(a.shape[:-core], b.shape[:-core])
    except RuntimeError:
        first, second = names.split(", ")
        raise ValueError(
            f"{names}: leading (batch) dimensions do not broadcast: {first} "
            f"{tuple(a.shape)}, {second} {tuple(b.shape)}"
        ) from None


def check_count(name: str, value: Any, least: int = 1) -> int:
    """``value`` as an ``int >= least``, else a ``ValueError`` naming it.

    Any integer type passes (Python, numpy or a 0-d integer tensor's ``item()``), bools and
    floats do not: ``True`` would read as 1 and ``2.5`` truncate without a word.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
        raise ValueError(f"{name}: expected an integer >= {least}, got {value!r}")
    return int(value)


def is_real(value: Any) -> bool:
    """Whether ``value`` is one real number of any type (Python, numpy's ``float32`` or
    ``int64``), not a bool: ``isinstance(v, (int, float))`` refuses numpy's scalars other
    than ``float64`` and lets ``True`` through as 1."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_step(name: str, dt: Any) -> float:
    """``dt`` as a float, a finite sample step ``> 0`` [s] (any real number type, not a bool),
    else a ``ValueError`` naming it."""
    if not is_real(dt) or not (0 < dt < math.inf):
        raise ValueError(f"{name}: expected a finite sample step > 0 [s], got {dt!r}")
    return float(dt)


def _zero_d_real(value: Any) -> bool:
    """A 0-d tensor or array of a real, non-bool dtype (its ``item()`` is the number)."""
    if isinstance(value, torch.Tensor):
        return value.ndim == 0 and not (value.dtype == torch.bool or value.is_complex())
    return isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"


def check_real(
    name: str,
    value: Any,
    *,
    above: float | None = None,
    at_least: float | None = None,
    below: float | None = None,
    at_most: float | None = None,
    unit: str = "",
) -> float:
    """``value`` as a float: one finite real number (any real type, not a bool or a string; a
    0-d real tensor or array counts) with ``value > above``, ``value >= at_least``,
    ``value < below`` and ``value <= at_most`` where given. Else a ``TypeError`` (not a
    number) or ``ValueError`` (out of range) naming it; ``unit`` (e.g. ``"s"``) is shown in
    the message."""
    ops = ((">", above), (">=", at_least), ("<", below), ("<=", at_most))
    cond = " and ".join(f"{op} {b:g}" for op, b in ops if b is not None)
    want = f"a finite number{' ' + cond if cond else ''}{f' [{unit}]' if unit else ''}"
    if _zero_d_real(value):
        value = value.item()
    if not is_real(value):
        raise TypeError(f"{name}: expected {want}, got {type(value).__name__} {value!r}")
    v = float(value)
    if not (
        math.isfinite(v)
        and (above is None or v > above)
        and (at_least is None or v >= at_least)
        and (below is None or v < below)
        and (at_most is None or v <= at_most)
    ):
        raise ValueError(f"{name}: expected {want}, got {value!r}")
    return v


def check_seed(name: str, seed: Any, error: type[Exception] = ValueError) -> int:
    """``seed`` as an ``int`` in ``[0, SEED_MAX]`` (any integer type or a 0-d integer tensor,
    not a bool or a float: ``int(1.7)`` would truncate without a word), else ``error`` naming
    it."""
    if isinstance(seed, torch.Tensor) and seed.ndim == 0 and not seed.is_floating_point():
        seed = seed.item()  # a bool tensor's item() is a bool, refused below
    if (
        isinstance(seed, bool)
        or not isinstance(seed, numbers.Integral)
        or not 0 <= seed <= SEED_MAX
    ):
        raise error(f"{name}: expected an integer in [0, 2**64 - 1], got {repr(seed)[:60]}")
    return int(seed)


def as_real_tensor(name: str, value: Any, dtype: torch.dtype, device=None) -> torch.Tensor:
    """``value`` (numbers, nested sequences, an array or a tensor) as a real tensor, else a
    ``TypeError`` naming it: ``torch.as_tensor`` reads ``True`` as 1 and fails on a string
    with "invalid data type 'str'". Values and shapes are the caller's to check."""
    if isinstance(value, torch.Tensor):
        bad = value.dtype == torch.bool or value.is_complex()
    else:
        try:  # numpy reads what torch would: bools (np.bool_, [True]), strings, complex
            bad = np.asarray(value).dtype.kind not in "iuf"
        except (TypeError, ValueError):  # ragged sequences: torch's own error below
            bad = False
    if bad:
        raise TypeError(f"{name}: expected real numbers, got {type(value).__name__} {value!r}")
    try:
        return torch.as_tensor(value, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(
            f"{name}: expected real numbers, got {type(value).__name__} {str(value)[:60]}"
        ) from None
