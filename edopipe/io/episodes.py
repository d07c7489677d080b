"""The episode store: write and read one canonical MCAP episode.

An episode is one MCAP file holding the recording of one cloth in one environment. Topics:

======================  ==========================  =============================================
topic                   schema                      content
======================  ==========================  =============================================
``/cloud``              foxglove.PointCloud         point clouds, in the frame they were taken in
``/tf``                 foxglove.FrameTransforms    gripper and sensor frames
``/wrench/<id>``        edopipe.Wrench              raw force/torque of sensor ``<id>``
``/wrench_smoothed/<id>`` edopipe.Wrench            smoothed force/torque (smooth-forces)
``/graph/mesh``         edopipe.ClothGraph          full-resolution simulation mesh
``/mesh/points``        foxglove.PointCloud         the mesh vertices, for Foxglove's 3D panel
``/mesh/edges``         foxglove.SceneUpdate        the mesh edges as a line list, for the same
``/graph``              edopipe.ClothGraph          the rows x cols model graph (extract-graphs)
``/action``             edopipe.Action              the discretised actions
======================  ==========================  =============================================

Point clouds are written into chunks of their own, and every other topic into chunks of its
own, so reading the light channels never decompresses a cloud (see :class:`EpisodeWriter`).
"""

from __future__ import annotations

import builtins
import hashlib
import itertools
import struct
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from edopipe import __version__
from edopipe.core.records import METADATA_NAME, EpisodeMeta, canonical_json, check_name
from edopipe.core.series import (
    ActionSeries,
    GraphSeries,
    LineListSeries,
    PointCloud,
    TransformSeries,
    WrenchSeries,
    decode_transforms,
    encode_transforms,
)
from edopipe.errors import CorruptFileError, InputError
from edopipe.io.atomic import Sync, atomic_output, clear_stale_temps, temp_path
from edopipe.io.descriptors import MESSAGE_TYPES, file_descriptor_set
from edopipe.io.mcapfile import DEFAULT_LIMITS, Channel, Limits, McapFile, RawMessage

TOPIC_CLOUD = "/cloud"
TOPIC_TF = "/tf"
WRENCH_PREFIX = "/wrench/"
SMOOTHED_PREFIX = "/wrench_smoothed/"
TOPIC_MESH = "/graph/mesh"
TOPIC_MESH_POINTS = "/mesh/points"
TOPIC_MESH_EDGES = "/mesh/edges"
TOPIC_GRAPH = "/graph"
# The rows x cols graph of the simulation mesh, beside a /graph measured by a simulated sensor:
# the ground truth that export turns into the sensor floor.
TOPIC_GRAPH_MESH = "/graph_mesh"
TOPIC_ACTION = "/action"

EPISODE_SUFFIX = ".mcap"
PROFILE = ""  # no MCAP well-known profile fits protobuf episodes
_COMPRESSION = {
    "none": CompressionType.NONE,
    "lz4": CompressionType.LZ4,
    "zstd": CompressionType.ZSTD,
}


HASH_SUFFIX = ".sha256"
# What content hashes mean; hash records name it, so one written under another definition is
# recognised as such, not taken for a damaged file.
CONTENT_HASH = "edopipe-episode-content-v2"


def hash_record_path(path: Path) -> Path:
    """Where a finished episode's content hash is recorded: ``<file>.sha256``, written after it."""
    return path.with_name(path.name + HASH_SUFFIX)


def clear_episode_temps(folder: Path, names: Iterable[str]) -> None:
    """Remove what killed runs left in ``folder`` for these episodes and their hash records."""
    names = list(names)
    clear_stale_temps(folder, [*names, *(n + HASH_SUFFIX for n in names)])


