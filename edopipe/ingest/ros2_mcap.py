"""ROS 2 MCAP storage: the files of a rosbag2 folder with MCAP storage, and bare ``.mcap`` files.

Read with edopipe's own :class:`~edopipe.io.mcapfile.McapFile`, not with rosbags, because rosbags'
MCAP storage lacks what hostile input needs: it decompresses each chunk with an unbounded
``zstd.decompress`` or ``lz4.frame.decompress`` (a few kilobytes can claim gigabytes), checks no
CRC, and stops at the first damage with nothing kept. :class:`McapFile` checks every record length
against the file and every chunk's declared uncompressed size against ``options.limits`` before it
decompresses, and verifies the CRCs. ``options.salvage`` keeps every complete message before the
first damage and reports a :class:`~edopipe.io.mcapfile.Loss` (with the number of lost messages
when ``metadata.yaml`` or the file's summary counts them).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from edopipe.errors import CorruptFileError, InputError
from edopipe.ingest.base import ConvertReport, IngestOptions, Sink, SourceKind
from edopipe.ingest.ros import Assembler, resolve_roles, ros2_typestore
from edopipe.io.mcapfile import McapFile
from edopipe.io.salvage import Loss

__all__ = ["convert_ros2_mcap", "read_mcap_storage"]


def read_mcap_storage(
    source: Path,
    files: Sequence[Path],
    counts: Mapping[str, int],
    sink: Sink,
    options: IngestOptions,
    report: ConvertReport,
    unpack: Callable[[Any, str], bytes] | None = None,
) -> None:
    """Read the MCAP storage ``files`` of one recording into ``sink``, noting losses in ``report``.

    ``counts`` (file name -> message count, from metadata.yaml) sizes a salvaged file's loss.
    """
    opened: list[McapFile] = []
    lossy = False
    try:
        topics: dict[str, set[str]] = {}
        for path in files:
            f = McapFile(path, options.limits)
            opened.append(f)
            if not f.has_summary:
                # No summary (a crashed recorder): learn the channels from a first pass.
                first: list[Loss] = []
                for _ in f.walk(salvage=options.salvage, losses=first):
                    pass
                lossy = lossy or bool(first)
                report.notes.append(f"{path.name}: {f.summary_problem}; read it linearly")
            for c in f.channels.values():
                topics.setdefault(c.topic, set()).add(c.schema_name)
        roles = resolve_roles(topics, options, source, report, lossy=lossy)
        wanted = roles.topics()
        for f in opened:
            for c in f.channels.values():
                if c.topic in wanted and c.message_encoding != "cdr":
                    raise InputError(
                        f"{f.path}: topic {c.topic} is encoded as {c.message_encoding!r}, not "
                        "ROS 2 CDR; this is not a ROS 2 recording of that topic."
                    )
        asm = Assembler(sink, options, report, roles, ros2_typestore().deserialize_cdr, unpack)
        for f in opened:
            losses: list[Loss] = []
            read = 0
            for kind, rec in f.walk(salvage=options.salvage, losses=losses):
                if kind != "message":
                    continue
                read += 1
                channel = f.channels.get(rec.channel_id)
                if channel is None:
                    raise CorruptFileError(
                        f"{f.path}: a message at log time {rec.log_time} ns refers to channel "
                        f"{rec.channel_id}, which is never defined; the file is damaged."
                    )
                if channel.topic in wanted:
                    asm.message(f.path, channel.topic, channel.schema_name, rec.data, rec.log_time)
            expected = counts.get(f.path.name)
            if expected is None and f.has_summary and f.statistics is not None:
                expected = int(f.statistics.message_count)
            for loss in losses:
                if expected is not None:
                    loss.lost_messages = max(0, expected - read)
                    loss.unknown_tail = False
            report.losses.extend(losses)
        asm.finish(source)
    finally:
        for f in opened:
            f.close()


def convert_ros2_mcap(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Read a single ROS 2 .mcap (a rosbag2 storage file without metadata.yaml) into ``sink``."""
    source = Path(source)
    report = ConvertReport(SourceKind.ROS2_MCAP)
    read_mcap_storage(source, [source], {}, sink, options, report)
    return report
