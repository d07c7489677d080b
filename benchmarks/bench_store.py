"""Issue-15 benchmarks: the episode store on the stock libraries against the commit before it.

Both trees run the same workload (``benchmarks/store_workload.py``) in one ``make bench``: the
stages of ``sim-paper-subset`` up to export (simulate, extract-graphs, smooth-forces, split,
export) with one worker, then light-channel and whole-episode reads. The two workloads run at
the same time, one process each, so that whatever else the machine does slows both alike. The
old tree is a ``git worktree`` of :data:`BASE_COMMIT`, made in a temporary folder and removed
afterwards (``EDOPIPE_BENCH_BASE=/path/to/tree`` uses an existing one instead).

``EDOPIPE_BENCH_STORE_GRID`` picks the grid: ``subset`` (default, the 42 cloths of
``pipelines/grids/paper-subset.toml``, about 18 min per tree here), ``tiny`` (3 cloths on a
9 x 9 mesh, a few minutes for both) or the path of a grid TOML.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from benchmarks.cloud_episode import write_cloud_episode
from benchmarks.common import REPO, Row, run_in_trees, tree_at

BASE_COMMIT = "03f7db6935c4ab87b7b8ceddfbddd365deb28924"  # HEAD when issue 15 was started
STAGES = ("simulate", "extract-graphs", "smooth-forces", "split", "export")

TINY_GRID = """name = "tiny"
description = "3 cloths on a 9 x 9 mesh, short settling (bench_store)"
[grid]
elastic_stiffness = [10.0, 28.0, 46.0]
bending_stiffness = [2.51]
[sim]
rows = 9
cols = 9
settle_steps = 96
pull_steps = 120
pull_observations = 31
lift_move_steps = 4
lift_settle_steps = 16
bandage_move_steps = 4
bandage_settle_steps = 16
"""


def _grid(root: Path) -> tuple[str, str]:
    choice = os.environ.get("EDOPIPE_BENCH_STORE_GRID", "subset")
    if choice == "tiny":
        path = root / "tiny.toml"
        path.write_text(TINY_GRID)
        return str(path), "tiny grid (3 cloths, 9 x 9)"
    if choice == "subset":
        return str(REPO / "pipelines" / "grids" / "paper-subset.toml"), "paper-subset grid"
    return choice, Path(choice).name


def run() -> list[Row]:
    """Measure and return the rows."""
    with tempfile.TemporaryDirectory(prefix="edopipe-bench-store-") as tmp:
        root = Path(tmp)
        grid, label = _grid(root)
        cloud = write_cloud_episode(root / "cloud.mcap")  # by the working tree, read by both
        with tree_at(BASE_COMMIT, root) as base:
            trees = {"old": base, "new": REPO}
            got = run_in_trees("store_workload.py", trees, root, grid, str(cloud))
    old, new = got["old"], got["new"]
    n = new["episodes"]
    rows = [
        Row(
            f"sim-paper-subset up to export, {label}, 1 worker",
            sum(new["stages"].values()),
            sum(old["stages"].values()),
            "s",
            "<= 1.10x",
            lower_is_better=True,
            note=f"vs {BASE_COMMIT[:7]} (the hand-written store); {n} episodes",
        ),
        Row(
            f"stages after simulation (extract-graphs to export), {label}, 1 worker",
            sum(t for stage, t in new["stages"].items() if stage != "simulate"),
            sum(t for stage, t in old["stages"].items() if stage != "simulate"),
            "s",
            "reported",
            lower_is_better=True,
            note=f"vs {BASE_COMMIT[:7]}: what a user waits for after changing a stage's parameters",
        ),
    ]
    for stage in STAGES:
        rows.append(
            Row(
                f"{stage}, {label}, 1 worker",
                n / new["stages"][stage],
                n / old["stages"][stage],
                "episodes/s",
                "reported",
                note=f"vs {BASE_COMMIT[:7]}",
            )
        )
    for kind, what in (("sim", f"{n} sim episodes"), ("cloud", "30 x 300k-point clouds")):
        for tree, res in (("new", new), ("old", old)):
            light, whole = res["reads"][f"{kind}-light"], res["reads"][f"{kind}-whole"]
            rows.append(
                Row(
                    f"read wrench+tf+action vs whole episode ({what}), {tree} store",
                    light * 1e3,
                    whole * 1e3,
                    "ms",
                    "<= 0.1x" if tree == "new" else "reported",
                    lower_is_better=True,
                    note="open (integrity checks included) and decode" if tree == "new" else "",
                )
            )
    return rows
