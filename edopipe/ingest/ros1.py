"""ROS 1 bags (format 2.0), read through ``rosbags.rosbag1.Reader`` with bounded decompression.

What rosbags lacks, and what this module adds:

* **Declared sizes.** rosbags trusts every length in the file. Before it reads a byte,
  :func:`check_ros1_layout` walks the bag header, the index section, every chunk header and every
  index-data record, checking each declared length against the bytes that remain and each chunk's
  declared uncompressed size against ``options.limits.max_chunk_bytes``.
* **Bounded decompression.** rosbags decompresses a whole chunk with ``bz2.decompress`` or
  ``lz4.frame.decompress``, whatever it inflates to. The reader here is rosbags' own, with its
  ``read_chunk`` extended to hand back a decompressor that stops at the chunk's checked size (a
  decompression bomb fails, it does not allocate). ``rosbags.highlevel.AnyReader`` is not used
  for ROS 1: it builds its own ``rosbag1.Reader``, so the bound cannot be put in, and it rebuilds
  the types of every topic from the definitions the bag embeds, where edopipe deserialises the
  standard ROS 1 Noetic types and refuses a role topic whose md5 differs from theirs.
* **Salvage.** rosbags refuses an unindexed or damaged bag. With ``options.salvage`` a linear scan
  replaces the reader: it keeps every message before the first damage (also of an unindexed bag
  left by a crashed recorder) and reports the loss.

Not bounded beyond the file size: the reader's in-memory index (one small entry per message, some
100 bytes per 12 file bytes) and the connection headers.
"""

from __future__ import annotations

import bz2
import mmap
import struct
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import lz4.frame
from rosbags.rosbag1 import Reader
from rosbags.rosbag1.reader import Chunk
from rosbags.typesys.msg import normalize_msgtype

from edopipe.errors import CorruptFileError, InputError
from edopipe.ingest.base import ConvertReport, IngestOptions, Sink, SourceKind
from edopipe.ingest.ros import NS, Assembler, guarded, resolve_roles, ros1_typestore
from edopipe.io.mcapfile import Limits
from edopipe.io.salvage import Loss

__all__ = ["Ros1Chunk", "check_ros1_layout", "convert_ros1_bag"]

_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_MAX_RECORD_HEADER = 1 << 20  # real record headers are a few dozen bytes
_OP_MSG, _OP_BAG, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONN = 2, 3, 4, 5, 6, 7
_ROS1_ERRORS = (
    ValueError,
    EOFError,
    struct.error,
    KeyError,
    UnicodeDecodeError,
    OSError,
    RuntimeError,  # lz4
)


@dataclass(frozen=True)
class Ros1Chunk:
    """A ROS 1 chunk whose header was checked: where it is and what it declares."""

    pos: int
    compression: str
    size: int  # declared uncompressed bytes
    data_pos: int
    data_len: int


def _ros1_record(buf: Any, pos: int, end: int) -> tuple[dict[str, bytes], int, int]:
    """Header fields, data offset and data length of the record at ``pos``, bounded by ``end``."""
    if end - pos < 4:
        raise EOFError(f"the record at byte {pos} is cut off")
    (hlen,) = struct.unpack_from("<I", buf, pos)
    if hlen > min(_MAX_RECORD_HEADER, end - pos - 4):
        raise EOFError(
            f"the record at byte {pos} declares a {hlen}-byte header; {end - pos - 4} remain"
        )
    raw = bytes(buf[pos + 4 : pos + 4 + hlen])
    fields: dict[str, bytes] = {}
    i = 0
    while i < hlen:
        if hlen - i < 4:
            raise ValueError(f"the header of the record at byte {pos} is malformed")
        (n,) = struct.unpack_from("<I", raw, i)
        i += 4
        name, sep, value = raw[i : i + n].partition(b"=")
        if n > hlen - i or not sep:
            raise ValueError(f"the header of the record at byte {pos} is malformed")
        fields[name.decode("ascii")] = value
        i += n
    dpos = pos + 4 + hlen
    if end - dpos < 4:
        raise EOFError(f"the record at byte {pos} is cut off before its data")
    (dlen,) = struct.unpack_from("<I", buf, dpos)
    if dlen > end - dpos - 4:
        raise EOFError(
            f"the record at byte {pos} declares {dlen} data bytes; only {end - dpos - 4} remain"
        )
    return fields, dpos + 4, dlen


