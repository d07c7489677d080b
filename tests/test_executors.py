"""Tests of edopipe.executors: serial, process pool and Ray give the same results."""

from __future__ import annotations

import os
import sys
import time

import pytest

from edopipe.errors import SimulationError, UsageError
from edopipe.executors import ExecutorKind, WorkerCrashed, default_workers, run_tasks


def square(x: int) -> int:
    """Square, or fail for 3 (module level, so pool workers can import it)."""
    if x == 3:
        raise SimulationError("Task 3 is unstable on purpose.")
    return x * x


def crash_on_two(x: int) -> int:
    """Kill the worker process outright for task 2."""
    if x == 2:
        os._exit(17)
    time.sleep(0.05)
    return x + 100


def collect(executor: str, workers: int, tasks: list[int], fn=square) -> dict[int, object]:
    return dict(run_tasks(fn, tasks, executor=executor, workers=workers))


def check_squares(results: dict[int, object]) -> None:
    assert set(results) == set(range(6))
    for x, r in results.items():
        if x == 3:
            assert isinstance(r, SimulationError)
            assert "unstable on purpose" in str(r)
        else:
            assert r == x * x


def test_serial_returns_errors_and_keeps_going() -> None:
    results = list(run_tasks(square, list(range(6)), executor="serial"))
    assert [t for t, _ in results] == list(range(6))  # serial keeps task order
    check_squares(dict(results))


@pytest.mark.parametrize("workers", [1, 2])
def test_process_pool_matches_serial(workers: int) -> None:
    check_squares(collect("process", workers, list(range(6))))


def test_empty_task_list_yields_nothing() -> None:
    assert list(run_tasks(square, [], executor="process")) == []


def test_unknown_executor_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match=r"Unknown executor 'dask'; use one of: serial, process"):
        list(run_tasks(square, [1], executor="dask"))


def test_bad_worker_count_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match=r"number of workers must be at least 1, not 0"):
        list(run_tasks(square, [1], executor="process", workers=0))


def test_default_workers_is_positive() -> None:
    assert default_workers() >= 1


def test_missing_ray_is_a_usage_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(UsageError, match=r"ray executor needs the optional package ray"):
        list(run_tasks(square, [1], executor=ExecutorKind.RAY))


def test_progress_bar_counts_to_the_end(capsys: pytest.CaptureFixture[str]) -> None:
    out = list(run_tasks(square, [0, 1, 2], executor="serial", progress="squaring"))
    assert len(out) == 3
    err = capsys.readouterr().err
    assert "squaring" in err and "3/3" in err


def test_a_crashing_worker_fails_only_its_task() -> None:
    results = collect("process", 2, [0, 1, 2, 3, 4], fn=crash_on_two)
    assert set(results) == {0, 1, 2, 3, 4}
    assert isinstance(results[2], WorkerCrashed)
    assert "died while running it alone" in str(results[2])
    assert {x: results[x] for x in (0, 1, 3, 4)} == {0: 100, 1: 101, 3: 103, 4: 104}


@pytest.mark.slow
def test_ray_matches_process() -> None:
    pytest.importorskip("ray")
    check_squares(collect("ray", 2, list(range(6))))


def allocator_tuned(_: int) -> int:
    """How many times this process has tuned its allocator (module level, for pool workers)."""
    from edopipe.runtime import tune_allocator

    return tune_allocator.cache_info().misses


def test_pool_workers_tune_their_allocator() -> None:
    results = collect("process", 2, [0, 1], fn=allocator_tuned)
    assert results == {0: 1, 1: 1}
