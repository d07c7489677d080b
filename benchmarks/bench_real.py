"""The real path: ingest + extract-graphs of a recording set, against reading it with rosbags.

The set is written by ``edopipe.ingest.synthetic.write_real_samples`` (``small=True``: 2000
cloth points per cloud of some 5000, 30 bandage levels of 0.2 s, a 3.5 s pull; wrenches at
500 Hz, tf at 100 Hz). Ours is what a user runs on it: ``edopipe.ingest.ingest`` with the
set's manifest (which names the frames and the actions), then extract-graphs, 1 worker. The
reference is the peer a user would pick instead: ``rosbags.rosbag2.Reader`` and rosbags'
deserialiser over every message of the same topics, each cloud's x, y, z viewed as an array.
Both read the same bags from the page cache; ours also validates, converts, writes and hashes
the episodes and fits 64 graph nodes per cloud.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from benchmarks.common import Row, interleaved_all
from edopipe.ingest import IngestOptions, ingest
from edopipe.ingest.manifest import load_manifest, lookup
from edopipe.ingest.synthetic import write_real_samples
from edopipe.preprocess.params import ExtractParams
from edopipe.preprocess.run import run_stage

TEXTILES = 4  # 8 recordings: a pull and a bandage each
WRENCH_TOPICS = {"/ft_a/wrench": "a", "/ft_b/wrench": "b"}  # as pipelines/real-bandage.toml


def _rosbags(bags: list[Path]) -> int:
    """Deserialise every message of every bag with rosbags; view each cloud's points."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    n = 0
    for bag in bags:
        with Reader(bag) as r:
            for c, _, raw in r.messages():
                msg = ts.deserialize_cdr(raw, c.msgtype)
                if c.msgtype == "sensor_msgs/msg/PointCloud2":
                    data = np.asarray(msg.data, np.uint8)
                    count = msg.width * msg.height
                    np.ndarray((count, 3), "<f4", buffer=data, strides=(msg.point_step, 4))
                n += 1
    return n


def run() -> list[Row]:
    """Measure and return the rows."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        sample = write_real_samples(root / "set", textiles=TEXTILES, small=True)
        written_s = time.perf_counter() - t0
        bags = list(sample.recordings)
        table = load_manifest(sample.manifest)
        options = IngestOptions(wrench_topics=WRENCH_TOPICS)

        def ingest_only() -> None:
            report = ingest(bags, root / "ep", infos=lambda s: lookup(table, s), options=options)
            assert not report.failed, report.failed

        def ours() -> None:
            ingest_only()
            st = run_stage(
                "extract-graphs", [root / "ep"], root / "gr", ExtractParams(), executor="serial"
            )
            assert len(st.written) == len(bags) and not st.failed, st.failed

        def clear() -> None:
            shutil.rmtree(root / "ep", ignore_errors=True)
            shutil.rmtree(root / "gr", ignore_errors=True)

        messages = _rosbags(bags)  # also warms the page cache for every run alike
        t_ours, t_ingest, t_ref = interleaved_all(
            [ours, ingest_only, lambda: _rosbags(bags)], 3, setup=[clear, clear, None]
        )
        n = len(bags)
        size = f"{n} recordings, {sample.bytes / 1e6:.0f} MB, {messages} messages"
        peer = "vs rosbags Reader + deserialize every message"
        return [
            Row(
                "ingest + extract-graphs of a real recording set, 1 worker",
                n / t_ours,
                n / t_ref,
                "recordings/s",
                "reported",
                note=f"{peer}; {size}; {t_ours / n:.2f} s per recording; the set itself "
                f"is written in {written_s:.1f} s",
            ),
            Row(
                "ingest of a real recording set (manifest, actions)",
                n / t_ingest,
                n / t_ref,
                "recordings/s",
                "reported",
                note=f"{peer}; {size}",
            ),
        ]
