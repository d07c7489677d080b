"""MCAP records parsed by the stock ``mcap`` reader, kept inside their declared lengths, and
bounded chunk decompression. See :mod:`edopipe.io.mcapfile` for why each piece is ours.

Two record types are parsed here, not by the stock reader: Message records inside a chunk
(:func:`chunk_records`) and the entries of MessageIndex records. They are most of the records
of an episode (a 1 kHz wrench is a thousand messages and a thousand index entries a second),
and the stock reader parses every field through a Python stream, at about 3.4 µs a message;
here a message is one ``struct.unpack_from`` and an index one ``struct.iter_unpack``. Every other
record, and every other field, is the stock reader's. Both parsers are checked against the
stock reader on random and damaged records in ``tests/io/test_mcaprecords.py``.
"""

from __future__ import annotations

import io
import mmap
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import lz4.frame
import zstandard
from isal.isal_zlib import crc32
from mcap import records as mr
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.stream_reader import StreamReader

MAGIC = b"\x89MCAP0\r\n"
FOOTER_LEN = 1 + 8 + 20  # a Footer record
_APPLICATION = 0x80  # opcodes 0x80-0xFF are reserved for application extensions

DATA_OPS = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    }
)
CHUNK_OPS = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE})
SUMMARY_OPS = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX,
        Opcode.METADATA_INDEX,
        Opcode.STATISTICS,
        Opcode.SUMMARY_OFFSET,
    }
)

PARSE_ERRORS = (
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    OverflowError,
    UnicodeDecodeError,
    McapError,
    struct.error,
    zstandard.ZstdError,
    RuntimeError,
    MemoryError,
)


