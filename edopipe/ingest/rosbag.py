"""Converters of ROS recordings: rosbag2 folders (MCAP or sqlite3), bare ROS 2 .mcap, ROS 1 bags.

Each converter reads ``sensor_msgs/msg/PointCloud2`` (streamed into the sink one cloud at a time),
``geometry_msgs/msg/WrenchStamped`` (one series per topic) and ``tf2_msgs/msg/TFMessage`` on
``/tf`` and ``/tf_static`` (one series per parent/child pair). Times are header stamps, never log
times. Topics are found by message type unless :class:`IngestOptions` names them.

Nothing is sorted: per topic (and per transform pair) header stamps must strictly increase in the
order the bag holds them, else an InputError names the first bad sample. Only exact repeats of a
transform (same stamp, same pose: a re-published static transform) are dropped, with a note.

What is bounded on untrusted input
----------------------------------
* **ROS 2 MCAP** (rosbag2 folders with MCAP storage, bare ``.mcap`` files): read with edopipe's own
  :class:`~edopipe.io.mcapfile.McapFile`, which checks every record length against the file and
  every chunk's declared uncompressed size against ``options.limits`` before it decompresses, and
  verifies the CRCs. ``options.salvage`` keeps every complete message before the first damage and
  reports a :class:`Loss` (with the number of lost messages when ``metadata.yaml`` or the
  file's summary counts them).
* **ROS 2 sqlite3**: read with ``rosbags.rosbag2.Reader``; SQLite bounds every blob (10^9 bytes by
  default) and checks its pages. Salvage does not apply: SQLite keeps every committed message.
* **rosbag2 compression** (zstd, see :mod:`edopipe.ingest.compression`): in ``file`` mode each
  storage file is decompressed, streaming, into a private temporary folder (removed afterwards,
  also on error) and read as above; it stops at ``options.limits.max_bag_file_bytes`` (64 GiB by
  default, on disk) and before a frame that declares more. In ``message`` mode each payload of a
  topic that is read is decompressed just before deserialisation, at most
  ``options.limits.max_message_bytes``; a frame that declares more is refused before allocation,
  one that does not is stopped at the limit. Truncated frames are errors. Formats other than zstd
  are refused. MCAP chunk compression (``storage`` mode) is read normally.
* **ROS 1 bags**: before ``rosbags.rosbag1.Reader`` reads a byte, :func:`check_ros1_layout` walks
  the bag header, the index section, every chunk header and every index-data record, checking each
  declared length against the bytes that remain and each chunk's declared uncompressed size against
  ``options.limits.max_chunk_bytes``; the reader's decompressors are then replaced by ones that
  stop at the declared size (a decompression bomb fails, it does not allocate). Not bounded beyond
  the file size: the reader's in-memory index (one small entry per message, some 100 bytes per 12
  file bytes) and the connection headers. With ``options.salvage`` a linear scan replaces the
  reader: it keeps every message before the first damage (also of an unindexed bag left by a
  crashed recorder) and reports the loss.
* **Deserialisation**: rosbags checks every sequence length against the bytes of the message; the
  PointCloud2 layout (fields, steps, sizes) is checked against its data before any view is made.
"""

from __future__ import annotations

import bz2
import mmap
import re
import struct
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path, PurePath
from typing import Any

import lz4.frame
import numpy as np
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype

from edopipe.errors import CorruptFileError, EdopipeError, InputError, UnsafeNameError
from edopipe.ingest.actions import ACTION_TYPES, action_series, field_value
from edopipe.ingest.base import (
    ConvertReport,
    IngestOptions,
    Sink,
    SourceKind,
    check_finite,
    check_times,
)
from edopipe.ingest.compression import message_unpacker, plain_bag
from edopipe.ingest.manifest import check_name  # the strict (fullmatch) name check
from edopipe.io.mcapfile import Limits, Loss, McapFile
from edopipe.records import PointCloud, TransformSeries, WrenchSeries
from edopipe.rig import ActionFrom

__all__ = [
    "CLOUD_TYPE",
    "TF_TYPE",
    "WRENCH_TYPE",
    "CloudConversion",
    "Ros1Chunk",
    "TopicRoles",
    "check_ros1_layout",
    "cloud_from_pointcloud2",
    "convert_ros1_bag",
    "convert_ros2_bag",
    "convert_ros2_mcap",
    "resolve_topics",
    "ros1_typestore",
    "ros2_typestore",
    "sensor_id_from_topic",
]

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
_TF_TYPES = frozenset({TF_TYPE, "tf/msg/tfMessage"})  # the second is ROS 1's old tf package
_DEFAULT_TF_TOPICS = IngestOptions().tf_topics
_TF_DEFINITION = "geometry_msgs/TransformStamped[] transforms"
_NS = 1_000_000_000
_MAX_METADATA_BYTES = 16 << 20


