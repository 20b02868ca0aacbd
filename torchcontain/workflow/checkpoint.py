"""Checkpoints: one documented, safe-to-load, atomically written format.

Format (``FORMAT_VERSION = 1``)
-------------------------------
A checkpoint is a file written by :func:`torch.save` (a zip archive) holding one ``dict``
that loads with ``torch.load(path, weights_only=True)`` -- no pickled code, so loading an
untrusted file cannot execute anything. It contains only tensors (always stored on the
CPU, so a file written on a GPU machine loads anywhere; pass ``map_location`` to place
them), dicts, lists, tuples, ``str``, ``int``, ``float``, ``bool`` and ``None``.

Metadata keys, added by :func:`save_checkpoint` (a payload may not define them):

==================  ============================================================
``format_version``  ``int``, this format's version (1)
``library_version`` ``str``, ``torchcontain.__version__`` of the writer
``torch_version``   ``str``, ``torch.__version__`` of the writer
``created``         ``str``, UTC time of writing, ISO 8601 (``2025-01-31T12:00:00Z``)
``step``            ``int`` or absent: the step given to :meth:`CheckpointManager.save`
==================  ============================================================

Every other top-level key is the caller's payload. The training scripts of this project
use (see ``train/paper.py``)::

    config     to_dict(ExperimentConfig)       the resolved configuration
    counters   {"iteration": int, ...}         policy-iteration and step counters
    policies   {channel: {follower: state_dict}}  weights of every approximator
    solver     dict                            solver / optimizer state_dicts
    rng        rng_state()                     torch (CPU, CUDA), numpy, python RNGs
    replay     dict of tensors, optional       recorded data

Writing is atomic: the bytes are serialised in memory, verified by loading them back with
``weights_only=True``, written to a hidden temporary file in the destination directory,
``fsync``-ed, and moved over the destination with :func:`os.replace` (then the directory
is ``fsync``-ed). A crash or ``SIGKILL`` at any moment leaves either the old file or the
new one, never a mix; at worst a stale ``.<name>.tmp-*`` file remains (removed by
:class:`CheckpointManager`).

Loading (:func:`load_checkpoint`) checks the zip CRCs of every member before unpickling
(``torch.load`` itself does not, so flipped bits in tensor data would load silently) and
raises :class:`CheckpointError` naming the file and what to do for: a missing file, a
truncated or corrupted file, a file that is not a torchcontain checkpoint, a format
version it cannot read, and (with ``expected_keys``) missing, extra or renamed top-level
keys. :func:`load_state_dict_strict` checks every key, shape and value of a state dict
against a module *before* loading anything, so a mismatch never leaves a half-loaded
policy.

Layout kept by :class:`CheckpointManager` in ``<run_dir>/checkpoints/``: ``latest.pt``
(every save), ``best.pt`` (saves with ``is_best=True``) and, with ``keep_steps=True``,
``step_000042.pt``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import difflib
import io
import os
import pickle
import random
import tempfile
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcontain.checks import check_count

__all__ = [
    "FORMAT_VERSION",
    "METADATA_KEYS",
    "CheckpointError",
    "CheckpointManager",
    "CheckpointNotFoundError",
    "atomic_write_bytes",
    "load_checkpoint",
    "load_state_dict_strict",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]

#: Version of the on-disk layout written by :func:`save_checkpoint`.
FORMAT_VERSION = 1

#: Top-level keys owned by this module.
METADATA_KEYS = ("format_version", "library_version", "torch_version", "created", "step")

_SCALARS = (str, int, float, bool, type(None))


class CheckpointError(RuntimeError):
    """A checkpoint cannot be written or loaded; the message names the file and the fix."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist."""


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable (POSIX); not available / not needed on Windows.
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it where the OS says it (Linux); elsewhere
    by setting and restoring it (briefly ``0o777``: other threads' files are then at worst
    more private than asked, never less)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o777)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same directory, fsync,
    :func:`os.replace`). On any error the destination is untouched and the temporary
    file is removed. The parent directory is created if needed. The file gets the mode a plain
    ``open(path, "w")`` would give it (``0o666`` less the umask), not ``mkstemp``'s private
    ``0o600``: runs and checkpoints are shared."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        try:
            if hasattr(os, "fchmod"):  # not on Windows before Python 3.13
                try:
                    os.fchmod(fd, 0o666 & ~_umask())
                except OSError:  # a filesystem without modes (vfat, some network mounts)
                    pass
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def _sanitize(obj: Any, where: str) -> Any:
    """Check that ``obj`` is weights_only-loadable; tensors are detached and moved to CPU.

    Raises ``TypeError`` naming the offending entry (``payload['rng']['numpy']``).
    """
    if isinstance(obj, torch.Tensor):
        if type(obj) not in (torch.Tensor, torch.nn.Parameter):
            raise TypeError(
                f"{where}: tensor subclass {type(obj).__name__} is not supported; "
                f"store a plain tensor (t.as_subclass(torch.Tensor))"
            )
        t = obj.detach()
        if t.is_sparse or t.layout != torch.strided:
            raise TypeError(
                f"{where}: only strided (dense) tensors are supported, got layout {t.layout}"
            )
        t = t.cpu()
        # A view would drag its whole storage into the file (torch.save keeps storages).
        if t.untyped_storage().nbytes() != t.numel() * t.element_size():
            t = t.clone()
        return t
    if type(obj) in _SCALARS:
        return obj
    if isinstance(obj, Mapping) and type(obj) in (dict, OrderedDict):
        out = type(obj)()
        for k, v in obj.items():
            if type(k) not in (str, int):
                raise TypeError(
                    f"{where}: dict keys must be str or int, got {type(k).__name__} ({k!r})"
                )
            out[k] = _sanitize(v, f"{where}[{k!r}]")
        meta = getattr(obj, "_metadata", None)  # nn.Module.state_dict() version info
        if meta is not None:
            out._metadata = _sanitize(dict(meta), f"{where}._metadata")
        return out
    if type(obj) in (list, tuple):
        return type(obj)(_sanitize(v, f"{where}[{i}]") for i, v in enumerate(obj))
    hint = ""
    if isinstance(obj, (np.ndarray, np.generic)):
        hint = "; convert numpy data with torch.as_tensor(x) or x.item()"
    elif dataclasses.is_dataclass(obj):
        hint = "; store a config as torchcontain.workflow.config.to_dict(cfg)"
    raise TypeError(
        f"{where}: {type(obj).__module__}.{type(obj).__qualname__} cannot be "
        f"loaded with torch.load(weights_only=True){hint}"
    )


