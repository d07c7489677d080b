"""The ray executor: edopipe's tasks on a Ray cluster, as a cluster user expects them to run.

- **The cluster.** ``RAY_ADDRESS`` (which the CLI's ``--ray-address`` sets) names a cluster to
  connect to; without it a local Ray with ``workers`` CPUs is started for the tasks and shut
  down after them.
- **Resources.** Each task books its :class:`TaskResources`: ``num_cpus`` (a training run's
  torch threads) and ``num_gpus`` (1 for a CUDA run, so that Ray gives the task a GPU and sets
  its ``CUDA_VISIBLE_DEVICES``). A local Ray that lacks what a task asks for is a usage error
  before anything is sent, not a task that waits for ever.
- **Retries.** A task lost with its worker or node (a preempted node, a killed process) is sent
  again, up to :data:`RETRIES` times: every edopipe task is idempotent, as it returns bytes or
  writes its outputs atomically under names of its own. An exception the task raises is its
  result and is never retried.
- **Logs.** What the workers print reaches the driver when the ``edopipe`` logger shows debug
  messages (``edopipe -v``).
- **Versions.** Every task first checks that its worker runs the driver's edopipe (the same
  source files) and pybullet; a mismatch fails the task with both versions named, so that an
  episode never records the driver's pybullet while a worker's other version made it.

What Ray lacks and this module adds: the version check, the feasibility check of a local
cluster, and the mapping of Ray's errors onto the executors' results (the task's own exception,
or :class:`~edopipe.runtime.graph.WorkerCrashed`).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import math
import os
import platform
from collections.abc import Callable, Generator, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Protocol, TypeVar

from edopipe.errors import EdopipeError, UsageError
from edopipe.runtime.allocator import tune_allocator
from edopipe.runtime.graph import TaskGraph, WorkerCrashed
from edopipe.runtime.inbox import POLL_S, Inbox

T = TypeVar("T")
R = TypeVar("R")

RETRIES = 3
"""How many times Ray sends again a task whose worker or node was lost."""


@dataclass(frozen=True)
class TaskResources:
    """What one task books on a Ray node: ``cpus`` cores and ``gpus`` devices.

    Only the ray executor reads it; the local process pool sizes itself by its workers.
    """

    cpus: float = 1.0
    gpus: float = 0.0

    def __post_init__(self) -> None:
        for name, value in (("cpus", self.cpus), ("gpus", self.gpus)):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise UsageError(f"A task's {name} must be a number, not {value!r}.")
            if not math.isfinite(value) or value < 0:
                raise UsageError(f"A task's {name} must be a finite number >= 0, not {value!r}.")
        if self.cpus <= 0:
            raise UsageError(f"A task needs more than 0 CPUs, not {self.cpus!r}.")


@dataclass(frozen=True)
class NodeVersions:
    """The software a node runs tasks with: edopipe (its version and a hash of its source
    files) and pybullet (None where it is not installed)."""

    edopipe: str
    pybullet: str | None

    def differs(self, driver: NodeVersions) -> bool:
        """Whether this worker cannot run the driver's tasks: another edopipe, or another
        pybullet where both have one (a node without pybullet only trains)."""
        if self.edopipe != driver.edopipe:
            return True
        return None not in (self.pybullet, driver.pybullet) and self.pybullet != driver.pybullet


class VersionMismatch(EdopipeError):
    """A Ray worker runs another edopipe or pybullet than the driver."""


@cache
def node_versions() -> NodeVersions:
    """This process's :class:`NodeVersions` (computed once per process)."""
    import edopipe

    root = Path(edopipe.__file__).parent
    h = hashlib.sha256(b"edopipe-source-v1\0")
    for path in sorted(root.rglob("*")):
        if path.suffix in (".py", ".cpp") and "__pycache__" not in path.parts:
            h.update(path.relative_to(root).as_posix().encode() + b"\0")
            h.update(path.read_bytes() + b"\0")
    try:
        pybullet: str | None = importlib.metadata.version("pybullet")
    except importlib.metadata.PackageNotFoundError:
        pybullet = None
    return NodeVersions(f"{edopipe.__version__}+{h.hexdigest()[:12]}", pybullet)


def call_checked(fn: Callable[[T], R], driver: NodeVersions, task: T) -> R:
    """Run one task in a Ray worker: check the worker's versions against the driver's, tune
    the allocator as in every edopipe process, then call ``fn``."""
    mine = node_versions()
    if mine.differs(driver):
        raise VersionMismatch(
            f"The Ray worker on {platform.node()} runs edopipe {mine.edopipe} with pybullet "
            f"{mine.pybullet or 'not installed'}, but the driver runs edopipe {driver.edopipe} "
            f"with pybullet {driver.pybullet or 'not installed'}; install the driver's edopipe "
            "and pybullet on every node of the cluster, then run again."
        )
    tune_allocator()
    return fn(task)


