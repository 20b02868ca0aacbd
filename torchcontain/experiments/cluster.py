"""Run a Monte Carlo's chunks in parallel: on this machine's cores (:class:`ProcessBackend`,
the standard library's process pool) or on a Ray cluster (:class:`RayBackend`, the ``ray``
extra: ``pip install -e '.[ray]'``).

:class:`ProcessBackend` spawns ``workers`` processes of one torch thread each and runs one
chunk at a time in each: the eager Radau step of a Monte Carlo chunk is bound by the cost of
its many small tensor operations, which a second torch thread barely shares out, so the cores
are used by flying chunks side by side (``python -m train.bench --sections montecarlo``, on
this project's 2-core CPU: worlds 0-63 for 1 s in chunks of 16, 153 s on one thread, 146 s on
two, 83 s in two processes).

:class:`RayBackend` connects to a running cluster (``address="auto"`` or ``"HOST:PORT"``) or
starts a local instance (``address=None``), and its :meth:`~RayBackend.map` is the
``map_chunks`` of :func:`~torchcontain.experiments.montecarlo.monte_carlo`: every chunk is one
Ray task (one CPU, so torch runs one thread in it), the chunk function and its arguments go to
the object store once, and the results come back in chunk order. Each chunk draws and flies
the same worlds as in a single process, so the merged rows are the same.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import socket
from concurrent.futures import ProcessPoolExecutor, wait
from pathlib import Path

from torchcontain.checks import check_count

__all__ = ["ClusterError", "ProcessBackend", "RayBackend"]

#: Seconds to wait for a cluster address to accept a connection before giving up.
CONNECT_TIMEOUT_S = 5.0


class ClusterError(RuntimeError):
    """Ray missing, or a cluster address that does not answer."""


def _probe(address: str, timeout: float) -> None:
    """Fail fast on an address nothing listens on (``ray.init`` itself retries for minutes)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ClusterError(f"Ray address {address!r}: expected HOST:PORT, 'auto' or none (local)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise ClusterError(
            f"Ray address {address} does not answer within {timeout:g} s ({e}); is the "
            f"cluster up (`ray start --head`)?"
        ) from None


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def available_memory(meminfo="/proc/meminfo", cgroup="/sys/fs/cgroup") -> int | None:
    """Bytes of memory available to new work on this machine: Linux's ``MemAvailable``, less
    where this process's cgroup (a container, a batch job) allows less (cgroup v2's
    ``memory.max`` less its working set, ``memory.current`` without the reclaimable page cache,
    ``inactive_file`` of ``memory.stat``, as container tools count it); None where the OS says
    neither. ``meminfo`` and ``cgroup``: where they are read (a test's files)."""
    found = []
    try:
        with open(meminfo) as f:
            found += [int(ln.split()[1]) * 1024 for ln in f if ln.startswith("MemAvailable:")]
    except (OSError, ValueError, IndexError):
        pass
    try:
        cg = Path(cgroup)
        limit = (cg / "memory.max").read_text().strip()
        if limit != "max":
            used = int((cg / "memory.current").read_text())
            with contextlib.suppress(OSError, ValueError):  # older kernels: no memory.stat
                stat = dict(ln.split() for ln in (cg / "memory.stat").read_text().splitlines())
                used -= min(used, int(stat.get("inactive_file", 0)))
            found.append(int(limit) - used)
    except (OSError, ValueError):
        pass
    return min(found) if found else None


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


_PROGRESS = None  # a ProcessBackend worker's queue for the flights' progress


def _worker_start(reports) -> None:
    global _PROGRESS
    _one_thread()
    # A worker whose unread reports fill the pipe (after Ctrl-C, nobody reads) must still
    # exit: the reports may be lost.
    reports.cancel_join_thread()
    _PROGRESS = reports


