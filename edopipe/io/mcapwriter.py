"""An MCAP writer with separate chunk groups and a fast path for many small messages.

The stock Python writer puts every channel into one chunk stream, so a reader that wants the
light channels (wrenches, graphs) must decompress the point clouds too, and it spends about
10 us of Python per message. This writer keeps one chunk builder per *group* (clouds and light
channels are different groups), packs message records with one ``struct`` call each, and writes
the full summary: schemas, channels, statistics, chunk and metadata indexes, summary offsets,
and chunk, data-section and summary CRCs. Record layouts come from ``mcap.records`` except for
Message and MessageIndex, which are packed here (see the MCAP specification, version 0).
"""

from __future__ import annotations

import itertools
import struct
import zlib
from collections import defaultdict
from collections.abc import Iterable, Sequence
from typing import Any, BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap import records as mr
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from numpy.typing import NDArray

from edopipe.io.mcapfile import MAGIC, MESSAGE_HEAD
from edopipe.payloads import interleave

_MSG_HEAD = struct.Struct("<BQHIQQ")  # the same 31 bytes as MESSAGE_HEAD
_MSG_FIXED = 22  # channel id, sequence, log time, publish time


class _Chunk:
    """Message records of one group waiting to become a chunk."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.start = 0
        self.end = 0
        self.count = 0
        self.index: dict[int, list[tuple[int, int]]] = defaultdict(list)

    def add(self, channel_id: int, sequence: int, t: int, data: bytes) -> None:
        if self.count == 0:
            self.start = self.end = t
        elif t < self.start:
            self.start = t
        elif t > self.end:
            self.end = t
        self.index[channel_id].append((t, self.size))
        head = _MSG_HEAD.pack(Opcode.MESSAGE, _MSG_FIXED + len(data), channel_id, sequence, t, t)
        if len(data) > 65536:
            # A large payload (a cloud) stays its own part: never copied into a record.
            self.parts += (head, data)
        else:
            self.parts.append(head + data)
        self.size += len(head) + len(data)
        self.count += 1


class McapWriter:
    """Write an MCAP file to an open binary stream; call :meth:`finish` once at the end."""

    def __init__(
        self,
        stream: BinaryIO,
        *,
        library: str,
        profile: str = "",
        compression: str = "lz4",
        chunk_size: int = 1 << 20,
    ) -> None:
        if compression not in ("", "none", "lz4", "zstd"):
            raise ValueError(f"unsupported compression {compression!r}")
        self._f = stream
        self._compression = "" if compression == "none" else compression
        self._chunk_size = chunk_size
        self._pos = 0
        self._crc = 0
        self._schemas: list[mr.Schema] = []
        self._channels: list[mr.Channel] = []
        self._chunk_indexes: list[mr.ChunkIndex] = []
        self._metadata_indexes: list[mr.MetadataIndex] = []
        self._groups: dict[str, _Chunk] = {}
        self._counts: dict[int, int] = defaultdict(int)
        self._start: int | None = None
        self._end = 0
        self._metadata_count = 0
        self._emit(MAGIC)
        b = RecordBuilder()
        mr.Header(profile=profile, library=library).write(b)
        self._emit(b.end())

    def _emit(self, data: bytes | bytearray | memoryview) -> None:
        self._f.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Write a schema record; returns its id."""
        schema = mr.Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        b = RecordBuilder()
        schema.write(b)
        self._emit(b.end())
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """Write a channel record; returns its id."""
        channel = mr.Channel(
            id=len(self._channels),
            topic=topic,
            message_encoding=message_encoding,
            metadata={},
            schema_id=schema_id,
        )
        self._channels.append(channel)
        b = RecordBuilder()
        channel.write(b)
        self._emit(b.end())
        return channel.id

    def add_messages(self, messages: Iterable[tuple[int, int, bytes]], *, group: str) -> None:
        """Add (channel id, log time, payload) messages to the chunks of ``group``."""
        chunk = self._groups.setdefault(group, _Chunk())
        counts = self._counts
        for cid, t, data in messages:
            chunk.add(cid, counts[cid], t, data)
            counts[cid] += 1
            if self._start is None or t < self._start:
                self._start = t
            if t > self._end:
                self._end = t
            if chunk.size >= self._chunk_size:
                self.flush_group(group)
                chunk = self._groups.setdefault(group, _Chunk())

    def add_batch(
        self,
        channel_ids: NDArray[np.integer[Any]],
        log_times: NDArray[np.int64],
        data: NDArray[np.uint8],
        starts: NDArray[np.int64],
        lengths: NDArray[np.int64],
        *,
        group: str,
    ) -> None:
        """Add many small messages at once: message i is ``data[starts[i]:+lengths[i]]``.

        The records are packed with numpy instead of one Python call per message; messages of
        ``group`` still pending from :meth:`add_messages` are written first. Chunks are cut
        like :meth:`add_messages` cuts them, at the message that reaches the chunk size.
        """
        n = len(log_times)
        if n == 0:
            return
        self.flush_group(group)
        cids = np.asarray(channel_ids, np.int64)
        times = np.asarray(log_times, np.int64)
        # Runs of one channel (a writer passing topic after topic has one run per channel):
        # sequence numbers and message indexes are built run by run, from slices.
        cut = np.flatnonzero(cids[1:] != cids[:-1]) + 1
        runs = list(itertools.pairwise([0, *cut.tolist(), n]))
        run_cid = cids[[a for a, _ in runs]].tolist()
        seq = np.empty(n, np.int64)
        for (a, b), cid in zip(runs, run_cid, strict=True):
            seq[a:b] = np.arange(self._counts[cid], self._counts[cid] + b - a)
            self._counts[cid] += b - a
        lo, hi = int(times.min()), int(times.max())
        self._start = lo if self._start is None else min(self._start, lo)
        self._end = max(self._end, hi)
        heads = np.empty(n, MESSAGE_HEAD)
        heads["opcode"] = Opcode.MESSAGE
        heads["length"] = _MSG_FIXED + lengths
        heads["channel"] = cids
        heads["sequence"] = seq
        heads["log_time"] = times
        heads["publish_time"] = times
        sizes = MESSAGE_HEAD.itemsize + lengths
        ends = np.cumsum(sizes)
        begin = 0
        while begin < n:
            base = int(ends[begin - 1]) if begin else 0
            # the first message whose record brings the chunk to the chunk size closes it
            stop = int(np.searchsorted(ends, base + self._chunk_size, side="left")) + 1
            stop = min(max(stop, begin + 1), n)
            body = interleave(
                heads[begin:stop].view(np.uint8).reshape(stop - begin, -1),
                data,
                starts[begin:stop],
                lengths[begin:stop],
            )
            parts: dict[int, list[NDArray[np.uint64]]] = {}
            for (a, b), cid in zip(runs, run_cid, strict=True):
                a, b = max(a, begin), min(b, stop)
                if a < b:
                    pairs = np.empty((b - a, 2), "<u8")
                    pairs[:, 0] = times[a:b]
                    pairs[:, 1] = ends[a:b] - sizes[a:b] - base
                    parts.setdefault(cid, []).append(pairs)
            index = {
                cid: (sum(len(p) for p in ps), b"".join(p.tobytes() for p in ps))
                for cid, ps in parts.items()
            }
            lo, hi = int(times[begin:stop].min()), int(times[begin:stop].max())
            self._write_chunk([body.data], len(body), lo, hi, index)  # no copy into bytes
            begin = stop

    def flush_group(self, group: str) -> None:
        """Write the pending messages of ``group`` as one chunk and its message indexes."""
        chunk = self._groups.pop(group, None)
        if chunk is None or chunk.count == 0:
            return
        # A few large parts (clouds) are compressed and checksummed one by one, so a cloud
        # payload is never joined into a copy; many small ones are joined first.
        parts = chunk.parts if len(chunk.parts) <= 16 else [b"".join(chunk.parts)]
        index = {
            cid: (len(e), struct.pack(f"<{2 * len(e)}Q", *(v for pair in e for v in pair)))
            for cid, e in chunk.index.items()
        }
        self._write_chunk(parts, chunk.size, chunk.start, chunk.end, index)

    def _write_chunk(
        self,
        parts: Sequence[bytes | memoryview],
        size: int,
        start_time: int,
        end_time: int,
        index: dict[int, tuple[int, bytes]],
    ) -> None:
        """Compress and write one chunk, then its message indexes (count, packed pairs)."""
        raw_crc = 0
        for part in parts:
            raw_crc = zlib.crc32(part, raw_crc)
        pieces: Sequence[bytes | memoryview]
        if self._compression == "lz4":
            # independent blocks: about a quarter faster here and no larger on our chunks
            comp_lz4 = lz4.frame.LZ4FrameCompressor(block_linked=False)
            pieces = [comp_lz4.begin(), *(comp_lz4.compress(p) for p in parts), comp_lz4.flush()]
        elif self._compression == "zstd":
            comp_zstd = zstandard.ZstdCompressor().compressobj(size=size)
            pieces = [*(comp_zstd.compress(p) for p in parts), comp_zstd.flush()]
        else:
            pieces = parts
        data_len = sum(len(p) for p in pieces)
        comp = self._compression.encode()
        body_len = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + data_len
        start = self._pos
        head = struct.pack(
            f"<BQQQQII{len(comp)}sQ",
            Opcode.CHUNK,
            body_len,
            start_time,
            end_time,
            size,
            raw_crc,
            len(comp),
            comp,
            data_len,
        )
        self._emit(head)
        for piece in pieces:
            self._emit(piece)
        chunk_length = self._pos - start
        index_offsets: dict[int, int] = {}
        index_start = self._pos
        for cid in sorted(index):
            count, pairs = index[cid]
            index_offsets[cid] = self._pos
            payload = struct.pack("<HI", cid, 16 * count) + pairs
            self._emit(struct.pack("<BQ", Opcode.MESSAGE_INDEX, len(payload)) + payload)
        self._chunk_indexes.append(
            mr.ChunkIndex(
                message_start_time=start_time,
                message_end_time=end_time,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=self._pos - index_start,
                compression=self._compression,
                compressed_size=data_len,
                uncompressed_size=size,
            )
        )

    def copy_chunk(self, chunk: Any, record: bytes, indexes: bytes, counts: dict[int, int]) -> None:
        """Write a chunk record and its message indexes from another file, byte for byte.

        ``chunk`` is the source's ChunkIndex, ``record`` the chunk record, ``indexes`` the
        message index records that follow it and ``counts`` its messages per channel. The
        channel ids inside must be this file's ids for the same topics.
        """
        start = self._pos
        self._emit(record)
        index_start = self._pos
        self._emit(indexes)
        old_index_start = chunk.chunk_start_offset + chunk.chunk_length
        self._chunk_indexes.append(
            mr.ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=start,
                chunk_length=len(record),
                message_index_offsets={
                    cid: off - old_index_start + index_start
                    for cid, off in chunk.message_index_offsets.items()
                },
                message_index_length=len(indexes),
                compression=chunk.compression,
                compressed_size=chunk.compressed_size,
                uncompressed_size=chunk.uncompressed_size,
            )
        )
        for cid, n in counts.items():
            self._counts[cid] += n
        if sum(counts.values()):
            lo, hi = int(chunk.message_start_time), int(chunk.message_end_time)
            self._start = lo if self._start is None else min(self._start, lo)
            self._end = max(self._end, hi)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record (indexed in the summary)."""
        b = RecordBuilder()
        mr.Metadata(name=name, metadata=data).write(b)
        rec = b.end()
        self._metadata_indexes.append(
            mr.MetadataIndex(offset=self._pos, length=len(rec), name=name)
        )
        self._emit(rec)
        self._metadata_count += 1

    def finish(self) -> None:
        """Flush every group, then write the data end, the summary and the footer."""
        for group in sorted(self._groups):
            self.flush_group(group)
        b = RecordBuilder()
        mr.DataEnd(data_section_crc=self._crc).write(b)
        self._emit(b.end())
        summary_start = self._pos
        offsets: list[mr.SummaryOffset] = []
        builder = RecordBuilder()

        def add_group(opcode: int, recs: list[object]) -> None:
            if not recs:
                return
            begin = builder.count
            for r in recs:
                r.write(builder)  # type: ignore[attr-defined]
            offsets.append(
                mr.SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + begin,
                    group_length=builder.count - begin,
                )
            )

        stats = mr.Statistics(
            message_count=sum(self._counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=self._metadata_count,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start or 0,
            message_end_time=self._end,
            channel_message_counts=dict(sorted(self._counts.items())),
        )
        add_group(Opcode.SCHEMA, list(self._schemas))
        add_group(Opcode.CHANNEL, list(self._channels))
        add_group(Opcode.STATISTICS, [stats])
        add_group(Opcode.CHUNK_INDEX, list(self._chunk_indexes))
        add_group(Opcode.METADATA_INDEX, list(self._metadata_indexes))
        offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._emit(summary)
        self._emit(footer_head + struct.pack("<I", crc))
        self._emit(MAGIC)
