"""Per-record work of the data stages on a local process pool, Dask or Ray (no scheduler of our own).

``map_records(fn, items, backend, workers)`` returns ``[fn(x) for x in items]``,
in the order of ``items``, computed by

- ``"local"``, ``workers=1`` (the default): in this process, a plain loop;
- ``"local"``, ``workers>1``: a :class:`concurrent.futures.ProcessPoolExecutor`
  with the ``forkserver`` start method (a plain ``fork`` of this process could
  inherit polars' busy thread pool; the fork server imports the data stages
  once, so a worker starts in milliseconds rather than the seconds an import
  of polars + satp takes);
- ``"dask"``: the current ``distributed`` client if there is one
  (``distributed.get_client()``), else a ``LocalCluster(n_workers=workers,
  threads_per_worker=1, processes=True)`` started and closed for this call;
- ``"ray"``: the current Ray session if ``ray.is_initialized()``, else
  ``ray.init(num_cpus=workers)`` for this call (shut down after it).

Inside ``with shared_engine():`` (what ``satp run`` wraps a pipeline in) the
first Dask or Ray call's cluster or session is kept for the later ones and
closed when the block ends: one engine start per pipeline run, none when
every data stage is skipped.

Dask and Ray are optional extras (``pip install 'satp[dask]'`` /
``pip install 'satp[ray]'``); this module imports them only when such a
backend is asked for, and a missing one is a one-line ValueError naming the
install command.

The unit of work is one recording. The callers (ingest, resample,
build-windows) keep the engine out of everything that must not depend on it:
each task writes only its own deterministic output file(s) (its hive
partition ``<table>/dataset=<d>/record=<r>/part-0.parquet`` in the stage's
staging folder, or its window shard) and returns what the parent needs; the
parent holds the data folder's lock (:mod:`satp.locks`), merges the returned
accounting in the order of ``items`` and commits once, so the outputs, the
manifests (stage hashes) and the ingest report are byte-identical whatever
the backend. ``map_records`` waits for every task to end before it returns or
raises (an error: the one of the first failing item in ``items`` order), so no
task writes into a staging folder after the parent has dropped it.

``fn`` and the items must be picklable (a module-level function, plain data).
"""

from __future__ import annotations

import importlib.util
from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator, Sequence

BACKENDS = ("local", "dask", "ray")
_EXTRAS = {"dask": ("dask", "distributed"), "ray": ("ray",)}
#: modules the local pool's fork server imports before it forks workers (before polars' thread pool exists)
_PRELOAD = ["satp.data.ingest", "satp.data.resample", "satp.data.windows"]


#: while a :func:`shared_engine` block is open: its depth and the closers of the engines it started
_shared: dict[str, Any] = {"depth": 0, "close": []}


@contextmanager
def shared_engine() -> Iterator[None]:
    """Keep the Dask cluster / Ray session the first call inside starts until the block ends."""
    _shared["depth"] += 1
    try:
        yield
    finally:
        _shared["depth"] -= 1
        if _shared["depth"] == 0:
            closers, _shared["close"] = _shared["close"], []
            for close in reversed(closers):
                close()


def _keep(close: Callable[[], None]) -> bool:
    """Hand an engine's ``close`` to the open :func:`shared_engine` block; False (close it yourself) if none."""
    if _shared["depth"]:
        _shared["close"].append(close)
        return True
    return False


def check_backend(backend: str, workers: int = 1) -> None:
    """Raise a one-line ValueError for an unknown backend, a bad worker count or a missing extra."""
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers = {workers!r}: must be an integer >= 1")
    missing = [m for m in _EXTRAS.get(backend, ()) if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(f"backend {backend!r} needs {' and '.join(missing)}, which are not installed: "
                         f"pip install 'satp[{backend}]'")


def is_serial(backend: str = "local", workers: int = 1) -> bool:
    """True for the default in-process loop (``local``, one worker)."""
    return backend == "local" and workers == 1


class _Task:
    """``fn(item)`` as one object, so that Dask does not take a tuple item for a task spec."""

    __slots__ = ("fn", "item")

    def __init__(self, fn: Callable, item: Any):
        self.fn, self.item = fn, item

    def __call__(self) -> Any:
        return self.fn(self.item)


def _run(task: _Task) -> Any:
    return task()


def map_records(fn: Callable[[Any], Any], items: Iterable[Any], backend: str = "local", workers: int = 1) -> list:
    """``[fn(x) for x in items]`` on ``backend`` with ``workers`` processes (see the module docstring)."""
    check_backend(backend, workers)
    items = list(items)
    if not items:
        return []
    if is_serial(backend, workers):
        return [fn(x) for x in items]
    tasks = [_Task(fn, x) for x in items]
    if backend == "local":
        return _local(tasks, workers)
    if backend == "dask":
        return _dask(tasks, workers)
    return _ray(tasks, workers)


def _first_error(results: Sequence[tuple[bool, Any]]) -> list:
    for ok, value in results:
        if not ok:
            raise value
    return [v for _, v in results]


def _local(tasks: list[_Task], workers: int) -> list:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)  # imported once, in the fork server, not in every worker
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx) as pool:
        futs = [pool.submit(_run, t) for t in tasks]
        results = []
        for f in futs:
            try:
                results.append((True, f.result()))
            except BaseException as e:  # noqa: BLE001 -- re-raised below, after every task has ended
                results.append((False, e))
                for g in futs:
                    g.cancel()
                wait(futs)
                break
    return _first_error(results)


def _dask(tasks: list[_Task], workers: int) -> list:
    from distributed import Client, LocalCluster, get_client, wait

    own = None
    try:
        client = get_client()
    except ValueError:  # no client in this process: a local cluster for this call
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = own = Client(cluster)

        def close(c=client, cl=cluster) -> None:
            c.close()
            cl.close()

        if _keep(close):
            own = None
    try:
        futs = client.map(_run, tasks, pure=False)
        wait(futs)
        results = []
        for f in futs:
            if f.status == "finished":
                results.append((True, f.result()))
            else:
                results.append((False, f.exception() or RuntimeError(f"dask task {f.key}: {f.status}")))
        return _first_error(results)
    finally:
        if own is not None:
            close()


def _ray(tasks: list[_Task], workers: int) -> list:
    import ray

    own = not ray.is_initialized()
    if own:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
        own = not _keep(ray.shutdown)
    try:
        remote = ray.remote(num_cpus=1)(_run)
        refs = [remote.remote(t) for t in tasks]
        ray.wait(refs, num_returns=len(refs), fetch_local=False)
        results = []
        for r in refs:
            try:
                results.append((True, ray.get(r)))
            except ray.exceptions.RayTaskError as e:  # the task's own exception, not Ray's wrapper
                cause = getattr(e, "cause", None)
                results.append((False, cause if isinstance(cause, BaseException) else e))
        return _first_error(results)
    finally:
        if own:
            ray.shutdown()


__all__ = ["BACKENDS", "check_backend", "is_serial", "map_records", "shared_engine"]
