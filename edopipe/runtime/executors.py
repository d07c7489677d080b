"""Run independent tasks serially, in a local process pool, or as Ray tasks.

:func:`run_tasks` yields ``(task, result)`` pairs in completion order, where ``result`` is the
function's return value or the exception it raised; one failing task never stops the others.
Tasks and results must be picklable and the function importable (a module-level function):
the process pool starts its workers with ``forkserver`` (``spawn`` where that is missing), so
each worker is a fresh interpreter with its own pybullet. A task's result depends only on the
task, never on the executor or the worker count. Workers exit when the process that owns the
pool dies, even by ``kill -9`` (see :func:`_worker_init`), and so do the forkserver and the
resource tracker.

:func:`run_graph` does the same for tasks that wait for others (a training run that starts
from another run's weights): a task starts once every task it waits for has returned, and a
task whose prerequisite failed, or was itself not run, is not run; its result is a
:class:`DependencyFailed` naming the prerequisite. The pool and Ray start the tasks with the
longest chain of dependants first; serially, tasks run in their given order.

Ray is optional: ``executor="ray"`` connects to the cluster named by ``RAY_ADDRESS``, or
starts a local Ray with ``workers`` CPUs (and shuts it down afterwards) when none is given;
each task books its :class:`~edopipe.runtime.raytasks.TaskResources` there, and is retried when
its worker is lost (:mod:`edopipe.runtime.raytasks`).

``prepare`` turns a task into what its worker receives, on the driver, just before the task is
handed out: a task that carries its inputs' bytes to a worker that shares no disk with the
driver (extract-graphs, smooth-forces) reads them only then, and at most ``PREPARED_IN_FLIGHT``
times the workers' count of prepared tasks wait or run at once, which bounds the driver's memory.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import select
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from edopipe.core.choices import ExecutorKind
from edopipe.errors import UsageError, did_you_mean
from edopipe.io.atomic import pid_alive
from edopipe.runtime.allocator import tune_allocator
from edopipe.runtime.bars import bar
from edopipe.runtime.graph import DependencyFailed, TaskGraph, WorkerCrashed
from edopipe.runtime.inbox import (
    POLL_S,
    Inbox,
    LocalInbox,
    PoolInbox,
    RayInbox,
    Told,
    keep_pool_queue,
)
from edopipe.runtime.raytasks import TaskResources, run_ray

__all__ = [
    "DependencyFailed",
    "ExecutorKind",
    "TaskResources",
    "Told",
    "WorkerCrashed",
    "default_workers",
    "executor_kind",
    "run_graph",
    "run_tasks",
]

T = TypeVar("T")
R = TypeVar("R")
PREPARED_IN_FLIGHT = 2  # prepared tasks handed out at once, per worker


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
        names = [k.value for k in ExecutorKind]
        raise UsageError(
            f"Unknown executor {executor!r}; use one of: {', '.join(names)}."
            f"{did_you_mean(executor, names)}"
        ) from None


@contextmanager
def _progress(description: str | None, total: int) -> Iterator[Callable[[], None]]:
    """A rich progress bar with count, elapsed time and ETA; yields the advance callback."""
    if description is None:
        yield lambda: None
        return
    progress = bar(description)
    with progress:
        task_id = progress.add_task("", total=total)
        yield lambda: progress.advance(task_id)


def run_tasks(
    fn: Callable[[Any], R],
    tasks: Sequence[T],
    *,
    executor: ExecutorKind | str = ExecutorKind.PROCESS,
    workers: int | None = None,
    progress: str | None = None,
    resources: TaskResources | Sequence[TaskResources] = TaskResources(),
    prepare: Callable[[T], Any] | None = None,
) -> Iterator[tuple[T, R | BaseException]]:
    """Run ``fn`` on every task (on ``prepare(task)`` when given); yield (task, result or
    exception) as each one finishes."""
    tasks = list(tasks)
    for i, result in run_graph(
        fn,
        tasks,
        executor=executor,
        workers=workers,
        progress=progress,
        resources=resources,
        prepare=prepare,
    ):
        yield tasks[i], result


def run_graph(
    fn: Callable[[Any], R],
    tasks: Sequence[T],
    after: Sequence[Iterable[int]] | None = None,
    *,
    executor: ExecutorKind | str = ExecutorKind.PROCESS,
    workers: int | None = None,
    progress: str | None = None,
    resources: TaskResources | Sequence[TaskResources] = TaskResources(),
    prepare: Callable[[T], Any] | None = None,
    listen: Callable[[Any], None] | None = None,
) -> Iterator[tuple[int, R | BaseException]]:
    """Run ``fn`` on every task, task ``i`` only after the tasks ``after[i]`` have returned.

    Yields (index, result or exception) as each task finishes. A task whose prerequisite
    raised, or was itself not run, is not run: its result is a :class:`DependencyFailed`,
    yielded right after the failure that caused it. Indices that are out of range, a task that
    waits for itself, or a cycle raise UsageError before anything runs. ``resources`` is what
    each task (one record for all, or one per task) books on a Ray node. With ``prepare``, a
    worker receives ``prepare(task)``, made on the driver when the task is handed out. With
    ``listen``, a worker receives a :class:`~edopipe.runtime.inbox.Told` (the payload and a
    ``tell`` to call with picklable messages), and ``listen`` is called in this thread with
    each message, every message of a task before its result is yielded
    (:mod:`edopipe.runtime.inbox`).
    """
    kind = executor_kind(executor)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise UsageError(f"The number of workers must be at least 1, not {workers}.")
    n_workers = workers or default_workers()
    tasks = list(tasks)
    if not tasks:
        return
    graph = TaskGraph(len(tasks), after, by_depth=kind is not ExecutorKind.SERIAL)
    runner: Generator[tuple[int, R | BaseException], None, None]
    inbox = _inbox(kind, listen, getattr(fn, "__module__", ""))
    payload = _Payloads(tasks, prepare, inbox)
    if kind is ExecutorKind.RAY:
        each = [resources] * len(tasks) if isinstance(resources, TaskResources) else resources
        if len(each) != len(tasks):
            raise UsageError(f"There are {len(tasks)} tasks but resources for {len(each)}.")
        cap = PREPARED_IN_FLIGHT * n_workers if prepare is not None else None
        runner = run_ray(fn, payload, graph, n_workers, list(each), cap=cap, inbox=inbox)
    elif kind is ExecutorKind.PROCESS:
        n = min(n_workers, len(tasks))
        # Without prerequisites every task is queued at once; with them, only as many as there
        # are workers, so that a task that has just become ready can start before the rest;
        # prepared tasks, a few per worker.
        cap = n if graph.has_prerequisites else None
        if prepare is not None:
            cap = PREPARED_IN_FLIGHT * n
        runner = _run_pool(fn, payload, graph, n, cap=cap, inbox=inbox)
    else:
        runner = _run_serial(fn, payload, graph)
    with _progress(progress, len(tasks)) as advance:
        try:
            for item in runner:
                advance()
                yield item
        finally:
            runner.close()
            if inbox is not None:
                inbox.close()


def _inbox(kind: ExecutorKind, listen: Callable[[Any], None] | None, module: str) -> Inbox | None:
    """The inbox of the executor, when the driver listens to its tasks."""
    if listen is None:
        return None
    if kind is ExecutorKind.RAY:
        return RayInbox(listen)
    if kind is ExecutorKind.PROCESS:
        return PoolInbox(listen, _mp_context(module))
    return LocalInbox(listen)


class _Payloads:
    """What the workers receive for task ``i``: the task, or ``prepare(task)`` made only when
    it is asked for (as the task is handed out), never kept; with an inbox, wrapped in a
    :class:`Told`."""

    def __init__(
        self, tasks: list[Any], prepare: Callable[[Any], Any] | None, inbox: Inbox | None = None
    ) -> None:
        self._tasks, self._prepare, self.inbox = tasks, prepare, inbox

    def __len__(self) -> int:
        return len(self._tasks)

    def __getitem__(self, i: int) -> Any:
        task = self._tasks[i]
        payload = task if self._prepare is None else self._prepare(task)
        return payload if self.inbox is None else Told(payload, self.inbox.tell())


def _run_serial(
    fn: Callable[[T], R], tasks: _Payloads, graph: TaskGraph
) -> Generator[tuple[int, R | BaseException], None, None]:
    while (i := graph.pop()) is not None:
        try:
            result: R | BaseException = fn(tasks[i])
        except Exception as err:
            result = err
        yield from graph.settle(i, result)


def _mp_context(preload: str) -> Any:
    """forkserver (preloading the task's module, so workers start warm), else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        if preload and preload != "__main__":
            ctx.set_forkserver_preload([preload])  # ignored once the server runs
        return ctx
    return multiprocessing.get_context("spawn")


_PR_SET_PDEATHSIG = 1


def _worker_init(owner: int, queue: Any = None) -> None:
    """Initialise a pool worker: tune the allocator, and exit when the pool's owner dies.

    A worker's parent is the forkserver, not the process that owns the pool, so two watches:
    ``PR_SET_PDEATHSIG`` (Linux) kills the worker when the forkserver goes (which it does when
    its owner dies), and a thread waits for the owner itself to exit (a pidfd, or polling).
    Without them a killed ``edopipe`` leaves its workers, blocked on the task queue, for good.
    """
    tune_allocator()
    if queue is not None:
        keep_pool_queue(queue)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the thread suffices
            pass
    threading.Thread(
        target=_exit_with, args=(owner,), name="edopipe-owner-watch", daemon=True
    ).start()


def _exit_with(owner: int) -> None:
    """Block until process ``owner`` exits, then end this process at once."""
    try:
        fd = os.pidfd_open(owner)
    except (AttributeError, OSError):  # gone already, or no pidfd: poll
        while pid_alive(owner):
            time.sleep(0.5)
    else:
        select.select([fd], [], [])  # a pidfd turns readable when its process exits
    os._exit(1)


def _call_marked(fn: Callable[[T], R], marks: str, index: int, task: T) -> R:
    """Run one task in a pool worker, leaving a mark that it started."""
    Path(marks, str(index)).touch()
    return fn(task)


def _pool_round(
    fn: Callable[[T], R],
    tasks: _Payloads,
    graph: TaskGraph,
    workers: int,
    marks: str,
    cap: int | None,
    alone: int | None,
    inbox: Inbox | None = None,
) -> Generator[tuple[int, R | BaseException], None, list[int]]:
    """Run ready tasks (or only ``alone``) in one pool, starting each as the graph allows, at
    most ``cap`` at a time; yield results; return the tasks lost to a broken pool."""
    lost: list[int] = []
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=_mp_context(getattr(fn, "__module__", "")),
        initializer=_worker_init,
        initargs=(os.getpid(), inbox.queue if isinstance(inbox, PoolInbox) else None),
    )
    running: dict[Future[R], int] = {}
    broken = False

    def submit(i: int) -> None:
        nonlocal broken
        try:
            running[pool.submit(_call_marked, fn, marks, i, tasks[i])] = i
        except BrokenProcessPool:
            broken = True
            lost.append(i)

    def fill() -> None:
        while not broken and (cap is None or len(running) < cap):
            i = graph.pop()
            if i is None:
                return
            submit(i)

    try:
        if alone is not None:
            submit(alone)
        else:
            fill()
        while running:
            done, _ = wait(running, POLL_S if inbox else None, return_when=FIRST_COMPLETED)
            if inbox is not None:
                inbox.drain()  # before any result: a task's messages come first
            for fut in sorted(done, key=running.__getitem__):
                i = running.pop(fut)
                try:
                    result: R | BaseException = fut.result()
                except BrokenProcessPool:
                    broken = True
                    lost.append(i)
                    continue
                except Exception as err:
                    result = err
                yield from graph.settle(i, result)
            if alone is None:
                fill()
    finally:
        for fut in running:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
    return sorted(lost)