def _field(fields: Mapping[str, bytes], name: str, fmt: str, pos: int) -> int:
    value = fields.get(name)
    if value is None or len(value) != struct.calcsize(fmt):
        raise ValueError(f"the record at byte {pos} lacks a valid {name!r} field")
    return int(struct.unpack(fmt, value)[0])


def _ros1_chunk_header(buf: Any, pos: int, end: int, limits: Limits) -> Ros1Chunk:
    fields, dpos, dlen = _ros1_record(buf, pos, end)
    if _field(fields, "op", "<B", pos) != _OP_CHUNK:
        raise ValueError(f"the record at byte {pos} is not a chunk")
    comp = fields.get("compression", b"").decode("ascii")
    size = _field(fields, "size", "<I", pos)
    if comp not in ("none", "bz2", "lz4"):
        raise ValueError(f"the chunk at byte {pos} uses the unsupported compression {comp!r}")
    if size > limits.max_chunk_bytes:
        raise ValueError(
            f"the chunk at byte {pos} declares {size} uncompressed bytes, over the limit of "
            f"{limits.max_chunk_bytes}"
        )
    if comp == "none" and size != dlen:
        raise ValueError(
            f"the uncompressed chunk at byte {pos} declares {size} bytes but holds {dlen}"
        )
    return Ros1Chunk(pos, comp, size, dpos, dlen)


def _ros1_decompress(chunk: Ros1Chunk, data: bytes, *, partial: bool = False) -> bytes:
    """Decompress a chunk's data, never producing more than its declared size."""
    if chunk.compression == "none":
        out = bytes(data)
    elif chunk.compression == "bz2":
        dec: Any = bz2.BZ2Decompressor()
        out = dec.decompress(data, max_length=chunk.size + 1)
    else:
        dec = lz4.frame.LZ4FrameDecompressor()
        out = dec.decompress(data, max_length=chunk.size + 1)
    if partial:
        return out[: chunk.size]
    if len(out) != chunk.size or (chunk.compression != "none" and not dec.eof):
        raise ValueError(
            f"the chunk at byte {chunk.pos} does not decompress to its declared {chunk.size} bytes"
        )
    return out


@contextmanager
def _mapped(path: Path) -> Iterator[mmap.mmap]:
    """The bytes of a ROS 1 bag, memory-mapped read-only."""
    try:
        fh = open(path, "rb")
    except OSError as err:
        raise InputError(f"Cannot read {path}: {err.strerror}.") from err
    with fh:
        if fh.seek(0, 2) < len(_ROS1_MAGIC) + 8:
            raise CorruptFileError(f"{path}: too short to be a ROS 1 bag.")
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            yield mm


def check_ros1_layout(path: Path, limits: Limits) -> dict[int, Ros1Chunk]:
    """Check every declared size of a ROS 1 bag's header, index and chunk headers; return chunks."""
    with _mapped(path) as mm:
        return _check_ros1(mm, path, limits)


def _ros1_start(mm: Any, path: Path) -> tuple[int, int, int, int]:
    """(index_pos, conn_count, chunk_count, first record after the bag header)."""
    if mm[: len(_ROS1_MAGIC)] != _ROS1_MAGIC:
        raise CorruptFileError(f"{path}: not a ROS 1 bag of version 2.0 (bad magic).")
    start = len(_ROS1_MAGIC)
    fields, dpos, dlen = _ros1_record(mm, start, len(mm))
    if _field(fields, "op", "<B", start) != _OP_BAG:
        raise ValueError(f"the record at byte {start} is not the bag header")
    return (
        _field(fields, "index_pos", "<Q", start),
        _field(fields, "conn_count", "<I", start),
        _field(fields, "chunk_count", "<I", start),
        dpos + dlen,
    )