@lru_cache(maxsize=1)
def ros2_typestore() -> Any:
    """The ROS 2 (Humble) typestore that deserialises CDR messages."""
    return get_typestore(Stores.ROS2_HUMBLE)


@lru_cache(maxsize=1)
def ros1_typestore() -> Any:
    """The ROS 1 (Noetic) typestore, plus tf2_msgs/TFMessage and tf/tfMessage, which it lacks."""
    store = get_typestore(Stores.ROS1_NOETIC)
    types = dict(get_types_from_msg(_TF_DEFINITION, TF_TYPE))
    types.update(get_types_from_msg(_TF_DEFINITION, "tf/msg/tfMessage"))
    store.register(types)
    return store


# -- topic discovery ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicRoles:
    """The input topics an episode is made of: one cloud topic, wrench sensors and transforms."""

    cloud: str
    wrenches: Mapping[str, str]  # input topic -> sensor id
    tf: tuple[str, ...]
    action: str | None = None  # the command topic, when the action is read from one

    def topics(self) -> frozenset[str]:
        """Every input topic that is read."""
        extra = {self.action} if self.action else set()
        return frozenset({self.cloud, *self.wrenches, *self.tf, *extra})

    def as_report(self) -> dict[str, str]:
        """Role -> input topic, for :class:`ConvertReport`."""
        out = {"cloud": self.cloud}
        if self.action:
            out["action"] = self.action
        out.update({f"wrench/{sensor}": topic for topic, sensor in self.wrenches.items()})
        for topic in self.tf:
            out[
                "tf" if topic == "/tf" else "tf_static" if topic == "/tf_static" else f"tf:{topic}"
            ] = topic
        return out


def _listing(topics: Mapping[str, set[str]]) -> str:
    if not topics:
        return "no topics at all"
    rows = [
        f"{t} ({', '.join(sorted(types)) or 'unknown type'})" for t, types in sorted(topics.items())
    ]
    more = f" and {len(rows) - 40} more" if len(rows) > 40 else ""
    return ", ".join(rows[:40]) + more


_GENERIC_PARTS = frozenset(
    {"wrench", "wrenches", "wrench_stamped", "data", "raw", "ft", "force_torque", "measurement"}
)


def _safe_part(part: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]", "_", part)
    s = re.sub(r"\.{2,}", ".", s)
    return re.sub(r"^[^A-Za-z0-9]+", "", s)[:128]


def sensor_id_from_topic(topic: str) -> str:
    """A safe sensor id for a wrench topic: its last non-generic part (/ft_left/wrench: ft_left)."""
    parts = [p for p in (_safe_part(x) for x in topic.split("/")) if p]
    named = [p for p in parts if p.lower() not in _GENERIC_PARTS] or parts or ["wrench"]
    return check_name(named[-1], "sensor id")


def _joined_id(topic: str) -> str:
    parts = [p for p in (_safe_part(x) for x in topic.split("/")) if p] or ["wrench"]
    return check_name(_safe_part("_".join(parts)) or "wrench", "sensor id")


def _check_named(
    topic: str,
    want: frozenset[str],
    topics: Mapping[str, set[str]],
    what: str,
    where: str,
    option: str,
) -> None:
    if topic not in topics:
        raise InputError(
            f"{where}: the {option} option names {topic}, which the recording does not have; "
            f"it has: {_listing(topics)}. Name one of those."
        )
    types = topics[topic]
    if not types <= want:
        raise InputError(
            f"{where}: topic {topic}, named by the {option} option as the {what}, carries "
            f"{', '.join(sorted(types)) or 'an unknown type'}, not {' or '.join(sorted(want))}; "
            "name a topic of that type."
        )


def _resolve(
    topics: Mapping[str, set[str]],
    options: IngestOptions,
    source: Path,
    report: ConvertReport,
    *,
    lossy: bool = False,
) -> TopicRoles:
    """resolve_topics, recording the roles and notes in ``report``; say so when salvage cut it."""
    try:
        roles, notes = resolve_topics(topics, options, str(source))
    except InputError as err:
        if not lossy:
            raise
        raise type(err)(
            f"{err} The file is damaged: these are only the topics found before the damage."
        ) from err
    report.topics.update(roles.as_report())
    report.notes.extend(notes)
    return roles


