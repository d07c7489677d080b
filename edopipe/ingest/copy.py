"""Re-validate an edopipe episode and copy it (or, with salvage, what is proven intact of it)."""

from __future__ import annotations

from pathlib import Path
from typing import cast

from google.protobuf.message import DecodeError

from edopipe.core.records import METADATA_NAME, EpisodeMeta
from edopipe.core.series import PointCloud
from edopipe.errors import CorruptFileError, InputError
from edopipe.ingest.base import ConvertReport, IngestOptions, Sink, SourceKind
from edopipe.io.descriptors import MESSAGE_TYPES
from edopipe.io.episodes import EpisodeWriter
from edopipe.io.mcapfile import McapFile
from edopipe.io.salvage import Loss


def read_meta(source: Path) -> EpisodeMeta:
    """The metadata of an episode file, kept only when nothing says it is damaged."""
    losses: list[Loss] = []
    with McapFile(source) as f:
        records = [
            r[1]
            for k, r in f.walk(salvage=True, losses=losses)
            if k == "metadata" and r[0] == METADATA_NAME
        ]
    if any(loss.unproven_metadata for loss in losses):
        records = []
    if len(records) != 1:
        raise CorruptFileError(
            f"{source}: expected one intact '{METADATA_NAME}' metadata record, found "
            f"{len(records)}; re-create the episode from its recording."
        )
    return EpisodeMeta.from_mcap(records[0], where=str(source))


def convert_episode(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Copy an episode message by message, checking CRCs, schemas, decoding and time order.

    With ``options.salvage`` a damaged chunk is dropped whole, a cut chunk keeps its complete
    messages, and the metadata is kept only when nothing says it is damaged (the data-section
    CRC matches, or the file is cut before its end). Nothing recovered is an error, and then
    no output file is written.
    """
    writer = cast(EpisodeWriter, sink)
    report = ConvertReport(SourceKind.EPISODE, topics={"episode": source.name})
    light: dict[str, tuple[str, list[tuple[int, bytes]]]] = {}
    metas: list[EpisodeMeta] = []
    with McapFile(source, options.limits) as f:
        for kind, rec in f.walk(salvage=options.salvage, losses=report.losses):
            if kind == "metadata" and rec[0] == METADATA_NAME:
                metas.append(EpisodeMeta.from_mcap(rec[1], where=str(source)))
            elif kind == "message":
                c = f.channels.get(rec.channel_id)
                if c is None:
                    raise CorruptFileError(
                        f"{source}: a message at log time {rec.log_time} ns names channel "
                        f"{rec.channel_id}, which is never defined; the file is damaged."
                    )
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
    if any(loss.unproven_metadata for loss in report.losses):
        metas = []
        report.notes.append(
            "the data-section CRC does not match, so the episode metadata is not proven intact "
            "and was not kept; it was rebuilt from the flags"
        )
    if len(metas) > 1:
        raise CorruptFileError(
            f"{source}: there are {len(metas)} '{METADATA_NAME}' metadata records, not one; "
            "re-create the episode from its recording."
        )
    if options.salvage and report.messages == 0:
        lost = "; ".join(loss.describe() for loss in report.losses) or "no message in it"
        raise CorruptFileError(
            f"{source}: nothing of the episode is recoverable ({lost}); no output was written. "
            "Re-create the episode from its recording."
        )
    if not metas and options.salvage:
        if not report.notes:
            report.notes.append("the episode metadata was lost; it was rebuilt from the flags")
    elif not metas:
        raise CorruptFileError(
            f"{source}: the episode metadata record is missing; re-create the episode from its "
            "recording."
        )
    for topic, (schema, msgs) in sorted(light.items()):
        msgs.sort(key=lambda m: m[0])
        writer.add_raw(topic, schema, msgs)
    if metas:
        writer.set_meta(metas[0])
    return report