def _corrupt_ros1(path: Path, err: BaseException) -> CorruptFileError:
    return CorruptFileError(
        f"{path}: corrupt ROS 1 bag: {err}. Check it with `rosbag check`, repair it with "
        "`rosbag reindex`, or ingest it with --salvage to keep what is intact."
    )


def _check_ros1(mm: Any, path: Path, limits: Limits) -> dict[int, Ros1Chunk]:
    size = len(mm)
    try:
        index_pos, conn_count, chunk_count, first = _ros1_start(mm, path)
        if index_pos == 0:
            raise CorruptFileError(
                f"{path}: the ROS 1 bag has no index (its recorder did not close it). Repair it "
                "with `rosbag reindex`, or ingest it with --salvage to keep what is intact."
            )
        if not first <= index_pos <= size:
            raise ValueError(f"the index position {index_pos} is outside the file")
        conns = 0
        infos: list[tuple[int, int]] = []
        pos = index_pos
        while pos < size:
            fields, dpos, dlen = _ros1_record(mm, pos, size)
            op = _field(fields, "op", "<B", pos)
            if op == _OP_CONN:
                conns += 1
            elif op == _OP_CHUNK_INFO:
                count = _field(fields, "count", "<I", pos)
                if _field(fields, "ver", "<I", pos) != 1 or dlen != 8 * count:
                    raise ValueError(f"the chunk info at byte {pos} is malformed")
                infos.append((_field(fields, "chunk_pos", "<Q", pos), count))
            else:
                raise ValueError(f"unexpected record type {op} in the index at byte {pos}")
            pos = dpos + dlen
        if conns < conn_count or len(infos) < chunk_count:
            raise ValueError(
                f"the index holds {conns} connections and {len(infos)} chunk infos, not the "
                f"{conn_count} and {chunk_count} the bag header declares"
            )
        chunks: dict[int, Ros1Chunk] = {}
        for chunk_pos, count in infos:
            if not first <= chunk_pos < index_pos:
                raise ValueError(f"a chunk info points at byte {chunk_pos}, outside the data")
            chunk = _ros1_chunk_header(mm, chunk_pos, index_pos, limits)
            pos = chunk.data_pos + chunk.data_len
            for _ in range(count):
                fields, dpos, dlen = _ros1_record(mm, pos, index_pos)
                n = _field(fields, "count", "<I", pos)
                if _field(fields, "op", "<B", pos) != _OP_INDEX or dlen != 12 * n:
                    raise ValueError(f"the index data at byte {pos} is malformed")
                pos = dpos + dlen
            chunks[chunk_pos] = chunk
        return chunks
    except _ROS1_ERRORS as err:
        raise _corrupt_ros1(path, err) from err


def _md5_check(topic: str, msgtype: str, digest: str, path: Path) -> None:
    want = ros1_typestore().generate_msgdef(msgtype)[1]
    if digest and digest != "*" and digest != want:
        raise InputError(
            f"{path}: topic {topic} has a {msgtype} definition with md5 {digest}, not the "
            f"standard {want}; edopipe reads only the standard message."
        )


def _ros1_connection(
    fields: Mapping[str, bytes], data: bytes, pos: int
) -> tuple[int, str, str, str]:
    conn = _field(fields, "conn", "<I", pos)
    topic = fields.get("topic", b"").decode()
    inner: dict[str, bytes] = {}
    i = 0
    while i + 4 <= len(data):
        (n,) = struct.unpack_from("<I", data, i)
        name, _, value = data[i + 4 : i + 4 + n].partition(b"=")
        inner[name.decode("ascii", "replace")] = value
        i += 4 + n
    msgtype = normalize_msgtype(inner.get("type", b"").decode())
    topic = "/" * topic.startswith("/") + "/".join(p for p in topic.split("/") if p)
    return conn, topic, msgtype, inner.get("md5sum", b"").decode()


