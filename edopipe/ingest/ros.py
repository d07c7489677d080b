"""What the three ROS formats share: message types, topic roles, and assembling an episode.

The converters (:mod:`edopipe.ingest.ros1`, :mod:`edopipe.ingest.ros2_mcap`,
:mod:`edopipe.ingest.ros2_sqlite3`, and :mod:`edopipe.ingest.rosbag2` for rosbag2 folders) read
``sensor_msgs/msg/PointCloud2`` (streamed into the sink one cloud at a time),
``geometry_msgs/msg/WrenchStamped`` (one series per topic) and ``tf2_msgs/msg/TFMessage`` on
``/tf`` and ``/tf_static`` (one series per parent/child pair). Times are header stamps, never log
times. Topics are found by message type unless :class:`IngestOptions` names them.

Nothing is sorted: per topic (and per transform pair) header stamps must strictly increase in the
order the bag holds them, else an InputError names the first bad sample. Only exact repeats of a
transform (same stamp, same pose: a re-published static transform) are dropped, with a note.
Deserialisation is rosbags': it checks every sequence length against the bytes of the message.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from edopipe.core.rig import ActionFrom
from edopipe.core.series import TransformSeries, WrenchSeries
from edopipe.errors import CorruptFileError, EdopipeError, InputError, UnsafeNameError
from edopipe.ingest.actions import ACTION_TYPES, action_series, field_value
from edopipe.ingest.base import ConvertReport, IngestOptions, Sink, check_finite, check_times
from edopipe.ingest.manifest import check_name  # the strict (fullmatch) name check
from edopipe.ingest.pointcloud2 import cloud_from_pointcloud2

__all__ = [
    "CLOUD_TYPE",
    "NS",
    "TF_TYPE",
    "WRENCH_TYPE",
    "Assembler",
    "TopicRoles",
    "guarded",
    "resolve_roles",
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
NS = 1_000_000_000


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


def resolve_roles(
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
    spec = options.action
    command = spec.topic if spec is not None and spec.source is ActionFrom.TOPIC else None
    cloud = _cloud_topic(topics, options, where)
    for t in (t for t, types in topics.items() if CLOUD_TYPE in types and t != cloud):
        notes.append(f"ignored the point-cloud topic {t}")
    if options.wrench_topics:
        wrenches = _named_wrenches(topics, options, where)
    else:
        wrenches = _found_wrenches(topics, command, where)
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


def _cloud_topic(topics: Mapping[str, set[str]], options: IngestOptions, where: str) -> str:
    """The one point-cloud topic: the one named, else the only one there is."""
    if options.cloud_topic:
        cloud_t = frozenset({CLOUD_TYPE})
        _check_named(options.cloud_topic, cloud_t, topics, "cloud", where, "cloud_topic")
        return options.cloud_topic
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
    return clouds[0]


def _named_wrenches(
    topics: Mapping[str, set[str]], options: IngestOptions, where: str
) -> dict[str, str]:
    """The wrench topics the options name, each with its sensor id, checked."""
    wrench_t = frozenset({WRENCH_TYPE})
    wrenches: dict[str, str] = {}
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
    return wrenches


def _found_wrenches(
    topics: Mapping[str, set[str]], command: str | None, where: str
) -> dict[str, str]:
    """The one or two wrench topics of the recording (not the command topic), each with a
    sensor id from its name."""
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
    return dict(zip(found, ids, strict=True))


# -- assembling an episode from deserialised messages -------------------------------------------


def _stamp(header: Any) -> int:
    return int(header.stamp.sec) * NS + int(header.stamp.nanosec)


@dataclass
class _WrenchAcc:
    t: list[int] = field(default_factory=list)
    values: list[tuple[float, ...]] = field(default_factory=list)
    frames: set[str] = field(default_factory=set)
    frame: str = ""


class Assembler:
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


def guarded(items: Iterator[Any], source: Path, what: str) -> Iterator[Any]:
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