def init_options(workers: int) -> dict[str, Any]:
    """The keywords of ``ray.init``: connect to ``RAY_ADDRESS``, or start a local Ray with
    ``workers`` CPUs; worker logs reach the driver at debug level (``edopipe -v``)."""
    verbose = logging.getLogger("edopipe").isEnabledFor(logging.DEBUG)
    opts: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": verbose}
    address = os.environ.get("RAY_ADDRESS")
    if address:
        opts["address"] = address
    else:
        opts.update(num_cpus=workers, include_dashboard=False)
    return opts


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise UsageError(
            "The ray executor needs the optional package ray, which is not installed; install "
            "it with `pip install 'edopipe[ray]'`, or use --executor process."
        ) from err
    return ray


def _check_feasible(ray: Any, resources: Sequence[TaskResources], local: bool) -> None:
    """A local Ray (no ``RAY_ADDRESS``) must hold what every task asks for, or the task would
    wait for ever; a cluster may grow, so a warning says what the tasks wait for."""
    have = ray.cluster_resources()
    for kind, key in (("cpus", "CPU"), ("gpus", "GPU")):
        need = max(getattr(r, kind) for r in resources)
        if need <= have.get(key, 0):
            continue
        text = f"A task asks for {need:g} {key}(s), but the Ray cluster has {have.get(key, 0):g}"
        if local:
            fix = (
                "use device = 'cpu' or fewer threads, or connect to a cluster that has them "
                "(--ray-address / RAY_ADDRESS)"
            )
            raise UsageError(f"{text}; {fix}.")
        logging.getLogger(__name__).warning(f"{text}; it waits until a node that has them joins.")


def _connect(ray: Any, workers: int) -> bool:
    """Start a local Ray of ``workers`` CPUs, or connect to ``RAY_ADDRESS``, unless Ray is up;
    whether a local Ray was started here (and is to be shut down by the caller)."""
    if ray.is_initialized():
        return False
    opts = init_options(workers)
    try:
        ray.init(**opts)
    except Exception as err:
        raise UsageError(
            f"Ray could not start or connect ({type(err).__name__}: {err}); check "
            "--ray-address (RAY_ADDRESS), or use --executor process."
        ) from err
    return "address" not in opts


@contextmanager
def ray_session(workers: int) -> Iterator[None]:
    """One Ray for everything inside: a pipeline run whose stages use the ray executor starts
    (or connects to) Ray once, not once per stage, which costs seconds each time."""
    ray = _import_ray()
    started = _connect(ray, workers)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


class Indexed(Protocol):
    """What the runners index tasks in: a list, or the executors' prepared payloads."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Any: ...


def run_ray(
    fn: Callable[[Any], R],
    tasks: Indexed,
    graph: TaskGraph,
    workers: int,
    resources: Sequence[TaskResources],
    *,
    cap: int | None = None,
    inbox: Inbox | None = None,
) -> Generator[tuple[int, R | BaseException], None, None]:
    """Run the tasks of ``graph`` as Ray tasks (see the module docstring); yield results. At
    most ``cap`` tasks are submitted at once (None: every task that may start). ``inbox`` is
    drained while the tasks run and before each result."""
    ray = _import_ray()
    started = _connect(ray, workers)
    try:
        _check_feasible(ray, resources, local=not os.environ.get("RAY_ADDRESS"))
        driver = node_versions()
        remote: Any = ray.remote(call_checked)
        refs: dict[Any, int] = {}

        def fill() -> None:  # Ray queues and places the tasks itself: submit all that may start
            while (cap is None or len(refs) < cap) and (i := graph.pop()) is not None:
                r = resources[i]
                call = remote.options(num_cpus=r.cpus, num_gpus=r.gpus, max_retries=RETRIES)
                refs[call.remote(fn, driver, tasks[i])] = i

        fill()
        while refs:
            wait = {"timeout": POLL_S} if inbox is not None else {}
            done, _ = ray.wait(list(refs), num_returns=1, **wait)
            if inbox is not None:
                inbox.drain()  # before any result: a task's messages come first
            for ref in done:
                i = refs.pop(ref)
                try:
                    result: R | BaseException = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    cause = getattr(err, "cause", None)
                    result = cause if isinstance(cause, BaseException) else err
                except ray.exceptions.RayError as err:
                    result = WorkerCrashed(
                        f"Ray lost task {i + 1} of {len(tasks)} {RETRIES + 1} times "
                        f"({type(err).__name__}: {err}); rerun to retry it."
                    )
                yield from graph.settle(i, result)
            fill()
    finally:
        if started:
            ray.shutdown()