def _ros1_scan(
    mm: Any, path: Path, limits: Limits, losses: list[Loss] | None
) -> Iterator[tuple[str, Any]]:
    """Linear pass over a ROS 1 bag's records, in file order, for salvage.

    Yields ("connection", (conn, topic, msgtype, md5)) and ("message", (conn, time, data)). Stops
    at the first damage and appends a Loss to ``losses``; raises instead when losses is None.
    """
    size = len(mm)
    try:
        *_, pos = _ros1_start(mm, path)
    except _ROS1_ERRORS as err:
        raise CorruptFileError(
            f"{path}: corrupt ROS 1 bag: {err}; its header is damaged, so nothing in it can be "
            "salvaged. Re-record or re-export it."
        ) from err
    try:
        while pos < size:
            try:
                fields, dpos, dlen = _ros1_record(mm, pos, size)
            except EOFError:
                # A chunk cut off by a crash: keep the complete records at its start.
                fields, dpos, dlen = _cut_chunk(mm, pos, size)
                if fields is None:
                    raise
                chunk = _ros1_chunk_header_unchecked(fields, pos, dpos, dlen, limits)
                yield from _ros1_chunk_records(
                    _ros1_decompress(chunk, bytes(mm[dpos : dpos + dlen]), partial=True),
                    chunk.pos,
                    cut=True,
                )
                raise
            op = _field(fields, "op", "<B", pos)
            if op == _OP_CHUNK:
                chunk = _ros1_chunk_header(mm, pos, size, limits)
                data = _ros1_decompress(chunk, bytes(mm[dpos : dpos + dlen]))
                yield from _ros1_chunk_records(data, pos)
            elif op == _OP_CONN:
                yield "connection", _ros1_connection(fields, bytes(mm[dpos : dpos + dlen]), pos)
            pos = dpos + dlen
    except _ROS1_ERRORS as err:
        if losses is None:
            raise _corrupt_ros1(path, err) from err
        losses.append(Loss(offset=pos, reason=str(err), lost_bytes=size - pos, unknown_tail=True))


def _cut_chunk(mm: Any, pos: int, size: int) -> tuple[Any, int, int]:
    """Header fields, data offset and available length of a chunk whose data is cut off."""
    try:
        if size - pos < 4:
            return None, 0, 0
        (hlen,) = struct.unpack_from("<I", mm, pos)
        if hlen > min(_MAX_RECORD_HEADER, size - pos - 8):
            return None, 0, 0
        fields, _, _ = _ros1_record(bytes(mm[pos : pos + 4 + hlen]) + b"\0\0\0\0", 0, 8 + hlen)
        if fields.get("op") != bytes([_OP_CHUNK]):
            return None, 0, 0
        dpos = pos + 8 + hlen
        return fields, dpos, size - dpos
    except _ROS1_ERRORS:
        return None, 0, 0


def _ros1_chunk_header_unchecked(
    fields: Mapping[str, bytes], pos: int, dpos: int, dlen: int, limits: Limits
) -> Ros1Chunk:
    comp = fields.get("compression", b"").decode("ascii")
    size = _field(fields, "size", "<I", pos)
    if comp not in ("none", "bz2", "lz4") or size > limits.max_chunk_bytes:
        raise ValueError(f"the cut chunk at byte {pos} cannot be read")
    return Ros1Chunk(pos, comp, size, dpos, dlen)