def resolve_topics(
    topics: Mapping[str, set[str]], options: IngestOptions, where: str
) -> tuple[TopicRoles, list[str]]:
    """Pick the cloud, wrench and tf topics by message type and options; raise when unclear.

    ``topics`` maps each input topic to its message types. Returns the roles and notes.
    """
    notes: list[str] = []
    cloud_t, wrench_t = frozenset({CLOUD_TYPE}), frozenset({WRENCH_TYPE})
    spec = options.action
    command = spec.topic if spec is not None and spec.source is ActionFrom.TOPIC else None
    if options.cloud_topic:
        _check_named(options.cloud_topic, cloud_t, topics, "cloud", where, "cloud_topic")
        cloud = options.cloud_topic
    else:
        clouds = sorted(t for t, types in topics.items() if CLOUD_TYPE in types)
        if not clouds:
            raise InputError(
                f"{where}: the recording has no {CLOUD_TYPE} topic; it has: {_listing(topics)}. "
                "Record the point clouds, or ingest another recording."
            )
        if len(clouds) > 1:
            raise InputError(
                f"{where}: {len(clouds)} {CLOUD_TYPE} topics could be the cloud: "
                f"{', '.join(clouds)}. Choose one with the cloud_topic option "
                "(--cloud-topic, or cloud_topic in the topic mapping file)."
            )
        cloud = clouds[0]
    for t in (t for t, types in topics.items() if CLOUD_TYPE in types and t != cloud):
        notes.append(f"ignored the point-cloud topic {t}")

    wrenches: dict[str, str] = {}
    if options.wrench_topics:
        for topic, sensor in options.wrench_topics.items():
            _check_named(topic, wrench_t, topics, "wrench", where, "wrench_topics")
            try:
                wrenches[topic] = check_name(sensor, "sensor id")
            except UnsafeNameError as err:
                raise UnsafeNameError(f"{where}: wrench topic {topic}: {err}") from err
        if len(set(wrenches.values())) < len(wrenches):
            raise InputError(
                f"{where}: the wrench_topics option gives two topics the same sensor id "
                f"({', '.join(f'{t} -> {s}' for t, s in sorted(wrenches.items()))}); "
                "give each sensor its own id."
            )
    else:
        found = sorted(t for t, types in topics.items() if WRENCH_TYPE in types and t != command)
        if not found:
            raise InputError(
                f"{where}: the recording has no {WRENCH_TYPE} topic; it has: "
                f"{_listing(topics)}. Record the force/torque sensors, or ingest another recording."
            )
        if len(found) > 2:
            raise InputError(
                f"{where}: {len(found)} {WRENCH_TYPE} topics could be the one or two wrench "
                f"sensors: {', '.join(found)}. Choose them with the wrench_topics option "
                "(--wrench-topic TOPIC=SENSOR, or wrench_topics in the topic mapping file)."
            )
        ids = [sensor_id_from_topic(t) for t in found]
        if len(set(ids)) < len(ids):
            ids = [_joined_id(t) for t in found]
        if len(set(ids)) < len(ids):
            raise InputError(
                f"{where}: the wrench topics {', '.join(found)} give no distinct sensor ids; "
                "name the sensors with the wrench_topics option."
            )
        wrenches = dict(zip(found, ids, strict=True))
        for topic in (
            t
            for t, types in topics.items()
            if WRENCH_TYPE in types and t not in wrenches and t != command
        ):
            notes.append(f"ignored the wrench topic {topic}")

    tf: list[str] = []
    for topic in options.tf_topics:
        if topic not in topics:
            if topic not in _DEFAULT_TF_TOPICS:
                _check_named(topic, _TF_TYPES, topics, "transforms", where, "tf_topics")
            continue
        _check_named(topic, _TF_TYPES, topics, "transforms", where, "tf_topics")
        tf.append(topic)
    for topic in sorted(t for t, types in topics.items() if types & _TF_TYPES and t not in tf):
        notes.append(f"ignored the transform topic {topic} (add it to tf_topics to read it)")
    if command is not None:
        _check_named(command, ACTION_TYPES, topics, "action", where, "action topic")
        if command in wrenches:
            raise InputError(
                f"{where}: the topic {command} is named both as a wrench sensor and as the "
                "action's command topic; name another wrench topic or command topic."
            )
    return TopicRoles(cloud, wrenches, tuple(tf), command), notes


# -- point clouds ------------------------------------------------------------------------------

_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_PACKED_COLOURS = frozenset({"rgb", "rgba", "bgr", "bgra", "argb"})


@dataclass(frozen=True)
class CloudConversion:
    """A converted cloud, how many non-finite points it lost, and the fields it could not keep."""

    cloud: PointCloud
    dropped: int
    skipped: tuple[str, ...] = ()


