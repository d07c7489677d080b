"""One tree's side of ``bench_readpath``: run in a subprocess whose ``sys.path`` starts at a tree.

Usage: ``python readpath_workload.py TREE SIM_DIR CLOUD_EPISODE WORK_DIR OUT.json``. Runs the
stages after simulation (extract-graphs, smooth-forces, split, export) on the episodes of
``SIM_DIR`` with one worker, then reads the light channels and the whole of ``CLOUD_EPISODE``,
and writes the timings as JSON.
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


def main(tree: str, sim_dir: str, cloud: str, work: str, out: str) -> None:
    sys.path.insert(0, tree)
    import edopipe
    from edopipe.datasets import export, split

    try:
        from edopipe.io import episodes
        from edopipe.preprocess.params import ExtractParams, SmoothParams
        from edopipe.preprocess.run import run_stage
        from edopipe.runtime.allocator import tune_allocator
    except ImportError:  # a tree from before the packages were laid out as the pipeline
        from edopipe.process import (  # type: ignore[no-redef]
            ExtractParams,
            SmoothParams,
            run_stage,
        )

        from edopipe import episodes  # type: ignore[no-redef]
        from edopipe.runtime import tune_allocator  # type: ignore[no-redef]

    assert Path(edopipe.__file__).resolve().is_relative_to(Path(tree).resolve()), edopipe.__file__
    tune_allocator()
    root, sim = Path(work), Path(sim_dir)
    graphs, smooth = root / "graphs", root / "smooth"
    times = {
        "extract-graphs": _timed(
            lambda: run_stage("extract-graphs", [sim], graphs, ExtractParams(), executor="serial")
        ),
        "smooth-forces": _timed(
            lambda: run_stage("smooth-forces", [graphs], smooth, SmoothParams(), executor="serial")
        ),
        "split": _timed(
            lambda: split([smooth], root / "split.json", ratios=[0.6, 0.2, 0.2], stratify=True)
        ),
        "export": _timed(
            lambda: export(
                [smooth], root / "split.json", root / "export", interaction_envs=("lift", "bandage")
            )
        ),
    }

    def light() -> None:
        with episodes.open(cloud) as ep:
            ep.wrenches()
            ep.transforms()
            ep.actions()

    def whole() -> None:
        with episodes.open(cloud) as ep:
            for topic, c in ep.topics.items():
                if c.schema_name == "foxglove.PointCloud":
                    list(ep.clouds(topic))
            ep.wrenches()
            ep.transforms()
            ep.actions()

    reads = {
        "light": min(_timed(light) for _ in range(15)),
        "whole": min(_timed(whole) for _ in range(15)),
    }
    n = len(list(sim.glob("*.mcap")))
    Path(out).write_text(json.dumps({"episodes": n, "stages": times, "reads": reads}))


if __name__ == "__main__":
    main(*sys.argv[1:6])
