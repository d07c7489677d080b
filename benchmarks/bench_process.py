"""Issue-4 benchmarks: stage throughput over a folder of episodes vs reading them."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from benchmarks.common import Row, interleaved
from edopipe import episodes
from edopipe.process import ExtractParams, SmoothParams, run_stage
from tests.test_process import sim_episode

N_EPISODES = 8


def _read_all(folder: Path) -> None:
    """Read every channel of every episode with the episode store (the reference)."""
    for p in sorted(folder.glob("*.mcap")):
        with episodes.open(p) as ep:
            ep.wrenches()
            ep.wrenches("/wrench_smoothed/")
            for topic in ("/graph/mesh", "/graph"):
                if topic in ep.topics:
                    ep.graphs(topic)
            ep.actions()


def run() -> list[Row]:
    """Measure and return the rows."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for i in range(N_EPISODES):
            sim_episode(root / "in" / f"s{i:02d}.lift.mcap", seed=i, wrench_n=3000)
        run_stage(
            "extract-graphs", [root / "in"], root / "graphs", ExtractParams(), executor="serial"
        )

        def extract() -> None:
            shutil.rmtree(root / "g2", ignore_errors=True)
            run_stage(
                "extract-graphs", [root / "in"], root / "g2", ExtractParams(), executor="serial"
            )

        def smooth() -> None:
            shutil.rmtree(root / "s2", ignore_errors=True)
            run_stage(
                "smooth-forces", [root / "graphs"], root / "s2", SmoothParams(), executor="serial"
            )

        t_e, t_re = interleaved(extract, lambda: _read_all(root / "in"), repeat=3)
        t_s, t_rs = interleaved(smooth, lambda: _read_all(root / "graphs"), repeat=3)
        rows.append(
            Row(
                "extract-graphs (sim mesh), 1 worker",
                N_EPISODES / t_e,
                N_EPISODES / t_re,
                "episodes/s",
                "reported",
                note="vs reading the same episodes",
            )
        )
        rows.append(
            Row(
                "smooth-forces, 1 worker",
                N_EPISODES / t_s,
                N_EPISODES / t_rs,
                "episodes/s",
                ">= 0.5x reading",
                note="vs reading the same episodes",
            )
        )
    return rows
