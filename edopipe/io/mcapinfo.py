"""`edopipe info` and `edopipe validate`: describe and check MCAP files without trusting them."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message
from mcap.opcode import Opcode

from edopipe.core.records import METADATA_NAME, EpisodeMeta
from edopipe.errors import CorruptFileError, EdopipeError, InputError
from edopipe.io.mcapfile import Channel, McapFile
from edopipe.io.mcaprecords import Bad, records
from edopipe.io.salvage import Loss


@dataclass(frozen=True)
class Problem:
    """One thing wrong with one file."""

    path: Path
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


@dataclass(frozen=True)
class ChannelInfo:
    """Summary of one channel."""

    topic: str
    schema: str
    encoding: str
    count: int
    first_ns: int | None
    last_ns: int | None

    @property
    def rate_hz(self) -> float | None:
        """Mean message rate over the channel's span."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None:
            return None
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if span > 0 else None


@dataclass(frozen=True)
class FileInfo:
    """What `edopipe info` shows about one file."""

    path: Path
    size: int
    library: str
    chunks: int
    compression: tuple[str, ...]
    channels: tuple[ChannelInfo, ...]
    metadata: tuple[tuple[str, dict[str, str]], ...]
    indexed: bool

    @property
    def span_ns(self) -> tuple[int, int] | None:
        """(first, last) message time over all channels."""
        times = [(c.first_ns, c.last_ns) for c in self.channels if c.first_ns is not None]
        if not times:
            return None
        return min(t[0] for t in times if t[0] is not None), max(
            t[1] for t in times if t[1] is not None
        )


def mcap_files(paths: Iterable[str | Path], *, recursive: bool = True) -> list[Path]:
    """Expand folders into the MCAP files in (or under) them, sorted; files are kept as given."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = p.rglob("*.mcap") if recursive else p.glob("*.mcap")
            out.extend(sorted(q for q in found if not q.name.startswith(".")))
        else:
            out.append(p)
    return out


def info(path: str | Path) -> FileInfo:
    """Describe an MCAP file: channels, counts, time span, rates and metadata.

    Each channel's count and first and last log times are those of its own messages, never of the
    chunks that hold them. They come from the message indexes when every chunk has them (nothing
    is decompressed), else from the chunks' message records; no payload is decoded either way.
    """
    path = Path(path)
    if path.is_dir():
        inside = sorted(p.name for p in path.glob("*.mcap"))[:3]
        hint = f" such as {path / inside[0]}" if inside else ""
        raise InputError(
            f"{path} is a folder, not an MCAP file. Name an .mcap file inside it{hint}, or, for "
            f"a recording (a rosbag2 folder), ingest it first: edopipe ingest {path} "
            "--sample-id ID --env ENV --out DIR, then edopipe info DIR/ID.ENV.mcap."
        )
    with McapFile(path) as f:
        times: dict[int, _Times] = {}
        if f.has_summary:
            channels = f.channels
            compression = tuple(sorted({ci.compression or "none" for ci in f.chunk_indexes}))
            chunks = len(f.chunk_indexes)
            metadata = f.metadata()  # checks the data section first
            times = _indexed_times(f)
        else:
            channels, metadata = {}, []
            for kind, rec in f.walk(salvage=True):
                if kind == "channel":
                    channels[rec.id] = rec
                elif kind == "message":
                    times.setdefault(rec.channel_id, _Times()).add(rec.log_time)
                elif kind == "metadata":
                    metadata.append(rec)
            compression, chunks = (), 0
        infos = tuple(
            ChannelInfo(
                c.topic,
                c.schema_name,
                c.message_encoding,
                times[cid].count if cid in times else 0,
                times[cid].first if cid in times else None,
                times[cid].last if cid in times else None,
            )
            for cid, c in sorted(channels.items(), key=lambda kv: kv[1].topic)
        )
        return FileInfo(
            path=path,
            size=f.size,
            library=f.header.library if f.header else "",
            chunks=chunks,
            compression=compression,
            channels=infos,
            metadata=tuple(metadata),
            indexed=f.has_summary,
        )


@dataclass
class _Times:
    """The count and the first and last log times [ns] of one channel's messages."""

    count: int = 0
    first: int | None = None
    last: int | None = None

    def add(self, t: int) -> None:
        self.count += 1
        self.first = t if self.first is None else min(self.first, t)
        self.last = t if self.last is None else max(self.last, t)


