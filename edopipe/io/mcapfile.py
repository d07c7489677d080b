"""A defensive MCAP reader over untrusted bytes.

It parses records itself, from an mmap, so that every declared length is checked against the
bytes that exist and every chunk's declared uncompressed size against a limit *before* anything
is allocated or decompressed. Chunk, data-section and summary CRCs are verified. Any failure is a
:class:`~edopipe.errors.CorruptFileError` naming the file and byte offset; no third-party exception
escapes. With a summary, messages of chosen channels are read from only the chunks that hold them.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import lz4.frame
import numpy as np
import zstandard
from mcap import records as mr
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from numpy.typing import NDArray

from edopipe.errors import CorruptFileError, InputError
from edopipe.payloads import Payloads

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x06,
)
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET = 0x0B, 0x0C, 0x0D, 0x0E
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")
PARSE_ERRORS = (
    EOFError,
    ValueError,
    struct.error,
    UnicodeDecodeError,
    KeyError,
    IndexError,
    OverflowError,
    McapError,
    zstandard.ZstdError,
    RuntimeError,
)
_MSG = struct.Struct("<HIQQ")


class Limits(NamedTuple):
    """Upper bounds on what a file may make the reader allocate (or, for disk, write)."""

    max_chunk_bytes: int = 1 << 30
    max_message_bytes: int = 1 << 30
    # One storage file of a rosbag2 bag compressed in ``file`` mode, decompressed to a temporary
    # file on disk (not memory): 64 GiB by default. ``message`` mode uses max_message_bytes.
    max_bag_file_bytes: int = 64 << 30


DEFAULT_LIMITS = Limits()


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


class RawMessage(NamedTuple):
    """One message as stored: channel id, sequence, log and publish time [ns], payload."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class Loss:
    """What a salvage pass could not recover."""

    offset: int
    reason: str
    lost_bytes: int
    lost_messages: int = 0
    unknown_tail: bool = False

    def describe(self) -> str:
        """One sentence for the user."""
        msgs = f"{self.lost_messages} message(s)" + (" or more" if self.unknown_tail else "")
        return f"lost {msgs} ({self.lost_bytes} bytes from offset {self.offset}: {self.reason})"


def _parse(cls: Any, body: bytes | memoryview) -> Any:
    return cls.read(ReadDataStream(io.BytesIO(bytes(body))))


class ChunkView(NamedTuple):
    """A Chunk record whose compressed data is a view into the file, not a copy."""

    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: memoryview


_CHUNK_HEAD = struct.Struct("<QQQII")


def parse_chunk(body: memoryview) -> ChunkView:
    """Parse the body of a Chunk record without copying its data."""
    start, end, size, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    pos = _CHUNK_HEAD.size
    if clen > 64 or pos + clen + 8 > len(body):
        raise ValueError("chunk compression name is malformed")
    compression = bytes(body[pos : pos + clen]).decode()
    pos += clen
    (dlen,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    if dlen != len(body) - pos:
        raise ValueError(f"chunk declares {dlen} data bytes but its record holds {len(body) - pos}")
    return ChunkView(start, end, size, crc, compression, body[pos:])


def parse_message(body: bytes | memoryview) -> RawMessage:
    """Parse the body of a Message record."""
    if len(body) < _MSG.size:
        raise ValueError("message record shorter than its fixed fields")
    ch, seq, log_t, pub_t = _MSG.unpack_from(body, 0)
    return RawMessage(ch, seq, log_t, pub_t, bytes(body[_MSG.size :]))


class CutRecord(EOFError):
    """A record header or body runs past the end of the bytes available."""

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.offset = offset


_MSG_REC = struct.Struct("<BQHIQQ")


def messages_in(data: bytes) -> list[RawMessage]:
    """Every Message record in decompressed chunk bytes, in one tight loop."""
    out: list[RawMessage] = []
    pos, n = 0, len(data)
    rec, unpack = _REC.unpack_from, _MSG_REC.unpack_from
    while pos < n:
        if n - pos < _REC.size:
            raise CutRecord(f"record header cut at offset {pos} of a chunk", pos)
        opcode, length = rec(data, pos)
        end = pos + _REC.size + length
        if end > n:
            raise CutRecord(f"record at offset {pos} of a chunk runs past the chunk", pos)
        if opcode == OP_MESSAGE:
            if length < _MSG.size:
                raise ValueError(f"message record at offset {pos} of a chunk is too short")
            _, _, ch, seq, log_t, pub_t = unpack(data, pos)
            out.append(RawMessage(ch, seq, log_t, pub_t, data[pos + _MSG_REC.size : end]))
        pos = end
    return out


INDEXED_MIN = 256  # messages in a chunk below which parsing record by record is faster
_INDEX_HEAD = struct.Struct("<HI")  # message index: channel id, byte length of its entries
MESSAGE_HEAD = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)  # a Message record up to its payload, packed: 31 bytes