def cloud_from_pointcloud2(msg: Any, t_ns: int, *, where: str) -> CloudConversion:
    """Convert a PointCloud2 of any layout into a PointCloud, dropping non-finite points.

    Every field is read through a strided numpy view of the message's bytes (no per-point
    Python): x, y, z of any numeric type and offset; extra single-valued numeric fields become
    float32 (packed colours such as ``rgb`` keep their 32 bits); ``is_bigendian`` is honoured,
    and organised clouds (height > 1, padded rows) are flattened row by row.
    """
    height, width = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    data = msg.data if isinstance(msg.data, np.ndarray) else np.frombuffer(msg.data, np.uint8)
    n = height * width
    if n == 0:
        raise InputError(
            f"{where}: the cloud is empty ({width} x {height} points); an episode needs points "
            "in every cloud, so drop this message from the recording or re-record it."
        )
    if step <= 0:
        raise CorruptFileError(f"{where}: the cloud's point step is {step}; it must be positive.")
    stride = row_step if height > 1 or row_step >= width * step else width * step
    if stride < width * step:
        raise CorruptFileError(
            f"{where}: the cloud's row step {row_step} is smaller than {width} points of "
            f"{step} bytes; the message is malformed."
        )
    need = (height - 1) * stride + width * step
    if data.size < need:
        raise CorruptFileError(
            f"{where}: the cloud declares {height} x {width} points of {step} bytes (row step "
            f"{row_step}), {need} bytes, but holds only {data.size}; the message is malformed."
        )
    order = ">" if msg.is_bigendian else "<"
    columns: dict[str, tuple[int, np.dtype[Any], int]] = {}
    skipped: list[str] = []
    for f in msg.fields:
        name, offset, kind, count = str(f.name), int(f.offset), int(f.datatype), int(f.count)
        essential = name in ("x", "y", "z")
        if name in columns:
            skipped.append(f"{name!r} (listed twice; the first is kept)")
            continue
        problem = ""
        if not name or name.startswith("_"):
            problem = "padding"
        elif kind not in _FIELD_DTYPES:
            problem = f"unsupported datatype {kind}"
        elif count > 1:
            problem = f"count {count}; only single values are kept"
        if problem:
            if essential:
                raise InputError(
                    f"{where}: the cloud's field {name!r} has {problem}; x, y and z must be "
                    "single numbers."
                )
            skipped.append(f"{name!r} ({problem})")
            continue
        dtype = np.dtype(order + _FIELD_DTYPES[kind])
        if offset < 0 or offset + dtype.itemsize > step:
            raise CorruptFileError(
                f"{where}: the cloud's field {name!r} at offset {offset} ({dtype.itemsize} bytes) "
                f"does not fit in the point step of {step} bytes; the message is malformed."
            )
        columns[name] = (offset, dtype, kind)
    missing = [c for c in ("x", "y", "z") if c not in columns]
    if missing:
        raise InputError(
            f"{where}: the cloud has no {', '.join(missing)} field (it has "
            f"{', '.join(repr(str(f.name)) for f in msg.fields) or 'none'}); it cannot be ingested."
        )

    def view(offset: int, dtype: np.dtype[Any]) -> NDArray[Any]:
        return np.ndarray(
            (height, width), dtype, buffer=data, offset=offset, strides=(stride, step)
        )

    fast = _packed_fast_path(msg, columns, data, n, step, stride, width, t_ns)
    if fast is not None:
        return fast
    points = np.empty((height, width, 3), np.float32)
    for i, axis in enumerate(("x", "y", "z")):
        offset, dtype, _ = columns[axis]
        points[..., i] = view(offset, dtype)
    flat = points.reshape(n, 3)
    if np.isfinite(flat).all():  # the common case; a flat reduction is the fast one
        keep, kept = None, n
    else:
        valid = np.isfinite(flat[:, 0]) & np.isfinite(flat[:, 1]) & np.isfinite(flat[:, 2])
        keep = np.flatnonzero(valid)  # take() with indices is far faster than a 2-D mask
        kept = len(keep)
    if kept == 0:
        raise InputError(
            f"{where}: the cloud holds no valid point (all {n} are NaN or inf); an episode needs "
            "points in every cloud, so drop this message from the recording or re-record it."
        )
    extra: dict[str, NDArray[np.float32]] = {}
    for name, (offset, dtype, _kind) in columns.items():
        if name in ("x", "y", "z"):
            continue
        col = view(offset, dtype)
        values: NDArray[np.float32]
        if name.lower() in _PACKED_COLOURS and dtype.itemsize == 4:
            # Packed colours are bit patterns: keep the 32 bits, not the numeric value.
            values = col.view(order + "u4").astype(np.uint32).view(np.float32).reshape(n)
        else:
            values = col.astype(np.float32).reshape(n)
        extra[name] = values if keep is None else values.take(keep)
    pts = flat if keep is None else flat.take(keep, axis=0)
    frame = str(msg.header.frame_id).lstrip("/")
    return CloudConversion(PointCloud(t_ns, frame, pts, extra), n - kept, tuple(skipped))


