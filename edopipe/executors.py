"""Run independent tasks serially, in a local process pool, or as Ray tasks.

:func:`run_tasks` yields ``(task, result)`` pairs in completion order, where ``result`` is the
function's return value or the exception it raised; one failing task never stops the others.
Tasks and results must be picklable and the function importable (a module-level function):
the process pool starts its workers with ``forkserver`` (``spawn`` where that is missing), so
each worker is a fresh interpreter with its own pybullet. A task's result depends only on the
task, never on the executor or the worker count.

Ray is optional: ``executor="ray"`` connects to the cluster named by ``RAY_ADDRESS``, or
starts a local Ray with ``workers`` CPUs (and shuts it down afterwards) when none is given.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import tempfile
from collections.abc import Callable, Generator, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Any, TypeVar

from edopipe.errors import EdopipeError, UsageError
from edopipe.runtime import tune_allocator

T = TypeVar("T")
R = TypeVar("R")


class ExecutorKind(StrEnum):
    """Where tasks run."""

    SERIAL = "serial"
    PROCESS = "process"
    RAY = "ray"


class WorkerCrashed(EdopipeError):
    """A worker process died (a crash in native code, or killed) while running a task."""


def default_workers() -> int:
    """Number of CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def executor_kind(executor: ExecutorKind | str) -> ExecutorKind:
    """Parse an executor name; raise UsageError naming the choices."""
    try:
        return ExecutorKind(executor)
    except ValueError:
        names = ", ".join(k.value for k in ExecutorKind)
        raise UsageError(f"Unknown executor {executor!r}; use one of: {names}.") from None


@contextmanager
def _progress(description: str | None, total: int) -> Iterator[Callable[[], None]]:
    """A rich progress bar with count, elapsed time and ETA; yields the advance callback."""
    if description is None:
        yield lambda: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    progress = Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("elapsed"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
    )
    with progress:
        task_id = progress.add_task(description, total=total)
        yield lambda: progress.advance(task_id)


def run_tasks(
    fn: Callable[[T], R],
    tasks: Sequence[T],
    *,
    executor: ExecutorKind | str = ExecutorKind.PROCESS,
    workers: int | None = None,
    progress: str | None = None,
) -> Iterator[tuple[T, R | BaseException]]:
    """Run ``fn`` on every task; yield (task, result or exception) as each one finishes."""
    kind = executor_kind(executor)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise UsageError(f"The number of workers must be at least 1, not {workers}.")
    n_workers = workers or default_workers()
    tasks = list(tasks)
    if not tasks:
        return
    if kind is ExecutorKind.RAY:
        runner = _run_ray(fn, tasks, n_workers)
    elif kind is ExecutorKind.PROCESS:
        runner = _run_pool(fn, tasks, min(n_workers, len(tasks)))
    else:
        runner = _run_serial(fn, tasks)
    with _progress(progress, len(tasks)) as advance:
        try:
            for item in runner:
                advance()
                yield item
        finally:
            runner.close()


def _run_serial(
    fn: Callable[[T], R], tasks: list[T]
) -> Generator[tuple[T, R | BaseException], None, None]:
    for task in tasks:
        try:
            result: R | BaseException = fn(task)
        except Exception as err:
            result = err
        yield task, result


