"""Every script command the README and docs/ show still runs as written: its arguments parse,
the checkpoints and configs it names are in the repository, and its ``--set`` overrides name
fields of the configuration it would fly, with values that configuration accepts.

A command with a placeholder (``[...]``, ``…``, ``$VAR``) is a synopsis, not a command, and is
not checked. Nothing is flown: this guards the documentation against renamed flags and keys.
"""

from __future__ import annotations

import importlib
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _commands() -> list[tuple[str, str]]:
    """``(where, command)`` for every ``python -m train.X ...`` in an inline code span (which
    may wrap lines) or a fenced block line (``\\`` continues it) of the documentation."""
    found: dict[str, str] = {}
    for path in DOCS:
        text = path.read_text()
        spans = [(m.start(), m.group(1)) for m in re.finditer(r"```\w*\n(.*?)```", text, re.S)]
        blank = re.sub(r"```\w*\n.*?```", lambda m: " " * len(m.group(0)), text, flags=re.S)
        spans += [
            (m.start(), m.group(1).replace("\n", " ")) for m in re.finditer(r"`([^`]+)`", blank)
        ]
        for pos, span in spans:
            for line in span.replace("\\\n", " ").split("\n"):
                # Shell separators (a pipe between spaces: `onnx|json` is one argument).
                for part in re.split(r"&&|;|\s\|\s", line.split(" # ")[0]):
                    part = " ".join(part.split())
                    i = part.find("python -m train.")
                    if i >= 0:
                        cmd = part[i:]
                        where = f"{path.name}:{text.count(chr(10), 0, pos) + 1}"
                        found.setdefault(cmd, where)
    return [(w, c) for c, w in found.items()]


COMMANDS = _commands()
CHECKED = [(w, c) for w, c in COMMANDS if not re.search(r"\[|…|\.\.\.|\$", c)]


def test_the_docs_show_commands():
    # The extractor found them: 68 distinct commands at the time of writing, 57 of them checked
    # (the rest are synopses with placeholders); a broken extractor would find far fewer.
    assert len(COMMANDS) >= 60 and len(CHECKED) >= 50


def _option(argv: list[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv else None


@pytest.mark.parametrize("where,command", CHECKED, ids=[w for w, _ in CHECKED])
def test_a_documented_command_runs_as_written(where, command):
    from torchcontain.workflow.config import apply_overrides, saved_config

    _, _, module, *argv = shlex.split(command)
    try:
        args = importlib.import_module(module).parse_args(argv)
    except SystemExit:
        pytest.fail(f"{where}: `{command}`: the arguments do not parse (usage above)")
    for flag in ("--checkpoint", "--config"):
        value = _option(argv, flag)
        if value and value.split("/")[0] in ("checkpoints", "configs"):
            assert (ROOT / value).is_file(), f"{where}: `{command}`: no file {value}"
    if module == "train.paper":  # a bad key or value raises ConfigError
        from train.paper import config_from_args

        args.config = args.config and str(ROOT / args.config)
        config_from_args(args)
        return
    overrides = list(getattr(args, "overrides", []))
    if getattr(args, "duration", None) is not None:  # what evaluate and montecarlo set
        overrides.append(f"sim.duration={args.duration}")
    if not overrides:
        return
    import torch

    ckpt = args.checkpoint if (ROOT / args.checkpoint).is_file() else "checkpoints/paper.pt"
    payload = torch.load(ROOT / ckpt, weights_only=True, map_location="cpu")
    config = getattr(args, "config", None)
    apply_overrides(saved_config(payload["config"]), overrides, path=config and ROOT / config)


def _cited(pattern: str) -> list[tuple[str, str]]:
    """``(where, name)`` for every match of ``pattern`` in an inline code span of the docs."""
    found: dict[str, str] = {}
    for path in DOCS:
        text = path.read_text()
        for m in re.finditer(r"`([^`]+)`", text):
            for name in re.findall(pattern, " ".join(m.group(1).split())):
                found.setdefault(name, f"{path.name}:{text.count(chr(10), 0, m.start()) + 1}")
    return [(w, n) for n, w in found.items()]


def test_the_tests_the_docs_cite_exist():
    # A decision's doc names the test that checks it: a renamed test leaves a dangling name.
    cited = _cited(r"tests/\w+\.py(?:::\w+)?")
    assert len(cited) >= 20  # 27 at the time of writing
    for where, name in cited:
        path, _, test = name.partition("::")
        assert (ROOT / path).is_file(), f"{where}: no file {path}"
        if test:
            source = (ROOT / path).read_text()
            assert re.search(rf"def {test}\b", source), f"{where}: no test {test} in {path}"


def _short_names() -> list[tuple[str, str]]:
    """Names written without the package, ``sim.graph.CommunicationGraph``: a subpackage, one
    of its modules and an attribute (a config key such as ``sim.dt`` names no module)."""
    pkg = ROOT / "torchcontain"
    out = []
    for where, name in _cited(
        r"(?<![\w.])(?:sim|control|irl|workflow|experiments|envs)(?:\.\w+){2,}"
    ):
        sub, mod = name.split(".")[:2]
        if (pkg / sub / f"{mod}.py").exists() or (pkg / sub / mod / "__init__.py").exists():
            out.append((where, "torchcontain." + name))
    return out


def test_the_library_names_the_docs_cite_exist():
    cited = _cited(r"\btorchcontain(?:\.\w+)+")
    assert len(cited) >= 10  # 18 at the time of writing
    short = _short_names()  # how P7's sim.graph.containment_error_compact slipped through
    assert len(short) >= 25  # 33 at the time of writing
    for where, name in cited + short:
        parts = name.split(".")
        for i in range(len(parts), 0, -1):  # the longest importable prefix, then attributes
            try:
                obj = importlib.import_module(".".join(parts[:i]))
                break
            except ImportError:
                continue
        for attr in parts[i:]:
            assert hasattr(obj, attr), f"{where}: {name}: no {attr} in {obj!r}"
            obj = getattr(obj, attr)