def _reporting(fn, call: int, k: int, *task):
    """``fn(*task, report=...)`` in a worker, ``report(fraction)`` sent on to the driver as
    ``(call, k, fraction)`` every half percent (and at the end)."""
    last = [-1.0]

    def report(fraction: float) -> None:
        if fraction - last[0] >= 0.005 or fraction >= 1.0:
            last[0] = fraction
            _PROGRESS.put((call, k, fraction))

    return fn(*task, report=report)


class ProcessBackend:
    """``workers`` local processes whose :meth:`map` runs tasks side by side.

    Parameters
    ----------
    workers : int
        Processes (>= 1), each of one torch thread; :func:`available_cpus` uses every core.
        Each holds one chunk's flight in memory (the Monte Carlo's: 2.9 GB at 256 worlds,
        5.4 GB at 512; ``montecarlo.auto_chunk``).

    The processes are spawned (a forked child of a process whose torch thread pool has started
    can deadlock) and import torchcontain once each (a few seconds). Use as a context manager:
    the processes end on exit, and pending tasks are cancelled.
    """

    def __init__(self, workers: int):
        check_count("ProcessBackend: workers", workers)
        self.workers = workers
        ctx = multiprocessing.get_context("spawn")
        self._progress, self._calls = ctx.Queue(), 0
        self._pool = ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_worker_start, initargs=(self._progress,)
        )

    def map(self, fn, tasks, on_progress=None):
        """``fn(*task)`` for every task in the worker processes, yielded in task order.

        ``on_progress(k, fraction)``: task ``k``'s progress while it runs, in this process;
        ``fn`` then takes ``report=`` (a callable of the fraction done, in the worker)."""
        if on_progress is None:
            futures = [self._pool.submit(fn, *task) for task in tasks]
        else:
            self._calls += 1  # tells this call's reports from a stopped earlier call's
            futures = [
                self._pool.submit(_reporting, fn, self._calls, k, *task)
                for k, task in enumerate(tasks)
            ]
        for f in futures:
            while on_progress is not None:
                done, _ = wait([f], timeout=0.5)  # not f.result(timeout): a task may raise one
                self._drain(on_progress)
                if done:
                    break
            yield f.result()

    def _drain(self, on_progress) -> None:
        while True:
            try:
                call, k, fraction = self._progress.get_nowait()
            except queue.Empty:
                return
            if call == self._calls:
                on_progress(k, fraction)

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)
        self._progress.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RayBackend:
    """A Ray connection whose :meth:`map` runs tasks on the cluster's workers.

    Parameters
    ----------
    address : str or None
        ``None``: start a local Ray instance (``num_cpus`` workers, default every core);
        ``"auto"``: the cluster this machine is part of; ``"HOST:PORT"``: that cluster's head
        (checked to answer within :data:`CONNECT_TIMEOUT_S` before Ray is asked).
    num_cpus : int, optional
        CPUs of a local instance (ignored when connecting to a cluster).

    Use as a context manager: the connection (and a local instance) ends on exit. Its
    ``workers`` are the cluster's CPUs when connected: the tasks of one CPU each that run side
    by side (a cluster that scales later runs more).
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise ClusterError(
                "the Ray backend needs the ray extra: pip install -e '.[ray]'"
            ) from None
        if address not in (None, "auto"):
            _probe(address, CONNECT_TIMEOUT_S)
        self._ray = ray
        kw = {"num_cpus": num_cpus} if address is None else {}
        try:
            ray.init(
                address=address,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
                **kw,
            )
        except ConnectionError as e:
            raise ClusterError(f"Ray address {address!r}: {e}") from None
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def map(self, fn, tasks, on_progress=None):
        """``fn(*task)`` for every task on the cluster, yielded in task order (``on_progress``
        is not called: a task reports when it returns)."""
        ray = self._ray
        fn_ref = ray.put(fn)
        run = ray.remote(num_cpus=1)(_call)
        refs = [run.remote(fn_ref, *task) for task in tasks]
        for ref in refs:
            yield ray.get(ref)

    def close(self) -> None:
        self._ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _call(fn, *args):
    return fn(*args)