def hash_record_bytes(path: Path, digest: str, file_sha256: str) -> bytes:
    """The content of the hash record of episode ``path``: its content hash, and the SHA-256
    of the file's bytes it was computed from (:func:`recorded_content_hash`)."""
    record = {
        "content_sha256": digest,
        "definition": CONTENT_HASH,
        "episode": path.name,
        "file_sha256": file_sha256,
    }
    return (canonical_json(record) + "\n").encode()


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes (streamed)."""
    with builtins.open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def read_hash_record(path: Path) -> str | None:
    """The content hash recorded for ``path``; None if absent, unreadable or not CONTENT_HASH."""
    record = _hash_record(path)
    return None if record is None else record[0]


def _hash_record(path: Path) -> tuple[str, str | None] | None:
    """(content hash, file SHA-256 or None) of ``path``'s hash record; None when unusable."""
    import json

    try:
        record = json.loads(hash_record_path(path).read_text(encoding="utf-8"))
        value, definition = record["content_sha256"], record.get("definition")
        file_hash = record.get("file_sha256")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    if not isinstance(value, str) or definition != CONTENT_HASH:
        return None
    return value, file_hash if isinstance(file_hash, str) else None


def recorded_content_hash(path: Path) -> str | None:
    """The content hash of episode ``path`` from its hash record, when the record also gives
    the SHA-256 of the file's bytes and the file still has them; else None (compute it).

    The content hash decodes every message of the episode; a SHA-256 of the file runs at disk
    speed. Both prove the same thing of a file written by edopipe: the record was computed from
    exactly these bytes. (They guard against damage and stale records, not against someone who
    writes a consistent false record into the store: such a writer can replace anything.)"""
    record = _hash_record(path)
    if record is None or record[1] is None:
        return None
    try:
        same = file_sha256(path) == record[1]
    except OSError:
        return None
    return record[0] if same else None


def episode_filename(meta: EpisodeMeta) -> str:
    """Canonical file name of an episode: ``<sample_id>.<environment>.mcap``."""
    return f"{meta.sample_id}.{meta.environment.value}{EPISODE_SUFFIX}"