def _packed_fast_path(
    msg: Any,
    columns: dict[str, tuple[int, np.dtype[Any], int]],
    data: NDArray[np.uint8],
    n: int,
    step: int,
    stride: int,
    width: int,
    t_ns: int,
) -> CloudConversion | None:
    """Wrap the message bytes without copying when they already are an episode cloud's layout.

    That is: little-endian float32 x, y, z at offsets 0, 4, 8, then only float32 fields
    packed after them, no padding, rows not padded, and every point finite.
    """
    names = list(columns)
    f32 = np.dtype("<f4")
    if (
        msg.is_bigendian
        or names[:3] != ["x", "y", "z"]
        or step != 4 * len(names)
        or stride != width * step
        or len(msg.fields) != len(names)
        or any(
            off != 4 * i or dt != f32 or name.lower() in _PACKED_COLOURS
            for i, (name, (off, dt, _)) in enumerate(columns.items())
        )
    ):
        return None
    packed = np.frombuffer(data, dtype=f32, count=n * len(names)).reshape(n, len(names))
    if not np.isfinite(packed[:, :3]).all():
        return None
    frame = str(msg.header.frame_id).lstrip("/")
    return CloudConversion(PointCloud.from_packed(t_ns, frame, packed, names), 0, ())


# -- assembling an episode from deserialised messages -------------------------------------------


def _stamp(header: Any) -> int:
    return int(header.stamp.sec) * _NS + int(header.stamp.nanosec)


@dataclass
class _WrenchAcc:
    t: list[int] = field(default_factory=list)
    values: list[tuple[float, ...]] = field(default_factory=list)
    frames: set[str] = field(default_factory=set)
    frame: str = ""


