"""A real-style episode for the read benchmarks: 30 clouds of 300k points, two 1 kHz wrenches
and a 1 kHz tf over one second (108 MB). It uses whichever ``edopipe`` is first on
``sys.path``, so a workload script can write it with the tree it measures."""

from __future__ import annotations

from pathlib import Path


def write_cloud_episode(path: Path) -> Path:
    """Write the episode to ``path`` (seed 0) and return the path."""
    import numpy as np

    from edopipe.core.records import EpisodeMeta
    from edopipe.core.series import PointCloud, TransformSeries, WrenchSeries
    from edopipe.io import episodes

    rng = np.random.default_rng(0)
    t = np.arange(1000, dtype=np.int64) * 1_000_000 + 1
    episodes.write(
        path,
        EpisodeMeta("real1", "real", "bandage"),  # type: ignore[arg-type]
        clouds=[
            PointCloud(int(t[i * 33]), "camera", rng.normal(size=(300_000, 3)), {})
            for i in range(30)
        ],
        wrenches=[
            WrenchSeries(s, "ft", t, rng.normal(size=(1000, 3)), rng.normal(size=(1000, 3)))
            for s in ("a", "b")
        ],
        transforms=[
            TransformSeries("world", "g", t, rng.normal(size=(1000, 3)), rng.normal(size=(1000, 4)))
        ],
    )
    return path
