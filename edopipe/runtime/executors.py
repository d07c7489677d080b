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
starts a local Ray with ``workers`` CPUs (and shuts it down afterwards) when none is given.
"""

from __future__ import annotations

import ctypes
import heapq
import logging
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
from edopipe.errors import EdopipeError, UsageError, did_you_mean
from edopipe.io.atomic import pid_alive
from edopipe.runtime.allocator import tune_allocator
from edopipe.runtime.bars import bar

T = TypeVar("T")
R = TypeVar("R")


class WorkerCrashed(EdopipeError):
    """A worker process died (a crash in native code, or killed) while running a task."""


class DependencyFailed(EdopipeError):
    """A task of :func:`run_graph` that was not run: a task it waits for failed or was not run.

    ``task`` and ``prerequisite`` are indices into the task list; ``prerequisite`` is the task
    it waits for directly (itself perhaps not run because of another).
    """

    def __init__(self, message: str, task: int, prerequisite: int) -> None:
        super().__init__(message)
        self.task = task
        self.prerequisite = prerequisite

    def __reduce__(self) -> tuple[Any, tuple[str, int, int]]:
        return type(self), (str(self), self.task, self.prerequisite)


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
    fn: Callable[[T], R],
    tasks: Sequence[T],
    *,
    executor: ExecutorKind | str = ExecutorKind.PROCESS,
    workers: int | None = None,
    progress: str | None = None,
) -> Iterator[tuple[T, R | BaseException]]:
    """Run ``fn`` on every task; yield (task, result or exception) as each one finishes."""
    tasks = list(tasks)
    for i, result in run_graph(fn, tasks, executor=executor, workers=workers, progress=progress):
        yield tasks[i], result


def run_graph(
    fn: Callable[[T], R],
    tasks: Sequence[T],
    after: Sequence[Iterable[int]] | None = None,
    *,
    executor: ExecutorKind | str = ExecutorKind.PROCESS,
    workers: int | None = None,
    progress: str | None = None,
) -> Iterator[tuple[int, R | BaseException]]:
    """Run ``fn`` on every task, task ``i`` only after the tasks ``after[i]`` have returned.

    Yields (index, result or exception) as each task finishes. A task whose prerequisite
    raised, or was itself not run, is not run: its result is a :class:`DependencyFailed`,
    yielded right after the failure that caused it. Indices that are out of range, a task that
    waits for itself, or a cycle raise UsageError before anything runs.
    """
    kind = executor_kind(executor)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise UsageError(f"The number of workers must be at least 1, not {workers}.")
    n_workers = workers or default_workers()
    tasks = list(tasks)
    if not tasks:
        return
    graph = _Graph(len(tasks), after, by_depth=kind is not ExecutorKind.SERIAL)
    runner: Generator[tuple[int, R | BaseException], None, None]
    if kind is ExecutorKind.RAY:
        runner = _run_ray(fn, tasks, graph, n_workers)
    elif kind is ExecutorKind.PROCESS:
        n = min(n_workers, len(tasks))
        # Without prerequisites every task is queued at once; with them, only as many as there
        # are workers, so that a task that has just become ready can start before the rest.
        runner = _run_pool(fn, tasks, graph, n, cap=n if graph.has_prerequisites else None)
    else:
        runner = _run_serial(fn, tasks, graph)
    with _progress(progress, len(tasks)) as advance:
        try:
            for item in runner:
                advance()
                yield item
        finally:
            runner.close()


class _Graph:
    """Which tasks may start: each waits for its prerequisites, and is not run if one fails."""

    def __init__(self, n: int, after: Sequence[Iterable[int]] | None, *, by_depth: bool) -> None:
        if after is not None and len(after) != n:
            raise UsageError(f"There are {n} tasks but prerequisites for {len(after)}.")
        parents: list[list[int]] = []
        for i in range(n):
            ps = list(after[i]) if after is not None else []
            for p in ps:
                if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p < n or p == i:
                    raise UsageError(
                        f"Task {i + 1} of {n} waits for {p!r}, which is not another task's index."
                    )
            parents.append(sorted(set(ps)))
        self.n = n
        self.has_prerequisites = any(parents)
        self._children: list[list[int]] = [[] for _ in range(n)]
        for i, ps in enumerate(parents):
            for p in ps:
                self._children[p].append(i)
        # Kahn's algorithm: a topological order, or a cycle.
        waiting = [len(ps) for ps in parents]
        order = [i for i in range(n) if not waiting[i]]
        for i in order:
            for c in self._children[i]:
                waiting[c] -= 1
                if not waiting[c]:
                    order.append(c)
        if len(order) < n:
            cycle = sorted(set(range(n)) - set(order))
            raise UsageError(
                "The tasks' prerequisites form a cycle (tasks "
                + ", ".join(str(i + 1) for i in cycle)
                + ")."
            )
        depth = [0] * n  # the longest chain of tasks that wait for this one
        for i in reversed(order):
            depth[i] = max((depth[c] + 1 for c in self._children[i]), default=0)
        self._key = [(-depth[i] if by_depth else 0, i) for i in range(n)]
        self._waiting = [len(ps) for ps in parents]
        self._resolved = [False] * n
        self._ready = [self._key[i] for i in range(n) if not parents[i]]
        heapq.heapify(self._ready)

    @property
    def ready(self) -> bool:
        """Whether a task may start now."""
        return bool(self._ready)

    def pop(self) -> int | None:
        """The next task to start (the longest chain first, then the lowest index), or None."""
        return heapq.heappop(self._ready)[1] if self._ready else None

    def push(self, i: int) -> None:
        """Put back a task that was taken but did not run (its pool broke)."""
        heapq.heappush(self._ready, self._key[i])

    def settle(self, i: int, result: Any) -> list[tuple[int, Any]]:
        """Record task ``i``'s result; return it and those of the tasks now given up."""
        self._resolved[i] = True
        out: list[tuple[int, Any]] = [(i, result)]
        if not isinstance(result, BaseException):
            for c in self._children[i]:
                self._waiting[c] -= 1
                if not self._waiting[c] and not self._resolved[c]:
                    heapq.heappush(self._ready, self._key[c])
            return out
        k = 0
        while k < len(out):
            j = out[k][0]
            for c in self._children[j]:
                if not self._resolved[c]:
                    self._resolved[c] = True
                    why = "failed" if j == i else "was not run"
                    out.append(
                        (
                            c,
                            DependencyFailed(
                                f"Task {c + 1} of {self.n} was not run: it waits for task "
                                f"{j + 1}, which {why}.",
                                c,
                                j,
                            ),
                        )
                    )
            k += 1
        return out


