"""Checked reading of untrusted MCAP files, on the stock ``mcap`` library.

Records are parsed by ``mcap``'s :class:`~mcap.stream_reader.StreamReader`, with a record size
limit from :class:`Limits`; the stock reader is subclassed only to see each record's opcode,
offset and declared length. Our own code stays where the stock library lacks something, each
for the reason given:

* **Message records inside chunks and message-index entries** (:func:`chunk_records`,
  ``_message_index``). The stock reader parses each field through a Python stream, about
  3.4 µs a message; a 1 kHz wrench is a thousand messages and a thousand index entries a
  second. These two are parsed with ``struct`` into the same records, checked
  against the stock reader in the tests; every other record and field is the stock reader's.
* **CRCs** with ISA-L's ``crc32`` (about 3x ``zlib``'s here), one pass each over the data
  section, the summary and every chunk read.
* **Bounded chunk decompression** (:func:`decompress_chunk`). The stock reader decompresses lz4
  chunks with an unbounded ``lz4.frame.decompress`` and zstd chunks into the size they declare,
  so a few kilobytes can claim gigabytes. Here the declared size is capped by
  ``Limits.max_chunk_bytes`` before anything is allocated, and the output of every chunk is
  capped at its declared size.
* **Exact records.** The stock reader skips the bytes a record leaves unread and every unknown
  opcode. Here a record must fill exactly the length it declares, no field may run past it, and
  an opcode the MCAP specification does not allow at that place (data section, chunk, summary)
  is an error; opcodes 0x80-0xFF, which the specification reserves for applications, are skipped
  where records may appear.
* **The summary CRC**, which the stock reader does not check, and the summary's agreement with
  the data section (chunk, message and metadata indexes, statistics).
* **Salvage of a damaged or cut file** (:meth:`McapFile.walk`): a chunk whose CRC fails is
  dropped whole, a cut chunk keeps only its complete messages, and what was kept and lost is
  counted per topic.

Any failure is a :class:`~edopipe.errors.CorruptFileError` naming the file and the byte offset.
"""

from __future__ import annotations

import contextlib
import io
import mmap
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from isal.isal_zlib import crc32
from mcap import records as mr
from mcap.opcode import Opcode
from mcap.stream_reader import MAGIC_SIZE

from edopipe.errors import CorruptFileError, InputError
from edopipe.io.mcaprecords import (
    DATA_OPS,
    DEFAULT_LIMITS,
    FOOTER_LEN,
    MAGIC,
    PARSE_ERRORS,
    SUMMARY_OPS,
    Bad,
    Limits,
    RawMessage,
    chunk_records,
    decompress_chunk,
    records,
)
from edopipe.io.salvage import Loss, count_lost, cut_chunk_data, finish_losses

__all__ = ["DEFAULT_LIMITS", "MAGIC", "Channel", "Limits", "McapFile", "RawMessage"]