class _Assembler:
    """Turns the messages of the role topics into clouds (streamed), wrenches and transforms."""

    def __init__(
        self,
        sink: Sink,
        options: IngestOptions,
        report: ConvertReport,
        roles: TopicRoles,
        deserialize: Callable[[Any, str], Any],
        unpack: Callable[[Any, str], bytes] | None = None,  # rosbag2 'message' compression
    ) -> None:
        self.unpack = unpack
        self.sink, self.options, self.report, self.roles = sink, options, report, roles
        self.deserialize = deserialize
        self._last_cloud: int | None = None
        self._wrench: dict[str, _WrenchAcc] = {t: _WrenchAcc() for t in roles.wrenches}
        self._tf: dict[tuple[str, str], dict[str, list[tuple[int, tuple[float, ...]]]]] = {}
        self._action: tuple[list[int], list[float]] = ([], [])

    def note(self, text: str) -> None:
        if text not in self.report.notes:
            self.report.notes.append(text)

    def message(self, file: Path, topic: str, msgtype: str, data: Any, log_time: int) -> None:
        """Deserialise one message of a role topic and take what it holds."""
        if self.unpack is not None:
            where = f"{file}: the {msgtype} message on {topic} at log time {log_time} ns"
            data = self.unpack(data, where)
        try:
            msg = self.deserialize(data, msgtype)
        except Exception as err:  # rosbags raises many kinds on malformed bytes
            raise CorruptFileError(
                f"{file}: the {msgtype} message on {topic} at log time {log_time} ns does not "
                f"deserialise ({type(err).__name__}: {err}); the recording is damaged or uses "
                "another definition of the message. Re-record or re-export it."
            ) from err
        self.report.messages += 1
        if topic == self.roles.cloud:
            self._cloud(file, topic, msg)
        elif topic in self._wrench:
            acc = self._wrench[topic]
            w = msg.wrench
            acc.t.append(_stamp(msg.header))
            acc.values.append((w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z))
            frame = str(msg.header.frame_id).lstrip("/")
            if not acc.frames:
                acc.frame = frame
            acc.frames.add(frame)
        elif topic == self.roles.action:
            t = _stamp(msg.header) if hasattr(msg, "header") else int(log_time)
            assert self.options.action is not None and self.options.action.field is not None
            where = f"{file} {topic} ({msgtype}) at t = {t} ns"
            self._action[0].append(t)
            self._action[1].append(field_value(msg, self.options.action.field, where))
        else:
            self._transforms(file, topic, msg)

    def _cloud(self, file: Path, topic: str, msg: Any) -> None:
        t = _stamp(msg.header)
        where = f"{file} {topic} at t = {t} ns"
        if t < 0:
            raise InputError(f"{where}: the header stamp is negative; fix the recording's stamps.")
        last = self._last_cloud
        if last is not None and t <= last:
            kind = "duplicated" if t == last else "going backwards"
            raise InputError(
                f"{file} {topic}: cloud header stamps are {kind} at t = {t} ns after {last} ns "
                f"(cloud {self.report.clouds + 1}). Fix the recording's header stamps."
            )
        self._last_cloud = t
        conv = cloud_from_pointcloud2(msg, t, where=where)
        self.report.dropped_points += conv.dropped
        for s in conv.skipped:
            self.note(f"{topic}: skipped the point field {s}")
        if conv.dropped and msg.is_dense:
            self.note(f"{topic}: clouds claim is_dense but hold NaN/inf points; they were dropped")
        self.sink.add_cloud(conv.cloud)
        self.report.clouds += 1

    def _frame(self, name: str, file: Path, topic: str, t: int) -> str:
        frame = name.lstrip("/")
        try:
            return check_name(frame, "frame name")
        except UnsafeNameError as err:
            raise UnsafeNameError(f"{file} {topic} at t = {t} ns: {err}") from err

    def _transforms(self, file: Path, topic: str, msg: Any) -> None:
        for tf in msg.transforms:
            t = _stamp(tf.header)
            parent = self._frame(str(tf.header.frame_id), file, topic, t)
            child = self._frame(str(tf.child_frame_id), file, topic, t)
            r, q = tf.transform.translation, tf.transform.rotation
            vals = (r.x, r.y, r.z, q.x, q.y, q.z, q.w)
            if not all(np.isfinite(vals)):
                raise InputError(
                    f"{file} {topic} at t = {t} ns: the transform {parent} -> {child} holds NaN "
                    "or inf; fix the recording."
                )
            self._tf.setdefault((parent, child), {}).setdefault(topic, []).append((t, vals))

    def finish(self, source: Path) -> None:
        """Check and hand over the wrench and transform series; raise on missing data."""
        lost = " (what salvage recovered)" if self.report.losses else ""
        if self.report.clouds == 0:
            raise InputError(
                f"{source}: the cloud topic {self.roles.cloud} holds no messages{lost}; an "
                "episode needs point clouds."
            )
        for topic, sensor in self.roles.wrenches.items():
            acc = self._wrench[topic]
            where = f"{source} {topic}"
            if not acc.t:
                raise InputError(
                    f"{where}: the wrench topic holds no messages{lost}; an episode needs the "
                    "force/torque series of every sensor it names."
                )
            t = np.array(acc.t, np.int64)
            v = np.array(acc.values, np.float64).reshape(-1, 6)
            check_finite(v, t, where)
            check_times(t, where)
            if t[0] < 0:
                raise InputError(f"{where}: the header stamps are negative; fix the recording.")
            if len(acc.frames) > 1:
                self.note(
                    f"{topic}: frame_id changes ({', '.join(sorted(acc.frames))}); "
                    f"kept {acc.frame!r}"
                )
            self.sink.add_wrench(WrenchSeries(sensor, acc.frame, t, v[:, :3], v[:, 3:]))
        if self.roles.action:
            spec = self.options.action
            assert spec is not None and spec.unit is not None
            where = f"{source} {self.roles.action}{lost}"
            self.sink.add_actions(action_series(*self._action, spec.unit, where))
        series: list[TransformSeries] = []
        for (parent, child), by_topic in sorted(self._tf.items()):
            rows: list[tuple[int, tuple[float, ...]]] = []
            for topic, samples in by_topic.items():
                samples = self._dedupe(samples, topic)
                check_times(
                    np.array([s[0] for s in samples], np.int64),
                    f"{source} {topic} transform {parent} -> {child}",
                )
                rows.extend(samples)
            if len(by_topic) > 1:
                rows = self._dedupe(sorted(rows, key=lambda s: s[0]), "+".join(by_topic))
                check_times(
                    np.array([s[0] for s in rows], np.int64),
                    f"{source} {' and '.join(by_topic)} transform {parent} -> {child}",
                )
            arr = np.array([s[1] for s in rows], np.float64).reshape(-1, 7)
            t = np.array([s[0] for s in rows], np.int64)
            series.append(TransformSeries(parent, child, t, arr[:, :3], arr[:, 3:]))
        if series:
            self.sink.add_transforms(series)
            world = self.options.world_frame
            if world and not any(world in (s.parent, s.child) for s in series):
                self.note(f"no transform involves the world frame {world!r}")

    def _dedupe(
        self, samples: list[tuple[int, tuple[float, ...]]], topic: str
    ) -> list[tuple[int, tuple[float, ...]]]:
        # Identical repeats (same stamp, same pose) are re-published static transforms; they
        # carry nothing. Repeats with another pose stay, and check_times rejects them.
        out = [s for i, s in enumerate(samples) if i == 0 or s != samples[i - 1]]
        if len(out) < len(samples):
            self.note(f"{topic}: dropped {len(samples) - len(out)} identical repeated transform(s)")
        return out


def _guarded(items: Iterator[Any], source: Path, what: str) -> Iterator[Any]:
    """Yield from a third-party reader, turning its exceptions into CorruptFileError."""
    last: int | None = None
    while True:
        try:
            item = next(items)
        except StopIteration:
            return
        except EdopipeError:
            raise
        except Exception as err:  # rosbags, apsw, lz4, bz2 and struct errors alike
            after = "before the first message" if last is None else f"after log time {last} ns"
            raise CorruptFileError(
                f"{source}: reading the {what} failed {after} ({type(err).__name__}: {err}). "
                "The file is damaged: re-record or re-export it"
                + (", or ingest it with --salvage." if what == "ROS 1 bag" else ".")
            ) from err
        last = int(item[1])
        yield item


