"""Worker processes of parallel runs start with one BLAS / solver thread each."""

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor

from needleplan.experiments.reproduce import _init_worker


def _threads_in_worker() -> tuple[list[int], str | None]:
    import numpy as np
    from threadpoolctl import threadpool_info

    np.ones((4, 4)) @ np.ones((4, 4))  # BLAS loaded and used
    return [p["num_threads"] for p in threadpool_info()], os.environ.get("MKL_NUM_THREADS")


def test_worker_start_limits_threads():
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker, initargs=(1,)) as pool:
        counts, mkl = pool.submit(_threads_in_worker).result(timeout=120)
    assert counts and all(c == 1 for c in counts)
    assert mkl == "1"