def _indexed_times(f: McapFile) -> dict[int, _Times]:
    """Per-channel message times of a checked file with a summary.

    From the message indexes after each chunk when every chunk has them and they count every
    message the statistics count (no message outside a chunk); else from the chunks themselves.
    """
    out: dict[int, _Times] = {}
    indexed = bool(f.chunk_indexes) and all(ci.message_index_offsets for ci in f.chunk_indexes)
    if indexed:
        ops = frozenset({Opcode.MESSAGE_INDEX})
        with open(f.path, "rb") as fh:
            for ci in f.chunk_indexes:
                start = int(ci.chunk_start_offset) + int(ci.chunk_length)
                fh.seek(start)
                buf = fh.read(int(ci.message_index_length))
                try:
                    for _o, _e, rec in records(
                        buf, 0, len(buf), ops, "the message indexes", f.limits
                    ):
                        acc = out.setdefault(rec.channel_id, _Times())
                        for t, _offset in rec.records:
                            acc.add(int(t))
                except Bad as err:
                    raise CorruptFileError(
                        f"{f.path}: corrupt MCAP at byte {start + err.offset}: the message "
                        f"indexes of the chunk at byte {ci.chunk_start_offset} are bad "
                        f"({err.what}). Re-record or re-export the file."
                    ) from err
        stats = f.statistics
        if stats is None or stats.message_count == sum(t.count for t in out.values()):
            return out
        out = {}
    for kind, rec in f.walk():
        if kind == "message":
            out.setdefault(rec.channel_id, _Times()).add(rec.log_time)
    return out


@dataclass
class _Decoders:
    """Message classes built from each channel's embedded schema, never from edopipe's code."""

    cache: dict[tuple[str, bytes], Callable[[bytes], Message] | str] = field(default_factory=dict)

    def get(self, c: Channel) -> Callable[[bytes], Message] | str:
        key = (c.schema_name, c.schema_data)
        if key not in self.cache:
            self.cache[key] = self._build(c)
        return self.cache[key]

    @staticmethod
    def _build(c: Channel) -> Callable[[bytes], Message] | str:
        if c.message_encoding != "protobuf" or c.schema_encoding != "protobuf":
            return f"encoding {c.message_encoding!r} is not checked"
        try:
            fds = descriptor_pb2.FileDescriptorSet.FromString(c.schema_data)
            pool = descriptor_pool.DescriptorPool()
            pending = list(fds.file)
            while pending:
                progress = False
                for fd in list(pending):
                    if all(_has_file(pool, d) for d in fd.dependency):
                        pool.Add(fd)
                        pending.remove(fd)
                        progress = True
                if not progress:
                    missing = sorted({d for fd in pending for d in fd.dependency})
                    return f"ERROR: its FileDescriptorSet is not self-contained (needs {missing})"
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(c.schema_name))
        except Exception as err:  # protobuf raises TypeError, KeyError, DecodeError, ...
            return f"ERROR: its embedded schema {c.schema_name!r} does not load ({err})"
        return cls.FromString  # type: ignore[no-any-return]


def _has_file(pool: Any, name: str) -> bool:
    try:
        pool.FindFileByName(name)
    except KeyError:
        return False
    return True


