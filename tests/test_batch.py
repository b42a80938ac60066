"""The generic runner: serial = embedded cluster = real scheduler; resume; dead workers."""

import json

import pytest

import _batch_tasks as bt
from dask_cluster import SubprocessCluster
from needleplan.batch import Task, TaskFailedError, run_tasks


def make_tasks(ns, sleep_s=0.0):
    return [Task(f"t{n:02d}", bt.series, {"n": n, "sleep_s": sleep_s}) for n in ns]


def expected(n):
    s = sum(1.0 / (k * k) for k in range(1, 1000 * n + 1))
    return s


def test_serial_run_writes_every_task_and_resumes(tmp_path):
    bt.CALLS.clear()
    seen = []
    res = run_tasks(make_tasks([3, 1, 2]), tmp_path, workers=0, progress=lambda *a: seen.append(a))
    assert [r["n"] for r in res] == [3, 1, 2]
    assert [r["sum"] for r in res] == [expected(3), expected(1), expected(2)]
    assert seen == [(0, 3, None), (1, 3, "t03"), (2, 3, "t01"), (3, 3, "t02")]
    stored = json.loads((tmp_path / "t01.json").read_text())
    assert stored["result"] == res[1] and stored["key"] == "t01"
    # second run: nothing recomputed, same results
    bt.CALLS.clear()
    assert run_tasks(make_tasks([3, 1, 2]), tmp_path, workers=0) == res
    assert bt.CALLS == []
    # a changed input is recomputed, the others are not
    tasks = make_tasks([3, 1, 2])
    tasks[1] = Task("t01", bt.series, {"n": 4, "sleep_s": 0.0})
    assert run_tasks(tasks, tmp_path, workers=0)[1]["n"] == 4
    assert bt.CALLS == [4]


def test_interrupted_run_resumes_to_the_same_results(tmp_path):
    ref = run_tasks(make_tasks([1, 2, 3, 4]), tmp_path / "ref", workers=0)

    def stop_after_two(done, total, key):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_tasks(make_tasks([1, 2, 3, 4]), tmp_path / "run", workers=0, progress=stop_after_two)
    assert sorted(p.name for p in (tmp_path / "run").glob("*.json")) == ["t01.json", "t02.json"]
    bt.CALLS.clear()
    assert run_tasks(make_tasks([1, 2, 3, 4]), tmp_path / "run", workers=0) == ref
    assert bt.CALLS == [3, 4]


def test_failures_are_reported_after_the_others_finish(tmp_path):
    tasks = [*make_tasks([1]), Task("bad", bt.fails, {"n": 7}), *make_tasks([2])]
    with pytest.raises(TaskFailedError) as info:
        run_tasks(tasks, tmp_path, workers=0)
    assert "bad: ValueError: bad input 7" in str(info.value)
    assert sorted(p.name for p in tmp_path.glob("*.json")) == ["t01.json", "t02.json"]
    with pytest.raises(ValueError, match="unique"):
        run_tasks(make_tasks([1, 1]), tmp_path, workers=0)
    with pytest.raises(ValueError, match="task key"):
        Task("a/b", bt.series, {})


def test_embedded_local_cluster_equals_serial(tmp_path):
    serial = run_tasks(make_tasks([1, 2, 3]), tmp_path / "s", workers=0)
    res = run_tasks(make_tasks([1, 2, 3]), tmp_path / "d", workers=2)
    assert res == serial  # (the default size, one worker per CPU: tests/test_implant.py)


def test_embedded_workers_get_one_thread_and_glibcs_own_heap_trimming(tmp_path, monkeypatch):
    """The nannies spawn workers with one BLAS/OpenMP thread and without distributed's
    MALLOC_TRIM_THRESHOLD_=65536 (which made an insertion 26 % slower: every freed array
    went back to the system); a threshold the user configured is kept."""
    import dask
    import distributed  # noqa: F401 - its defaults in dask's configuration

    from needleplan.batch.runner import worker_environ

    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    names = ["MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"]
    assert dask.config.get("distributed.nanny.pre-spawn-environ")["MALLOC_TRIM_THRESHOLD_"]
    (seen,) = run_tasks([Task("env", bt.environment, {"names": names})], None, workers=1)
    assert seen == {"MALLOC_TRIM_THRESHOLD_": None, **dict.fromkeys(names[1:], "1")}
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": 1 << 26}):
        assert worker_environ()["MALLOC_TRIM_THRESHOLD_"] == str(1 << 26)


def test_embedded_cluster_is_quiet_under_the_cli_logging():
    """The in-process scheduler logs at INFO; under the CLI's logging set-up (a root handler on
    stderr, level WARNING) none of it reaches the terminal, and the level is restored."""
    import subprocess
    import sys

    code = (
        "import logging, sys; logging.basicConfig(level=logging.WARNING, stream=sys.stderr);"
        "from needleplan.batch import Task, run_tasks;"
        "print(run_tasks([Task('a', abs, -1), Task('b', abs, -3)], None, workers=2));"
        "print(logging.getLogger('distributed').level)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[:2] == ["[1,", "3]"]
    assert "INFO" not in out.stderr, out.stderr
    assert int(out.stdout.split()[-1]) != 40  # not left at ERROR


@pytest.fixture
def subprocess_cluster(tmp_path):
    cluster = SubprocessCluster(tmp_path, n_workers=2)
    try:
        yield cluster
    finally:
        cluster.close()


def test_real_scheduler_and_workers_in_separate_processes(tmp_path, subprocess_cluster):
    from distributed import Client

    tasks = make_tasks([1, 2, 3, 4, 5, 6], sleep_s=0.2)
    serial = run_tasks(tasks, tmp_path / "s", workers=0)
    with Client(subprocess_cluster.address) as c:
        c.wait_for_workers(2, timeout=60)
    assert run_tasks(tasks, tmp_path / "d", scheduler=subprocess_cluster.address) == serial
    # a worker that dies in its task: the scheduler retries the task on another worker
    # (one marker: only the first attempt of any task kills its worker, one worker survives)
    marker = str(tmp_path / "marker")
    dying = [Task(f"d{n}", bt.die_once, {"n": n, "marker": marker}) for n in (1, 2, 3)]
    res = run_tasks(dying, tmp_path / "dying", scheduler=subprocess_cluster.address)
    assert [r["square"] for r in res] == [1, 4, 9]
    assert all(r["pid_differs"] for r in res)  # finished by the surviving worker process
    assert sum(p.poll() is None for p in subprocess_cluster.workers) == 1
