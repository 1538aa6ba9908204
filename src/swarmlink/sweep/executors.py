"""Where a sweep's runs execute: a local process pool, or Dask (local cluster or scheduler).

An executor takes a function and a list of items and yields ``(index, result)`` as each
finishes (completion order); ``result`` is the exception instead when the task could not
run at all (a worker that died, an item that would not pickle), so one lost run never
stops a sweep. The function must be picklable (a module-level function,
optionally through :func:`functools.partial`); items are small (a run carries its
resolved scenario as TOML text), so nothing needs a shared filesystem.

* :class:`LocalExecutor`: :class:`concurrent.futures.ProcessPoolExecutor` with the
  ``spawn`` start method (fork would copy numba's and rich's threads into children);
  ``workers = 1`` runs in this process, which is what tests and debuggers want.
* :class:`DaskExecutor`: :mod:`distributed` — a :class:`~distributed.LocalCluster` of
  ``workers`` single-threaded processes by default, or the scheduler at ``address``.

:func:`make_executor` picks Dask when ``kind = "auto"`` and it is installed, else the
process pool.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Literal

from swarmlink.errors import SweepError

__all__ = [
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "check_executor",
    "dask_available",
    "make_executor",
]

ExecutorKind = Literal["auto", "local", "dask"]


def dask_available() -> bool:
    """Whether :mod:`distributed` can be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


class Executor:
    """Base class: ``map_unordered`` and a context manager that frees the workers."""

    name = "executor"
    workers = 1

    def map_unordered(
        self, fn: Callable[[Any], Any], items: Sequence[Any]
    ) -> Iterator[tuple[int, Any]]:
        raise NotImplementedError

    def close(self) -> None:
        """Stop the workers (pending work is cancelled)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LocalExecutor(Executor):
    """A plain process pool (``workers`` processes; 1 = in this process)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers if workers is not None else max(os.cpu_count() or 1, 1)
        if self.workers < 1:
            raise SweepError(f"--workers = {self.workers}: must be ≥ 1")
        self._pool: ProcessPoolExecutor | None = None
        if self.workers > 1:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn")
            )

    def map_unordered(self, fn, items):
        if self._pool is None:
            for index, item in enumerate(items):
                try:
                    yield index, fn(item)
                except Exception as exc:
                    yield index, exc
            return
        # Keep a bounded window in flight: an interrupted sweep then has little to cancel
        # and memory does not hold every pending item's future.
        window = 4 * self.workers
        pending: dict[Future, int] = {}
        next_item = 0
        while next_item < len(items) or pending:
            while next_item < len(items) and len(pending) < window:
                pending[self._pool.submit(fn, items[next_item])] = next_item
                next_item += 1
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                index = pending.pop(future)
                exc = future.exception()
                yield index, (exc if exc is not None else future.result())

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """Dask distributed: a LocalCluster of ``workers`` processes, or ``address``."""

    name = "dask"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise SweepError(
                "--executor dask needs dask.distributed: pip install 'swarmlink[sweep]' "
                "(or use --executor local)"
            ) from None
        # Dask logs every worker start and stop at INFO: a sweep's progress bar says enough.
        for name in ("distributed", "distributed.nanny", "distributed.scheduler"):
            logging.getLogger(name).setLevel(logging.WARNING)
        self._cluster = None
        if address is not None:
            try:
                self._client = Client(address, timeout="20s")
            except OSError as exc:
                raise SweepError(
                    f"--address {address}: cannot reach the scheduler ({exc})"
                ) from None
            info = self._client.scheduler_info()
            self.workers = max(len(info.get("workers", {})), 1)
        else:
            self.workers = workers if workers is not None else max(os.cpu_count() or 1, 1)
            if self.workers < 1:
                raise SweepError(f"--workers = {self.workers}: must be ≥ 1")
            self._cluster = LocalCluster(
                n_workers=self.workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",  # a free port: 8787 may be taken
                silence_logs=logging.WARNING,
            )
            self._client = Client(self._cluster)

    def map_unordered(self, fn, items):
        from distributed import as_completed

        window = 4 * self.workers
        futures = {}

        def submit(k: int):
            # pure=False: identical items (never in a sweep) would otherwise share a key.
            future = self._client.submit(fn, items[k], pure=False)
            futures[future.key] = k
            return future

        queue = as_completed([submit(k) for k in range(min(window, len(items)))])
        next_item = min(window, len(items))
        for future in queue:
            index = futures.pop(future.key)
            try:
                result = future.result()
            except Exception as exc:  # e.g. KilledWorker: the run is recorded as failed
                result = exc
            future.release()
            if next_item < len(items):
                queue.add(submit(next_item))
                next_item += 1
            yield index, result

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._client.close()
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close()


def check_executor(kind: str, address: str | None) -> None:
    """SweepError for executor arguments that cannot work (before anything is written)."""
    if kind not in ("auto", "local", "dask"):
        raise SweepError(f"--executor {kind!r}: must be local, dask or auto")
    if address is not None and kind == "local":
        raise SweepError("--address names a Dask scheduler: use it with --executor dask")


def make_executor(
    kind: ExecutorKind = "auto", workers: int | None = None, address: str | None = None
) -> Executor:
    """The executor ``kind`` names (``auto``: Dask if installed, else the process pool)."""
    check_executor(kind, address)
    if kind == "auto":
        kind = "dask" if (address is not None or dask_available()) else "local"
    if kind == "dask":
        return DaskExecutor(workers, address)
    if kind == "local":
        return LocalExecutor(workers)
    raise AssertionError(kind)  # check_executor refused it
