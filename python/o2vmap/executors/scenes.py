"""Many scenes, one job each: run serially in this process or as Ray tasks, each writing its own files.

``o2vmap map`` and ``o2vmap eval`` give several scene folders (or a glob); each scene becomes a
:class:`SceneTask` (its name, the scene path as given, the file or folder it writes) and a job function writes that
output. :func:`run_scenes` skips the tasks whose output is finished already, runs the others serially or as Ray tasks
(``num_cpus`` / ``num_gpus`` each), and reports one :class:`SceneOutcome` per task as it ends: a failing scene is
reported and the others go on.

Shared storage: a Ray task runs on any node of the cluster, in the working directory of the process that submitted
it, and reads and writes the scene and output paths as they are; so every node must see the same files at the same
paths (one machine, or a shared file system such as NFS mounted at the same place on every node). Results come back
as those files, not as objects held in the cluster: a task returns only its status. A task whose worker process dies
(killed, out of memory) is run again by Ray up to twice; the jobs resume from what they had saved.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from o2vmap.executors import ray_cluster


@dataclass(frozen=True)
class SceneTask:
    """One scene of a many-scene run."""

    name: str
    """The scene folder's name: the key of its output (``DIR/<name>/`` or ``DIR/<name>.json``)."""
    scene: str
    """The scene path as the user gave it (relative paths are relative to the submitting process's directory)."""
    out: str
    """The file or folder the job writes."""


@dataclass
class SceneOutcome:
    """How a task ended."""

    task: SceneTask
    """The task."""
    status: str
    """``done``, ``skipped`` (its output was finished already) or ``failed``."""
    seconds: float
    """Wall time of the job (NaN when it never ran)."""
    error: str = ""
    """The error of a failed task, one line."""
    detail: str = ""
    """The traceback of a failed task (for ``O2VMAP_TRACEBACK``)."""


def run_scenes(
    tasks: Sequence[SceneTask],
    job: Callable[[SceneTask], Any],
    *,
    finished: Callable[[SceneTask], bool],
    use_ray: bool = False,
    ray_address: str | None = None,
    num_cpus: float = 1.0,
    num_gpus: float = 0.0,
    on_outcome: Callable[[SceneOutcome], None] | None = None,
) -> list[SceneOutcome]:
    """Run ``job`` for every task whose output is not finished; one outcome per task, in the order they end.

    Args:
        tasks: The scenes.
        job: Writes a task's output; raises on failure. With Ray it must pickle (a module-level function or a
            ``functools.partial`` of one) and be importable on every node (o2vmap installed there).
        finished: Whether a task's output is complete already (then it is ``skipped``, not redone); an error it
            raises (an output of other settings) makes the task ``failed`` without running it.
        use_ray: Run the jobs as Ray tasks instead of one after another in this process.
        ray_address: The cluster (see :func:`o2vmap.executors.ray_cluster.acquire`; None: start or join a local
            one).
        num_cpus: CPUs Ray reserves for each task.
        num_gpus: GPUs Ray reserves for each task.
        on_outcome: Called with each outcome as it comes (e.g. to advance a progress bar).

    Returns:
        The outcomes (skipped ones first).

    Raises:
        ValueError: A local cluster o2vmap started has fewer CPUs / GPUs than one task asks for.
        KeyboardInterrupt: Passed on after the Ray tasks still running are cancelled.
    """
    say = on_outcome or (lambda outcome: None)
    outcomes: list[SceneOutcome] = []
    todo: list[SceneTask] = []
    for task in tasks:
        try:
            skip = finished(task)
        except Exception as exc:  # an output that cannot be continued (e.g. made with other settings)
            outcomes.append(SceneOutcome(task, "failed", math.nan, _line(exc), traceback.format_exc()))
            say(outcomes[-1])
            continue
        if skip:
            outcomes.append(SceneOutcome(task, "skipped", math.nan))
            say(outcomes[-1])
        else:
            todo.append(task)
    if not todo:
        return outcomes
    if not use_ray:
        for task in todo:
            outcomes.append(attempt(job, task, os.getcwd()))
            say(outcomes[-1])
        return outcomes
    return outcomes + _run_on_ray(todo, job, ray_address, num_cpus, num_gpus, say)


def attempt(job: Callable[[SceneTask], Any], task: SceneTask, cwd: str) -> SceneOutcome:
    """Run one job in ``cwd`` with its standard output silenced; its failure is an outcome, not an exception.

    Args:
        job: The job.
        task: Its task.
        cwd: The working directory of the process that submitted it (the same path on every node).

    Returns:
        ``done`` or ``failed`` (with the error's line and traceback).
    """
    start = time.perf_counter()
    try:
        if os.getcwd() != cwd:
            try:
                os.chdir(cwd)
            except OSError as exc:
                raise OSError(
                    f"working directory {cwd} not found on this node ({exc}); many-scene runs on Ray need the same "
                    "files at the same paths on every node (shared storage)"
                ) from exc
        with contextlib.redirect_stdout(io.StringIO()):
            job(task)
    except Exception as exc:
        return SceneOutcome(task, "failed", time.perf_counter() - start, _line(exc), traceback.format_exc())
    return SceneOutcome(task, "done", time.perf_counter() - start)


def _run_on_ray(
    todo: list[SceneTask],
    job: Callable[[SceneTask], Any],
    address: str | None,
    num_cpus: float,
    num_gpus: float,
    say: Callable[[SceneOutcome], None],
) -> list[SceneOutcome]:
    ray = ray_cluster.import_ray()
    connection = ray_cluster.acquire(address)
    outcomes: list[SceneOutcome] = []
    pending: dict[Any, SceneTask] = {}
    try:
        if connection.started_local:
            total = ray.cluster_resources()
            for key, option, need in (("CPU", "--ray-cpus", num_cpus), ("GPU", "--ray-gpus", num_gpus)):
                if need > float(total.get(key, 0.0)) + 1e-9:
                    raise ValueError(
                        f"{option}: each scene asks for {need:g} {key}, the local Ray cluster has "
                        f"{float(total.get(key, 0.0)):g}"
                    )
        remote = ray.remote(attempt).options(num_cpus=float(num_cpus), num_gpus=float(num_gpus), max_retries=2)
        job_ref = ray.put(job)
        cwd = os.getcwd()
        pending = {remote.remote(job_ref, task, cwd): task for task in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                task = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as exc:  # the task's worker kept dying, or its node was lost
                    outcome = SceneOutcome(task, "failed", math.nan, _line(exc), traceback.format_exc())
                outcomes.append(outcome)
                say(outcome)
    except BaseException:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        raise
    finally:
        ray_cluster.release()
    return outcomes


def _line(exc: BaseException, limit: int = 400) -> str:
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        text = exc.args[0]
    else:
        text = str(exc) or type(exc).__name__
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
