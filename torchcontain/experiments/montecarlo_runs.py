"""A Monte Carlo run's ``worlds.csv`` written and read back, and several runs of one design
joined into one (``train.montecarlo --merge``): every check before anything is written, no
printing."""

from __future__ import annotations

import csv
import io
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path

from torchcontain.experiments.montecarlo import merge_rows
from torchcontain.workflow.checkpoint import atomic_write_bytes
from torchcontain.workflow.config import saved_config
from torchcontain.workflow.schema import config_differences, to_dict

__all__ = ["MergeError", "MergedRuns", "merge_runs", "read_csv", "world_gaps", "write_csv"]

#: The files of a ``train.montecarlo`` run that a merge reads.
RUN_FILES = ("worlds.csv", "summary.json", "config.json")


class MergeError(ValueError):
    """Runs that cannot be joined; the message names the run and the reason."""


@dataclass
class MergedRuns:
    """What :func:`merge_runs` joined: the rows sorted by world, the first run's config (as
    this version reads it), the summary fields the runs share, and warnings to show."""

    rows: list[dict]
    config: dict
    summary: dict
    warnings: list[str] = field(default_factory=list)


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as CSV, written atomically (a run stopped mid-write keeps the last file)."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write_bytes(path, buf.getvalue().encode())


def read_csv(path: Path) -> list[dict]:
    """``worlds.csv`` as :func:`write_csv` wrote it: ``world`` an int, ``*/failure`` a kind
    (``""`` for none), every other column a float."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    conv = lambda k, v: int(v) if k == "world" else v if k.endswith("/failure") else float(v)  # noqa: E731
    return [{k: conv(k, v) for k, v in r.items()} for r in rows]


def world_gaps(worlds: list[int]) -> str:
    """The worlds missing between the first and the last of the sorted ``worlds``, as ranges
    (``"1, 4-8"``; ``""`` for none)."""
    out = [
        f"{a + 1}" if b - a == 2 else f"{a + 1}-{b - 1}"
        for a, b in itertools.pairwise(worlds)
        if b - a > 1
    ]
    return ", ".join(out)


def _read_run(d: Path) -> tuple[list[dict], dict, dict]:
    for name in RUN_FILES:
        if not (d / name).is_file():
            raise MergeError(f"{d} has no {name} (not a train.montecarlo run)")
    try:
        rows = read_csv(d / "worlds.csv")
        info = json.loads((d / "summary.json").read_text())
    except (ValueError, KeyError, TypeError, AttributeError, OSError) as e:
        raise MergeError(f"{d}: worlds.csv or summary.json is not a run's ({e})") from None
    if not isinstance(info, dict):
        raise MergeError(f"{d / 'summary.json'} is not a run's summary")
    if not rows or "world" not in rows[0]:
        raise MergeError(f"{d / 'worlds.csv'} holds no worlds")
    try:  # as the run meant it: a field added since takes its default (saved_config)
        cfg = to_dict(saved_config(json.loads((d / "config.json").read_text())).validate())
    except (ValueError, TypeError) as e:
        raise MergeError(f"{d / 'config.json'}: {e}") from None
    return rows, info, cfg


def merge_runs(dirs: list[Path]) -> MergedRuns:
    """Join the runs in ``dirs``: one checkpoint (the same bytes wherever it lay), config and
    seed, worlds that do not overlap. Raises :class:`MergeError` naming the run that differs;
    a world flown twice, or other columns, too. The merged summary's ``wall_s`` is the
    parts' sum."""
    dirs = [Path(d) for d in dirs]
    parts, infos, configs = [], [], []
    for d in dirs:
        rows, info, cfg = _read_run(d)
        if parts and rows[0].keys() != parts[0][0].keys():
            raise MergeError(f"{d / 'worlds.csv'} has other columns than {dirs[0] / 'worlds.csv'}")
        parts.append(rows)
        infos.append(info)
        configs.append(cfg)
    # Runs written before the checkpoint's hash was recorded compare their paths.
    same = "checkpoint_sha256" if all("checkpoint_sha256" in s for s in infos) else "checkpoint"
    for i in range(1, len(dirs)):
        for key in ("seed", same):
            if infos[i].get(key) != infos[0].get(key):
                raise MergeError(
                    f"{dirs[i]} has {key} {infos[i].get(key)!r}, {dirs[0]} {infos[0].get(key)!r}"
                )
        differ = config_differences(configs[0], configs[i])
        if differ:
            raise MergeError(f"{dirs[0]} and {dirs[i]} differ in config: {differ}")
    warnings = []
    old = [str(d) for d, s in zip(dirs, infos, strict=True) if "duration_s" not in s]
    if old and len(old) < len(dirs):  # a run from before --duration was recorded
        warnings.append(
            f"{', '.join(old)} predate the recorded flight duration: their config.json's "
            "sim.duration may not be what they flew"
        )
    try:
        rows = merge_rows(parts, names=[str(d) for d in dirs])
    except ValueError as e:
        raise MergeError(str(e).removeprefix("merge: ")) from None
    if gaps := world_gaps(sorted(int(r["world"]) for r in rows)):
        warnings.append(
            f"the runs hold worlds {rows[0]['world']} to {rows[-1]['world']} but not {gaps}: "
            "the summary is of the worlds they hold"
        )
    shared = ("checkpoint_sha256", "duration_s")
    summary = {
        "seed": infos[0].get("seed"),
        "checkpoint": infos[0].get("checkpoint"),
        **{k: infos[0][k] for k in shared if all(k in s for s in infos)},
        "wall_s": sum(float(s.get("wall_s", 0.0)) for s in infos),
        "merged_from": [str(d) for d in dirs],
    }
    return MergedRuns(rows, configs[0], summary, warnings)
