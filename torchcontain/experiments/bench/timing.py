"""The benchmarks' configuration and timing helpers."""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

DT = 1e-3


@dataclass
class BenchConfig:
    vehicles: tuple = (1, 64, 4096, 65536)
    dtypes: tuple = ("float32", "float64")
    modes: tuple = ("eager", "compiled")
    devices: tuple = ("cpu",)
    threads: tuple = ()  # CPU thread counts to time; () = (default, 1)
    min_time: float = 0.25  # seconds per timed repeat
    repeats: int = 3
    quick: bool = False
    sections: tuple = ()  # () = all
    notes: list = field(default_factory=list)
    #: Closed loop: the world counts flown in float64 eager.
    worlds: tuple = (1, 64, 1024, 16384)
    #: Closed loop beyond those: ``(worlds, dtype, mode, flown_s)`` records. In float32 Radau's
    #: float64-sized tolerances make a step of the start-up ~9x dearer (so 1 s flown). A
    #: compiled record, e.g. ``(1, "float64", "compiled", 20.0)`` (its step skips Radau's
    #: checks), is not among them: compiling the step took ~20 min on 2 CPU cores.
    closed_loop_extra: tuple = ((1, "float32", "eager", 1.0),)
    #: Closed loop: world-seconds of flight a record flies, at most the whole flight: up to
    #: 102 worlds the whole 20 s, 1024 worlds its first 2 s, 16384 the first 0.125 s (its wall
    #: time then extrapolated, an upper bound: the start-up's steps are the dearest).
    closed_loop_world_seconds: float = 2048.0
    checkpoint: str = str(Path(__file__).resolve().parents[3] / "checkpoints" / "paper.pt")


# ---------------------------------------------------------------------- timing helpers
def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def best_time(fn, device: str, min_time: float, repeats: int) -> float:
    """Seconds per call: the best mean over many short batches of calls.

    The budget is ``repeats * min_time`` seconds, split into batches of ~20 ms (at least
    one call each); the minimum over batches filters out the stalls of a shared machine
    (another process descheduling one of our threads stalls every OpenMP barrier).
    """
    fn()
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    one = max(time.perf_counter() - t0, 1e-7)
    per_batch = max(1, int(min(min_time, 0.02) / one))
    n_batches = max(repeats, int(repeats * min_time / (per_batch * one)))
    best = math.inf
    for _ in range(n_batches):
        t0 = time.perf_counter()
        for _ in range(per_batch):
            fn()
        _sync(device)
        best = min(best, (time.perf_counter() - t0) / per_batch)
    return best


def _compile(fn, device: str):
    # On CPU the C++ wrapper halves the per-call overhead of the generated code.
    opts = {"cpp_wrapper": True} if device == "cpu" else None
    return torch.compile(fn, dynamic=False, options=opts)


def _allow_recompiles() -> None:
    # Every size, dtype and CPU thread count is a separate compiled graph of the same code
    # object (dynamo guards on the thread count); past the default limit of 8, dynamo would
    # silently fall back to eager and "compiled" figures would be eager ones.
    torch._dynamo.config.recompile_limit = 1024
    torch._dynamo.config.accumulated_recompile_limit = 1 << 16


def _thread_counts(cfg: BenchConfig, device: str):
    if device != "cpu":
        return [torch.get_num_threads()]
    if cfg.threads:
        return list(cfg.threads)
    d = torch.get_num_threads()
    return [d] if d == 1 else [d, 1]


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch's CPU thread count set to ``n`` inside the block (``None`` or 0: left as it is)
    and restored after it, so that one record's setting never leaks into the next."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
