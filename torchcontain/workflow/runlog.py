"""Run directories and TensorBoard logging (progress bars are the scripts': train/common.py).

Run directory layout (:func:`run_paths`)::

    runs/<name>/
        config.json           resolved configuration (torchcontain.workflow.config.save_config)
        events.out.tfevents.*  TensorBoard events (RunLogger), so that
                              ``tensorboard --logdir runs`` lists one run per directory
        checkpoints/          latest.pt, best.pt, step_XXXXXX.pt (CheckpointManager)
        metrics.json          final metrics
        trajectories.npz      recorded trajectories
        figures/              evaluation figures (PNG/PDF)

:func:`make_run_dir` never reuses an existing run directory unless asked to resume: an
existing ``runs/<name>`` makes it create ``runs/<name>-1``, ``runs/<name>-2``, ... (the
first free one, claimed atomically with ``mkdir``) and return that path.

:class:`RunLogger` wraps :class:`torch.utils.tensorboard.SummaryWriter`. Scalar tags must
be namespaced: ``train/...`` (learning), ``eval/...`` (closed-loop metrics), ``time/...``
(throughput, wall time). For resuming, pass ``purge_step`` = the first step the resumed
run will log: TensorBoard then discards the events at that step and later that the
interrupted run wrote after its last checkpoint, so every curve continues without
duplicates.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchcontain.checks import check_count

__all__ = [
    "SCALAR_NAMESPACES",
    "RunLogger",
    "RunPaths",
    "make_run_dir",
    "run_paths",
]

#: Allowed first components of scalar tags.
SCALAR_NAMESPACES = ("train", "eval", "time")

_TAG = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*(/[A-Za-z0-9_][A-Za-z0-9_.\-]*)+$")


@dataclass(frozen=True)
class RunPaths:
    """Where things land inside a run directory."""

    root: Path
    config: Path
    checkpoints: Path
    metrics: Path
    trajectories: Path
    figures: Path


def run_paths(run_dir: str | os.PathLike) -> RunPaths:
    """The standard file locations inside ``run_dir`` (nothing is created)."""
    root = Path(run_dir)
    return RunPaths(
        root=root,
        config=root / "config.json",
        checkpoints=root / "checkpoints",
        metrics=root / "metrics.json",
        trajectories=root / "trajectories.npz",
        figures=root / "figures",
    )


def make_run_dir(root: str | os.PathLike, name: str, resume: bool = False) -> Path:
    """Create (or, with ``resume``, reuse) the run directory ``root/name``.

    Parameters
    ----------
    root : path-like
        Directory holding all runs (created if needed), e.g. ``"runs"``.
    name : str
        Run name: a single path component (no ``/``, not ``.`` or ``..``).
    resume : bool
        ``True``: return ``root/name``, creating it if it does not exist yet (a resume of a
        run that never wrote anything starts from scratch). ``False``: never touch an
        existing directory; if ``root/name`` exists, create ``root/name-1``, ``name-2``,
        ... (the first that does not exist).

    Returns
    -------
    pathlib.Path
        The directory actually used; callers must use this path, not ``root/name``.
    """
    if (
        not isinstance(name, str)
        or not name
        or name in (".", "..")
        or "/" in name
        or "\\" in name
        or (os.sep in name)
        or (os.altsep and os.altsep in name)
    ):
        raise ValueError(
            f"name: expected a non-empty directory name without path separators, got {name!r}"
        )
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / name
    if resume:
        if path.exists() and not path.is_dir():
            raise ValueError(f"resume: {str(path)!r} exists and is not a directory")
        path.mkdir(exist_ok=True)
        return path
    for i in range(1_000_000):
        candidate = path if i == 0 else root / f"{name}-{i}"
        try:
            candidate.mkdir()  # atomic claim: fails if it exists (two starts can't collide)
            return candidate
        except FileExistsError:
            continue
    raise RuntimeError(f"make_run_dir: no free name {name}-N under {str(root)!r}")


class RunLogger:
    """TensorBoard logging into a run directory, with namespaced tags.

    Parameters
    ----------
    run_dir : path-like
        Event files are written directly into it.
    enabled : bool
        ``False``: every method is a no-op (no files are written); tag checks still run,
        so a wrong tag is caught in quiet runs too.
    purge_step : int, optional
        On resume, the first step the resumed run will log (see the module docstring).
    namespaces : sequence of str
        Allowed first components of scalar tags (default :data:`SCALAR_NAMESPACES`).
    flush_secs : float
        Flush interval of the event writer [s].

    Usable as a context manager (closes on exit). Non-finite scalar values are logged
    (TensorBoard shows them) and warned about once per tag.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        enabled: bool = True,
        purge_step: int | None = None,
        namespaces: Iterable[str] = SCALAR_NAMESPACES,
        flush_secs: float = 10.0,
    ):
        self.run_dir = Path(run_dir)
        self.enabled = bool(enabled)
        self.namespaces = tuple(namespaces)
        self._warned: set[str] = set()
        self._writer = None
        if purge_step is not None:
            check_count("purge_step", purge_step, least=0)
        if self.enabled:
            from torch.utils.tensorboard import SummaryWriter

            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._writer = SummaryWriter(
                log_dir=str(self.run_dir), purge_step=purge_step, flush_secs=flush_secs
            )

    # -- tags ------------------------------------------------------------------------
    def _check_tag(self, tag: Any, scalar: bool) -> str:
        if not isinstance(tag, str) or not _TAG.match(tag):
            raise ValueError(
                f"tag: expected 'namespace/name' (letters, digits, _ . -, "
                f"components separated by '/'), got {tag!r}"
            )
        if scalar and tag.split("/", 1)[0] not in self.namespaces:
            raise ValueError(
                f"tag: scalar tags must start with one of "
                f"{', '.join(n + '/' for n in self.namespaces)}; got {tag!r}"
            )
        return tag

    # -- writing ---------------------------------------------------------------------
    def scalar(self, tag: str, value: Any, step: int) -> None:
        """Log one scalar (a number, a 0-dim/1-element tensor or numpy scalar)."""
        self._check_tag(tag, scalar=True)
        step = check_count("step", step, least=0)
        if isinstance(value, bool):
            raise TypeError(f"value of {tag!r}: expected a real number, got bool")
        try:
            v = float(value.item() if hasattr(value, "item") else value)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(
                f"value of {tag!r}: expected a real number, got "
                f"{type(value).__name__} ({value!r:.60})"
            ) from None
        if not math.isfinite(v) and tag not in self._warned:
            self._warned.add(tag)
            warnings.warn(
                f"RunLogger: non-finite value {v} for {tag!r} at step {step}",
                RuntimeWarning,
                stacklevel=2,
            )
        if self._writer is not None:
            self._writer.add_scalar(tag, v, step)

    def scalars(self, values: Mapping[str, Any], step: int) -> None:
        """Log several scalars at one step; all tags are checked before anything is written."""
        for tag in values:
            self._check_tag(tag, scalar=True)
        for tag, v in values.items():
            self.scalar(tag, v, step)

    def text(self, tag: str, markdown: str, step: int = 0) -> None:
        """Log a markdown text (tables render in TensorBoard's Text tab)."""
        self._check_tag(tag, scalar=False)
        step = check_count("step", step, least=0)
        if not isinstance(markdown, str):
            raise TypeError(f"markdown: expected str, got {type(markdown).__name__}")
        if self._writer is not None:
            self._writer.add_text(tag, markdown, step)

    def hparams_table(self, cfg: Any, tag: str = "config/hparams", step: int = 0) -> None:
        """Log :func:`torchcontain.workflow.config.config_table` of ``cfg`` as text."""
        from torchcontain.workflow.config import config_table

        self.text(tag, config_table(cfg), step)

    def image(self, tag: str, png: str | Path, step: int = 0) -> None:
        """Log a PNG file already written (a figure saved with ``savefig``) as an image.

        Its pixels are logged as they are: a figure written to disk is not drawn again, which
        for the evaluation's line plots of 20 s flights is most of the cost of logging it."""
        self._check_tag(tag, scalar=False)
        step = check_count("step", step, least=0)
        path = Path(png)
        with open(path, "rb") as f:  # a missing file fails here, by its name
            if f.read(8) != b"\x89PNG\r\n\x1a\n":
                raise ValueError(f"png: expected a PNG file, got {str(path)!r}")
        if self._writer is not None:
            import numpy as np
            from PIL import Image

            with Image.open(path) as im:
                pixels = np.asarray(im.convert("RGB"))
            self._writer.add_image(tag, pixels, step, dataformats="HWC")

    def figure(self, tag: str, figure: Any, step: int = 0, close: bool = True) -> None:
        """Log a matplotlib figure as an image (closed afterwards unless ``close=False``).
        A figure also saved to disk is logged cheaper from its file (:meth:`image`)."""
        self._check_tag(tag, scalar=False)
        step = check_count("step", step, least=0)
        if not hasattr(figure, "savefig"):
            raise TypeError(f"figure: expected a matplotlib Figure, got {type(figure).__name__}")
        if self._writer is not None:
            self._writer.add_figure(tag, figure, step, close=close)
        elif close:
            import matplotlib.pyplot as plt

            plt.close(figure)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