def _serialize(payload: Mapping[str, Any], step: int | None) -> bytes:
    if not isinstance(payload, Mapping):
        raise TypeError(f"payload: expected a dict, got {type(payload).__name__}")
    clash = [k for k in payload if k in METADATA_KEYS]
    if clash:
        raise ValueError(
            f"payload: keys {clash} are reserved for checkpoint metadata {list(METADATA_KEYS)}"
        )
    step = None if step is None else check_count("step", step, least=0)
    import torchcontain

    obj: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "library_version": str(torchcontain.__version__),
        "torch_version": str(torch.__version__),  # a str subclass, not weights_only-safe
        "created": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    if step is not None:
        obj["step"] = step
    for k, v in payload.items():
        if not isinstance(k, str):
            raise TypeError(f"payload: top-level keys must be str, got {type(k).__name__} ({k!r})")
        obj[k] = _sanitize(v, f"payload[{k!r}]")
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getvalue()
    # Belt and braces: what we write must load back in the safe mode.
    try:
        torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as e:  # pragma: no cover - _sanitize should have caught it
        detail = [ln for ln in str(e).splitlines() if "Unsupported global" in ln] or [str(e)]
        raise TypeError(
            f"payload: does not load back with weights_only=True: {detail[0].strip()}"
        ) from e
    return data


