"""Tests of edopipe.runtime.executors: serial, process pool and Ray give the same results."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edopipe.errors import SimulationError, UsageError
from edopipe.runtime.executors import (
    DependencyFailed,
    ExecutorKind,
    Told,
    WorkerCrashed,
    default_workers,
    run_graph,
    run_tasks,
)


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


def negate(x: int) -> int:
    time.sleep(0.02)
    return -x


def tell_three_times(told: Told) -> int:
    """Tell the driver three numbers while running (the last a large one), then return."""
    x = told.payload
    for k in range(3):
        told.tell((x, k, b"x" * (1 << 18) if k == 2 else b""))  # over a pipe's buffer
        time.sleep(0.01)
    return x


def _check_told(executor: str) -> None:
    heard: list[tuple[int, int]] = []
    for i, result in run_graph(tell_three_times, list(range(6)), executor=executor,
                               workers=2, listen=lambda m: heard.append(m[:2])):  # fmt: skip
        assert result == i
        # every message the task sent before it returned was handled before its result
        assert [k for x, k in heard if x == i] == [0, 1, 2]
    assert sorted(heard) == [(x, k) for x in range(6) for k in range(3)]


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_what_a_task_tells_is_heard_before_its_result(executor: str) -> None:
    _check_told(executor)


@pytest.mark.slow
def test_what_a_ray_task_tells_is_heard_before_its_result(ray_session: None) -> None:
    _check_told("ray")


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_prepared_tasks_are_made_as_they_are_handed_out_a_few_per_worker(executor: str) -> None:
    # What a worker receives is made on the driver only when the task is handed out, so that a
    # task carrying an episode's bytes holds them only while it waits or runs.
    prepared: list[int] = []
    in_flight: list[int] = []
    finished = 0

    def prepare(x: int) -> int:
        prepared.append(x)
        in_flight.append(len(prepared) - finished)
        return 10 * x

    results = []
    for task, result in run_tasks(negate, list(range(12)), executor=executor, workers=2,
                                  prepare=prepare):  # fmt: skip
        finished += 1
        results.append((task, result))
    assert sorted(results) == [(x, -10 * x) for x in range(12)]  # the task, with its result
    assert sorted(prepared) == list(range(12))
    assert max(in_flight) <= (1 if executor == "serial" else 4), in_flight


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
def test_ray_matches_process(ray_session: None) -> None:
    check_squares(collect("ray", 2, list(range(6))))


@pytest.mark.slow
def test_the_ray_executor_starts_ray_and_stops_it_when_none_runs() -> None:
    pytest.importorskip("ray")
    code = (
        "import ray\n"
        "from edopipe.runtime.executors import run_tasks\n"
        "from tests.runtime.test_executors import square\n"
        "got = dict(run_tasks(square, [0, 1, 2], executor='ray', workers=1))\n"
        "print(sorted(got.items()), ray.is_initialized())"
    )
    root = Path(__file__).resolve().parents[2]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    want = sorted((i, square(x)) for i, x in enumerate([0, 1, 2]))
    assert out.stdout.strip().splitlines()[-1] == f"{want} False"


def allocator_tuned(_: int) -> int:
    """How many times this process has tuned its allocator (module level, for pool workers)."""
    from edopipe.runtime.allocator import tune_allocator

    return tune_allocator.cache_info().misses


def test_pool_workers_tune_their_allocator() -> None:
    results = collect("process", 2, [0, 1], fn=allocator_tuned)
    assert results == {0: 1, 1: 1}


# --------------------------------------------------------------------------------------------
# run_graph: tasks that wait for others


def after_its_prerequisite(task: tuple[str, int, int | None]) -> int:
    """Task (folder, index, prerequisite): fail unless the prerequisite has finished, then
    take a while and leave a mark that this one has (module level, for pool workers)."""
    folder, i, before = task
    if before is not None and not Path(folder, f"done-{before}").exists():
        raise SimulationError(f"Task {i} started before task {before} had finished.")
    if i == 4:
        raise SimulationError("Task 4 fails on purpose.")
    time.sleep(0.2 if before is None else 0.05)
    Path(folder, f"done-{i}").touch()
    return i * 10


# 0 <- 1 <- 2 (a chain), 3 (alone), 4 (fails) <- 5 <- 6
AFTER: list[list[int]] = [[], [0], [1], [], [], [4], [5]]


@pytest.mark.parametrize(("executor", "workers"), [("serial", 1), ("process", 2), ("process", 3)])
def test_a_task_starts_after_its_prerequisites_and_not_after_a_failed_one(
    executor: str, workers: int, tmp_path: Path
) -> None:
    tasks = [(str(tmp_path), i, AFTER[i][0] if AFTER[i] else None) for i in range(7)]
    results = list(
        run_graph(after_its_prerequisite, tasks, AFTER, executor=executor, workers=workers)
    )
    assert sorted(i for i, _ in results) == list(range(7))
    got = dict(results)
    assert {i: got[i] for i in (0, 1, 2, 3)} == {0: 0, 1: 10, 2: 20, 3: 30}
    assert isinstance(got[4], SimulationError)
    five, six = got[5], got[6]
    assert isinstance(five, DependencyFailed) and isinstance(six, DependencyFailed)
    assert (five.task, five.prerequisite, six.task, six.prerequisite) == (5, 4, 6, 5)
    assert "Task 6 of 7 was not run: it waits for task 5, which failed." in str(five)
    assert "Task 7 of 7 was not run: it waits for task 6, which was not run." in str(six)
    order = [i for i, _ in results]
    assert order.index(4) < order.index(5) < order.index(6)  # the failure, then what it stops
    assert not (tmp_path / "done-5").exists() and not (tmp_path / "done-6").exists()
    if executor == "serial":
        assert order == list(range(7))  # serially, the given order


def test_a_dependency_failure_survives_pickling() -> None:
    import pickle

    err = pickle.loads(pickle.dumps(DependencyFailed("Task 2 was not run.", 1, 0)))
    assert (str(err), err.task, err.prerequisite) == ("Task 2 was not run.", 1, 0)


def test_bad_prerequisites_are_usage_errors() -> None:
    with pytest.raises(UsageError, match=r"prerequisites form a cycle \(tasks 1, 2\)"):
        list(run_graph(square, [1, 2, 5], [[1], [0], []], executor="serial"))
    with pytest.raises(UsageError, match=r"Task 1 of 2 waits for 0, which is not another task"):
        list(run_graph(square, [1, 2], [[0], []], executor="serial"))
    with pytest.raises(UsageError, match=r"Task 2 of 2 waits for 7"):
        list(run_graph(square, [1, 2], [[], [7]], executor="serial"))
    with pytest.raises(UsageError, match=r"2 tasks but prerequisites for 1"):
        list(run_graph(square, [1, 2], [[]], executor="serial"))


def test_a_crash_in_a_graph_fails_its_task_and_what_waits_for_it() -> None:
    # 2 kills its worker; 3 waits for 2; 4 waits for 1
    results = dict(
        run_graph(
            crash_on_two, [0, 1, 2, 3, 4], [[], [], [], [2], [1]], executor="process", workers=2
        )
    )
    assert isinstance(results[2], WorkerCrashed)
    assert isinstance(results[3], DependencyFailed) and results[3].prerequisite == 2
    assert {x: results[x] for x in (0, 1, 4)} == {0: 100, 1: 101, 4: 104}


@pytest.mark.slow
def test_ray_runs_a_graph_like_the_pool(tmp_path: Path, ray_session: None) -> None:
    tasks = [(str(tmp_path), i, AFTER[i][0] if AFTER[i] else None) for i in range(7)]
    got = dict(run_graph(after_its_prerequisite, tasks, AFTER, executor="ray", workers=2))
    assert {i: got[i] for i in (0, 1, 2, 3)} == {0: 0, 1: 10, 2: 20, 3: 30}
    assert isinstance(got[4], SimulationError)
    assert isinstance(got[5], DependencyFailed) and isinstance(got[6], DependencyFailed)


def sleep_and_tell(path: str) -> int:
    """Write this worker's pid to ``path``, then block (module level, for pool workers)."""
    Path(path).write_text(str(os.getpid()))
    time.sleep(120)
    return 0