# -- ROS 2: rosbag2 folders and bare MCAP -------------------------------------------------------


@dataclass(frozen=True)
class _BagMeta:
    storage: str
    files: tuple[Path, ...]
    counts: Mapping[str, int]  # file name -> message count, where metadata.yaml has it
    compression_mode: str
    info: Mapping[str, Any] = field(default_factory=dict)  # rosbag2_bagfile_information


def _refuse_aliases(yaml: Any, text: str, path: Path, fix: str) -> None:
    """Raise unless the YAML ``text`` is free of anchors and aliases.

    ``ros2 bag`` never writes them, and nested aliases expand exponentially when composed (a
    400-byte "billion laughs" file takes gigabytes), so the events are scanned first: that
    costs as much as the text is long, since nothing is expanded yet.
    """
    from ruamel.yaml.events import AliasEvent

    for event in yaml.parse(text):
        if isinstance(event, AliasEvent) or getattr(event, "anchor", None) is not None:
            line = event.start_mark.line + 1 if event.start_mark is not None else "?"
            raise CorruptFileError(
                f"{path}, line {line}: the rosbag2 metadata uses a YAML anchor or alias "
                f"({'*' if isinstance(event, AliasEvent) else '&'}{event.anchor}), which "
                f"ros2 bag never writes and which can expand without bound; remove it{fix}"
            )


def _read_bag_metadata(folder: Path) -> _BagMeta:
    from ruamel.yaml import YAML

    path = folder / "metadata.yaml"
    bad = f"{path}: the rosbag2 metadata is"
    fix = "; regenerate it with `ros2 bag reindex`."
    try:
        if path.stat().st_size > _MAX_METADATA_BYTES:
            raise InputError(f"{bad} larger than {_MAX_METADATA_BYTES} bytes{fix}")
        text = path.read_text(encoding="utf-8")
        _refuse_aliases(YAML(typ="safe", pure=True), text, path, fix)
        doc = YAML(typ="safe", pure=True).load(text)
        info = doc["rosbag2_bagfile_information"]
        storage = str(info["storage_identifier"])
        names = [PurePath(str(p)).name for p in info["relative_file_paths"]]
        mode = str(info.get("compression_mode") or "").lower()
        fmt = str(info.get("compression_format") or "").lower()
        counts = {
            PurePath(str(f["path"])).name: int(f["message_count"])
            for f in info.get("files") or []
            if isinstance(f, dict) and "path" in f and "message_count" in f
        }
    except EdopipeError:
        raise
    except OSError as err:
        raise InputError(f"Cannot read {path}: {err.strerror}.") from err
    except KeyError as err:
        raise CorruptFileError(f"{bad} missing the key {err.args[0]!r}{fix}") from err
    except Exception as err:  # ruamel's YAMLError tree, TypeError/ValueError on wrong shapes
        raise CorruptFileError(f"{bad} malformed ({type(err).__name__}: {err}){fix}") from err
    if mode in ("file", "message") and fmt != "zstd":
        raise InputError(
            f"{folder}: the bag is compressed in {mode!r} mode with "
            + (f"the format {fmt!r}" if fmt else "no compression_format in metadata.yaml")
            + "; edopipe reads only zstd in 'file' or 'message' mode (and MCAP chunk "
            "compression). Recompress it to zstd, or remove the compression, with "
            "`ros2 bag convert`."
        )
    files = tuple(folder / n for n in names if n not in ("", ".", ".."))
    missing = [p.name for p in files if not p.is_file()]
    if not files or missing:
        raise InputError(
            f"{folder}: the bag's metadata.yaml lists "
            + (f"files that are missing: {', '.join(missing)}" if missing else "no storage files")
            + "; copy the whole bag folder."
        )
    return _BagMeta(storage, files, counts, mode, info)


def _convert_mcap(
    source: Path,
    files: Sequence[Path],
    counts: Mapping[str, int],
    sink: Sink,
    options: IngestOptions,
    report: ConvertReport,
    unpack: Callable[[Any, str], bytes] | None = None,
) -> None:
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
        roles = _resolve(topics, options, source, report, lossy=lossy)
        wanted = roles.topics()
        for f in opened:
            for c in f.channels.values():
                if c.topic in wanted and c.message_encoding != "cdr":
                    raise InputError(
                        f"{f.path}: topic {c.topic} is encoded as {c.message_encoding!r}, not "
                        "ROS 2 CDR; this is not a ROS 2 recording of that topic."
                    )
        asm = _Assembler(sink, options, report, roles, ros2_typestore().deserialize_cdr, unpack)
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