def save_checkpoint(
    path: str | os.PathLike, payload: Mapping[str, Any], step: int | None = None
) -> Path:
    """Write ``payload`` plus metadata to ``path`` atomically (see the module docstring).

    Parameters
    ----------
    path : path-like
        Destination file (conventionally ``.pt``); its directory is created if needed.
    payload : dict
        str keys; values made of tensors, dicts (str/int keys), lists, tuples, str, int,
        float, bool, None. Tensors are stored detached, on the CPU. Use :func:`rng_state`
        for random-generator states (it converts numpy's and Python's to tensors).
    step : int, optional
        Stored as the ``step`` metadata key.

    Raises
    ------
    TypeError
        An entry that ``torch.load(weights_only=True)`` could not read; the message gives
        its path in the payload, e.g. ``payload['solver']['history'][3]``.
    ValueError
        A payload key that is reserved for metadata.
    """
    return atomic_write_bytes(path, _serialize(payload, step))


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------

_BAD_FILE_ADVICE = (
    "The file is truncated or corrupted (an interrupted copy or download, a "
    "full disk, or a file that is not a checkpoint). Use another checkpoint "
    "of the run (checkpoints/latest.pt, best.pt or step_*.pt) or copy the "
    "file again."
)


def _exported_policy(path: Path) -> str | None:
    """What ``train.export`` wrote at ``path`` ("JSON", "ONNX"), or None: a policy file, which
    reads as a damaged checkpoint to the zip check."""
    from torchcontain.workflow.export import FORMAT  # local: the loader needs no policies

    with open(path, "rb") as f:
        head = f.read(4096)
    if head.lstrip().startswith(b"{") and f'"{FORMAT}"'.encode() in head:
        return "JSON"
    if path.suffix.lower() == ".onnx":
        return "ONNX"
    return None


def _check_integrity(path: Path) -> None:
    try:
        kind = _exported_policy(path)
    except OSError as e:  # unreadable: one line, as a damaged file is
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read ({e})") from e
    if kind is not None:
        reader = (
            "torchcontain.workflow.export.load_policy_json" if kind == "JSON" else "onnxruntime"
        )
        raise CheckpointError(
            f"{str(path)!r} is an exported {kind} policy (train.export), not a checkpoint: "
            f"the scripts read the checkpoint it was exported from (read the policy itself "
            f"with {reader})"
        )
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except Exception as e:  # BadZipFile, EOFError, UnicodeDecodeError on a damaged directory...
        raise CheckpointError(
            f"checkpoint {str(path)!r} cannot be read as a torch.save zip "
            f"archive ({type(e).__name__}: {e}). {_BAD_FILE_ADVICE}"
        ) from e
    if bad is not None:
        raise CheckpointError(
            f"checkpoint {str(path)!r}: member {bad!r} fails its CRC check. {_BAD_FILE_ADVICE}"
        )


def _check_map_location(map_location: Any) -> None:
    """A device named by ``map_location`` (str or torch.device) exists here: a bad one is the
    argument's fault, not the file's (torch.load's error read as a corrupted file)."""
    if not isinstance(map_location, (str, torch.device)):
        return  # None, a dict or a callable: torch.load's own
    try:
        device = torch.device(map_location)
    except (RuntimeError, ValueError):
        raise ValueError(
            f"map_location: expected a torch device such as 'cpu' or 'cuda:0', got {map_location!r}"
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"map_location: {map_location!r}, but this torch sees no CUDA device")