def _run_serial(
    fn: Callable[[T], R], tasks: list[T], graph: _Graph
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


def _worker_init(owner: int) -> None:
    """Initialise a pool worker: tune the allocator, and exit when the pool's owner dies.

    A worker's parent is the forkserver, not the process that owns the pool, so two watches:
    ``PR_SET_PDEATHSIG`` (Linux) kills the worker when the forkserver goes (which it does when
    its owner dies), and a thread waits for the owner itself to exit (a pidfd, or polling).
    Without them a killed ``edopipe`` leaves its workers, blocked on the task queue, for good.
    """
    tune_allocator()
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


def _call_tuned(fn: Callable[[T], R], task: T) -> R:
    """Run one task in a Ray worker, with the allocator tuned as in every edopipe process."""
    tune_allocator()
    return fn(task)


def _call_marked(fn: Callable[[T], R], marks: str, index: int, task: T) -> R:
    """Run one task in a pool worker, leaving a mark that it started."""
    Path(marks, str(index)).touch()
    return fn(task)


def _pool_round(
    fn: Callable[[T], R],
    tasks: list[T],
    graph: _Graph,
    workers: int,
    marks: str,
    cap: int | None,
    alone: int | None,
) -> Generator[tuple[int, R | BaseException], None, list[int]]:
    """Run ready tasks (or only ``alone``) in one pool, starting each as the graph allows, at
    most ``cap`` at a time; yield results; return the tasks lost to a broken pool."""
    lost: list[int] = []
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=_mp_context(getattr(fn, "__module__", "")),
        initializer=_worker_init,
        initargs=(os.getpid(),),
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
            done, _ = wait(running, return_when=FIRST_COMPLETED)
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
    fn: Callable[[T], R], tasks: list[T], graph: _Graph, workers: int, *, cap: int | None
) -> Generator[tuple[int, R | BaseException], None, None]:
    """Process pool. When a worker dies, the tasks that had started are rerun one at a time,
    each alone in a fresh pool, to find the one that kills it; the others are simply rerun."""
    with tempfile.TemporaryDirectory(prefix="edopipe-pool-") as marks:
        suspects: list[int] = []
        futile = 0  # consecutive broken pools in which no task had even started
        while graph.ready or suspects:
            alone = None if graph.ready else suspects.pop(0)
            lost = yield from _pool_round(
                fn, tasks, graph, 1 if alone is not None else workers, marks, cap, alone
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


def _run_ray(
    fn: Callable[[T], R], tasks: list[T], graph: _Graph, workers: int
) -> Generator[tuple[int, R | BaseException], None, None]:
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
        refs: dict[Any, int] = {}

        def fill() -> None:  # Ray queues and places the tasks itself: submit all that may start
            while (i := graph.pop()) is not None:
                refs[remote.remote(fn, tasks[i])] = i

        fill()
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                i = refs.pop(ref)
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
                yield from graph.settle(i, result)
            fill()
    finally:
        if started:
            ray.shutdown()