class _Part(NamedTuple):
    """One channel's messages from one chunk, with their sequence numbers."""

    payloads: Payloads
    seq: NDArray[np.int64]
    ordered: bool  # already in (log time, sequence) order


def indexed_messages(data: bytes, index: dict[int, NDArray[np.uint64]]) -> dict[int, _Part] | None:
    """Messages of decompressed chunk bytes, located by the chunk's message indexes.

    None unless the indexed records are messages of the channels and times the index says
    and account for every byte of the chunk (so no message can be missed): then the caller
    parses the chunk record by record instead.
    """
    buf = np.frombuffer(data, np.uint8)
    if not index:
        return None
    labels = np.concatenate([np.full(len(e), cid, np.int64) for cid, e in index.items()])
    entries = np.concatenate(list(index.values()))
    if (entries[:, 1] > len(buf)).any():
        return None
    order = np.argsort(entries[:, 1], kind="stable")
    at = entries[order, 1].astype(np.int64)
    width = MESSAGE_HEAD.itemsize
    if len(at) == 0 or at[0] != 0 or (at > len(buf) - width).any():
        return None
    head = np.ascontiguousarray(buf[at[:, None] + np.arange(width)]).view(MESSAGE_HEAD)[:, 0]
    length = head["length"]
    if (
        (head["opcode"] != OP_MESSAGE).any()
        or (length < _MSG.size).any()
        or (length > len(buf)).any()
        or (head["channel"] != labels[order]).any()
        or (head["log_time"] != entries[order, 0]).any()
    ):
        return None
    end = at + _REC.size + length.astype(np.int64)
    if (at[1:] != end[:-1]).any() or end[-1] != len(buf):
        return None
    out = {}
    for cid in index:
        rows = labels[order] == cid
        t_ns = head["log_time"][rows].view(np.int64)
        size = length[rows].astype(np.int64) - _MSG.size
        payloads = Payloads.from_ranges(t_ns, buf, at[rows] + width, size)
        out[cid] = _Part(payloads, head["sequence"][rows].astype(np.int64), False)
    return out


def _linear_parts(data: bytes) -> dict[int, _Part]:
    """Messages of decompressed chunk bytes, record by record, grouped by channel and sorted."""
    by_channel: dict[int, list[RawMessage]] = {}
    for m in messages_in(data):
        by_channel.setdefault(m.channel_id, []).append(m)
    out = {}
    for cid, msgs in by_channel.items():
        msgs.sort(key=lambda m: (m.log_time, m.sequence))  # stable, like the indexed path
        log = np.array([m.log_time for m in msgs], np.uint64).view(np.int64)
        payloads = Payloads.from_lists(log, [m.data for m in msgs])
        out[cid] = _Part(payloads, np.array([m.sequence for m in msgs], np.int64), True)
    return out


