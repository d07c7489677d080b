"""Shared fixtures: small, real episodes written through the episode store."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

# Under pytest-xdist (`make test` runs one worker per core), each worker and every process it
# starts computes on one thread: two workers with a pool of threads each oversubscribe the
# cores, and OpenMP threads of small ops then wait for each other. Set before torch loads.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

from hypothesis import settings

from edopipe.core.records import EpisodeMeta
from edopipe.core.series import ActionSeries, GraphSeries, PointCloud, TransformSeries, WrenchSeries
from edopipe.io import episodes

# No per-example deadline: hypothesis' deadline is a timing check, and a loaded machine (a CI
# runner, or a job beside the suite) trips it with no bug in the code. Timing claims live in
# benchmarks/, not in tests; every @settings below inherits this profile's other defaults.
settings.register_profile("edopipe", deadline=None)
settings.load_profile("edopipe")


@pytest.fixture(autouse=True, scope="session")
def private_cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """edopipe's machine cache (shard verification markers) in a folder of this test session.

    Worker processes inherit the variable, so no test writes to the user's cache.
    """
    mp = pytest.MonkeyPatch()
    mp.setenv("EDOPIPE_CACHE_DIR", str(tmp_path_factory.mktemp("edopipe-cache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """One intra-op torch thread for a test module (``pytestmark = usefixtures(...)``).

    Their tensors are tiny: one thread is as fast, gives the same numbers every run, and is
    immune to a busy machine, where OpenMP threads of small ops wait for each other (10-100x
    slowdowns seen).
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_meta(sample_id: str = "s001", environment: str = "bandage") -> EpisodeMeta:
    """A typical real-data episode's metadata."""
    return EpisodeMeta(
        sample_id=sample_id,
        source="real",  # type: ignore[arg-type]
        environment=environment,  # type: ignore[arg-type]
        physical={"elastic_stiffness": 12.5},
        textile={"material": "wool", "weave": "knit"},
        seed=7,
        config={"sensor": {"jaw_width": 0.08}},
    )


def write_episode(path: Path, *, clouds: int = 4, points: int = 500, seed: int = 0) -> Path:
    """Write an episode with clouds, two wrenches, graphs, actions and transforms."""
    rng = np.random.default_rng(seed)
    t = np.arange(200, dtype=np.int64) * 1_000_000 + 1_000_000_000
    wrenches = [
        WrenchSeries(s, f"ft_{s}", t, rng.normal(size=(200, 3)), rng.normal(size=(200, 3)))
        for s in ("a", "b")
    ]
    g = GraphSeries(t[:30:3], rng.normal(size=(10, 64, 3)), 8, 8)
    a = ActionSeries("force", t[:30:3], np.linspace(0, 5, 10), np.arange(10), 30, 15.0)
    tf = [
        TransformSeries(
            "world", c, t[:10], rng.normal(size=(10, 3)), np.tile([0, 0, 0, 1.0], (10, 1))
        )
        for c in ("gripper_a", "gripper_b")
    ]
    cl = [
        PointCloud(
            int(t[i * 10]),
            "camera",
            rng.normal(size=(points, 3)),
            {"intensity": rng.random(points)},
        )
        for i in range(clouds)
    ]
    return episodes.write(
        path,
        make_meta(),
        clouds=cl,
        wrenches=wrenches,
        graphs={"/graph": g},
        actions=a,
        transforms=tf,
    )


@pytest.fixture
def episode(tmp_path: Path) -> Path:
    """Path of a freshly written episode."""
    return write_episode(tmp_path / "s001.bandage.mcap")


@pytest.fixture(scope="session")
def sim_episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 simulated samples, each with a pull, lift and bandage episode (read-only)."""
    from tests.datasets.fixtures import write_samples

    d = tmp_path_factory.mktemp("sim") / "episodes"
    write_samples(d, 20)
    return d


@pytest.fixture(scope="session")
def sim_export(sim_episodes: Path) -> Path:
    """The export of ``sim_episodes`` split with seed 0 (read-only), shared by every test
    that only reads an export."""
    from tests.datasets.fixtures import make_export

    return make_export(sim_episodes.parent)


@pytest.fixture(scope="session")
def one_textile(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A sample recording set of one textile (a pull and a bandage rosbag2 recording, 300 cloud
    points, 4 bandage levels) and its manifest (read-only: copy it to change it)."""
    from edopipe.ingest.synthetic import RealSpec, write_real_samples

    root = tmp_path_factory.mktemp("one-textile") / "set"
    spec = RealSpec(textiles=1, points=300, levels=4, level_seconds=0.3, pull_seconds=1.5)
    write_real_samples(root, spec)
    return root


@pytest.fixture(scope="session")
def ray_session() -> Iterator[None]:
    """One local Ray cluster for every test of the ray executor, started once (a start takes
    seconds); the executor finds Ray running and leaves it so. That the executor starts and
    stops Ray itself is tested in a fresh interpreter (tests/runtime/test_executors.py)."""
    import logging

    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        ray.init(
            num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False
        )
    yield
    ray.shutdown()