class EpisodeWriter:
    """Write one episode atomically; nothing appears at ``path`` until :meth:`close` succeeds.

    The file is written by the stock ``mcap`` writer (data, chunk and summary CRCs on) at
    :meth:`close`: the header, then the ``edopipe.episode`` metadata record at the start of the
    data section (so a cut file still says what it is), then the clouds and then each light
    topic, with a ``flush`` (which ends the chunk) before each new topic. So clouds never share
    a chunk with a light channel, nor one light topic with another, and reading a light topic
    decompresses only its own chunks. Clouds wait in an unlinked temporary file next to the
    output until then, one encoded message after another, so memory stays bounded.
    """

    def __init__(
        self,
        path: str | Path,
        meta: EpisodeMeta,
        *,
        overwrite: bool = False,
        compression: str = "lz4",
        chunk_size: int = 1 << 20,
        compute_hash: bool = False,
        sync: Sync = Sync.FULL,
    ) -> None:
        self.path = Path(path)
        self.meta = meta
        self._compute_hash = compute_hash
        if compression not in _COMPRESSION:
            raise InputError(f"Unknown compression {compression!r}; use none, lz4 or zstd.")
        self._compression = _COMPRESSION[compression]
        self._chunk_size = chunk_size
        # where the bytes are once closed: the temporary file when its commit is deferred
        self.written_to = temp_path(self.path) if sync is Sync.DEFER else self.path
        self._ctx = atomic_output(self.path, overwrite=overwrite, sync=sync)
        self._file = self._ctx.__enter__()
        self._spool: BinaryIO | None = None
        self._clouds: list[tuple[str, int, int]] = []  # topic, log time, payload size
        self._light: dict[str, tuple[str, list[tuple[int, bytes]]]] = {}
        self._known_digests: dict[str, bytes] = {}
        self._last_cloud_t: dict[str, int] = {}
        self._cloud_hash: dict[str, TopicHasher] = {}
        self._closed = False
        self.content_hash: str | None = None

    def set_meta(self, meta: EpisodeMeta) -> None:
        """Replace the metadata; it is written at :meth:`close`, so converters can add to it."""
        self.meta = meta

    def _check_topic(self, topic: str) -> None:
        if not topic.startswith("/") or any(
            part != "" and check_name(part, "topic component") != part for part in topic.split("/")
        ):
            raise InputError(f"Topic {topic!r} must start with '/'.")
        if topic in self._light:
            raise InputError(f"{self.meta.sample_id}: topic {topic} was already added.")

    def add_cloud(self, cloud: PointCloud, topic: str = TOPIC_CLOUD) -> None:
        """Add one point cloud (kept on disk until :meth:`close`)."""
        self._add_cloud_bytes(topic, cloud.t_ns, cloud.encode())

    def _add_cloud_bytes(self, topic: str, t: int, data: bytes) -> None:
        self._check_topic(topic)
        last = self._last_cloud_t.get(topic)
        if last is not None and t <= last:
            raise InputError(
                f"{self.meta.sample_id}: cloud on {topic} at t = {t} ns is not after "
                f"the previous one at {last} ns; timestamps must increase."
            )
        self._last_cloud_t[topic] = t
        if self._spool is None:
            self._spool = tempfile.TemporaryFile(dir=self.path.parent)
        self._spool.write(data)
        self._clouds.append((topic, t, len(data)))
        if self._compute_hash:
            if topic not in self._cloud_hash:
                self._cloud_hash[topic] = TopicHasher(topic, PointCloud.SCHEMA)
            self._cloud_hash[topic].add(t, data)

    def _add_light(self, topic: str, schema: str, msgs: Iterable[tuple[int, bytes]]) -> None:
        self._check_topic(topic)
        if topic in self._last_cloud_t:
            raise InputError(f"{self.meta.sample_id}: topic {topic} was already added.")
        items = list(msgs)
        for (t0, _a), (t1, _b) in itertools.pairwise(items):
            if t1 <= t0:
                raise InputError(
                    f"{self.meta.sample_id}: on {topic}, t = {t1} ns follows {t0} ns; "
                    "timestamps must be strictly increasing (sort and de-duplicate first)."
                )
        self._light[topic] = (schema, items)

    def add_wrench(self, series: WrenchSeries, topic: str | None = None) -> None:
        """Add the force/torque series of one sensor (topic ``/wrench/<sensor_id>``)."""
        check_name(series.sensor_id, "sensor id")
        self._add_light(topic or WRENCH_PREFIX + series.sensor_id, series.SCHEMA, series.encode())

    def add_graphs(self, series: GraphSeries, topic: str = TOPIC_GRAPH) -> None:
        """Add a series of cloth graphs."""
        self._add_light(topic, series.SCHEMA, series.encode())

    def add_lines(self, series: LineListSeries, topic: str = TOPIC_MESH_EDGES) -> None:
        """Add a series of line lists (drawn by Foxglove's 3D panel)."""
        self._add_light(topic, series.SCHEMA, series.encode())

    def add_actions(self, series: ActionSeries, topic: str = TOPIC_ACTION) -> None:
        """Add the action series."""
        self._add_light(topic, series.SCHEMA, series.encode())

    def add_transforms(self, series: Sequence[TransformSeries], topic: str = TOPIC_TF) -> None:
        """Add frame transforms; samples sharing a stamp go into one FrameTransforms message."""
        for s in series:
            for name in (s.parent, s.child):
                check_name(name, "frame name")
        self._add_light(topic, TransformSeries.SCHEMA, encode_transforms(series))

    def add_raw(
        self,
        topic: str,
        schema_name: str,
        msgs: Iterable[tuple[int, bytes]],
        *,
        digest: bytes | None = None,
    ) -> None:
        """Add already-encoded messages of a known schema (used when copying episodes).

        ``digest`` is the :func:`topic_digest` of exactly these messages when the caller has it
        already (a copy of a topic whose source was hashed), so it is not computed twice.
        """
        if schema_name not in MESSAGE_TYPES:
            raise InputError(f"Schema {schema_name!r} is not an edopipe episode schema.")
        if schema_name == PointCloud.SCHEMA:
            for t, data in msgs:
                self._add_cloud_bytes(topic, t, data)
        else:
            self._add_light(topic, schema_name, msgs)
        if digest is not None:
            self._known_digests[topic] = digest

    def close(self) -> Path:
        """Write the episode with the stock mcap writer, fsync and rename into place."""
        if self._closed:
            return self.path
        try:
            self._write()
        except BaseException as exc:
            self.abort(exc)
            raise
        if self._compute_hash:
            digests = {t: h.digest() for t, h in self._cloud_hash.items()}
            for topic, (schema, items) in self._light.items():
                digests[topic] = self._known_digests.get(topic) or topic_digest(
                    topic, schema, items
                )
            self.content_hash = combine_digests(self.meta, digests)
        self._closed = True
        self._ctx.__exit__(None, None, None)
        return self.path

    def _write(self) -> None:
        w = Writer(
            self._file,
            chunk_size=self._chunk_size,
            compression=self._compression,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        w.start(profile=PROFILE, library=f"edopipe {__version__}")
        w.add_metadata(METADATA_NAME, self.meta.to_mcap())
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        topics = [(t, PointCloud.SCHEMA) for t in self._last_cloud_t]
        topics += [(t, self._light[t][0]) for t in sorted(self._light)]
        for topic, schema in topics:
            if schema not in schemas:
                schemas[schema] = w.register_schema(schema, "protobuf", file_descriptor_set(schema))
            channels[topic] = w.register_channel(topic, "protobuf", schemas[schema])
        if self._spool is not None:
            self._spool.seek(0)
            seq: dict[str, int] = {}
            for topic, t, size in self._clouds:
                data = self._spool.read(size)
                w.add_message(channels[topic], t, data, t, seq.setdefault(topic, 0))
                seq[topic] += 1
            self._spool.close()
            self._spool = None
        for topic in sorted(self._light):
            w.flush()  # ends the chunk: clouds and every light topic in chunks of their own
            cid = channels[topic]
            for i, (t, data) in enumerate(self._light[topic][1]):
                w.add_message(cid, t, data, t, i)
        w.finish()

    def abort(self, exc: BaseException) -> None:
        """Discard the partial file."""
        if not self._closed:
            self._closed = True
            if self._spool is not None:
                self._spool.close()
            self._ctx.__exit__(type(exc), exc, exc.__traceback__)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self.abort(exc)


def write(
    path: str | Path,
    meta: EpisodeMeta,
    *,
    clouds: Iterable[PointCloud] = (),
    wrenches: Sequence[WrenchSeries] = (),
    graphs: dict[str, GraphSeries] | None = None,
    actions: ActionSeries | None = None,
    transforms: Sequence[TransformSeries] = (),
    overwrite: bool = False,
    compression: str = "lz4",
) -> Path:
    """Write a whole episode in one call; returns the path written."""
    with EpisodeWriter(path, meta, overwrite=overwrite, compression=compression) as w:
        for c in clouds:
            w.add_cloud(c)
        for s in wrenches:
            w.add_wrench(s)
        for topic, g in (graphs or {}).items():
            w.add_graphs(g, topic)
        if actions is not None:
            w.add_actions(actions)
        if transforms:
            w.add_transforms(transforms)
    return Path(path)


class Episode:
    """A canonical episode opened for reading. Use as a context manager or call :meth:`close`.

    Opening checks the whole file without decompressing it: record framing, the data-section
    CRC (which covers the metadata), the summary CRC and the summary's agreement with the data
    section. Every chunk read is checked too (CRC, records, message indexes), so a damaged
    episode raises CorruptFileError naming the file and the byte offset.
    """

    def __init__(self, path: str | Path, limits: Limits = DEFAULT_LIMITS) -> None:
        self.path = Path(path)
        self._cache: dict[str, list[tuple[int, bytes]]] = {}
        self._digests: dict[str, bytes] | None = None
        self._f = McapFile(self.path, limits)
        try:
            self._f.check()
            if self._f.data_crc is None or not self._f.data_crc[1]:
                at = self._f.data_crc[0] if self._f.data_crc else 0
                raise CorruptFileError(
                    f"{self.path}: the DataEnd record at byte {at} carries no data-section CRC, "
                    "so the metadata cannot be checked; an episode written by edopipe always "
                    "has one. Re-create it with `edopipe ingest`."
                )
            records = [d for name, d in self._f.metadata() if name == METADATA_NAME]
            if len(records) != 1:
                raise CorruptFileError(
                    f"{self.path}: expected one '{METADATA_NAME}' metadata record, found "
                    f"{len(records)}; this is not an edopipe episode (ingest it first)."
                )
            self.meta = EpisodeMeta.from_mcap(records[0], where=str(self.path))
            for c in self._f.channels.values():
                if c.schema_name not in MESSAGE_TYPES or c.message_encoding != "protobuf":
                    raise CorruptFileError(
                        f"{self.path}: topic {c.topic} has schema {c.schema_name!r} "
                        f"({c.message_encoding}), which is not an edopipe episode schema."
                    )
        except BaseException:
            self._f.close()
            raise

    def close(self) -> None:
        """Release the file."""
        self._f.close()

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def topics(self) -> dict[str, Channel]:
        """Channels by topic."""
        return self._f.topics()

    def message_counts(self) -> dict[str, int]:
        """Number of messages per topic, from the statistics record."""
        stats = self._f.statistics
        counts = dict(stats.channel_message_counts) if stats else {}
        return {c.topic: int(counts.get(cid, 0)) for cid, c in self._f.channels.items()}

    def messages(self, topics: Iterable[str]) -> dict[str, list[tuple[int, bytes]]]:
        """(log time, payload) of the given light topics, in time order; read once and kept."""
        by_topic = self.topics
        wanted = [t for t in topics if t in by_topic]
        missing = {by_topic[t].id: t for t in wanted if t not in self._cache}
        if missing:
            got = self._f.read(missing)
            for cid, msgs in got.items():
                self._cache[missing[cid]] = [(m.log_time, m.data) for m in msgs]
        return {t: self._cache[t] for t in wanted}

    def _payloads(self, topic: str) -> list[bytes]:
        if topic not in self.topics:
            raise InputError(
                f"{self.path} (sample {self.meta.sample_id}) has no topic {topic}; "
                f"it has: {', '.join(sorted(self.topics)) or 'none'}."
            )
        return [data for _t, data in self.messages([topic])[topic]]

    def _decode(self, topic: str, decoder: Any) -> Any:
        try:
            return decoder(self._payloads(topic), where=f"{self.path} {topic}")
        except (ValueError, struct.error) as err:  # protobuf DecodeError is a ValueError too
            raise CorruptFileError(f"{self.path}: {topic} does not decode ({err}).") from err

    def wrench_topics(self, prefix: str = WRENCH_PREFIX) -> list[str]:
        """Wrench topics under ``prefix``, sorted."""
        return sorted(t for t in self.topics if t.startswith(prefix))

    def wrenches(self, prefix: str = WRENCH_PREFIX) -> dict[str, WrenchSeries]:
        """Wrench series by sensor id, for topics under ``prefix``."""
        topics = self.wrench_topics(prefix)
        self.messages(topics)
        out = {}
        for t in topics:
            try:
                out[t[len(prefix) :]] = WrenchSeries.decode(self._payloads(t))
            except Exception as err:  # protobuf DecodeError and numpy shape errors
                raise CorruptFileError(f"{self.path}: {t} does not decode ({err}).") from err
        return out

    def graphs(self, topic: str = TOPIC_GRAPH) -> GraphSeries:
        """The graph series on ``topic``."""
        return self._decode(topic, GraphSeries.decode)  # type: ignore[no-any-return]

    def actions(self, topic: str = TOPIC_ACTION) -> ActionSeries | None:
        """The action series, or None when the episode has none."""
        if topic not in self.topics:
            return None
        return self._decode(topic, ActionSeries.decode)  # type: ignore[no-any-return]

    def transforms(self, topic: str = TOPIC_TF) -> list[TransformSeries]:
        """All frame transforms, one series per (parent, child)."""
        if topic not in self.topics:
            return []
        try:
            return decode_transforms(self._payloads(topic))
        except ValueError as err:
            raise CorruptFileError(f"{self.path}: {topic} does not decode ({err}).") from err

    def transform(self, parent: str, child: str) -> TransformSeries:
        """The transform series child -> parent."""
        for s in self.transforms():
            if (s.parent, s.child) == (parent, child):
                return s
        raise InputError(
            f"{self.path} (sample {self.meta.sample_id}) has no transform {parent} -> {child}."
        )

    def raw_clouds(self, topic: str = TOPIC_CLOUD) -> Iterator[RawMessage]:
        """Raw cloud messages in time order, one chunk in memory at a time."""
        if topic not in self.topics:
            return
        for msgs in self._f.iter_chunks(self.topics[topic].id):
            yield from msgs

    def clouds(self, topic: str = TOPIC_CLOUD) -> Iterator[PointCloud]:
        """Point clouds in time order, decoded one chunk at a time."""
        for m in self.raw_clouds(topic):
            try:
                yield PointCloud.decode(m.data, where=f"{self.path} {topic}")
            except ValueError as err:
                raise CorruptFileError(f"{self.path}: {topic} does not decode ({err}).") from err

    def content_hash(self) -> str:
        """SHA-256 over the decoded records and metadata, independent of MCAP framing."""
        return content_hash(self)

    def topic_digests(self) -> dict[str, bytes]:
        """:func:`topic_digest` of every topic, computed once per open episode."""
        if self._digests is None:
            digests = {}
            topics = self.topics
            light = [t for t, c in topics.items() if c.schema_name != PointCloud.SCHEMA]
            batches = self.messages(light)
            for topic, c in topics.items():
                if topic in batches:
                    digests[topic] = topic_digest(topic, c.schema_name, batches[topic])
                else:
                    pairs = ((m.log_time, m.data) for m in self.raw_clouds(topic))
                    digests[topic] = topic_digest(topic, c.schema_name, pairs)
            self._digests = digests
        return dict(self._digests)


def open(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> Episode:  # noqa: A001
    """Open an episode for reading; raises EdopipeError when it is not a valid episode."""
    return Episode(path, limits)


class TopicHasher:
    """:func:`topic_digest` built message by message: payloads stream into one hash."""

    def __init__(self, topic: str, schema: str) -> None:
        self._head = _topic_head(topic, schema)
        self._payloads = hashlib.sha256()
        self._times: list[int] = []
        self._sizes: list[int] = []

    def add(self, t_ns: int, data: bytes) -> None:
        """Add the next message, in time order."""
        self._times.append(t_ns)
        self._sizes.append(len(data))
        self._payloads.update(data)

    def digest(self) -> bytes:
        """The digest of the messages added so far."""
        return _topic_hash(
            self._head,
            np.array(self._times, np.int64),
            np.array(self._sizes, np.int64),
            self._payloads.digest(),
        )


def _topic_head(topic: str, schema: str) -> bytes:
    return b"topic\0" + topic.encode() + b"\0" + schema.encode() + b"\0"


def _topic_hash(
    head: bytes, t_ns: NDArray[np.int64], sizes: NDArray[np.int64], payloads: bytes
) -> bytes:
    h = hashlib.sha256(head)
    h.update(struct.pack("<Q", len(t_ns)))
    h.update(t_ns.astype("<i8").tobytes())
    h.update(sizes.astype("<u8").tobytes())
    h.update(payloads)
    return h.digest()


def topic_digest(topic: str, schema: str, msgs: Iterable[tuple[int, bytes]]) -> bytes:
    """SHA-256 of one topic's messages, in time order.

    It covers the topic and schema names, the message count, every log time and payload size,
    and the SHA-256 of the payloads one after another (content hash v2).
    """
    hasher = TopicHasher(topic, schema)
    for t, data in msgs:
        hasher.add(t, data)
    return hasher.digest()


def combine_digests(meta: EpisodeMeta, digests: dict[str, bytes]) -> str:
    """The content hash from the metadata (minus the writer's version) and per-topic digests."""
    h = hashlib.sha256(CONTENT_HASH.encode() + b"\0")
    fields = meta.to_mcap()
    fields.pop("edopipe_version")
    h.update(canonical_json(fields).encode())
    for topic in sorted(digests):
        h.update(b"\0" + topic.encode() + b"\0" + digests[topic])
    return h.hexdigest()


def content_hash(ep: Episode) -> str:
    """Hash of an episode's metadata and every message it holds, independent of MCAP framing."""
    return combine_digests(ep.meta, ep.topic_digests())