def merge_parts(parts: list[_Part]) -> Payloads:
    """One channel's parts from several chunks as Payloads in (log time, sequence) order."""
    if not parts:
        return Payloads(np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(1, np.int64))
    if len(parts) == 1 and parts[0].ordered:
        return parts[0].payloads
    batch = parts[0].payloads if len(parts) == 1 else Payloads.concat([p.payloads for p in parts])
    log = batch.t_ns
    seq = np.concatenate([p.seq for p in parts])
    if np.all((log[1:] > log[:-1]) | ((log[1:] == log[:-1]) & (seq[1:] >= seq[:-1]))):
        return batch
    order = np.lexsort((seq, log.view(np.uint64)))  # stable: ties keep file order
    lengths = batch.lengths
    return Payloads.from_ranges(log[order], batch.data, batch.offsets[:-1][order], lengths[order])


def iter_records(
    buf: bytes | memoryview | mmap.mmap, start: int, end: int
) -> Iterator[tuple[int, int, memoryview]]:
    """Yield (offset, opcode, body) of every record in buf[start:end]; raise ValueError if cut."""
    view = memoryview(buf)
    pos = start
    while pos < end:
        if end - pos < _REC.size:
            raise CutRecord(f"record header cut at offset {pos}", pos)
        opcode, length = _REC.unpack_from(view, pos)
        if length > end - pos - _REC.size:
            raise CutRecord(
                f"record at offset {pos} declares {length} bytes but only "
                f"{end - pos - _REC.size} remain",
                pos,
            )
        body = view[pos + _REC.size : pos + _REC.size + length]
        yield pos, opcode, body
        pos += _REC.size + length


