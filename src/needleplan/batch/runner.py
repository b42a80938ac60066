"""A generic map-shaped task runner on Dask distributed, with resumable on-disk results.

``run_tasks(tasks, directory)`` runs every :class:`Task` (a picklable function and its
JSON-ready argument) and returns their results (JSON-ready dictionaries) in task order:

- on an embedded ``dask.distributed.LocalCluster`` sized to the machine (one process and one
  thread per worker, BLAS/OpenMP limited to one thread), on an existing cluster given by its
  scheduler address, or serially in this process (``workers=0``);
- every finished task is written at once, atomically, to ``directory/<key>.json`` together with
  a fingerprint of its function and argument; a later run with the same tasks reads those files
  and skips the tasks (resume), a task whose input changed is run again;
- a worker that dies has its task rescheduled on another worker by the Dask scheduler (its
  ``distributed.scheduler.allowed-failures`` setting bounds the retries);
- results are the same whatever the number of workers or where they run, because each task is
  a deterministic function of its argument, results are kept as JSON data and returned in task
  order; a task that raises does not stop the others, and :class:`TaskFailedError` is raised at
  the end, naming the failed keys (the finished ones are on disk for the next run).

The results of this run and of earlier ones are read back through the same JSON round trip, so
a resumed run returns exactly what an uninterrupted one does.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needleplan.errors import NeedleplanError
from needleplan.output.jsonio import read_json, to_jsonable, write_json

log = logging.getLogger(__name__)

#: progress(done, total, key): called once at the start (key None) and after every task
Progress = Callable[[int, int, str | None], None]
_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class TaskFailedError(NeedleplanError, RuntimeError):
    """Some tasks raised; ``failures`` maps their keys to the error text."""

    def __init__(self, message: str, failures: dict[str, str]) -> None:
        super().__init__(message)
        self.failures = failures


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(arg)`` returns a JSON-ready dictionary.

    ``fn`` must be importable by the workers (a module-level function); ``arg`` JSON-ready data.
    ``key`` names the result file: letters, digits, ``.``, ``_`` and ``-``.
    """

    key: str
    fn: Callable[[Any], dict[str, Any]]
    arg: Any

    def __post_init__(self) -> None:
        if not _KEY.match(self.key):
            raise ValueError(f"task key {self.key!r} must match {_KEY.pattern}")

    def fingerprint(self) -> str:
        """SHA-256 of the function's qualified name and the argument's canonical JSON."""
        name = f"{self.fn.__module__}.{self.fn.__qualname__}"
        text = json.dumps([name, to_jsonable(self.arg)], sort_keys=True, allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()


def _jsonable_result(result: Any) -> Any:
    """The JSON round trip of a result (what a resumed run reads back)."""
    return json.loads(json.dumps(to_jsonable(result), allow_nan=False))


def call_task(fn: Callable[[Any], Any], arg: Any) -> Any:
    """Run one task with one BLAS/OpenMP thread; returns its JSON data (runs on a worker)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _jsonable_result(fn(arg))


def _result_path(directory: Path, key: str) -> Path:
    return directory / f"{key}.json"


def load_finished(task: Task, directory: Path) -> Any | None:
    """The stored result of ``task`` if its file exists with the same fingerprint, else None."""
    path = _result_path(directory, task.key)
    if not path.is_file():
        return None
    try:
        data = read_json(path)
    except (OSError, ValueError) as exc:
        log.warning("ignoring unreadable task file %s: %s", path, exc)
        return None
    if not isinstance(data, dict) or data.get("fingerprint") != task.fingerprint():
        log.info("task %s changed since %s was written: running it again", task.key, path)
        return None
    return data.get("result")


def _store(task: Task, directory: Path, result: Any) -> None:
    write_json(
        _result_path(directory, task.key),
        {"key": task.key, "fingerprint": task.fingerprint(), "result": result},
    )


def default_workers() -> int:
    """Workers of the embedded cluster: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: to ``scheduler`` if given, else on an embedded LocalCluster.

    The embedded cluster has ``workers`` (default: the CPUs available) worker processes with one
    thread each, spawned with one BLAS/OpenMP thread, listening on 127.0.0.1 only, and no
    dashboard.
    """
    from distributed import Client

    if scheduler:
        with Client(scheduler, timeout="30s") as client:
            yield client
        return
    n = workers or default_workers()
    env = {"distributed.nanny.pre-spawn-environ": worker_environ()}
    # the embedded scheduler and nannies run in this process and log at INFO through
    # distributed's own handler; a run is quiet, so only errors while the cluster lives
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with _embedded_cluster(n, env) as client:
            yield client
    finally:
        quiet.setLevel(level)


#: distributed's default ``MALLOC_TRIM_THRESHOLD_`` for the workers it spawns (bytes)
_DASK_TRIM_DEFAULT = 65536


def worker_environ() -> dict[str, str]:
    """The environment the embedded cluster's nannies give the worker processes they spawn.

    distributed's ``pre-spawn-environ`` with one BLAS/OpenMP thread per worker, and without
    its default ``MALLOC_TRIM_THRESHOLD_=65536``: that makes glibc return every freed block
    over 64 KiB to the system (and fixes its mmap threshold), so a needle insertion's array
    temporaries fault their pages in again at every allocation: a paper's-resolution plan
    ran 26 % slower in a process started with it (5.13 -> 6.45 s), and 30 % slower on a
    one-worker cluster than serially. glibc's own adaptive thresholds apply instead. A value
    the user configured (other than that default) is kept.
    """
    import dask
    import distributed  # noqa: F401 - its defaults in dask's configuration

    configured = dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {}
    env = {str(k): str(v) for k, v in configured.items()}
    if env.get("MALLOC_TRIM_THRESHOLD_") == str(_DASK_TRIM_DEFAULT):
        del env["MALLOC_TRIM_THRESHOLD_"]
    env.update({v: "1" for v in _THREAD_VARS})
    return env


@contextmanager
def _embedded_cluster(n: int, env: dict[str, str]) -> Iterator[Any]:
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(env):
        with (
            LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},  # its HTTP server
                silence_logs=logging.ERROR,
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client


def run_tasks(
    tasks: Sequence[Task],
    directory: str | os.PathLike[str] | None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
    client: Any | None = None,
) -> list[Any]:
    """Run the tasks (skipping those finished in ``directory``); results in task order.

    Parameters
    ----------
    tasks : sequence of Task, keys unique
    directory : where each finished task is written as ``<key>.json`` (created with the first
        result); None keeps nothing on disk (no resume)
    scheduler : address of an existing Dask scheduler (``tcp://host:port``); default: embedded
    workers : workers of the embedded cluster (default: the CPUs available); 0 runs serially in
        this process without Dask
    progress : called as ``progress(done, total, key)``, first with the finished count
    client : an existing ``distributed.Client`` to use instead (``scheduler`` and ``workers``
        are then ignored)

    Raises
    ------
    TaskFailedError
        After all other tasks finished, if some raised.
    """
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"task keys must be unique, repeated: {dup}")
    out_dir = Path(directory) if directory is not None else None
    results: dict[str, Any] = {}
    if out_dir is not None:  # created with the first result, not before
        for t in tasks:
            stored = load_finished(t, out_dir)
            if stored is not None:
                results[t.key] = stored
    todo = [t for t in tasks if t.key not in results]
    total = len(tasks)
    if progress is not None:
        progress(len(results), total, None)
    log.info("%d of %d tasks already finished in %s", len(results), total, out_dir)
    failures: dict[str, str] = {}

    def finished(task: Task, result: Any) -> None:
        if out_dir is not None:
            _store(task, out_dir, result)
        results[task.key] = result
        if progress is not None:
            progress(len(results), total, task.key)

    if todo and workers == 0 and client is None and scheduler is None:
        for t in todo:
            try:
                res = call_task(t.fn, t.arg)
            except Exception as exc:  # noqa: BLE001 - reported with the key below
                failures[t.key] = f"{type(exc).__name__}: {exc}"
                continue
            finished(t, res)
    elif todo:
        ctx = _existing(client) if client is not None else dask_client(scheduler, workers)
        with ctx as c:
            _run_on_dask(c, todo, finished, failures)
    if failures:
        lines = "\n".join(f"  {k}: {v}" for k, v in failures.items())
        kept = f" (finished ones are kept in {out_dir})" if out_dir is not None else ""
        raise TaskFailedError(
            f"{len(failures)} of {total} tasks failed{kept}:\n" + lines,
            failures,
        )
    return [results[k] for k in keys]


@contextmanager
def _existing(client: Any) -> Iterator[Any]:
    yield client


def _run_on_dask(
    client: Any,
    todo: Sequence[Task],
    finished: Callable[[Task, Any], None],
    failures: dict[str, str],
) -> None:
    from distributed import as_completed

    by_key: dict[str, Task] = {}
    futures = []
    for t in todo:
        dkey = f"needleplan-{t.key}-{t.fingerprint()[:16]}"
        by_key[dkey] = t
        futures.append(client.submit(call_task, t.fn, t.arg, key=dkey, pure=False))
    for fut in as_completed(futures):
        t = by_key[fut.key]
        try:
            res = fut.result()
        except Exception as exc:  # noqa: BLE001 - reported with the key
            failures[t.key] = f"{type(exc).__name__}: {exc}"
            continue
        finally:
            fut.release()
        finished(t, res)
