"""Issue-2 benchmarks: ingest throughput against a raw mcap copy; light-channel reads."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from benchmarks.common import Row, interleaved
from benchmarks.sample_bag import SampleSpec, write_sample_bag
from edopipe.ingest import IngestOptions, SampleInfo, ingest_one
from edopipe.io import episodes

SPEC = SampleSpec(seconds=1.0, cloud_hz=30, wrench_hz=1000, points=300_000, seed=1)


def _raw_copy(src: Path, dst: Path) -> None:
    """Copy every message with the stock mcap reader and writer (same codec and CRCs)."""
    with src.open("rb") as f, dst.open("wb") as g:
        w = Writer(g, compression=CompressionType.LZ4, enable_data_crcs=True)
        w.start()
        ids: dict[int, int] = {}
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for sid, s in summary.schemas.items():
            ids[-sid] = w.register_schema(s.name, s.encoding, s.data)
        for _schema, channel, msg in reader.iter_messages():
            if channel.id not in ids:
                ids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, ids[-channel.schema_id]
                )
            w.add_message(ids[channel.id], msg.log_time, msg.data, msg.publish_time)
        w.finish()
        g.flush()
        os.fsync(g.fileno())  # episodes are fsynced too: compare like with like


def run() -> list[Row]:
    """Measure and return the rows."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        bag = write_sample_bag(root / "bag", SPEC)
        mcap_in = next(bag.glob("*.mcap"))
        cloud_mb = SPEC.points * 16 * round(SPEC.seconds * SPEC.cloud_hz) / 1e6
        info = SampleInfo("bench", "bandage")
        opts = IngestOptions(wrench_topics={"/ft_a/wrench": "a", "/ft_b/wrench": "b"})
        out = root / "episodes"

        def ours() -> None:
            ingest_one(bag, out, info, opts, overwrite=True)

        def raw() -> None:
            _raw_copy(mcap_in, root / "raw.mcap")

        t_ours, t_raw = interleaved(ours, raw, repeat=3)
        rows.append(
            Row(
                "ingest 300k-pt clouds @30 Hz + 2x1 kHz wrench",
                cloud_mb / t_ours,
                cloud_mb / t_raw,
                "cloud MB/s",
                ">= 0.8x raw mcap copy",
            )
        )
        episode = next(out.glob("*.mcap"))

        def light() -> None:
            with episodes.open(episode) as ep:
                ep.wrenches()
                ep.transforms()

        def whole() -> None:
            with episodes.open(episode) as ep:
                ep.messages(ep.topics)  # every message of every topic, clouds too

        t_light, t_whole = interleaved(light, whole, repeat=5)
        rows.append(
            Row(
                "read wrench+tf channels vs whole episode",
                t_light * 1e3,
                t_whole * 1e3,
                "ms",
                "<= 0.1x",
                lower_is_better=True,
            )
        )
    return rows
