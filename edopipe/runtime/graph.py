"""Which tasks of a run may start: a task waits for its prerequisites and is not run if one
fails; the errors that stand in for the result of a task that did not run to its end."""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Sequence
from typing import Any

from edopipe.errors import EdopipeError, UsageError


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


class TaskGraph:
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