def decompress_chunk(chunk: Any, limits: Limits, *, partial: bool = False) -> bytes:
    """Decompress a chunk's records, bounded by its declared size and the limits; check its CRC."""
    size = int(chunk.uncompressed_size)
    if size > limits.max_chunk_bytes:
        raise ValueError(
            f"chunk declares {size} uncompressed bytes, over the limit of {limits.max_chunk_bytes}"
        )
    comp = chunk.compression
    data: bytes
    if comp == "":
        data = bytes(chunk.data)
    elif comp == "zstd":
        dctx = zstandard.ZstdDecompressor()
        if partial:
            data = dctx.decompressobj().decompress(chunk.data)[:size]
        else:
            data = dctx.decompress(chunk.data, max_output_size=size)
    elif comp == "lz4":
        dec = lz4.frame.LZ4FrameDecompressor()
        data = dec.decompress(chunk.data, max_length=size + 1)
        if not partial and not dec.eof:
            raise ValueError("lz4 chunk is incomplete or larger than it declares")
    else:
        raise ValueError(f"unsupported chunk compression {comp!r}")
    if partial:
        return data
    if len(data) != size:
        raise ValueError(f"chunk decompressed to {len(data)} bytes, not the declared {size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return data


class McapFile:
    """An MCAP file opened for defensive reading. Use as a context manager."""

    def __init__(self, path: str | Path, limits: Limits = DEFAULT_LIMITS) -> None:
        self.path = Path(path)
        self.limits = limits
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Channel] = {}
        self.chunk_indexes: list[Any] = []
        self.metadata_indexes: list[Any] = []
        self.statistics: Any = None
        self.header: Any = None
        self.has_summary = False
        self.summary_problem: str | None = None
        self._indexes: dict[int, dict[int, NDArray[np.uint64]] | None] = {}
        try:
            self._file = open(self.path, "rb")
        except OSError as err:
            raise InputError(f"Cannot open {self.path}: {err.strerror}.") from err
        try:
            size = self._file.seek(0, io.SEEK_END)
            if size < len(MAGIC):
                raise CorruptFileError(f"{self.path}: {size} bytes is too short to be MCAP.")
            self._mm: mmap.mmap | bytes = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
            self.size = size
            if self._mm[: len(MAGIC)] != MAGIC:
                raise CorruptFileError(
                    f"{self.path}: not an MCAP file (the first bytes are not the MCAP magic)."
                )
            self._read_header()
            self._read_summary()
        except BaseException:
            self.close()
            raise

    # -- context management -------------------------------------------------------------------
    def close(self) -> None:
        """Release the mmap and the file."""
        mm = getattr(self, "_mm", None)
        if isinstance(mm, mmap.mmap):
            # A traceback may still hold a memoryview into the map; then the GC closes it.
            with contextlib.suppress(BufferError):
                mm.close()
        self._file.close()

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _corrupt(self, offset: int, what: str) -> CorruptFileError:
        return CorruptFileError(
            f"{self.path}: corrupt MCAP at byte {offset}: {what}. "
            "Re-record or re-export the file, or ingest it with --salvage to keep what is intact."
        )

    # -- structure ----------------------------------------------------------------------------
    def _read_header(self) -> None:
        try:
            _off, op, body = next(iter_records(self._mm, len(MAGIC), self.size))
            if op != OP_HEADER:
                raise ValueError("the first record is not a Header")
            self.header = _parse(mr.Header, body)
        except (StopIteration, *PARSE_ERRORS) as err:
            raise self._corrupt(len(MAGIC), f"bad header ({err})") from err

    def _read_summary(self) -> None:
        """Load schemas, channels and indexes from the summary, when the file has one."""
        footer_at = self.size - len(MAGIC) - _REC.size - 20
        if footer_at < len(MAGIC) or self._mm[self.size - len(MAGIC) :] != MAGIC:
            self.summary_problem = "the file does not end with the MCAP magic (truncated?)"
            return
        try:
            op, length = _REC.unpack_from(self._mm, footer_at)
            if op != OP_FOOTER or length != 20:
                raise ValueError("no footer record before the closing magic")
            summary_start, _offsets_start, summary_crc = struct.unpack_from(
                "<QQI", self._mm, footer_at + _REC.size
            )
            if summary_start == 0:
                self.summary_problem = "the file has no summary section"
                return
            if not len(MAGIC) < summary_start <= footer_at:
                raise ValueError(f"summary start {summary_start} is outside the file")
            if summary_crc:
                crc = zlib.crc32(self._mm[summary_start : footer_at + _REC.size + 16])
                if crc != summary_crc:
                    raise ValueError("summary CRC mismatch")
            for _off, opcode, body in iter_records(self._mm, summary_start, footer_at):
                self._summary_record(opcode, body)
            self.has_summary = True
        except PARSE_ERRORS as err:
            self.summary_problem = f"the summary is corrupt ({err})"
            self.schemas.clear()
            self.channels.clear()
            self.chunk_indexes.clear()
            self.metadata_indexes.clear()

    def _summary_record(self, opcode: int, body: memoryview) -> None:
        if opcode == OP_SCHEMA:
            s = _parse(mr.Schema, body)
            self.schemas[s.id] = s
        elif opcode == OP_CHANNEL:
            self._add_channel(_parse(mr.Channel, body))
        elif opcode == OP_CHUNK_INDEX:
            ci = _parse(mr.ChunkIndex, body)
            if ci.chunk_start_offset + ci.chunk_length > self.size:
                raise ValueError("a chunk index points past the end of the file")
            self.chunk_indexes.append(ci)
        elif opcode == OP_METADATA_INDEX:
            mi = _parse(mr.MetadataIndex, body)
            if mi.offset + mi.length > self.size:
                raise ValueError("a metadata index points past the end of the file")
            self.metadata_indexes.append(mi)
        elif opcode == OP_STATISTICS:
            self.statistics = _parse(mr.Statistics, body)

    def _add_channel(self, c: Any) -> None:
        if c.schema_id == 0:
            schema = None
        elif c.schema_id in self.schemas:
            schema = self.schemas[c.schema_id]
        else:
            raise ValueError(f"channel {c.topic!r} refers to unknown schema {c.schema_id}")
        self.channels[c.id] = Channel(
            id=c.id,
            topic=c.topic,
            message_encoding=c.message_encoding,
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            schema_data=bytes(schema.data) if schema else b"",
            metadata=dict(c.metadata),
        )

    # -- reading ------------------------------------------------------------------------------
    def topics(self) -> dict[str, Channel]:
        """Channels by topic (summary only)."""
        return {c.topic: c for c in self.channels.values()}

    def metadata(self) -> list[tuple[str, dict[str, str]]]:
        """All metadata records, from the index when there is one, else by a linear scan."""
        if not self.has_summary:
            return [(name, data) for kind, (name, data) in self.walk() if kind == "metadata"]
        out = []
        for mi in self.metadata_indexes:
            try:
                _off, op, body = next(iter_records(self._mm, mi.offset, mi.offset + mi.length))
                if op != OP_METADATA:
                    raise ValueError("the metadata index does not point at a metadata record")
                rec = _parse(mr.Metadata, body)
            except (StopIteration, *PARSE_ERRORS) as err:
                raise self._corrupt(mi.offset, f"bad metadata record ({err})") from err
            out.append((rec.name, dict(rec.metadata)))
        return out

    def read_chunk(self, ci: Any) -> Iterator[RawMessage]:
        """Yield the messages of the chunk an index points at, verifying its CRC."""
        data = self._chunk_data(ci)
        try:
            msgs = messages_in(data)
        except PARSE_ERRORS as err:
            raise self._corrupt(ci.chunk_start_offset, f"bad chunk ({err})") from err
        yield from msgs

    def _chunk_data(self, ci: Any) -> bytes:
        """The decompressed, CRC-checked records of the chunk an index points at."""
        start = ci.chunk_start_offset
        try:
            _off, op, body = next(iter_records(self._mm, start, start + ci.chunk_length))
            if op != OP_CHUNK:
                raise ValueError("the chunk index does not point at a chunk")
            return decompress_chunk(parse_chunk(body), self.limits)
        except (StopIteration, *PARSE_ERRORS) as err:
            raise self._corrupt(start, f"bad chunk ({err})") from err

    def _message_index(self, ci: Any) -> dict[int, NDArray[np.uint64]] | None:
        """(log time, offset) entries per channel of a chunk's message indexes.

        None unless the index records follow the chunk directly and are exactly those its
        chunk index lists (as edopipe writes them). Parsed once per chunk: a stage that reads a
        chunk and then copies it asks twice.
        """
        key = ci.chunk_start_offset
        if key not in self._indexes:
            self._indexes[key] = self._parse_message_index(ci)
        return self._indexes[key]

    def _parse_message_index(self, ci: Any) -> dict[int, NDArray[np.uint64]] | None:
        end = ci.chunk_start_offset + ci.chunk_length
        stop = end + ci.message_index_length
        if stop > self.size:
            return None
        out, seen = {}, {}
        try:
            for off, op, body in iter_records(self._mm, end, stop):
                if op != OP_MESSAGE_INDEX:
                    return None
                ch, size = _INDEX_HEAD.unpack_from(body, 0)
                if size != len(body) - _INDEX_HEAD.size or size % 16:
                    return None
                seen[ch] = off
                out[ch] = np.frombuffer(body[_INDEX_HEAD.size :], "<u8").reshape(-1, 2).copy()
        except PARSE_ERRORS:
            return None
        return out if seen == dict(ci.message_index_offsets) else None

    def raw_chunk(self, ci: Any) -> tuple[bytes, bytes, dict[int, int]] | None:
        """A chunk record, the message index records right after it, and its message counts.

        None when the indexes are not laid out as :meth:`_message_index` requires, so the bytes
        cannot be copied as they are.
        """
        index = self._message_index(ci)
        if index is None:
            return None
        start, end = ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length
        stop = end + ci.message_index_length
        counts = {cid: len(e) for cid, e in index.items()}
        return bytes(self._mm[start:end]), bytes(self._mm[end:stop]), counts

    def read_payloads(
        self,
        channel_ids: Iterable[int],
        *,
        keep_channels: Iterable[int] = (),
        indexed_min: int | None = None,
    ) -> dict[int, Payloads]:
        """Messages of the given channels as :class:`Payloads`, in log-time order per channel.

        Only the chunks whose index lists one of the channels are read; ``keep_channels`` are
        returned too from those chunks. A chunk is parsed through its message indexes when they
        account for all of it (files edopipe writes) and hold at least ``indexed_min`` messages
        (default :data:`INDEXED_MIN`), else record by record.
        """
        wanted = set(channel_ids)
        keep = wanted | set(keep_channels)
        minimum = INDEXED_MIN if indexed_min is None else indexed_min
        if not self.has_summary:
            raise InputError(f"{self.path} has no summary; read it with walk() instead.")
        parts: dict[int, list[_Part]] = {cid: [] for cid in keep}
        for ci in sorted(self.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if not wanted & set(ci.message_index_offsets):
                continue
            data = self._chunk_data(ci)
            # (a message index holds 15 bytes of headers per channel and 16 per message)
            index = None if ci.message_index_length < 16 * minimum else self._message_index(ci)
            got = None if index is None else indexed_messages(data, index)
            if got is None:
                try:
                    got = _linear_parts(data)
                except PARSE_ERRORS as err:
                    raise self._corrupt(ci.chunk_start_offset, f"bad chunk ({err})") from err
            for cid in keep & got.keys():
                parts[cid].append(got[cid])
        return {cid: merge_parts(p) for cid, p in parts.items()}

    def iter_messages(
        self,
        channel_ids: Iterable[int] | None = None,
        *,
        keep_channels: Iterable[int] | None = None,
    ) -> Iterator[RawMessage]:
        """Yield messages of the given channels (all when None), in log-time order per channel.

        With a summary only the chunks whose index lists one of the channels are read;
        ``keep_channels`` widens what is yielded from those chunks without reading more.
        """
        wanted = None if channel_ids is None else set(channel_ids)
        keep = wanted if keep_channels is None or wanted is None else wanted | set(keep_channels)
        if not self.has_summary:
            for kind, msg in self.walk():
                if kind == "message" and (keep is None or msg.channel_id in keep):
                    yield msg
            return
        batch: list[RawMessage] = []
        for ci in sorted(self.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if wanted is not None and not wanted & set(ci.message_index_offsets):
                continue
            batch.extend(m for m in self.read_chunk(ci) if keep is None or m.channel_id in keep)
        batch.sort(key=lambda m: (m.channel_id, m.log_time, m.sequence))
        yield from batch

    def walk(
        self, *, salvage: bool = False, losses: list[Loss] | None = None
    ) -> Iterator[tuple[str, Any]]:
        """Linear pass over the data section, verifying every CRC on the way.

        Yields ("schema", rec), ("channel", Channel), ("message", RawMessage) and
        ("metadata", (name, data)). Strict mode raises CorruptFileError at the first problem;
        salvage mode appends a :class:`Loss` to ``losses`` and stops there, keeping every
        complete message before it (and the complete messages of a cut chunk).
        """
        pending_index: dict[int, int] = {}
        channels: dict[int, Channel] = {}
        self.channels_seen = channels
        pos = len(MAGIC)
        try:
            for pos, opcode, body in iter_records(self._mm, len(MAGIC), self.size):
                if opcode == OP_SCHEMA:
                    s = _parse(mr.Schema, body)
                    self.schemas[s.id] = s
                    yield "schema", s
                elif opcode == OP_CHANNEL:
                    before = dict(self.channels)
                    self._add_channel(_parse(mr.Channel, body))
                    new = {k: v for k, v in self.channels.items() if k not in before}
                    for c in new.values():
                        channels[c.id] = c
                        yield "channel", c
                elif opcode == OP_MESSAGE:
                    yield "message", parse_message(body)
                elif opcode == OP_CHUNK:
                    chunk = parse_chunk(body)
                    data = decompress_chunk(chunk, self.limits)
                    for _o, op2, b2 in iter_records(data, 0, len(data)):
                        if op2 == OP_SCHEMA:
                            s = _parse(mr.Schema, b2)
                            self.schemas[s.id] = s
                        elif op2 == OP_CHANNEL:
                            c = _parse(mr.Channel, b2)
                            if c.id not in self.channels:
                                self._add_channel(c)
                                channels[c.id] = self.channels[c.id]
                                yield "channel", self.channels[c.id]
                        elif op2 == OP_MESSAGE:
                            yield "message", parse_message(b2)
                elif opcode == OP_MESSAGE_INDEX:
                    mi = _parse(mr.MessageIndex, body)
                    pending_index[mi.channel_id] = len(mi.records)
                elif opcode == OP_METADATA:
                    rec = _parse(mr.Metadata, body)
                    yield "metadata", (rec.name, dict(rec.metadata))
                elif opcode == OP_DATA_END:
                    (crc,) = struct.unpack_from("<I", body, 0)
                    if crc and zlib.crc32(self._mm[:pos]) != crc:
                        raise ValueError("data section CRC mismatch")
                    return
                elif opcode == OP_FOOTER:
                    return
            raise EOFError("the file ends before its data-end record")
        except PARSE_ERRORS as err:
            # A cut record is reported where it starts, not at the record before it.
            if isinstance(err, CutRecord) and err.offset > pos:
                pos = err.offset
            if not salvage:
                raise self._corrupt(pos, str(err)) from err
            loss = Loss(offset=pos, reason=str(err), lost_bytes=self.size - pos, unknown_tail=True)
            yield from self._salvage_cut_chunk(pos, loss)
            if losses is not None:
                losses.append(loss)

    def _salvage_cut_chunk(self, pos: int, loss: Loss) -> Iterator[tuple[str, Any]]:
        """Recover the complete messages at the start of a chunk cut off at ``pos``."""
        try:
            if self._mm[pos] != OP_CHUNK or self.size - pos < _REC.size + 32:
                return
            view = memoryview(self._mm)[pos + _REC.size :]
            stream = ReadDataStream(io.BytesIO(bytes(view[:32])))
            stream.read8()
            stream.read8()
            usize = stream.read8()
            stream.read4()
            clen = stream.read4()
            if clen > 16:
                return
            comp = bytes(view[32 : 32 + clen]).decode()
            data_start = 32 + clen + 8
            fake = mr.Chunk(
                compression=comp,
                data=bytes(view[data_start:]),
                message_start_time=0,
                message_end_time=0,
                uncompressed_crc=0,
                uncompressed_size=usize,
            )
            data = decompress_chunk(fake, self.limits, partial=True)
        except Exception:
            return
        view2 = memoryview(data)
        p = 0
        while p + _REC.size <= len(data):
            op, length = _REC.unpack_from(view2, p)
            if length > len(data) - p - _REC.size:
                break
            b = view2[p + _REC.size : p + _REC.size + length]
            try:
                if op == OP_CHANNEL:
                    c = _parse(mr.Channel, b)
                    if c.id not in self.channels:
                        self._add_channel(c)
                        yield "channel", self.channels[c.id]
                elif op == OP_SCHEMA:
                    s = _parse(mr.Schema, b)
                    self.schemas[s.id] = s
                elif op == OP_MESSAGE:
                    yield "message", parse_message(b)
            except PARSE_ERRORS:
                break
            p += _REC.size + length
        loss.reason += "; recovered the complete messages at the start of the cut chunk"