def _ros1_chunk_records(
    data: bytes, chunk_pos: int, *, cut: bool = False
) -> Iterator[tuple[str, Any]]:
    p = 0
    while p < len(data):
        try:
            fields, dpos, dlen = _ros1_record(data, p, len(data))
        except EOFError:
            if cut:
                return
            raise
        op = _field(fields, "op", "<B", chunk_pos)
        body = data[dpos : dpos + dlen]
        if op == _OP_MSG:
            conn = _field(fields, "conn", "<I", chunk_pos)
            sec, nsec = struct.unpack("<II", fields.get("time", b""))
            yield "message", (conn, sec * NS + nsec, body)
        elif op == _OP_CONN:
            yield "connection", _ros1_connection(fields, body, chunk_pos)
        p = dpos + dlen


def _ros1_salvage(source: Path, sink: Sink, options: IngestOptions, report: ConvertReport) -> None:
    with _mapped(source) as mm:
        conns: dict[int, tuple[str, str, str]] = {}
        first: list[Loss] = []
        for kind, rec in _ros1_scan(mm, source, options.limits, first):
            if kind == "connection":
                conns.setdefault(rec[0], rec[1:])
        topics: dict[str, set[str]] = {}
        for topic, msgtype, _md5 in conns.values():
            topics.setdefault(topic, set()).add(msgtype)
        roles = resolve_roles(topics, options, source, report, lossy=bool(first))
        report.notes.append("read linearly for salvage")
        wanted = roles.topics()
        for topic, msgtype, md5 in conns.values():
            if topic in wanted:
                _md5_check(topic, msgtype, md5, source)
        asm = Assembler(sink, options, report, roles, ros1_typestore().deserialize_ros1)
        for kind, rec in _ros1_scan(mm, source, options.limits, report.losses):
            if kind == "connection":
                continue
            conn, t, data = rec
            if conn not in conns:
                raise CorruptFileError(
                    f"{source}: a message at log time {t} ns refers to connection {conn}, "
                    "which the bag never defines; the bag is damaged."
                )
            topic, msgtype, _ = conns[conn]
            if topic in wanted:
                asm.message(source, topic, msgtype, data, t)
        asm.finish(source)


class _BoundedReader(Reader):
    """rosbags' ROS 1 reader whose chunks decompress to at most their checked declared sizes."""

    def __init__(self, path: Path, chunks: Mapping[int, Ros1Chunk]) -> None:
        super().__init__(path)
        self._checked = chunks

    def read_chunk(self) -> Chunk:
        """The chunk header at the current position, with a bounded decompressor."""
        assert self.bio is not None
        pos = self.bio.tell()
        checked = self._checked.get(pos)
        if checked is None:
            raise ValueError(f"the chunk at byte {pos} was not checked")
        return super().read_chunk()._replace(decompressor=partial(_ros1_decompress, checked))


def convert_ros1_bag(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Read a ROS 1 .bag into ``sink``, bounding every declared size before reading it."""
    source = Path(source)
    report = ConvertReport(SourceKind.ROS1_BAG)
    if options.salvage:
        _ros1_salvage(source, sink, options, report)
        return report
    reader = _BoundedReader(source, check_ros1_layout(source, options.limits))
    try:
        reader.open()
    except Exception as err:  # rosbags ReaderError, AssertionError, struct errors
        raise _corrupt_ros1(source, err) from err
    try:
        topics: dict[str, set[str]] = {}
        for c in reader.connections:
            topics.setdefault(c.topic, set()).add(c.msgtype)
        roles = resolve_roles(topics, options, source, report)
        conns = [c for c in reader.connections if c.topic in roles.topics()]
        for c in conns:
            _md5_check(c.topic, c.msgtype, c.digest, source)
        asm = Assembler(sink, options, report, roles, ros1_typestore().deserialize_ros1)
        for conn, log_time, data in guarded(
            reader.messages(connections=conns), source, "ROS 1 bag"
        ):
            asm.message(source, conn.topic, conn.msgtype, data, log_time)
        asm.finish(source)
    finally:
        with suppress(Exception):
            reader.close()
    return report