class RawMessage(NamedTuple):
    """One message as stored: channel id, sequence, log and publish time [ns], payload."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


class Limits(NamedTuple):
    """Upper bounds on what a file may make the reader allocate (or, for disk, write)."""

    max_chunk_bytes: int = 1 << 30
    max_message_bytes: int = 1 << 30
    # One storage file of a rosbag2 bag compressed in ``file`` mode, decompressed to a temporary
    # file on disk (not memory): 64 GiB by default. ``message`` mode uses max_message_bytes.
    max_bag_file_bytes: int = 64 << 30

    @property
    def record_bytes(self) -> int:
        """The record size limit given to the stock reader: a chunk or a message and its fields."""
        return max(self.max_chunk_bytes, self.max_message_bytes) + (1 << 16)


DEFAULT_LIMITS = Limits()


class Bad(Exception):
    """A problem at a byte offset; ``cut`` when the bytes end inside the record there."""

    def __init__(self, offset: int, what: str, *, cut: bool = False) -> None:
        super().__init__(what)
        self.offset = offset
        self.what = what
        self.cut = cut


_VIEW_MIN = 1 << 16  # reads of a file's map this long are views (a chunk's data), not copies


class View:
    """What the stock reader reads from: a buffer, a position and the end of the record read.

    Long reads from a file's map (a chunk's compressed data) are memoryviews, so that checking
    an episode at open costs its CRC, not a copy of every chunk.
    """

    def __init__(self, buf: Any, start: int, end: int) -> None:
        self.buf, self.pos, self.end, self.limit = buf, start, end, end
        self.record = start
        self._map = isinstance(buf, mmap.mmap)

    def read(self, n: int = -1) -> Any:
        stop = self.limit if n < 0 else self.pos + n
        if stop > self.limit:
            if self.limit < self.end:
                raise Bad(self.record, "a field runs past the end of its record")
            raise Bad(self.record, "the bytes end inside a record (cut?)", cut=True)
        if self._map and stop - self.pos >= _VIEW_MIN:
            data: Any = memoryview(self.buf)[self.pos : stop]
        else:
            data = bytes(self.buf[self.pos : stop])
        self.pos = stop
        return data


def _op_name(opcode: int) -> str:
    try:
        return f"0x{opcode:02x} ({Opcode(opcode).name})"
    except ValueError:
        return f"0x{opcode:02x}"


@dataclass(frozen=True)
class _Rules:
    """What may appear in a range of records: the opcodes allowed, where it is (for messages),
    the size limits, and whether it is the data section (magic first, DataEnd last)."""

    allowed: frozenset[int]
    where: str
    limits: Limits
    data_section: bool = False


class _Checked(StreamReader):
    """The stock stream reader, made to keep every record inside the length it declares.

    Its own CRC check is off: the stock reader runs ``zlib.crc32`` over every field it reads,
    at about 3 GB/s here; :func:`records` checks the data-section CRC in one pass of ISA-L's
    ``crc32`` (same polynomial, about 10 GB/s) over the mapped bytes instead, and
    :func:`decompress_chunk` checks chunk CRCs with it too.

    The stock record classes read their fields from a stream one ``read`` at a time. Records
    in memory (a chunk's records) are read from an ``io.BytesIO`` over the buffer, whose reads
    are C calls; in a file's map, each record's body is read once, inside its declared length,
    and its fields from a ``BytesIO`` over that body. Only chunk and attachment records are
    parsed from the map itself, through :class:`View`, so that their data stays a view.
    Either way the record must fill exactly the length it declares.
    """

    def __init__(self, buf: Any, start: int, end: int, rules: _Rules) -> None:
        self.end = end
        source: Any
        if isinstance(buf, mmap.mmap):
            self.view: View | None = View(buf, start, end)
            source = self.view
        else:
            self.view = None
            source = io.BytesIO(buf if isinstance(buf, bytes) else bytes(buf))
            source.seek(start)
        self.source = source
        super().__init__(
            source,
            skip_magic=not rules.data_section,
            emit_chunks=True,
            validate_crcs=False,
            record_size_limit=rules.limits.record_bytes,
        )
        self.allowed, self.where = rules.allowed, rules.where
        self.opcode = 0
        self.record = start

    @property
    def pos(self) -> int:
        """Where the next record starts (or the current one's fields have got to)."""
        return self.view.pos if self.view is not None else int(self.source.tell())

    def _read_record(self, opcode: int, length: int) -> Any:
        pos = self.pos
        start = pos - 9
        self.record, self.opcode = start, opcode
        if opcode not in self.allowed and opcode < _APPLICATION:
            raise Bad(start, f"record type {_op_name(opcode)} is not allowed in {self.where}")
        if length > self.end - pos:
            raise Bad(
                start,
                f"a {_op_name(opcode)} record declares {length} bytes but only "
                f"{self.end - pos} remain (the file is cut, or the length lies)",
                cut=True,
            )
        rec: Any
        if opcode == Opcode.MESSAGE_INDEX:
            rec, filled = _message_index(self._stream.read(length)), length
        elif self.view is None:
            rec = super()._read_record(opcode, length)
            filled = self.pos - pos
        elif opcode in _VIEWED:
            v = self.view
            v.record, v.limit = start, pos + length
            rec = super()._read_record(opcode, length)
            filled = v.pos - pos
            v.limit = v.end
        else:
            outer = self._stream
            self._stream = ReadDataStream(io.BytesIO(outer.read(length)))
            try:
                rec = super()._read_record(opcode, length)
                filled = self._stream.count
            finally:
                self._stream = outer
        if filled != length:
            raise Bad(
                start,
                f"a {_op_name(opcode)} record declares {length} bytes but its fields fill {filled}",
            )
        return rec


_VIEWED = frozenset({Opcode.CHUNK, Opcode.ATTACHMENT})  # records parsed from the map itself
_INDEX_HEAD = struct.Struct("<HI")  # channel id, byte length of the entries
_INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset of the message in the chunk
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time
_MESSAGE_FIELDS = _MESSAGE_HEAD.size - 9
_MESSAGE = int(Opcode.MESSAGE)


def _message_index(body: Any) -> mr.MessageIndex:
    """A MessageIndex record from its body: u16 channel, u32 length, (u64 time, u64 offset)s.

    The stock reader reads each entry as two ``read8`` calls; here all are one ``iter_unpack``.
    The entries must fill the body exactly.
    """
    if len(body) < _INDEX_HEAD.size:
        raise ValueError(f"its body is {len(body)} bytes, shorter than its 6 bytes of fields")
    channel_id, n = _INDEX_HEAD.unpack_from(body)
    if n % 16 or _INDEX_HEAD.size + n != len(body):
        raise ValueError(
            f"its entries declare {n} bytes, but {len(body) - _INDEX_HEAD.size} follow and an "
            "entry is 16"
        )
    return mr.MessageIndex(channel_id, list(_INDEX_ENTRY.iter_unpack(body[_INDEX_HEAD.size :])))


def chunk_records(data: bytes, limits: Limits) -> Iterator[tuple[int, int, Any]]:
    """(offset, end, record) of a chunk's decompressed records; messages as :class:`RawMessage`.

    A Message record (opcode, u64 length, u16 channel, u32 sequence, u64 log time, u64 publish
    time, then the payload up to the declared length) is read with one ``struct.unpack_from``.
    Schema and Channel records go to the stock reader, application opcodes (0x80-0xFF) are
    skipped, and any other opcode is an error, as in :func:`records`. Raises :class:`Bad`, with
    ``cut`` when the bytes end inside a record (salvage of a cut chunk stops there).
    """
    unpack = _MESSAGE_HEAD.unpack_from
    pos, end = 0, len(data)
    while pos < end:
        if end - pos < 9:
            raise Bad(pos, "the bytes end inside a record (cut?)", cut=True)
        opcode = data[pos]
        if opcode != _MESSAGE:
            length = int.from_bytes(data[pos + 1 : pos + 9], "little")
            stop = pos + 9 + length
            if opcode >= _APPLICATION and stop <= end:
                pos = stop
                continue
            one = records(data, pos, min(stop, end), CHUNK_OPS, "a chunk", limits)
            for _o, done, rec in one:
                yield pos, done, rec
            pos = stop
            continue
        if end - pos < _MESSAGE_HEAD.size:
            length = int.from_bytes(data[pos + 1 : pos + 9], "little")
            if length >= _MESSAGE_FIELDS:
                raise Bad(pos, "the bytes end inside a record (cut?)", cut=True)
        else:
            _op, length, channel_id, sequence, log_time, publish_time = unpack(data, pos)
        stop = pos + 9 + length
        if length < _MESSAGE_FIELDS:
            raise Bad(
                pos,
                f"a 0x05 (MESSAGE) record declares {length} bytes but its fields fill "
                f"{_MESSAGE_FIELDS} before its payload",
            )
        if stop > end:
            raise Bad(
                pos,
                f"a 0x05 (MESSAGE) record declares {length} bytes but only {end - pos - 9} "
                "remain (the file is cut, or the length lies)",
                cut=True,
            )
        yield (
            pos,
            stop,
            RawMessage(
                channel_id, sequence, log_time, publish_time, data[pos + _MESSAGE_HEAD.size : stop]
            ),
        )
        pos = stop


def records(
    buf: Any,
    start: int,
    end: int,
    allowed: frozenset[int],
    where: str,
    limits: Limits,
    *,
    data_section: bool = False,
) -> Iterator[tuple[int, int, Any]]:
    """(offset, end, record) of the records of buf[start:end], parsed by the stock reader.

    Raises :class:`Bad` at the first problem. The data section starts at the magic and ends at
    its DataEnd record, whose CRC (when not zero) must be that of every byte before it; other
    ranges end at ``end``.
    """
    reader = _Checked(buf, start, end, _Rules(allowed, where, limits, data_section))
    it = reader.records
    while True:
        at = reader.pos
        if not data_section and at >= end:
            return
        reader.record = at
        if reader.view is not None:
            reader.view.record = at
        elif end - at < 9:
            raise Bad(at, "the bytes end inside a record (cut?)", cut=True)
        try:
            rec = next(it)
        except StopIteration:
            return
        except Bad:
            raise
        except RecordLengthLimitExceeded as err:
            raise Bad(reader.record, f"{err}, the record size limit of Limits") from err
        except PARSE_ERRORS as err:
            what = str(err) or type(err).__name__
            bad = f"a {_op_name(reader.opcode)} record is malformed ({what})"
            raise Bad(reader.record, bad) from err
        if (
            data_section
            and isinstance(rec, mr.DataEnd)
            and rec.data_section_crc
            and rec.data_section_crc != crc32(memoryview(buf)[start : reader.record])
        ):
            raise Bad(reader.record, "the data-section CRC does not match")
        yield reader.record, reader.pos, rec
        if isinstance(rec, mr.DataEnd):
            return


def _inflate(chunk: Any, size: int, *, partial: bool) -> bytes:
    """At most ``size`` bytes of a chunk's records (``size + 1`` when it holds more)."""
    comp, data = chunk.compression, chunk.data
    if comp == "":
        return bytes(data[: size + 1])
    if comp == "zstd":
        if not partial:
            declared = zstandard.frame_content_size(data)
            if declared >= 0 and declared != size:
                raise ValueError(f"its zstd frame declares {declared} bytes, the chunk {size}")
        reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
        out = bytearray()
        while len(out) <= size:
            try:
                piece = reader.read(size + 1 - len(out))
            except zstandard.ZstdError:
                if partial:
                    break
                raise
            if not piece:
                break
            out += piece
        return bytes(out)
    if comp == "lz4":
        dec = lz4.frame.LZ4FrameDecompressor()
        try:
            out_lz4: bytes = dec.decompress(data, max_length=size + 1)
        except RuntimeError:
            if partial:
                return b""
            raise
        if not partial and len(out_lz4) == size and not dec.eof:
            raise ValueError("its lz4 frame does not end where the chunk says")
        return out_lz4
    raise ValueError(f"its compression {comp!r} is not none, lz4 or zstd")


def decompress_chunk(chunk: Any, limits: Limits, *, partial: bool = False) -> bytes:
    """A chunk's records: the declared size capped first, the output capped at it, CRC checked.

    ``partial`` (salvage of a cut chunk) returns what decodes of the first declared bytes,
    with no size or CRC check.
    """
    size = int(chunk.uncompressed_size)
    if size > limits.max_chunk_bytes:
        raise ValueError(
            f"the chunk declares {size} uncompressed bytes, over the limit of "
            f"{limits.max_chunk_bytes} (Limits.max_chunk_bytes); it is refused as a possible "
            "decompression bomb"
        )
    data = _inflate(chunk, size, partial=partial)
    if partial:
        return data[:size]
    if len(data) != size:
        more = "more than" if len(data) > size else f"{len(data)} bytes, not"
        raise ValueError(f"the chunk decompresses to {more} the {size} bytes it declares")
    if chunk.uncompressed_crc and crc32(data) != chunk.uncompressed_crc:
        raise ValueError("the chunk CRC does not match its records")
    return data
