"""The one worker pool of the studies (sweep, reproduce): local processes or a Dask cluster.

`run(fn, payloads, on_item, ...)` runs ``fn(payload, emit)`` for every payload and calls
``on_item(payload index, item)`` for every item `fn` emits, as soon as it reaches this process:

- ``executor="local"``, ``jobs == 1``: in this process;
- ``executor="local"``, ``jobs > 1``: `jobs` spawned worker processes (never fork: Zenoh may be
  loaded) that take payloads from a shared queue and send each item back as it is emitted;
  a worker exits by itself when this process dies (SIGKILL included);
- ``executor="dask"``: one Dask task per payload on a `distributed` cluster, the scheduler
  at `scheduler` (``tcp://HOST:8786``) or a LocalCluster of `jobs` single-threaded worker
  processes; a task's items come back when the task ends, and the scheduler reruns the
  tasks of a worker that is lost. `distributed` is imported only here, only then.

`fn` must be a module-level function (it is sent by reference) and its result must not
depend on which worker runs it: the studies' missions are keyed by their seeds.
"""

from __future__ import annotations

import functools
import os
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any

EXECUTORS = ("local", "dask")
#: A task: fn(payload, emit) with emit(item) sending one result item back.
TaskFn = Callable[[Any, Callable[[Any], None]], None]


class PoolError(RuntimeError):
    """A pool that cannot run (a dead worker, a failed task, no cluster to reach)."""


def run(
    fn: TaskFn,
    payloads: Sequence[Any],
    on_item: Callable[[int, Any], None],
    *,
    jobs: int = 1,
    executor: str = "local",
    scheduler: str | None = None,
) -> None:
    """on_item(payload index, item) for every item fn emits over `payloads` (see module doc)."""
    if executor not in EXECUTORS:
        raise ValueError(f"--executor {executor!r}: expected one of {', '.join(EXECUTORS)}")
    if scheduler is not None or executor == "dask":
        for i, item in _dask(fn, payloads, jobs, scheduler):
            on_item(i, item)
    elif jobs <= 1 or len(payloads) <= 1:
        for i, p in enumerate(payloads):
            fn(p, functools.partial(on_item, i))
    else:
        for i, item in _local(fn, payloads, min(jobs, len(payloads))):
            on_item(i, item)


def map(
    fn: Callable[..., Any],
    args: Sequence[tuple[Any, ...]],
    *,
    jobs: int = 1,
    executor: str = "local",
    scheduler: str | None = None,
) -> list[Any]:
    """[fn(*a) for a in args], over the pool, in the order of `args`."""
    out: list[Any] = [None] * len(args)

    def put(i: int, r: Any) -> None:
        out[i] = r

    payloads = [(fn, a) for a in args]
    run(_call, payloads, put, jobs=jobs, executor=executor, scheduler=scheduler)
    return out


def _call(payload: tuple[Callable[..., Any], tuple[Any, ...]], emit: Callable[[Any], None]) -> None:
    fn, a = payload
    emit(fn(*a))


# -- local processes ----------------------------------------------------------------------------


def _put(results: Any, i: int, item: Any) -> None:
    results.put(("item", i, item))


def _worker(fn: TaskFn, tasks: Any, results: Any, parent: int) -> None:
    """Worker process entry (spawn): take payloads until a None, send items as they come.

    Exits by itself when the parent dies (e.g. SIGKILL), instead of running on orphaned.
    """
    import threading

    def exit_with_parent() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=exit_with_parent, name="parent-watch", daemon=True).start()
    while True:
        job = tasks.get()
        if job is None:
            return
        i, payload = job
        try:
            fn(payload, functools.partial(_put, results, i))
            results.put(("done", i, None))
        except BaseException:
            results.put(("error", i, traceback.format_exc()))
            return


def _local(fn: TaskFn, payloads: Sequence[Any], jobs: int) -> Iterator[tuple[int, Any]]:
    import multiprocessing as mp
    import queue as queue_mod

    ctx = mp.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    for i, p in enumerate(payloads):
        tasks.put((i, p))
    for _ in range(jobs):
        tasks.put(None)
    procs = [
        ctx.Process(
            target=_worker,
            args=(fn, tasks, results, os.getpid()),
            name=f"isapf-pool-{w}",
            daemon=True,
        )
        for w in range(jobs)
    ]
    try:
        for pr in procs:
            pr.start()
        pending = set(range(len(payloads)))
        while pending:
            try:
                kind, i, payload = results.get(timeout=1.0)
            except queue_mod.Empty:
                for w, pr in enumerate(procs):
                    if not pr.is_alive() and pr.exitcode != 0 and results.empty():
                        raise PoolError(f"worker {w} died (exit code {pr.exitcode})") from None
                if all(not pr.is_alive() for pr in procs) and results.empty():
                    raise PoolError(f"workers ended with {len(pending)} tasks not done") from None
                continue
            if kind == "item":
                yield i, payload
            elif kind == "done":
                pending.discard(i)
            else:
                raise PoolError(f"task {i} failed:\n{payload}")
        for pr in procs:
            pr.join()
    finally:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
                pr.join(5)
        tasks.close()
        results.close()
        tasks.cancel_join_thread()


# -- Dask ----------------------------------------------------------------------------------------


def _collect(fn: TaskFn, payload: Any) -> list[Any]:
    """A Dask task: run fn on one payload and return what it emitted."""
    out: list[Any] = []
    fn(payload, out.append)
    return out


def _dask(
    fn: TaskFn, payloads: Sequence[Any], jobs: int, scheduler: str | None
) -> Iterator[tuple[int, Any]]:
    try:
        import distributed
    except ImportError:
        raise PoolError(
            "--executor dask / --scheduler need the 'distributed' package "
            "(pip install 'isapf[cluster]')"
        ) from None
    import logging

    cluster = None
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.WARNING)  # the in-process scheduler's INFO lines: not ours to print
    try:
        if scheduler is not None:
            try:
                client = distributed.Client(scheduler, timeout=30)
            except (OSError, TimeoutError) as e:
                raise PoolError(f"--scheduler {scheduler}: cannot reach it ({e})") from None
        else:
            cluster = distributed.LocalCluster(
                n_workers=max(1, jobs),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            client = distributed.Client(cluster)
        with client:
            futs = [client.submit(_collect, fn, p, pure=False) for p in payloads]
            index = {f.key: i for i, f in enumerate(futs)}
            for fut in distributed.as_completed(futs):
                try:
                    items = fut.result()
                except Exception as e:
                    raise PoolError(f"task {index[fut.key]} failed: {e!r}") from e
                for item in items:
                    yield index[fut.key], item
    finally:
        if cluster is not None:
            cluster.close()
        quiet.setLevel(level)
