"""Backends that run one function over many items: in-process, local processes, Dask.

A backend maps a picklable top-level function over picklable items and
returns the results in item order::

    from treegen.parallel import get_backend

    with get_backend("processes", workers=4) as backend:
        results = backend.map(fn, items, chunksize=4, progress="register")

Every task runs with one torch thread (the worker processes are started
that way and the in-process backend sets it around each call, restoring the
caller's setting afterwards), so N workers use N cores, and floating-point
reductions run in the same order whatever the backend: results are
identical across backends, not merely close.

Backends (:func:`get_backend`):

* ``"inprocess"``: a plain loop in the calling process (no pickling).
* ``"processes"``: :class:`concurrent.futures.ProcessPoolExecutor` with the
  ``spawn`` (default) or ``forkserver`` start method: torch's thread pools
  do not survive ``fork``. A pool whose worker died is started afresh and
  the lost tasks sent again; a task that kills its worker is given up after
  ``retries`` (2) tries.
* ``"dask"``: :mod:`dask.distributed`; a ``LocalCluster`` of single-threaded
  worker processes started here, or an existing scheduler
  (``address="tcp://host:8786"``) for a real cluster. A task is retried
  twice when its worker dies or ``fn`` raises (an error that always recurs
  is raised after the third try). Needs the ``scale`` extra (``dask``, ``distributed``),
  imported only when this backend is made.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import pickle
from typing import Any, Callable, Iterable, Iterator

import torch

from .._checks import check_int
from ..runtime import torch_threads

__all__ = [
    "Backend",
    "InProcessBackend",
    "ProcessBackend",
    "DaskBackend",
    "BACKENDS",
    "get_backend",
    "using_backend",
    "single_threaded",
    "available_cpus",
    "split_trees",
    "check_backend_options",
]

BACKENDS = ("inprocess", "processes", "dask")


def available_cpus() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def single_threaded():
    """Run the block with one torch intra-op thread, restoring the previous count afterwards.

    The order of floating-point reductions in torch depends on the thread
    count; every backend runs its tasks inside this, so their results agree
    bit for bit.
    """
    return torch_threads(1)


def _init_worker() -> None:
    """Initializer of every worker process: one torch thread; freed memory kept for reuse; gone with its parent."""
    torch.set_num_threads(1)
    from ..runtime import tune_allocator

    tune_allocator(256 << 20)  # per worker: N workers keep at most N x 256 MiB
    _exit_with_parent()


def _exit_with_parent() -> None:
    """End this worker when the process that started it dies (``kill -9`` leaves no orphans behind)."""
    import multiprocessing
    import threading

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch():
        parent.join()  # returns when the parent's sentinel closes, i.e. when it has exited
        os._exit(1)

    threading.Thread(target=watch, name="treegen-parent-watch", daemon=True).start()


_WORKER_READY = False


def _identity(value):
    return value


def _item_range(start: int, size: int) -> str:
    """Items ``start .. start + size - 1`` of a map, as an error message names them."""
    return f"{start}" if size == 1 else f"{start}-{start + size - 1}"


def _run_chunk_in_worker(fn: Callable, chunk: list, start: int = 0) -> list:
    """``_run_chunk`` in a worker that treegen did not start itself (dask): :func:`_init_worker` once first."""
    global _WORKER_READY
    if not _WORKER_READY:
        _init_worker()
        _WORKER_READY = True
    return _run_chunk(fn, chunk, start)


def _run_chunk(fn: Callable, chunk: list, start: int = 0) -> list:
    """Apply ``fn`` to each item of ``chunk`` (items ``start ..`` of the map) with one torch thread.

    An error raised by ``fn`` gets a note naming the item it failed on.
    """
    out = []
    with single_threaded():
        for k, item in enumerate(chunk):
            try:
                out.append(fn(item))
            except Exception as exc:
                if hasattr(exc, "add_note"):  # Python 3.11+
                    exc.add_note(f"treegen: raised by {getattr(fn, '__name__', fn)!s:.60} on item {start + k} of the map")
                raise
    return out


def _run_pickled(payload: bytes) -> bytes:
    """``_run_chunk`` on a plain-pickled ``(fn, chunk)``, its results plain-pickled back.

    The process pool would otherwise send tensors through torch's
    shared-memory reductions, which keep one open file descriptor per
    received tensor: a few thousand results exhaust the usual limit of 1024.
    """
    fn, chunk, start = pickle.loads(payload)
    return pickle.dumps(_run_chunk(fn, chunk, start), protocol=pickle.HIGHEST_PROTOCOL)


def split_trees(trees) -> list:
    """The trees of a ``TreeBatch`` (or a list of them) as ``B = 1`` batches that own their memory.

    ``trees[i]`` is a view, and pickling a view sends the storage of the
    whole batch: split a batch with this before handing its trees to
    :meth:`Backend.map`, so each task carries one tree.

    Returns:
        list of ``TreeBatch`` with ``B = 1`` (``points (1, N, H, W, 3)``, the batch's slot count ``N``).
    """
    from ..structures import TreeBatch

    batches = [trees] if isinstance(trees, TreeBatch) else list(trees)
    out = []
    for k, b in enumerate(batches):
        if not isinstance(b, TreeBatch):
            raise TypeError(f"trees[{k}] must be a TreeBatch, got {type(b).__name__}")
        for i in range(b.batch_size):
            out.append(TreeBatch(b.points[i : i + 1].clone(), b.parent[i : i + 1].clone(), b.s[i : i + 1].clone(),
                                 b.mask[i : i + 1].clone(), validate=False))
    return out


def _check_fn(fn) -> None:
    if not callable(fn):
        raise TypeError(f"fn must be a callable (a picklable top-level function), got {type(fn).__name__}")


def _chunks(items: Iterable, chunksize: int) -> Iterator[tuple[int, list]]:
    """``(index of the first item, list of up to chunksize items)``, lazily."""
    it = iter(items)
    start = 0
    while True:
        chunk = list(itertools.islice(it, chunksize))
        if not chunk:
            return
        yield start, chunk
        start += len(chunk)


class Backend:
    """Runs a function over items; subclasses implement :meth:`_submit_chunks`.

    Attributes:
        name: ``"inprocess"``, ``"processes"`` or ``"dask"``.
        workers: number of tasks run at the same time.
    """

    name = "base"

    def __init__(self, workers: int):
        self.workers = int(workers)
        self._closed = False

    # -- the two entry points -------------------------------------------------
    def map(self, fn: Callable[[Any], Any], items: Iterable, *, chunksize: int = 1, progress: str | bool | None = None) -> list:
        """``[fn(item) for item in items]``, run on the backend's workers, in item order.

        Args:
            fn: a picklable top-level function (or a ``functools.partial`` of
                one with picklable arguments) of one item.
            items: picklable items (``TreeBatch`` holds plain tensors, so it is
                one; split batches with :func:`split_trees`, a view of a batch
                would carry the whole batch's memory).
            chunksize: items sent to a worker per task (fewer, larger messages
                for cheap items; the result does not depend on it).
            progress: ``None``/``False`` for no bar; a string (the bar's label)
                or ``True`` for a tqdm bar over items.

        Returns:
            list of the results, ``len(items)`` long, in the order of ``items``.

        Raises:
            the first exception raised by ``fn`` (remaining tasks are cancelled).
        """
        items = list(items)
        out: list = [None] * len(items)
        bar = _bar(progress, len(items), "item")
        try:
            for index, result in self.imap_unordered(fn, items, chunksize=chunksize):
                out[index] = result
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
        return out

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable, *, chunksize: int = 1,
                       window: int | None = None) -> Iterator[tuple[int, Any]]:
        """Yield ``(index, fn(items[index]))`` as tasks complete, in completion order.

        ``items`` is consumed lazily: at most ``window`` tasks (of ``chunksize``
        items each; default ``2 * workers``) are submitted and not yet
        yielded, so a generator of large items is never materialised.
        """
        _check_fn(fn)
        check_int("chunksize", chunksize, 1)
        check_int("window", window, 1, allow_none=True)
        chunksize = int(chunksize)
        if self._closed:
            raise RuntimeError(f"the {self.name} backend is closed; make a new one with get_backend({self.name!r})")
        window = int(window or 2 * self.workers)
        for start, results in self._submit_chunks(fn, _chunks(items, chunksize), window):
            for k, r in enumerate(results):
                yield start + k, r

    def _submit_chunks(self, fn, chunks: Iterator[tuple[int, list]], window: int) -> Iterator[tuple[int, list]]:
        raise NotImplementedError

    # -- life cycle -------------------------------------------------------------
    def close(self, abort: bool = False) -> None:
        """Stop the workers (idempotent); ``abort`` stops them at once, without finishing running tasks."""
        self._closed = True

    def __enter__(self) -> "Backend":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(abort=exc_type is not None)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"

    def describe(self) -> dict:
        """JSON-ready summary (name, workers)."""
        return {"name": self.name, "workers": self.workers}


def _bar(progress, total: int, unit: str):
    if progress is None or progress is False:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=progress if isinstance(progress, str) else "tasks", unit=unit)


class InProcessBackend(Backend):
    """Runs the tasks one after the other in the calling process (nothing is pickled)."""

    name = "inprocess"

    def __init__(self):
        super().__init__(1)

    def _submit_chunks(self, fn, chunks, window):
        for start, chunk in chunks:
            yield start, _run_chunk(fn, chunk, start)


class ProcessBackend(Backend):
    """A pool of ``workers`` local processes, each with one torch thread.

    A worker that dies (killed, or by the out-of-memory killer) breaks a
    ``ProcessPoolExecutor`` for good, failing every task in flight; here the
    pool is started again and those tasks are sent again one at a time, so
    that a later death is charged to the task that was running alone, and
    a task is given up after ``retries`` such deaths. One death neither ends
    the map nor leaves the backend unusable. An exception raised by ``fn``
    is not retried (it would recur).

    Args:
        workers: number of processes (default: the cores available).
        context: multiprocessing start method, ``"spawn"`` (default, every
            platform) or ``"forkserver"`` (POSIX; faster to start workers).
            ``fork`` is refused: a forked torch thread pool can deadlock.
        retries: times a task may kill its worker while running alone
            (default 2); then ``map`` raises a ``RuntimeError`` naming its items.
    """

    name = "processes"

    def __init__(self, workers: int | None = None, context: str = "spawn", retries: int = 2):
        check_backend_options("processes", workers=workers, context=context, retries=retries)
        super().__init__(workers or available_cpus())
        self.context = context
        self.retries = retries
        self._pool = self._start_pool()

    def _start_pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(
            max_workers=self.workers, mp_context=multiprocessing.get_context(self.context), initializer=_init_worker
        )

    def _restart_pool(self) -> None:
        """A fresh pool in place of a broken one; every future of the old one is finished when this returns."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = self._start_pool()

    def _submit_chunks(self, fn, chunks, window):
        from collections import deque
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        # A broken pool fails every task in flight, whichever worker died. The lost tasks are
        # suspects: each is sent again alone, so that a death is charged only to the task running.
        pending: dict = {}  # future -> [index of its first item, number of items, payload, deaths]
        suspects: deque = deque()

        def died(future):
            return future.cancelled() or isinstance(future.exception(), BrokenProcessPool)

        def broken(alone: bool):
            """Start a fresh pool; the old one's lost tasks become suspects (charged a death if it ran alone)."""
            self._restart_pool()  # every future of the old pool is finished now
            for future, task in sorted(pending.items(), key=lambda item: item[1][0]):
                if died(future):
                    del pending[future]
                    task[3] += alone
                    if task[3] > self.retries:
                        raise RuntimeError(
                            f"a worker process died (killed, or out of memory) {task[3]} times while running "
                            f"items {_item_range(task[0], task[1])} of the map alone (retries={self.retries}); the backend's pool has been "
                            "started again. (Workers that die at once may not start: a script that makes a "
                            "processes backend needs an 'if __name__ == \"__main__\":' guard, as spawned "
                            "workers import it.)"
                        )
                    suspects.append(task)

        def submit(task):
            try:
                future = self._pool.submit(_run_pickled, task[2])
            except BrokenProcessPool:  # it broke since the last wait (or while idle)
                broken(alone=False)
                future = self._pool.submit(_run_pickled, task[2])
            pending[future] = task

        try:
            while True:
                if suspects:
                    if not pending:
                        submit(suspects.popleft())
                else:
                    for start, chunk in itertools.islice(chunks, window - len(pending)):
                        submit([start, len(chunk), pickle.dumps((fn, chunk, start), protocol=pickle.HIGHEST_PROTOCOL), 0])
                if not pending:
                    return
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                if any(died(f) for f in done):
                    broken(alone=len(pending) == 1)
                    done = list(pending)  # the tasks that finished before the break
                for future in sorted(done, key=lambda f: pending[f][0]):
                    start = pending.pop(future)[0]
                    yield start, pickle.loads(future.result())
        finally:  # an error, or the consumer stopped early: drop what has not started
            for future in pending:
                future.cancel()

    def close(self, abort: bool = False) -> None:
        if not self._closed:
            if abort:  # an error or a signal (Ctrl-C, SIGTERM) on its way: do not wait for running tasks
                for process in list(getattr(self._pool, "_processes", {}).values()):
                    process.terminate()
            self._pool.shutdown(wait=not abort, cancel_futures=True)
        super().close(abort)

    def describe(self) -> dict:
        return {**super().describe(), "context": self.context, "retries": self.retries}


def check_backend_options(name: str, **options) -> None:
    """Check the options of the backend ``name`` (``workers`` included) without starting it.

    Raises ``ValueError`` naming the option; the backends' constructors check the same way.
    """
    if "workers" in options:
        check_int("workers", options["workers"], 1, allow_none=True)
    check_int("retries", options.get("retries", 0), 0)
    if name == "processes" and options.get("context", "spawn") not in ("spawn", "forkserver"):
        raise ValueError(f"context must be 'spawn' or 'forkserver' (torch and fork do not mix), got {options['context']!r}")
    if name == "dask":
        address = options.get("address")
        if address is not None and not isinstance(address, str):
            raise ValueError(f"address must be a scheduler address string like 'tcp://host:8786', got {address!r}")
        dashboard = options.get("dashboard")
        if dashboard is not None and not isinstance(dashboard, str):
            raise ValueError(f"dashboard must be an address string like ':8787' or None, got {dashboard!r}")
        timeout = options.get("connect_timeout", 30.0)
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout < math.inf:
            raise ValueError(f"connect_timeout must be a finite number of seconds > 0, got {timeout!r}")
        limit = options.get("memory_limit")
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (str, int))):
            raise ValueError(f"memory_limit must be a size like '4GiB', a number of bytes or None, got {limit!r}")


def _connect(Client, address: str, timeout: float):
    """A ``distributed.Client`` of the scheduler at ``address`` that has a worker, or an OSError naming it."""
    try:
        client = Client(address, timeout=timeout)
    except ValueError as exc:  # dask's own parse of the address
        raise ValueError(f"address {address!r} is not a scheduler address like 'tcp://host:8786' ({exc})") from None
    except (OSError, TimeoutError) as exc:
        raise OSError(f"address {address!r}: no dask scheduler answered within {timeout:g} s ({exc}); start one "
                      "('dask scheduler', then 'dask worker ADDRESS'), or leave the address out for a local "
                      "cluster") from None
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        client.close()
        raise OSError(f"address {address!r}: the scheduler has no worker after {timeout:g} s ({type(exc).__name__}); "
                      "start one with 'dask worker ADDRESS'") from None
    return client


class DaskBackend(Backend):
    """Tasks on a :mod:`dask.distributed` cluster.

    Without ``address``, starts a ``LocalCluster`` of ``workers`` processes
    with one thread each (closed by :meth:`close`); with ``address``
    (``"tcp://host:8786"``), connects to that scheduler and leaves its
    cluster running on close. Each task is retried ``retries`` times (a
    worker that dies, or an exception in ``fn``), then its error is raised
    (a ``RuntimeError`` naming the items when its workers died). On an
    existing cluster, worker deaths are counted by its scheduler's
    ``distributed.scheduler.allowed-failures`` instead.

    Args:
        workers: processes of the local cluster (default: the cores
            available); with ``address``, only sizes the submission window
            (default: the cluster's worker threads).
        address: scheduler address of an existing cluster.
        retries: retries per task (default 2).
        memory_limit: per-worker limit of the local cluster (dask's syntax,
            e.g. ``"4GiB"``; default: dask's, the machine's memory / workers).
        dashboard: serve dask's dashboard (``":8787"``) from the local
            cluster; off by default (no port to collide with).
        connect_timeout: seconds to wait for the scheduler at ``address``
            to answer, and then for its first worker (default 30).

    Raises:
        OSError: naming ``address`` when no scheduler answers there, or it
            has no worker to run the tasks.
    """

    name = "dask"

    def __init__(self, workers: int | None = None, address: str | None = None, retries: int = 2,
                 memory_limit: str | int | None = None, dashboard: str | None = None,
                 connect_timeout: float = 30.0):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:
            raise ImportError(
                "the dask backend needs dask and distributed: pip install 'treegen[scale]'"
            ) from exc
        check_backend_options("dask", workers=workers, address=address, retries=retries,
                              memory_limit=memory_limit, dashboard=dashboard, connect_timeout=connect_timeout)
        self.retries = retries
        self.address = address
        self._cluster = None
        if address is None:
            import dask

            kw = {} if memory_limit is None else {"memory_limit": memory_limit}
            # a task whose worker dies is tried again retries times, as an exception in fn is
            with dask.config.set({"distributed.scheduler.allowed-failures": retries}):
                self._cluster = LocalCluster(
                    n_workers=workers or available_cpus(),
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=dashboard,
                    silence_logs=logging.ERROR,
                    **kw,
                )
            try:
                self._client = Client(self._cluster)
            except BaseException:
                self._cluster.close()
                raise
        else:
            self._client = _connect(Client, address, connect_timeout)
        if address is None:
            size = len(self._cluster.workers)
        else:  # the window of a remote cluster follows its size
            size = workers or max(1, sum(w["nthreads"] for w in self._client.scheduler_info()["workers"].values()))
        super().__init__(size)

    @property
    def client(self):
        """The ``distributed.Client``."""
        return self._client

    def _submit_chunks(self, fn, chunks, window):
        from concurrent.futures import CancelledError

        from dask.distributed import KilledWorker, as_completed

        submit = self._client.submit
        pending: dict = {}  # key -> (future, index of its first item, number of items)
        # fn (and what a partial binds, e.g. the current mean tree) goes to each worker once, not with every
        # task; made by a task, not scattered, so that the scheduler makes it again if its workers die
        fn_future = self._client.submit(_identity, fn, pure=False, retries=self.retries)

        def more(n):
            for start, chunk in itertools.islice(chunks, n):
                future = submit(_run_chunk_in_worker, fn_future, chunk, start, retries=self.retries, pure=False)
                pending[future.key] = (future, start, len(chunk))
                yield future

        try:
            self._client.replicate([fn_future])
            queue = as_completed(list(more(window)))
            for future in queue:
                _, start, size = pending.pop(future.key)
                try:
                    result = future.result()  # raises the task's error after its retries
                except KilledWorker as exc:
                    raise RuntimeError(
                        f"worker processes died (killed, or out of memory) while running items "
                        f"{_item_range(start, size)} of the map, "
                        "as many times as the scheduler allows (distributed.scheduler.allowed-failures; "
                        f"retries={self.retries} on a local cluster)"
                    ) from exc
                future.release()
                for new in more(1):
                    queue.add(new)
                yield start, result
        except CancelledError as exc:  # dask cancels every future when the scheduler goes away
            where = f"at {self.address!r}" if self.address else "of the local cluster"
            raise OSError(f"lost the dask scheduler {where} ({' '.join(str(exc).split())[:200]}); run again when "
                          "it is back (a checkpointed run resumes from its last completed step)") from exc
        finally:  # an error, or the consumer stopped early
            if pending:
                self._client.cancel([entry[0] for entry in pending.values()])
            fn_future.release()

    def close(self, abort: bool = False) -> None:
        if not self._closed:
            self._client.close()
            if self._cluster is not None:
                self._cluster.close()
        super().close(abort)

    def describe(self) -> dict:
        return {**super().describe(), "address": self.address or self._client.scheduler.address}


def get_backend(name: "str | dict | Backend | None" = "inprocess", workers: int | None = None, **kw) -> Backend:
    """Make a backend from a name or from a config mapping.

    Args:
        name: ``"inprocess"``, ``"processes"`` or ``"dask"``; or a config dict
            ``{"name": ..., "workers": ..., **options}`` (the ``backend:`` key
            of a config file); or a :class:`Backend`, returned as it is; or
            ``None`` (in-process).
        workers: number of workers (``processes``/``dask``; default: the
            cores available; ``inprocess`` accepts only ``None`` or 1).
        **kw: options of the backend's class: ``context``, ``retries`` (processes);
            ``address``, ``retries``, ``memory_limit``, ``dashboard`` (dask).

    Returns:
        a :class:`Backend`; close it (or use it as a context manager).
    """
    if isinstance(name, Backend):
        if workers is not None or kw:
            raise ValueError("workers and options cannot be given with a Backend instance; it is already configured")
        return name
    if name is None:
        name = "inprocess"
    if isinstance(name, dict):
        config = dict(name)
        if "name" not in config:
            raise ValueError(f"a backend config must have a 'name' (one of {BACKENDS}), got keys {sorted(config)}")
        name = config.pop("name")
        if workers is None:
            workers = config.pop("workers", None)
        else:
            config.pop("workers", None)
        kw = {**config, **kw}
    if name not in BACKENDS:
        raise ValueError(f"backend name must be one of {BACKENDS}, got {name!r}")
    if name == "inprocess":
        if workers not in (None, 1):
            raise ValueError(f"workers must be None or 1 for the inprocess backend, got {workers!r}")
        if kw:
            raise TypeError(f"the inprocess backend takes no options, got {sorted(kw)}")
        return InProcessBackend()
    cls = ProcessBackend if name == "processes" else DaskBackend
    try:
        return cls(workers=workers, **kw)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise TypeError(f"unknown option for the {name} backend: {exc}") from None
        raise


@contextlib.contextmanager
def using_backend(backend: "str | dict | Backend | None" = None):
    """A backend for the duration of the block: made (and closed) here from a name
    or config, or a given :class:`Backend` used as is and left open for its owner."""
    owned = not isinstance(backend, Backend)
    b = get_backend(backend)
    try:
        yield b
    except BaseException:
        if owned:
            b.close(abort=True)
        raise
    if owned:
        b.close()