def _convert_sqlite(
    source: Path,
    sink: Sink,
    options: IngestOptions,
    report: ConvertReport,
    unpack: Callable[[Any, str], bytes] | None = None,
    folder: Path | None = None,  # what rosbags opens: the bag, or its plain temporary copy
) -> None:
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(folder or source)
        reader.open()
    except Exception as err:  # rosbags ReaderError, apsw errors, missing files
        raise CorruptFileError(
            f"{source}: the rosbag2 sqlite3 bag cannot be opened ({type(err).__name__}: {err}); "
            "it is damaged or incomplete: re-record it, or repair it with `ros2 bag reindex`."
        ) from err
    try:
        topics: dict[str, set[str]] = {}
        for c in reader.connections:
            topics.setdefault(c.topic, set()).add(c.msgtype)
        roles = _resolve(topics, options, source, report)
        if options.salvage:
            report.notes.append("salvage does not apply to sqlite3 storage; read every message")
        asm = _Assembler(sink, options, report, roles, ros2_typestore().deserialize_cdr, unpack)
        conns = [c for c in reader.connections if c.topic in roles.topics()]
        for conn, log_time, data in _guarded(
            reader.messages(connections=conns), source, "sqlite3 bag"
        ):
            asm.message(source, conn.topic, conn.msgtype, data, log_time)
        asm.finish(source)
    finally:
        with suppress(Exception):
            reader.close()


def convert_ros2_bag(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Read a rosbag2 folder (metadata.yaml plus MCAP or sqlite3 storage) into ``sink``."""
    source = Path(source)
    report = ConvertReport(SourceKind.ROS2_BAG)
    meta = _read_bag_metadata(source)
    if meta.storage not in ("mcap", "sqlite3"):
        raise InputError(
            f"{source}: the bag uses the storage plugin {meta.storage!r}; edopipe reads mcap and "
            "sqlite3. Convert it with `ros2 bag convert`."
        )
    mode, limits = meta.compression_mode, options.limits
    unpack = message_unpacker(limits.max_message_bytes) if mode == "message" else None
    with plain_bag(source, meta.info, meta.files, meta.counts, mode, meta.storage, limits) as bag:
        if meta.storage == "mcap":
            _convert_mcap(source, bag.files, bag.counts, sink, options, report, unpack)
        else:
            _convert_sqlite(source, sink, options, report, unpack, bag.folder)
    return report


def convert_ros2_mcap(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Read a single ROS 2 .mcap (a rosbag2 storage file without metadata.yaml) into ``sink``."""
    source = Path(source)
    report = ConvertReport(SourceKind.ROS2_MCAP)
    _convert_mcap(source, [source], {}, sink, options, report)
    return report


# -- ROS 1 ----------------------------------------------------------------------------------------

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
            yield "message", (conn, sec * _NS + nsec, body)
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
        roles = _resolve(topics, options, source, report, lossy=bool(first))
        report.notes.append("read linearly for salvage")
        wanted = roles.topics()
        for topic, msgtype, md5 in conns.values():
            if topic in wanted:
                _md5_check(topic, msgtype, md5, source)
        asm = _Assembler(sink, options, report, roles, ros1_typestore().deserialize_ros1)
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


def convert_ros1_bag(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Read a ROS 1 .bag into ``sink``, bounding every declared size before reading it."""
    from rosbags.rosbag1 import Reader

    source = Path(source)
    report = ConvertReport(SourceKind.ROS1_BAG)
    if options.salvage:
        _ros1_salvage(source, sink, options, report)
        return report
    chunks = check_ros1_layout(source, options.limits)
    reader = Reader(source)
    try:
        reader.open()
    except Exception as err:  # rosbags ReaderError, AssertionError, struct errors
        raise _corrupt_ros1(source, err) from err
    try:
        for pos, chunk in list(reader.chunks.items()):
            if pos not in chunks:
                raise _corrupt_ros1(source, ValueError(f"the chunk at byte {pos} was not checked"))

            def bounded(data: bytes, c: Ros1Chunk = chunks[pos]) -> bytes:
                return _ros1_decompress(c, data)

            reader.chunks[pos] = chunk._replace(decompressor=bounded)
        topics: dict[str, set[str]] = {}
        for c in reader.connections:
            topics.setdefault(c.topic, set()).add(c.msgtype)
        roles = _resolve(topics, options, source, report)
        conns = [c for c in reader.connections if c.topic in roles.topics()]
        for c in conns:
            _md5_check(c.topic, c.msgtype, c.digest, source)
        asm = _Assembler(sink, options, report, roles, ros1_typestore().deserialize_ros1)
        for conn, log_time, data in _guarded(
            reader.messages(connections=conns), source, "ROS 1 bag"
        ):
            asm.message(source, conn.topic, conn.msgtype, data, log_time)
        asm.finish(source)
    finally:
        with suppress(Exception):
            reader.close()
    return report
