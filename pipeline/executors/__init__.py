"""Executors: where a stage function runs for each asset.

The interface is one method, ``run(tasks) -> iterator of Outcome``, in
completion order; ``close()`` stops everything. :class:`InProcess` runs tasks
in this process (``--workers 0``, for debugging: no timeout or memory cap).
:class:`ProcessPool` runs each task in a worker process and turns a crash,
a hang (``runner.timeout_s``) or a blown memory cap (``runner.memory_mb``)
into a failed outcome while the other tasks go on. Executors are a registry
(:data:`EXECUTORS`, name → factory) chosen by ``runner.executor``: a
distributed engine implements the same ``run`` and calls
:func:`register_executor`; neither the runner nor the stages change.

The package: ``base`` (Task, Outcome, :func:`execute`, the :class:`Executor` protocol), ``local`` (in-process
and the process pool), ``ray`` (the Ray engine, imported only when used); here the registry.
"""

from __future__ import annotations

from collections.abc import Callable

from pipeline.executors.base import (
    STDERR_TAIL,
    THREAD_VARS,
    Executor,
    Outcome,
    Task,
    add_warnings,
    execute,
    share_threads,
    stderr_warning,
)
from pipeline.executors.local import (
    POLL_S,
    WORKER_DIR_PREFIX,
    InProcess,
    ProcessPool,
    prestart,
    sweep_worker_dirs,
)

__all__ = [
    "EXECUTORS",
    "POLL_S",
    "STDERR_TAIL",
    "THREAD_VARS",
    "WORKER_DIR_PREFIX",
    "Executor",
    "InProcess",
    "Outcome",
    "ProcessPool",
    "Task",
    "add_warnings",
    "execute",
    "make_executor",
    "register_executor",
    "share_threads",
    "stderr_warning",
    "sweep_worker_dirs",
]

#: name → ``factory(workers, runner_cfg) -> executor``; the choices of ``runner.executor``.
EXECUTORS: dict[str, Callable] = {}


def register_executor(name: str, factory: Callable) -> Callable:
    """Add (or replace) an executor: ``factory(workers: int, runner_cfg)`` returns an
    object with ``run(tasks) -> iterator of Outcome`` (completion order) and ``close()``."""
    EXECUTORS[name] = factory
    return factory


register_executor("inprocess", lambda workers, runner_cfg: InProcess())


def _process(workers: int, runner_cfg):
    return ProcessPool(workers, runner_cfg.timeout_s, runner_cfg.memory_mb, runner_cfg.max_tasks_per_worker)


_process.prestart = prestart  # the runner starts the fork server before it plans (see ProcessPool)
register_executor("process", _process)


def make_executor(name: str, workers: int, runner_cfg):
    """The executor registered as ``name``; ``workers == 0`` always means in-process."""
    if workers == 0:
        name = "inprocess"
    if name not in EXECUTORS:
        raise KeyError(f"unknown executor {name!r}; registered: {', '.join(EXECUTORS)}")
    return EXECUTORS[name](workers, runner_cfg)


def _ray(workers: int | None, runner_cfg):
    # Ray is imported only when this executor is used (pip install 'volsurf[ray]')
    from pipeline.executors.ray import RayExecutor

    return RayExecutor(runner_cfg, workers=workers)  # workers None: the cluster's own slots


_ray.checks_nodes = True  # runs each stage's preflight on every node, not in the driver
_ray.uploads = True  # on a bucket output its workers upload their packs themselves (Task.dest)
register_executor("ray", _ray)
