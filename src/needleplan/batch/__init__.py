"""Generic resumable task runner on Dask distributed (embedded local cluster or a scheduler)."""

from needleplan.batch.runner import (
    Task,
    TaskFailedError,
    dask_client,
    default_workers,
    run_tasks,
)

__all__ = ["Task", "TaskFailedError", "dask_client", "default_workers", "run_tasks"]