def load_checkpoint(
    path: str | os.PathLike, map_location: Any = None, expected_keys: Iterable[str] | None = None
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, safely and with clear errors.

    Parameters
    ----------
    path : path-like
    map_location : str, torch.device, dict or callable, optional
        Passed to :func:`torch.load`; e.g. ``"cuda:0"`` to load straight to a GPU. ``None``
        keeps the stored device, which is always the CPU.
    expected_keys : iterable of str, optional
        The payload's top-level keys (metadata keys excluded; they are always checked).
        Any missing or extra key is an error; likely renames are suggested.

    Returns
    -------
    dict
        Metadata and payload.

    Raises
    ------
    CheckpointNotFoundError
        No such file.
    CheckpointError
        Truncated/corrupted file, not a torchcontain checkpoint, unsupported
        ``format_version``, or a key mismatch.
    ValueError
        ``map_location`` names no device of this machine.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(
            f"checkpoint {str(path)!r} does not exist"
            + (" (it is a directory)" if path.is_dir() else "")
        )
    _check_map_location(map_location)
    _check_integrity(path)
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            f"checkpoint {str(path)!r} contains objects that torch.load(weights_only=True) "
            f"refuses (it was not written by torchcontain.workflow.checkpoint.save_checkpoint, or it "
            f"was tampered with): {str(e).splitlines()[0]}"
        ) from e
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {str(path)!r} could not be loaded "
            f"({type(e).__name__}: {e}). {_BAD_FILE_ADVICE}"
        ) from e
    if not isinstance(obj, dict) or "format_version" not in obj:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is not a torchcontain checkpoint: "
            f"expected a dict with a 'format_version' key, got "
            f"{type(obj).__name__}"
        )
    version = obj["format_version"]
    if type(version) is not int:
        raise CheckpointError(
            f"checkpoint {str(path)!r}: format_version must be an int, got {version!r}"
        )
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {str(path)!r} has format_version {version}, written "
            f"by torchcontain {obj.get('library_version', '?')}; this "
            f"torchcontain reads format_version <= {FORMAT_VERSION}: upgrade "
            f"torchcontain"
        )
    if version < 1:
        raise CheckpointError(f"checkpoint {str(path)!r}: invalid format_version {version}")
    if expected_keys is not None:
        _check_keys(path, obj, expected_keys)
    _drop_retired_config_keys(obj)
    return obj


#: Per-channel learner settings of earlier versions that no longer mean anything: the
#: hand-written Adam's (the gradient learner is ``torch.optim`` on whitened coordinates, D28,
#: configured by ``gd_*``). A checkpoint's config loads with them dropped.
RETIRED_LEARNER_KEYS = ("adam_lr", "adam_steps", "adam_freeze_rcond")


def _drop_retired_config_keys(obj: dict) -> None:
    learner = obj.get("config", {}).get("learner") if isinstance(obj.get("config"), dict) else None
    if isinstance(learner, dict):
        for channel in learner.values():
            if isinstance(channel, dict):
                for key in RETIRED_LEARNER_KEYS:
                    channel.pop(key, None)


def _check_keys(path: Path, obj: Mapping[str, Any], expected_keys: Iterable[str]) -> None:
    expected = list(dict.fromkeys(expected_keys))
    found = [k for k in obj if k not in METADATA_KEYS]
    missing = [k for k in expected if k not in obj]
    extra = [k for k in found if k not in expected]
    if not missing and not extra:
        return
    parts = []
    if missing:
        parts.append(f"missing keys {missing}")
    if extra:
        parts.append(f"unexpected keys {extra}")
    renames = []
    for k in missing:
        close = difflib.get_close_matches(k, extra, n=1, cutoff=0.6)
        if close:
            renames.append(f"{close[0]!r} -> {k!r}")
    hint = f" (renamed? {', '.join(renames)})" if renames else ""
    raise CheckpointError(
        f"checkpoint {str(path)!r}: {'; '.join(parts)}{hint}. Expected "
        f"payload keys {expected}, found {found}. The file was written by "
        f"torchcontain {obj.get('library_version', '?')} with a different "
        f"layout; use a matching torchcontain version or retrain."
    )