@dataclass(frozen=True)
class Channel:
    """A channel with its schema resolved."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass
class _ChunkInfo:
    """A chunk as the data section holds it, and the message indexes that follow it."""

    offset: int
    length: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    times: tuple[int, int]
    index: dict[int, tuple[int, list[tuple[int, int]]]] = field(default_factory=dict)
    index_length: int = 0


def _message(rec: Any) -> RawMessage:
    return RawMessage(rec.channel_id, rec.sequence, rec.log_time, rec.publish_time, rec.data)


class McapFile:
    """An MCAP file opened for checked reading. Use as a context manager.

    Opening reads the header and the summary (a damaged or missing summary is noted in
    ``summary_problem``, not raised); :meth:`check` verifies the whole data section, which
    :meth:`read` needs; :meth:`walk` reads linearly, optionally salvaging.
    """

    def __init__(self, path: str | Path, limits: Limits = DEFAULT_LIMITS) -> None:
        self.path = Path(path)
        self.limits = limits
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Channel] = {}
        self.chunk_indexes: list[Any] = []
        self.metadata_indexes: list[Any] = []
        self.statistics: Any = None
        self.header: Any = None
        self.footer: Any = None
        self.footer_at = 0
        self.has_summary = False
        self.summary_problem: str | None = None
        self.data_crc: tuple[int, int] | None = None  # (DataEnd offset, its CRC), once checked
        self._chunks: dict[int, _ChunkInfo] | None = None
        self._loose: list[RawMessage] = []
        self._metadata: list[tuple[int, str, dict[str, str]]] = []
        self._raw_channels: dict[int, Any] = {}
        try:
            self._file = open(self.path, "rb")
        except OSError as err:
            raise InputError(
                f"Cannot open {self.path}: {err.strerror}. Check the path and its permissions."
            ) from err
        try:
            self.size = self._file.seek(0, io.SEEK_END)
            if self.size < MAGIC_SIZE:
                raise CorruptFileError(
                    f"{self.path}: the file ends at byte {self.size}, too short to be an MCAP "
                    "file; re-record or re-export it."
                )
            self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
            if self._mm[:MAGIC_SIZE] != MAGIC:
                raise CorruptFileError(
                    f"{self.path}: not an MCAP file (the first bytes at byte 0 are not the MCAP "
                    "magic); point edopipe at an .mcap file."
                )
            try:
                for _o, _e, rec in records(
                    self._mm,
                    MAGIC_SIZE,
                    self.size,
                    frozenset({Opcode.HEADER}),
                    "its place",
                    limits,
                ):
                    self.header = rec
                    break
            except Bad as err:
                raise self._corrupt(err.offset, f"the header is bad: {err.what}") from err
            if self.header is None:
                raise self._corrupt(MAGIC_SIZE, "the file ends before its header")
            self._read_summary()
        except BaseException:
            self.close()
            raise

    # -- context management -------------------------------------------------------------------
    def close(self) -> None:
        """Release the mmap and the file."""
        mm = getattr(self, "_mm", None)
        if mm is not None:
            with contextlib.suppress(BufferError):
                mm.close()
        self._file.close()

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _corrupt(self, offset: int, what: str) -> CorruptFileError:
        return CorruptFileError(
            f"{self.path}: corrupt MCAP at byte {offset}: {what}. Re-record or re-export the "
            "file, or ingest it with --salvage to keep what is proven intact."
        )

    # -- summary ------------------------------------------------------------------------------
    def _read_summary(self) -> None:
        """Load schemas, channels and indexes from the summary, when it is there and intact."""
        at = self.size - MAGIC_SIZE - FOOTER_LEN
        if at < MAGIC_SIZE or self._mm[self.size - MAGIC_SIZE :] != MAGIC:
            self.summary_problem = (
                f"the file does not end with the MCAP magic at byte {self.size - MAGIC_SIZE} "
                "(cut off?)"
            )
            return
        self.footer_at = at
        try:
            footer = next(
                records(
                    self._mm,
                    at,
                    at + FOOTER_LEN,
                    frozenset({Opcode.FOOTER}),
                    "its place",
                    self.limits,
                )
            )[2]
            self.footer = footer
            start, offsets = int(footer.summary_start), int(footer.summary_offset_start)
            if start == 0:
                self.summary_problem = "the file has no summary"
                return
            if not MAGIC_SIZE < start <= at or not (offsets == 0 or start <= offsets <= at):
                raise Bad(at, f"the footer points at a summary at byte {start}, outside the file")
            crc = crc32(self._mm[start : at + 1 + 8 + 16])
            if footer.summary_crc and crc != footer.summary_crc:
                raise Bad(start, "the summary CRC does not match")
            for _o, _e, rec in records(
                self._mm, start, at, SUMMARY_OPS, "the summary", self.limits
            ):
                self._summary_record(rec)
            for c in list(self._raw_channels.values()):
                self._add_channel(c, start)
            self.has_summary = True
        except Bad as err:
            self.summary_problem = f"the summary is corrupt at byte {err.offset}: {err.what}"
            self.schemas.clear()
            self.channels.clear()
            self.chunk_indexes.clear()
            self.metadata_indexes.clear()
            self.statistics = None

    def _summary_record(self, rec: Any) -> None:
        if isinstance(rec, mr.Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, mr.Channel):
            self._raw_channels[rec.id] = rec
        elif isinstance(rec, mr.ChunkIndex):
            self.chunk_indexes.append(rec)
        elif isinstance(rec, mr.MetadataIndex):
            self.metadata_indexes.append(rec)
        elif isinstance(rec, mr.Statistics):
            self.statistics = rec

    def _add_channel(self, c: Any, offset: int) -> Channel:
        if c.schema_id == 0:
            schema = None
        elif c.schema_id in self.schemas:
            schema = self.schemas[c.schema_id]
        else:
            raise Bad(offset, f"channel {c.topic!r} refers to unknown schema {c.schema_id}")
        ch = Channel(
            id=c.id,
            topic=c.topic,
            message_encoding=c.message_encoding,
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            schema_data=bytes(schema.data) if schema else b"",
            metadata=dict(c.metadata),
        )
        known = self.channels.get(c.id)
        if known is not None and known != ch:
            raise Bad(offset, f"channel {c.id} is defined twice, as {known.topic} and {c.topic}")
        self.channels[c.id] = ch
        return ch

    def topics(self) -> dict[str, Channel]:
        """Channels by topic."""
        return {c.topic: c for c in self.channels.values()}

    # -- the checked data section -------------------------------------------------------------
    def check(self) -> None:
        """Verify the data section (record framing, data-section CRC) against the summary.

        Chunks are not decompressed here; :meth:`read` checks each one it reads (CRC, records,
        message indexes). Raises CorruptFileError at the first problem.
        """
        if self._chunks is not None:
            return
        if not self.has_summary:
            raise CorruptFileError(
                f"{self.path}: {self.summary_problem}; an episode written by edopipe always has "
                "an intact summary. Re-create it, or run `edopipe ingest --salvage` on it."
            )
        chunks: dict[int, _ChunkInfo] = {}
        current: _ChunkInfo | None = None
        end, finished = 0, False
        try:
            for off, stop, rec in self._data_records():
                end = stop
                if isinstance(rec, mr.Header):
                    if off != MAGIC_SIZE:
                        raise Bad(off, "a second header record in the data section")
                    continue
                if isinstance(rec, mr.MessageIndex):
                    if current is None or rec.channel_id in current.index:
                        raise Bad(off, "a message index that does not follow its chunk")
                    current.index[rec.channel_id] = (off, rec.records)
                    current.index_length = stop - (current.offset + current.length)
                    continue
                current = None
                if isinstance(rec, mr.Chunk):
                    if rec.uncompressed_size > self.limits.max_chunk_bytes:
                        raise Bad(
                            off,
                            f"the chunk declares {rec.uncompressed_size} uncompressed bytes, "
                            f"over the limit of {self.limits.max_chunk_bytes}",
                        )
                    current = chunks[off] = _ChunkInfo(
                        off,
                        stop - off,
                        rec.compression,
                        len(rec.data),
                        rec.uncompressed_size,
                        (rec.message_start_time, rec.message_end_time),
                    )
                elif isinstance(rec, mr.Metadata):
                    self._metadata.append((off, rec.name, dict(rec.metadata)))
                elif isinstance(rec, mr.Message):
                    self._loose.append(_message(rec))
                elif isinstance(rec, mr.DataEnd):
                    finished = True
                    self.data_crc = (off, rec.data_section_crc)
            if not finished:
                raise Bad(end, "the data section has no DataEnd record", cut=True)
            self._agree(chunks, end)
        except Bad as err:
            self._metadata.clear()
            self._loose.clear()
            raise self._corrupt(err.offset, err.what) from err
        self._chunks = chunks

    def _agree(self, chunks: dict[int, _ChunkInfo], end: int) -> None:
        """Raise Bad unless the summary describes exactly the data section that was read."""
        assert self.footer is not None
        if end != self.footer.summary_start:
            raise Bad(
                end, f"the data section ends here, the footer says {self.footer.summary_start}"
            )
        if len(self.chunk_indexes) != len(chunks):
            raise Bad(
                end,
                f"the summary lists {len(self.chunk_indexes)} chunks, the file holds {len(chunks)}",
            )
        counts: dict[int, int] = {}
        for ci in self.chunk_indexes:
            info = chunks.get(ci.chunk_start_offset)
            offsets = {cid: off for cid, (off, _e) in info.index.items()} if info else None
            if (
                info is None
                or ci.chunk_length != info.length
                or ci.compression != info.compression
                or ci.compressed_size != info.compressed_size
                or ci.uncompressed_size != info.uncompressed_size
                or dict(ci.message_index_offsets) != offsets
                or ci.message_index_length != info.index_length
                or (ci.message_start_time, ci.message_end_time) != info.times
            ):
                raise Bad(ci.chunk_start_offset, "the chunk index does not match the chunk")
            for cid, (off, entries) in info.index.items():
                if cid not in self.channels:
                    raise Bad(off, f"a message index names unknown channel {cid}")
                counts[cid] = counts.get(cid, 0) + len(entries)
        for m in self._loose:
            counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
        seen = [(off, name) for off, name, _d in self._metadata]
        if sorted(seen) != sorted((mi.offset, mi.name) for mi in self.metadata_indexes):
            raise Bad(end, "the metadata indexes do not match the metadata records")
        stats = self.statistics
        if stats is not None and all(info.index for info in chunks.values()):
            listed = {k: v for k, v in stats.channel_message_counts.items() if v}
            if listed != counts or stats.message_count != sum(counts.values()):
                raise Bad(end, "the statistics do not count the messages the indexes list")

    def metadata(self) -> list[tuple[str, dict[str, str]]]:
        """The metadata records of the checked data section, in file order."""
        self.check()
        return [(name, data) for _off, name, data in self._metadata]

    def _chunkrecords(self, offset: int, length: int) -> tuple[Any, bytes]:
        rec = next(
            records(
                self._mm,
                offset,
                offset + length,
                frozenset({Opcode.CHUNK}),
                "its place",
                self.limits,
            )
        )[2]
        return rec, decompress_chunk(rec, self.limits)

    def _read_chunk(self, info: _ChunkInfo) -> list[RawMessage]:
        """The messages of a chunk, its CRC checked and its message indexes matched."""
        try:
            try:
                _chunk, data = self._chunkrecords(info.offset, info.length)
            except PARSE_ERRORS as err:
                raise Bad(info.offset, str(err)) from err
            out: list[RawMessage] = []
            found: dict[int, list[tuple[int, int]]] = {}
            try:
                for off, _stop, rec in chunk_records(data, self.limits):
                    if isinstance(rec, RawMessage):
                        out.append(rec)
                        found.setdefault(rec.channel_id, []).append((rec.log_time, off))
                    elif isinstance(rec, mr.Schema):
                        known = self.schemas.get(rec.id)
                        if known is None or known != rec:
                            raise Bad(off, f"schema {rec.id} differs from the summary's")
                    elif isinstance(rec, mr.Channel) and self._raw_channels.get(rec.id) != rec:
                        raise Bad(off, f"channel {rec.id} differs from the summary's")
            except Bad as err:
                raise Bad(info.offset, f"{err.what} (at byte {err.offset} of the chunk)") from err
            want = {cid: sorted(entries) for cid, (_o, entries) in info.index.items()}
            if info.index and {cid: sorted(e) for cid, e in found.items()} != want:
                raise Bad(info.offset, "the message indexes do not match the chunk's messages")
        except Bad as err:
            raise self._corrupt(err.offset, err.what) from err
        return out

    def read(self, channel_ids: Iterable[int]) -> dict[int, list[RawMessage]]:
        """Messages of the given channels, each in log-time order (ties in file order).

        Only the chunks whose message indexes list one of the channels are decompressed.
        """
        self.check()
        assert self._chunks is not None
        wanted = set(channel_ids)
        out: dict[int, list[RawMessage]] = {cid: [] for cid in wanted}
        for info in self._chunks_of(wanted):
            for m in self._read_chunk(info):
                if m.channel_id in wanted:
                    out[m.channel_id].append(m)
        for m in self._loose:
            if m.channel_id in wanted:
                out[m.channel_id].append(m)
        for msgs in out.values():
            msgs.sort(key=lambda m: m.log_time)  # stable: ties keep file order
        return out

    def _chunks_of(self, wanted: set[int]) -> list[_ChunkInfo]:
        assert self._chunks is not None
        return [
            info
            for off, info in sorted(self._chunks.items())
            if not info.index or wanted & set(info.index)
        ]

    def _data_records(self) -> Iterator[tuple[int, int, Any]]:
        """(offset, end, record) of the data section, from the magic on, header included."""
        return records(
            self._mm,
            0,
            self.size,
            DATA_OPS | {Opcode.HEADER},
            "the data section",
            self.limits,
            data_section=True,
        )

    def iter_chunks(self, channel_id: int) -> Iterator[list[RawMessage]]:
        """The messages of one channel chunk by chunk (one chunk in memory at a time)."""
        self.check()
        for info in self._chunks_of({channel_id}):
            msgs = [m for m in self._read_chunk(info) if m.channel_id == channel_id]
            yield sorted(msgs, key=lambda m: m.log_time)
        loose = [m for m in self._loose if m.channel_id == channel_id]
        if loose:
            yield sorted(loose, key=lambda m: m.log_time)

    def outline(self) -> tuple[list[str], set[str]]:
        """Metadata names and channel encodings seen without decompressing anything.

        From the summary when it is intact, else from the records of the data section outside
        chunks, up to the first problem (for format detection).
        """
        names: list[str] = [mi.name for mi in self.metadata_indexes]
        encodings = {c.message_encoding for c in self.channels.values()}
        if self.has_summary:
            return names, encodings
        with contextlib.suppress(Bad):
            for _o, _s, rec in self._data_records():
                if isinstance(rec, mr.Metadata):
                    names.append(rec.name)
                elif isinstance(rec, mr.Channel):
                    encodings.add(rec.message_encoding)
        return names, encodings

    # -- the linear pass, with salvage --------------------------------------------------------
    def walk(
        self, *, salvage: bool = False, losses: list[Loss] | None = None
    ) -> Iterator[tuple[str, Any]]:
        """Linear pass over the data section, decompressing and checking every chunk.

        Yields ("channel", Channel), ("message", RawMessage) and ("metadata", (name, data)).
        Strict mode raises CorruptFileError at the first problem. Salvage mode appends a
        :class:`Loss` to ``losses`` for each problem: a chunk that fails (CRC, size, records) is
        dropped whole and the walk goes on after it; a cut chunk gives its complete messages;
        any other problem ends the walk there.
        """
        found: list[Loss] = []
        kept: dict[int, int] = {}
        walker = self._data_records()
        dropped: Loss | None = None
        pos, finished = MAGIC_SIZE, False
        try:
            for off, stop, rec in walker:
                pos = stop
                if isinstance(rec, mr.MessageIndex):
                    if dropped is not None:
                        self._count_lost(dropped, rec.channel_id, len(rec.records))
                    continue
                dropped = None
                if isinstance(rec, mr.Header):
                    if off != MAGIC_SIZE:
                        raise Bad(off, "a second header record in the data section")
                elif isinstance(rec, mr.Chunk):
                    try:
                        data = decompress_chunk(rec, self.limits)
                        items = list(self._chunk_items(data, off))
                    except (Bad, *PARSE_ERRORS) as err:
                        what = err.what if isinstance(err, Bad) else str(err)
                        if not salvage:
                            raise Bad(off, what) from err
                        dropped = Loss(off, f"a damaged chunk ({what})", stop - off)
                        found.append(dropped)
                        continue
                    for kind, item in items:
                        if kind == "message":
                            kept[item.channel_id] = kept.get(item.channel_id, 0) + 1
                        yield kind, item
                elif isinstance(rec, mr.Channel):
                    if rec.id not in self.channels or self._raw_channels.get(rec.id) != rec:
                        self._raw_channels = {**self._raw_channels, rec.id: rec}
                        yield "channel", self._add_channel(rec, off)
                elif isinstance(rec, mr.Schema):
                    self.schemas[rec.id] = rec
                elif isinstance(rec, mr.Message):
                    kept[rec.channel_id] = kept.get(rec.channel_id, 0) + 1
                    yield "message", _message(rec)
                elif isinstance(rec, mr.Metadata):
                    yield "metadata", (rec.name, dict(rec.metadata))
                elif isinstance(rec, mr.DataEnd):
                    finished = True
            if not finished:
                raise Bad(pos, "the file ends before its DataEnd record (cut off?)", cut=True)
        except Bad as err:
            if not salvage:
                raise self._corrupt(err.offset, err.what) from err
            loss = Loss(err.offset, err.what, self.size - err.offset, unknown_tail=True)
            if err.what == "the data-section CRC does not match":
                loss = Loss(err.offset, err.what, 0, unproven_metadata=True)
            elif err.cut:
                for kind, item in self._salvage_cut_chunk(err.offset, loss):
                    if kind == "message":
                        kept[item.channel_id] = kept.get(item.channel_id, 0) + 1
                    yield kind, item
            found.append(loss)
        if found:
            self._finish_losses(found, kept)
        if losses is not None:
            losses.extend(found)

    def _chunk_items(self, data: bytes, chunk_at: int) -> Iterator[tuple[str, Any]]:
        for off, _stop, rec in chunk_records(data, self.limits):
            if isinstance(rec, RawMessage):
                yield "message", rec
            elif isinstance(rec, mr.Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, mr.Channel):
                if rec.id not in self.channels:
                    self._raw_channels = {**self._raw_channels, rec.id: rec}
                    yield "channel", self._add_channel(rec, chunk_at)
                elif self._raw_channels.get(rec.id) != rec:
                    raise Bad(off, f"channel {rec.id} is defined twice, differently")

    def _count_lost(self, loss: Loss, channel_id: int, n: int) -> None:
        count_lost(loss, self.channels, channel_id, n)

    def _finish_losses(self, found: list[Loss], kept: dict[int, int]) -> None:
        finish_losses(found, kept, self.channels, self.statistics if self.has_summary else None)

    def _salvage_cut_chunk(self, pos: int, loss: Loss) -> Iterator[tuple[str, Any]]:
        """The complete messages at the start of a chunk cut off at ``pos`` (bounded)."""
        data = cut_chunk_data(self._mm, pos, self.size, self.limits)
        if data is None:
            return
        got = 0
        try:
            for kind, item in self._chunk_items(data, pos):
                got += kind == "message"
                yield kind, item
        except (Bad, *PARSE_ERRORS):
            pass
        if got:
            loss.reason += f"; kept the {got} complete message(s) at the start of the cut chunk"
