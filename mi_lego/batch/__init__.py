"""Batch jobs: a resumable task-graph runner on Dask ``distributed`` (:mod:`.engine`) and the
project's grid jobs on it (:mod:`.jobs`: ``mi-lego batch stylize | render | score``)."""

from .engine import BatchError, Manifest, Task, TaskResult, load_manifest, run_tasks, task_threads

__all__ = ["BatchError", "Manifest", "Task", "TaskResult", "load_manifest", "run_tasks", "task_threads"]