def _run_pool(
    fn: Callable[[T], R],
    tasks: _Payloads,
    graph: TaskGraph,
    workers: int,
    *,
    cap: int | None,
    inbox: Inbox | None = None,
) -> Generator[tuple[int, R | BaseException], None, None]:
    """Process pool. When a worker dies, the tasks that had started are rerun one at a time,
    each alone in a fresh pool, to find the one that kills it; the others are simply rerun."""
    with tempfile.TemporaryDirectory(prefix="edopipe-pool-") as marks:
        suspects: list[int] = []
        futile = 0  # consecutive broken pools in which no task had even started
        while graph.ready or suspects:
            alone = None if graph.ready else suspects.pop(0)
            lost = yield from _pool_round(
                fn, tasks, graph, 1 if alone is not None else workers, marks, cap, alone, inbox
            )
            if not lost:
                futile = 0
                continue
            started = {int(m.name) for m in Path(marks).iterdir()}
            for i in lost:
                Path(marks, str(i)).unlink(missing_ok=True)
            futile = 0 if started & set(lost) else futile + 1
            for i in lost:
                if alone is not None or futile >= 2:
                    why = (
                        "the worker process died while running it alone"
                        if alone is not None
                        else "the worker processes die before running any task"
                    )
                    yield from graph.settle(
                        i,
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
                    graph.push(i)
