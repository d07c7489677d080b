"""The one hand-written read path, against the commit before it, on the job it is for.

``edopipe.io.mcaprecords`` parses two kinds of record without the stock ``mcap`` reader:
Message records inside chunks and the entries of MessageIndex records, most of an episode's
records. A hand-written path must earn 1.5x on a whole job, so this measures the job a user
re-runs after changing a graph or smoothing parameter: every stage after simulation
(extract-graphs, smooth-forces, split, export) with one worker, on episodes simulated once
with the paper-subset settings. The same job runs in a ``git worktree`` of :data:`BASE_COMMIT`
(every record through the stock reader) and in the working tree, at the same time, one process
each, so that load hits both alike. Both then read the light channels and the whole of a
real-style episode (30 clouds of 300k points, two 1 kHz wrenches, 1 kHz tf). A third tree, of
:data:`URL_BASE_COMMIT` (the commit before stores addressed by URL), runs the same job beside
them: the URL layer, and the workers that share no disk, must cost a local user nothing.

``EDOPIPE_BENCH_READPATH_GRID`` is a grid TOML to simulate instead of the default six cloths
(18 episodes, about 5 min here); ``EDOPIPE_BENCH_BASE`` an existing tree of the old commit.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from benchmarks.cloud_episode import write_cloud_episode
from benchmarks.common import REPO, Row, run_in_trees, tree_at

BASE_COMMIT = "4017feac6583ce4be69c931c1b2c066fa0c29537"  # every record through the stock reader
URL_BASE_COMMIT = "d7ce4d7fe7739a6264b0ac2ead5034e0bdeaefe5"  # the commit before store URLs
STAGES = ("extract-graphs", "smooth-forces", "split", "export")


def _grid(root: Path) -> Path:
    given = os.environ.get("EDOPIPE_BENCH_READPATH_GRID")
    if given:
        return Path(given)
    text = (REPO / "pipelines" / "grids" / "paper-subset.toml").read_text()
    lines = []
    for line in text.splitlines():
        if line.startswith("elastic_stiffness"):
            line = "elastic_stiffness = [10.0, 40.0]"
        elif line.startswith("bending_stiffness"):
            line = "bending_stiffness = [0.01, 2.01, 5.01]"
        elif line.startswith("name ="):
            line = 'name = "readpath"'
        lines.append(line)
    path = root / "readpath.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _inputs(root: Path) -> tuple[Path, Path]:
    """Simulated episodes and a real-style cloud episode, written by the working tree."""
    from edopipe.sim.run import simulate

    sim = root / "sim"
    simulate(
        ["pull", "lift", "bandage"],
        str(_grid(root)),
        sim,
        workers=1,
        executor="serial",
        progress=False,
    )
    cloud = write_cloud_episode(root / "cloud.mcap")
    return sim, cloud


def run() -> list[Row]:
    """Measure and return the rows."""
    with tempfile.TemporaryDirectory(prefix="edopipe-bench-readpath-") as tmp:
        root = Path(tmp)
        sim, cloud = _inputs(root)
        with (
            tree_at(BASE_COMMIT, root) as base,
            tree_at(URL_BASE_COMMIT, root, "url-base") as url_base,
        ):
            trees = {"old": base, "url": url_base, "new": REPO}
            got = run_in_trees("readpath_workload.py", trees, root, str(sim), str(cloud))
    old, url, new = got["old"], got["url"], got["new"]
    n, short = new["episodes"], BASE_COMMIT[:7]
    rows = [
        Row(
            "stages after simulation (extract-graphs to export), 1 worker, local store",
            sum(new["stages"].values()),
            sum(url["stages"].values()),
            "s",
            "<= 1.0x (no slower)",
            lower_is_better=True,
            note=f"vs {URL_BASE_COMMIT[:7]}, before store URLs; {n} episodes",
        ),
        Row(
            "stages after simulation (extract-graphs to export), 1 worker",
            sum(new["stages"].values()),
            sum(old["stages"].values()),
            "s",
            "<= 0.67x (1.5x faster)",
            lower_is_better=True,
            note=f"vs {short} (stock parse of every record); {n} episodes",
        ),
    ]
    for stage in STAGES:
        for ref, commit in ((url, URL_BASE_COMMIT), (old, BASE_COMMIT)):
            rows.append(
                Row(
                    f"{stage}, 1 worker, vs {commit[:7]}",
                    n / new["stages"][stage],
                    n / ref["stages"][stage],
                    "episodes/s",
                    "reported",
                )
            )
    for tree, res in (("new", new), ("old", old)):
        rows.append(
            Row(
                f"read wrench+tf+action vs whole real-style episode, {tree} tree",
                res["reads"]["light"] * 1e3,
                res["reads"]["whole"] * 1e3,
                "ms",
                "<= 0.1x" if tree == "new" else "reported",
                lower_is_better=True,
                note="open (integrity checks included) and decode",
            )
        )
    return rows