def _mp_context(preload: str) -> Any:
    """forkserver (preloading the task's module, so workers start warm), else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        if preload and preload != "__main__":
            ctx.set_forkserver_preload([preload])  # ignored once the server runs
        return ctx
    return multiprocessing.get_context("spawn")


def _call_tuned(fn: Callable[[T], R], task: T) -> R:
    """Run one task in a Ray worker, with the allocator tuned as in every edopipe process."""
    tune_allocator()
    return fn(task)


def _call_marked(fn: Callable[[T], R], marks: str, index: int, task: T) -> R:
    """Run one task in a pool worker, leaving a mark that it started."""
    Path(marks, str(index)).touch()
    return fn(task)


def _pool_round(
    fn: Callable[[T], R], tasks: list[T], batch: list[int], workers: int, marks: str
) -> Generator[tuple[T, R | BaseException], None, list[int]]:
    """Run ``batch`` in one pool; yield results; return the tasks lost to a broken pool."""
    lost: list[int] = []
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=_mp_context(getattr(fn, "__module__", "")),
        initializer=tune_allocator,
    )
    futures: dict[Future[R], int] = {}
    try:
        futures = {pool.submit(_call_marked, fn, marks, i, tasks[i]): i for i in batch}
        todo = set(futures)
        while todo:
            done, todo = wait(todo, return_when=FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: futures[f]):
                i = futures[fut]
                try:
                    result: R | BaseException = fut.result()
                except BrokenProcessPool:
                    lost.append(i)
                    continue
                except Exception as err:
                    result = err
                yield tasks[i], result
    finally:
        for fut in futures:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
    return sorted(lost)


def _run_pool(
    fn: Callable[[T], R], tasks: list[T], workers: int
) -> Generator[tuple[T, R | BaseException], None, None]:
    """Process pool. When a worker dies, the tasks that had started are rerun one at a time,
    each alone in a fresh pool, to find the one that kills it; the others are simply rerun."""
    with tempfile.TemporaryDirectory(prefix="edopipe-pool-") as marks:
        queue = list(range(len(tasks)))
        suspects: list[int] = []
        futile = 0  # consecutive broken pools in which no task had even started
        while queue or suspects:
            alone = not queue
            batch = [suspects.pop(0)] if alone else queue
            queue = []
            lost = yield from _pool_round(fn, tasks, batch, 1 if alone else workers, marks)
            if not lost:
                futile = 0
                continue
            started = {int(m.name) for m in Path(marks).iterdir()}
            for i in lost:
                Path(marks, str(i)).unlink(missing_ok=True)
            futile = 0 if started & set(lost) else futile + 1
            for i in lost:
                if alone or futile >= 2:
                    why = (
                        "the worker process died while running it alone"
                        if alone
                        else "the worker processes die before running any task"
                    )
                    yield (
                        tasks[i],
                        WorkerCrashed(
                            f"Task {i + 1} of {len(tasks)} failed: {why} (a crash in native "
                            "code, a kill, or a main script without `if __name__ == "
                            "'__main__':`, which workers re-import). Rerun to retry it, or use "
                            "--executor serial to see the cause."
                        ),
                    )
                elif i in started:
                    suspects.append(i)
                else:
                    queue.append(i)


def _run_ray(
    fn: Callable[[T], R], tasks: list[T], workers: int
) -> Generator[tuple[T, R | BaseException], None, None]:
    try:
        import ray
    except ImportError as err:
        raise UsageError(
            "The ray executor needs the optional package ray, which is not installed; install "
            "it with `pip install 'edopipe[ray]'`, or use --executor process."
        ) from err
    started = False
    if not ray.is_initialized():
        try:
            if os.environ.get("RAY_ADDRESS"):
                ray.init(logging_level=logging.WARNING, log_to_driver=False)
            else:
                ray.init(
                    num_cpus=workers,
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                    log_to_driver=False,
                )
                started = True
        except Exception as err:
            raise UsageError(
                f"Ray could not start or connect ({type(err).__name__}: {err}); check "
                "RAY_ADDRESS, or use --executor process."
            ) from err
    try:
        remote: Any = ray.remote(num_cpus=1, max_retries=0)(_call_tuned)
        refs = {remote.remote(fn, task): i for i, task in enumerate(tasks)}
        todo = list(refs)
        while todo:
            done, todo = ray.wait(todo, num_returns=1)
            for ref in done:
                i = refs[ref]
                try:
                    result: R | BaseException = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    cause = getattr(err, "cause", None)
                    result = cause if isinstance(cause, BaseException) else err
                except ray.exceptions.RayError as err:
                    result = WorkerCrashed(
                        f"Ray lost task {i + 1} of {len(tasks)} ({type(err).__name__}: {err}); "
                        "rerun to retry it."
                    )
                yield tasks[i], result
    finally:
        if started:
            ray.shutdown()
