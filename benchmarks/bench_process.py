"""Issue-4 benchmarks: stage throughput over a folder of episodes vs reading them.

The reference is reading with the episode store, as the issue words it; reading the same
channels with the stock mcap reader and protobuf decoding is reported beside it.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from benchmarks.common import Row, interleaved_all
from edopipe.io import episodes
from edopipe.preprocess.params import ExtractParams, SmoothParams
from edopipe.preprocess.run import run_stage
from tests.preprocess.test_run import sim_episode

N_EPISODES = 32  # enough that the fixed cost of a run (lock, progress bar, final fsyncs) is ~1%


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


def _read_all_stock(folder: Path) -> None:
    """The same channels with the raw libraries: the mcap reader and protobuf decoding."""
    for p in sorted(folder.glob("*.mcap")):
        with p.open("rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            rows: dict[str, list[Any]] = {}
            for _, channel, message, m in reader.iter_decoded_messages():
                t, out = message.log_time, rows.setdefault(channel.topic, [])
                if channel.topic.startswith(("/wrench/", "/wrench_smoothed/")):
                    f_, q = m.force, m.torque
                    out.append((t, f_.x, f_.y, f_.z, q.x, q.y, q.z))
                elif channel.topic.startswith("/graph"):
                    out.append(np.frombuffer(m.positions, "<f4").reshape(m.rows, m.cols, 3))
                elif channel.topic == "/action":
                    out.append((t, m.value, m.index))
            {topic: np.array(v) for topic, v in rows.items()}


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
            run_stage(
                "extract-graphs", [root / "in"], root / "g2", ExtractParams(), executor="serial"
            )

        def smooth() -> None:
            run_stage(
                "smooth-forces", [root / "graphs"], root / "s2", SmoothParams(), executor="serial"
            )

        # Each stage run writes a fresh folder; removing the last one is not timed.
        t_e, t_re, t_re_stock = interleaved_all(
            [extract, lambda: _read_all(root / "in"), lambda: _read_all_stock(root / "in")],
            5,
            setup=[lambda: shutil.rmtree(root / "g2", ignore_errors=True), None, None],
        )
        # smooth-forces against reading with the episode store is no longer a target (issue 15):
        # every faster read lowered that ratio. Against the stock libraries it is reported.
        t_s, t_rs_stock = interleaved_all(
            [smooth, lambda: _read_all_stock(root / "graphs")],
            5,
            setup=[lambda: shutil.rmtree(root / "s2", ignore_errors=True), None],
        )
        store = "vs reading the same episodes with the episode store"
        stock = "vs reading the same channels with the stock mcap reader and protobuf"
        for name, t, ref, target, note in (
            ("extract-graphs (sim mesh), 1 worker", t_e, t_re, "reported", store),
            ("extract-graphs (sim mesh), 1 worker", t_e, t_re_stock, "reported", stock),
            ("smooth-forces, 1 worker", t_s, t_rs_stock, "reported", stock),
        ):
            rows.append(
                Row(name, N_EPISODES / t, N_EPISODES / ref, "episodes/s", target, note=note)
            )
    return rows
