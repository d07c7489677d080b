"""Re-validate an edopipe episode and copy it (or, with salvage, what is intact of it)."""

from __future__ import annotations

from pathlib import Path
from typing import cast

from google.protobuf.message import DecodeError

from edopipe.episodes import EpisodeWriter
from edopipe.errors import CorruptFileError, InputError
from edopipe.ingest.base import ConvertReport, IngestOptions, Sink, SourceKind
from edopipe.io.descriptors import MESSAGE_TYPES
from edopipe.io.mcapfile import McapFile
from edopipe.records import METADATA_NAME, EpisodeMeta, PointCloud


def read_meta(source: Path) -> EpisodeMeta:
    """The metadata of an episode file, read without trusting its index."""
    with McapFile(source) as f:
        records = (
            [d for name, d in f.metadata() if name == METADATA_NAME]
            if f.has_summary
            else [
                r[1] for k, r in f.walk(salvage=True) if k == "metadata" and r[0] == METADATA_NAME
            ]
        )
    if len(records) != 1:
        raise CorruptFileError(
            f"{source}: expected one '{METADATA_NAME}' metadata record, found {len(records)}."
        )
    return EpisodeMeta.from_mcap(records[0], where=str(source))


def convert_episode(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Copy an episode message by message, checking CRCs, schemas, decoding and time order."""
    writer = cast(EpisodeWriter, sink)
    report = ConvertReport(SourceKind.EPISODE, topics={"episode": source.name})
    light: dict[str, tuple[str, list[tuple[int, bytes]]]] = {}
    meta: EpisodeMeta | None = None
    with McapFile(source, options.limits) as f:
        for kind, rec in f.walk(salvage=options.salvage, losses=report.losses):
            if kind == "metadata" and rec[0] == METADATA_NAME:
                meta = EpisodeMeta.from_mcap(rec[1], where=str(source))
            elif kind == "message":
                c = f.channels[rec.channel_id]
                if c.schema_name not in MESSAGE_TYPES:
                    raise InputError(
                        f"{source}: topic {c.topic} has schema {c.schema_name!r}, which is not "
                        "an edopipe episode schema; ingest the original recording instead."
                    )
                where = f"{source} {c.topic} at t = {rec.log_time} ns"
                report.messages += 1
                if c.schema_name == PointCloud.SCHEMA:
                    writer.add_cloud(PointCloud.decode(rec.data, where=where), c.topic)
                    report.clouds += 1
                    continue
                try:
                    MESSAGE_TYPES[c.schema_name].FromString(rec.data)
                except DecodeError as err:
                    raise CorruptFileError(f"{where}: the message does not decode.") from err
                light.setdefault(c.topic, (c.schema_name, []))[1].append((rec.log_time, rec.data))
    if meta is None and options.salvage:
        report.notes.append("the episode metadata was lost; it was rebuilt from the flags")
    elif meta is None:
        raise CorruptFileError(
            f"{source}: the episode metadata record is missing"
            + (" (it is written last, so a truncated episode loses it)" if report.losses else "")
            + "; re-create the episode from its recording."
        )
    for topic, (schema, msgs) in sorted(light.items()):
        msgs.sort(key=lambda m: m[0])
        writer.add_raw(topic, schema, msgs)
    if meta is not None:
        writer.set_meta(meta)
    return report