def load_state_dict_strict(
    module: torch.nn.Module,
    state_dict: Mapping[str, Any],
    name: str = "module",
    check_finite: bool = True,
) -> None:
    """Load ``state_dict`` into ``module`` only if every key, shape and value fits.

    All checks run before anything is copied, so on error the module is unchanged.

    Parameters
    ----------
    module : torch.nn.Module
    state_dict : Mapping
        E.g. from a checkpoint loaded with :func:`load_checkpoint`. Tensors may be on any
        device and of any floating dtype: they are copied into the module's own tensors,
        which keep their device and dtype.
    name : str
        What the module is (``"policies.position.follower_0"``), used in messages.
    check_finite : bool
        Also reject NaN/Inf in floating-point entries (a diverged or corrupted policy).

    Raises
    ------
    CheckpointError
        Missing or unexpected keys, a shape mismatch (first mismatching key with expected
        and found shapes), a non-tensor where a tensor belongs, non-finite values.
    """
    if not isinstance(state_dict, Mapping):
        raise CheckpointError(
            f"{name}: expected a state dict (mapping), got {type(state_dict).__name__}"
        )
    own = module.state_dict()
    missing = [k for k in own if k not in state_dict]
    extra = [k for k in state_dict if k not in own]
    if missing or extra:
        raise CheckpointError(
            f"{name}: state dict does not match {type(module).__name__}: "
            f"missing keys {missing}, unexpected keys {extra}"
        )
    for k, ref in own.items():
        v = state_dict[k]
        if isinstance(ref, torch.Tensor):
            if not isinstance(v, torch.Tensor):
                raise CheckpointError(
                    f"{name}: '{k}': expected a tensor of shape "
                    f"{tuple(ref.shape)}, found {type(v).__name__}"
                )
            if v.shape != ref.shape:
                raise CheckpointError(
                    f"{name}: '{k}': expected shape {tuple(ref.shape)}, found {tuple(v.shape)}"
                )
            if (
                v.is_floating_point() != ref.is_floating_point()
                or v.is_complex() != ref.is_complex()
            ):
                raise CheckpointError(f"{name}: '{k}': expected dtype {ref.dtype}, found {v.dtype}")
            if (
                check_finite
                and (v.is_floating_point() or v.is_complex())
                and v.device.type != "meta"
                and not torch.isfinite(v).all()
            ):
                raise CheckpointError(f"{name}: '{k}' contains NaN or Inf")
    # Every check passed; load_state_dict(strict=True) cannot fail on keys or shapes now.
    module.load_state_dict(state_dict, strict=True)


# --------------------------------------------------------------------------------------
# Manager
# --------------------------------------------------------------------------------------


class CheckpointManager:
    """``latest.pt`` / ``best.pt`` (and optionally ``step_XXXXXX.pt``) in
    ``<run_dir>/checkpoints/``.

    Parameters
    ----------
    run_dir : path-like
        The run directory; checkpoints go to its ``checkpoints/`` subdirectory.
    keep_steps : bool
        Also keep one ``step_XXXXXX.pt`` per :meth:`save` (6 digits, zero-padded).

    Stale temporary files of an earlier writer killed mid-write are removed on creation
    (one writer per run directory is assumed).
    """

    LATEST, BEST = "latest.pt", "best.pt"

    def __init__(self, run_dir: str | os.PathLike, keep_steps: bool = False):
        self.run_dir = Path(run_dir)
        self.directory = self.run_dir / "checkpoints"
        self.keep_steps = bool(keep_steps)
        self.directory.mkdir(parents=True, exist_ok=True)
        for stale in self.directory.glob(".*.pt.tmp-*"):
            stale.unlink(missing_ok=True)

    def step_path(self, step: int) -> Path:
        return self.directory / f"step_{step:06d}.pt"

    def save(self, payload: Mapping[str, Any], step: int, is_best: bool = False) -> Path:
        """Write ``latest.pt`` (and ``best.pt`` when ``is_best``, ``step_XXXXXX.pt`` when
        ``keep_steps``), each atomically; returns the path of ``latest.pt``.

        ``latest.pt`` is replaced first: it is what a resume reads.
        """
        data = _serialize(payload, step)
        latest = atomic_write_bytes(self.directory / self.LATEST, data)
        if is_best:
            atomic_write_bytes(self.directory / self.BEST, data)
        if self.keep_steps:
            atomic_write_bytes(self.step_path(step), data)
        return latest

    def latest(self) -> Path | None:
        """Path of ``latest.pt``, or ``None`` when nothing was saved yet."""
        p = self.directory / self.LATEST
        return p if p.is_file() else None

    def best(self) -> Path | None:
        """Path of ``best.pt``, or ``None``."""
        p = self.directory / self.BEST
        return p if p.is_file() else None

    def steps(self) -> list[Path]:
        """The kept ``step_XXXXXX.pt`` files, oldest first."""
        return sorted(self.directory.glob("step_[0-9][0-9][0-9][0-9][0-9][0-9]*.pt"))

    def resume_payload(
        self, map_location: Any = None, expected_keys: Iterable[str] | None = None
    ) -> dict[str, Any] | None:
        """Load ``latest.pt`` (see :func:`load_checkpoint`), or ``None`` if there is none.

        A damaged ``latest.pt`` raises :class:`CheckpointError`; it is never skipped
        silently in favour of an older file.
        """
        p = self.latest()
        return None if p is None else load_checkpoint(p, map_location, expected_keys)


