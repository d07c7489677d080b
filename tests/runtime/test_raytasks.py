"""The ray executor as a cluster user expects it: resources booked per task, retries of a lost
worker, worker logs at -v, the cluster address, and the workers' versions checked."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

from edopipe.errors import UsageError
from edopipe.runtime import raytasks
from edopipe.runtime.executors import run_tasks
from edopipe.runtime.raytasks import (
    NodeVersions,
    TaskResources,
    VersionMismatch,
    call_checked,
    init_options,
    node_versions,
)


def assigned(_: int) -> dict[str, float]:
    """What Ray gave this task (a module-level function: Ray workers import it)."""
    import ray

    return dict(ray.get_runtime_context().get_assigned_resources())


def dies_once(marker: str) -> str:
    """Kill this worker the first time (as a preempted node would); succeed when retried."""
    path = Path(marker)
    if not path.exists():
        path.touch()
        os._exit(1)
    return "done on retry"


def double(x: int) -> int:
    return 2 * x


@pytest.mark.parametrize(
    ("cpus", "gpus", "message"),
    [
        (-1, 0, r"cpus must be a finite number >= 0, not -1"),
        (float("nan"), 0, r"cpus must be a finite number >= 0, not nan"),
        (1, True, r"gpus must be a number, not True"),
        (1, "1", r"gpus must be a number, not '1'"),
        (0, 1, r"A task needs more than 0 CPUs, not 0"),
    ],
)
def test_bad_task_resources_are_usage_errors(cpus: object, gpus: object, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        TaskResources(cpus=cpus, gpus=gpus)  # type: ignore[arg-type]


def test_the_node_versions_name_edopipe_s_source_and_pybullet() -> None:
    import importlib.metadata

    import edopipe

    mine = node_versions()
    assert mine.edopipe.startswith(f"{edopipe.__version__}+") and len(mine.edopipe) > 13
    assert mine.pybullet == importlib.metadata.version("pybullet")
    assert not mine.differs(mine)
    assert NodeVersions(mine.edopipe, None).differs(mine) is False  # a training-only node
    assert NodeVersions(mine.edopipe, "0.0.1").differs(mine)
    assert NodeVersions("0+other", mine.pybullet).differs(mine)


def test_a_worker_with_other_versions_fails_naming_both() -> None:
    mine = node_versions()
    driver = NodeVersions("9.9+0123456789ab", "0.0.1")
    with pytest.raises(VersionMismatch, match=r"runs edopipe .* with pybullet") as err:
        call_checked(double, driver, 4)
    text = str(err.value)
    assert mine.edopipe in text and "9.9+0123456789ab" in text and "0.0.1" in text
    assert "install the driver's edopipe and pybullet on every node" in text
    assert call_checked(double, mine, 4) == 8


def test_ray_init_connects_to_the_address_and_shows_worker_logs_at_debug(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    logger = logging.getLogger("edopipe")
    before = logger.level
    try:
        logger.setLevel(logging.INFO)
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        local = init_options(3)
        monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
        logger.setLevel(logging.DEBUG)  # edopipe -v
        remote = init_options(3)
    finally:
        logger.setLevel(before)
    assert local["num_cpus"] == 3 and "address" not in local and local["log_to_driver"] is False
    assert remote["address"] == "ray://head:10001" and "num_cpus" not in remote
    assert remote["log_to_driver"] is True


def test_the_cli_s_ray_address_sets_ray_s_own_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from edopipe.cli.app import main

    monkeypatch.setenv("RAY_ADDRESS", "")  # put back as it was after the test
    monkeypatch.chdir(tmp_path)
    # A dry run touches no cluster: the option only names it.
    assert main(["run", "sim-quick", "--dry-run", "--ray-address", "head:6379"]) == 0
    assert os.environ["RAY_ADDRESS"] == "head:6379"


@pytest.mark.slow
def test_each_task_books_its_resources_on_ray(ray_session: None) -> None:
    got = dict(
        run_tasks(
            assigned,
            [0, 1],
            executor="ray",
            resources=[TaskResources(cpus=2), TaskResources(cpus=1)],
        )
    )
    assert got[0]["CPU"] == 2 and got[1]["CPU"] == 1 and "GPU" not in got[0]


@pytest.mark.slow
def test_a_gpu_task_on_a_local_ray_without_gpus_is_refused(
    ray_session: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with pytest.raises(UsageError, match=r"asks for 1 GPU\(s\), but the Ray cluster has 0"):
        list(run_tasks(double, [1], executor="ray", resources=TaskResources(gpus=1)))


@pytest.mark.slow
def test_a_task_whose_worker_dies_is_retried(tmp_path: Path, ray_session: None) -> None:
    got = dict(run_tasks(dies_once, [str(tmp_path / "died")], executor="ray"))
    assert list(got.values()) == ["done on retry"]


@pytest.mark.slow
def test_workers_check_their_versions_against_the_driver_s(
    ray_session: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = NodeVersions("0.0+000000000000", "0.0.0")
    monkeypatch.setattr(raytasks, "node_versions", lambda: fake)  # the driver's, not the workers'
    got = dict(run_tasks(double, [1, 2], executor="ray"))
    for result in got.values():
        assert isinstance(result, VersionMismatch), result
        assert "0.0+000000000000" in str(result) and "pybullet 0.0.0" in str(result)