_ORPHANS = """
import sys
from edopipe.runtime.executors import run_tasks
from tests.runtime.test_executors import sleep_and_tell
list(run_tasks(sleep_and_tell, [sys.argv[1] + "/0", sys.argv[1] + "/1"], workers=2))
"""


def _children(pid: int) -> set[int]:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_exit_when_their_parent_is_killed(tmp_path: Path) -> None:
    """kill -9 of the pool's owner: the forkserver, the resource tracker and the workers go."""
    import contextlib
    import signal
    import subprocess

    from edopipe.io.atomic import pid_alive

    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, "-c", _ORPHANS, str(tmp_path)], cwd=root)
    left: set[int] = set()
    try:
        deadline = time.monotonic() + 600  # niced on a busy machine, start-up is slow
        while len(list(tmp_path.iterdir())) < 2 or any(
            not p.read_text() for p in tmp_path.iterdir()
        ):
            assert parent.poll() is None and time.monotonic() < deadline, "no workers started"
            time.sleep(0.1)
        workers = {int(p.read_text()) for p in tmp_path.iterdir()}
        helpers = _children(parent.pid)  # the forkserver and the resource tracker
        assert helpers
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        left = workers | helpers
        deadline = time.monotonic() + 20  # seconds, even niced on a busy machine
        while (left := {p for p in left if pid_alive(p)}) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, f"processes outlived their parent: {sorted(left)}"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for pid in left:  # on failure, leave no orphan behind
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