# --------------------------------------------------------------------------------------
# Random-number-generator states
# --------------------------------------------------------------------------------------


def rng_state() -> dict[str, Any]:
    """States of the global RNGs, in a checkpoint-safe form (tensors, ints, floats).

    Keys: ``"torch"`` (uint8 tensor, CPU generator), ``"cuda"`` (list of uint8 tensors, one
    per visible GPU; present only when CUDA is available), ``"numpy"`` (the legacy global
    ``np.random`` MT19937 state: ``{"bit_generator", "keys" (int64 tensor), "pos",
    "has_gauss", "cached_gaussian"}``), ``"python"`` (``random``:
    ``{"version", "state" (int64 tensor), "gauss_next"}``).

    Explicit ``torch.Generator`` objects are not global: store ``g.get_state()`` yourself.
    """
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": str(name),
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "state": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": None if gauss_next is None else float(gauss_next),
        },
    }
    if torch.cuda.is_available():
        state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the global RNGs from :func:`rng_state` output (e.g. from a checkpoint).

    CUDA states are restored when CUDA is available; a state saved with CUDA restored on
    a machine without it, or with a different number of GPUs, restores what it can and
    warns (``RuntimeWarning``): CUDA random streams then differ from the original run.
    """
    for key in ("torch", "numpy", "python"):
        if key not in state:
            raise ValueError(
                f"state: missing key {key!r} (expected the output of rng_state(), "
                f"found keys {list(state)})"
            )
    try:
        torch.set_rng_state(torch.as_tensor(state["torch"], dtype=torch.uint8).cpu())
        npst = state["numpy"]
        np.random.set_state(
            (
                npst["bit_generator"],
                np.asarray(torch.as_tensor(npst["keys"]).cpu().numpy(), dtype=np.uint32),
                int(npst["pos"]),
                int(npst["has_gauss"]),
                float(npst["cached_gaussian"]),
            )
        )
        py = state["python"]
        random.setstate(
            (
                int(py["version"]),
                tuple(int(v) for v in torch.as_tensor(py["state"]).tolist()),
                py["gauss_next"],
            )
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"state: not a valid rng_state() dict ({type(e).__name__}: {e})") from e
    cuda = state.get("cuda")
    if cuda:
        if not torch.cuda.is_available():
            warnings.warn(
                "rng state: CUDA generator states saved but CUDA is not available; "
                "they are not restored",
                RuntimeWarning,
                stacklevel=2,
            )
            return
        n = torch.cuda.device_count()
        if n != len(cuda):
            warnings.warn(
                f"rng state: {len(cuda)} CUDA generator states saved, {n} devices "
                f"visible; restoring the first {min(n, len(cuda))}",
                RuntimeWarning,
                stacklevel=2,
            )
        for i, s in enumerate(cuda[:n]):
            torch.cuda.set_rng_state(torch.as_tensor(s, dtype=torch.uint8).cpu(), device=i)
