"""A pytest plugin that records what the tests' comparisons achieve, to size tolerances.

A tolerance should sit within ~10x of what the code achieves. Run the tests with this
plugin, one process (``-n 0``), and read the largest error each comparison saw::

    PYTHONPATH=tests python -m pytest -n 0 -p achieved_errors tests/test_irl.py
    python tests/achieved_errors.py            # prints achieved_errors.json, by line

Recorded per call site (test file and line): ``torch.testing.assert_close`` and
``numpy.testing.assert_allclose`` (the largest absolute difference over the finite entries,
and that over the largest expected magnitude), and a test module's own ``rel(a, b)`` helper
(its value). The maxima over every call of the session go to ``achieved_errors.json`` in
the current directory (``ACHIEVED_ERRORS`` names another file). Not a test: nothing is
checked.
"""

from __future__ import annotations

import inspect
import json
import os
import sys
from collections import defaultdict

import numpy as np
import torch

_RECORD: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
_assert_close, _assert_allclose = torch.testing.assert_close, np.testing.assert_allclose


def _site(depth: int = 3) -> str | None:
    frame = inspect.stack()[depth]
    if f"{os.sep}tests{os.sep}" not in frame.filename:
        return None
    return f"{os.path.basename(frame.filename)}:{frame.lineno}"


def _note(key: str | None, absolute: float, relative: float) -> None:
    if key is not None:
        r = _RECORD[key]
        r[0], r[1] = max(r[0], absolute), max(r[1], relative)


def _difference(actual, expected) -> tuple[float, float]:
    a = torch.as_tensor(np.asarray(actual, dtype=float) if not torch.is_tensor(actual) else actual)
    b = torch.as_tensor(
        np.asarray(expected, dtype=float) if not torch.is_tensor(expected) else expected
    )
    a, b = torch.broadcast_tensors(a.double().cpu(), b.double().cpu())
    finite = torch.isfinite(a) & torch.isfinite(b)
    if not finite.any():
        return 0.0, 0.0
    d, scale = float((a - b)[finite].abs().max()), float(b[finite].abs().max())
    return d, d / scale if scale else 0.0


def _spy(original):
    def compare(actual, expected, *args, **kwargs):
        try:
            _note(_site(2), *_difference(actual, expected))
        except (TypeError, ValueError, RuntimeError):  # not numbers: nothing to record
            pass
        return original(actual, expected, *args, **kwargs)

    return compare


def pytest_configure(config):
    torch.testing.assert_close = _spy(_assert_close)
    np.testing.assert_allclose = _spy(_assert_allclose)


def pytest_collection_modifyitems(session, config, items):
    for module in {item.module for item in items if hasattr(item, "module")}:
        rel = getattr(module, "rel", None)
        if callable(rel) and not getattr(rel, "_spied", False):

            def spied(*args, _rel=rel, **kwargs):
                value = _rel(*args, **kwargs)
                _note(_site(2), float(value), float(value))
                return value

            spied._spied = True
            module.rel = spied


def pytest_unconfigure(config):
    torch.testing.assert_close, np.testing.assert_allclose = _assert_close, _assert_allclose
    if _RECORD:
        with open(os.environ.get("ACHIEVED_ERRORS", "achieved_errors.json"), "w") as f:
            json.dump(dict(_RECORD), f, indent=1, sort_keys=True)


if __name__ == "__main__":
    path = sys.argv[1] if len(sys.argv) > 1 else "achieved_errors.json"
    with open(path) as f:
        record = json.load(f)
    for key in sorted(record, key=lambda k: (k.split(":")[0], int(k.split(":")[1]))):
        absolute, relative = record[key]
        print(f"{key:40s} absolute {absolute:9.2e}   relative {relative:9.2e}")