def validate(path: str | Path) -> list[Problem]:
    """Check one MCAP file: CRCs, decodable messages, metadata, monotonic time per channel."""
    path = Path(path)
    problems: list[Problem] = []

    def add(msg: str) -> None:
        problems.append(Problem(path, msg))

    try:
        with McapFile(path) as f:
            _check_framing(f, path, add)
            scan = _scan(f, add)
            for loss in scan.losses:
                add(f"corrupt data at byte {loss.offset}: {loss.reason}.")
            for cid, n in sorted(scan.bad_decode.items()):
                add(
                    f"topic {f.channels[cid].topic}: {n} message(s) do not decode with the "
                    f"embedded schema {f.channels[cid].schema_name}."
                )
            for c in sorted(f.channels.values(), key=lambda c: c.topic):
                dec = scan.decoders.get(c)
                if isinstance(dec, str) and dec.startswith("ERROR: "):
                    add(f"topic {c.topic}: {dec[len('ERROR: ') :]}.")
            if f.has_summary and f.statistics is not None and not scan.losses:
                for cid, n in f.statistics.channel_message_counts.items():
                    if scan.counts.get(cid, 0) != n:
                        add(
                            f"channel {cid} holds {scan.counts.get(cid, 0)} messages but the "
                            f"summary says {n}."
                        )
            _check_metadata(scan, path, add)
    except EdopipeError as err:
        add(str(err).removeprefix(f"{path}: "))
    except Exception as err:
        add(f"unexpected failure while reading ({type(err).__name__}: {err}); please report it.")
    return problems


def _check_framing(f: McapFile, path: Path, add: Callable[[str], None]) -> None:
    """The summary is there, and the framing, the data-section CRC and the summary agree."""
    if not f.has_summary:
        add(f"{f.summary_problem}; the file is not finished or not indexed.")
        return
    try:
        f.check()  # framing, data-section CRC, the summary against the data
        if f.data_crc is not None and not f.data_crc[1]:
            add(
                f"the DataEnd record at byte {f.data_crc[0]} carries no data-section "
                "CRC, so the metadata records are not protected."
            )
    except EdopipeError as err:
        add(str(err).removeprefix(f"{path}: "))


@dataclass
class _Scan:
    """What one pass over every record found."""

    decoders: _Decoders = field(default_factory=lambda: _Decoders())
    losses: list[Loss] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    bad_decode: dict[int, int] = field(default_factory=dict)
    metas: list[dict[str, str]] = field(default_factory=list)


def _scan(f: McapFile, add: Callable[[str], None]) -> _Scan:
    """Walk every record (salvaging past damage): count and decode each channel's messages,
    check that each channel's time goes forward, and collect the episode metadata."""
    scan = _Scan()
    last_t: dict[int, int] = {}
    bad_time: set[int] = set()
    for kind, rec in f.walk(salvage=True, losses=scan.losses):
        if kind == "message":
            c = f.channels.get(rec.channel_id)
            if c is None:
                add(f"a message at t = {rec.log_time} ns names unknown channel {rec.channel_id}.")
                continue
            scan.counts[c.id] = scan.counts.get(c.id, 0) + 1
            if rec.log_time <= last_t.get(c.id, -1) and c.id not in bad_time:
                bad_time.add(c.id)
                add(
                    f"topic {c.topic}: time goes backwards or repeats at t = "
                    f"{rec.log_time} ns (after {last_t[c.id]} ns)."
                )
            last_t[c.id] = max(rec.log_time, last_t.get(c.id, -1))
            dec = scan.decoders.get(c)
            if callable(dec):
                try:
                    dec(rec.data)
                except DecodeError:
                    scan.bad_decode[c.id] = scan.bad_decode.get(c.id, 0) + 1
        elif kind == "metadata" and rec[0] == METADATA_NAME:
            scan.metas.append(rec[1])
    if any(loss.unproven_metadata for loss in scan.losses):
        scan.metas = []
    return scan


def _check_metadata(scan: _Scan, path: Path, add: Callable[[str], None]) -> None:
    """Exactly one episode metadata record, proven intact, that reads as episode metadata."""
    metas = scan.metas
    if not metas and any(loss.unproven_metadata for loss in scan.losses):
        add(f"the '{METADATA_NAME}' metadata record is not proven intact.")
    elif not metas:
        add(f"there is no '{METADATA_NAME}' metadata record; ingest the file first.")
    elif len(metas) > 1:
        add(f"there are {len(metas)} '{METADATA_NAME}' metadata records, not one.")
    else:
        try:
            EpisodeMeta.from_mcap(metas[0], where=str(path))
        except EdopipeError as err:
            add(str(err).removeprefix(f"{path}: "))
