"""One tree's side of ``bench_store``: run in a subprocess whose ``sys.path`` starts at a tree.

Usage: ``python store_workload.py TREE GRID CLOUD_EPISODE WORK_DIR OUT.json``. Runs
`sim-paper-subset`'s stages up to export (simulate, extract-graphs, smooth-forces, split,
export) on ``GRID`` with one worker, then reads light channels and whole episodes (its own sim
episodes, and ``CLOUD_EPISODE``, written once by the working tree), and writes the timings as
JSON. It uses only what both the old and the new episode store offer.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def _timed(fn: object) -> float:
    t0 = time.perf_counter()
    fn()  # type: ignore[operator]
    return time.perf_counter() - t0


def main(tree: str, grid: str, cloud: str, work: str, out: str) -> None:
    sys.path.insert(0, tree)

    import edopipe
    from edopipe.datasets import export, split

    try:
        from edopipe.io import episodes
        from edopipe.preprocess.params import ExtractParams, SmoothParams
        from edopipe.preprocess.run import run_stage
        from edopipe.runtime.allocator import tune_allocator
        from edopipe.sim.run import simulate
    except ImportError:  # a tree from before the packages were laid out as the pipeline
        from edopipe.process import (  # type: ignore[no-redef]
            ExtractParams,
            SmoothParams,
            run_stage,
        )
        from edopipe.simulate import simulate  # type: ignore[no-redef]

        from edopipe import episodes  # type: ignore[no-redef]
        from edopipe.runtime import tune_allocator  # type: ignore[no-redef]

    assert Path(edopipe.__file__).resolve().is_relative_to(Path(tree).resolve()), edopipe.__file__
    tune_allocator()
    root = Path(work)
    sim, graphs, smooth = root / "sim", root / "graphs", root / "smooth"
    times: dict[str, float] = {}
    envs = ["pull", "lift", "bandage"]
    times["simulate"] = _timed(
        lambda: simulate(envs, grid, sim, workers=1, executor="serial", progress=False)
    )
    n = len(list(sim.glob("*.mcap")))
    times["extract-graphs"] = _timed(
        lambda: run_stage("extract-graphs", [sim], graphs, ExtractParams(), executor="serial")
    )
    times["smooth-forces"] = _timed(
        lambda: run_stage("smooth-forces", [graphs], smooth, SmoothParams(), executor="serial")
    )
    times["split"] = _timed(
        lambda: split([smooth], root / "split.json", ratios=[0.6, 0.2, 0.2], stratify=True)
    )
    times["export"] = _timed(
        lambda: export(
            [smooth],
            root / "split.json",
            root / "export",
            interaction_envs=("lift", "bandage"),
        )
    )

    def light(paths: list[Path]) -> None:
        for p in paths:
            with episodes.open(p) as ep:
                ep.wrenches()
                ep.transforms()
                ep.actions()

    def whole(paths: list[Path]) -> None:
        for p in paths:
            with episodes.open(p) as ep:
                for topic, c in ep.topics.items():
                    if c.schema_name == "foxglove.PointCloud":
                        list(ep.clouds(topic))
                    elif c.schema_name == "edopipe.ClothGraph":
                        ep.graphs(topic)
                ep.wrenches()
                ep.wrenches("/wrench_smoothed/")
                ep.wrenches("/wrench_paired/")
                ep.transforms()
                ep.actions()

    cloud_ep = Path(cloud)
    sims = sorted(smooth.glob("*.mcap"))
    reads: dict[str, float] = {}
    for name, paths, rounds in (("sim", sims, 3), ("cloud", [cloud_ep], 3)):
        reads[f"{name}-light"] = min(_timed(lambda p=paths: light(p)) for _ in range(rounds))
        reads[f"{name}-whole"] = min(_timed(lambda p=paths: whole(p)) for _ in range(rounds))
    Path(out).write_text(json.dumps({"episodes": n, "stages": times, "reads": reads}))


if __name__ == "__main__":
    main(*sys.argv[1:6])
