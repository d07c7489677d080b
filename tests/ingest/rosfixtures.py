"""Build real ROS messages and write real bags with the rosbags writers, for the ingest tests."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from edopipe.core.records import Environment, EpisodeMeta, Source
from edopipe.ingest.base import ConvertReport, IngestOptions
from edopipe.ingest.ros import (
    CLOUD_TYPE,
    TF_TYPE,
    WRENCH_TYPE,
    ros1_typestore,
    ros2_typestore,
)
from edopipe.io import episodes
from edopipe.io.episodes import EpisodeWriter

NS = 1_000_000_000
FLOAT32, FLOAT64, UINT8, UINT16, UINT32 = 7, 8, 2, 4, 6
_NUMPY = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass(frozen=True)
class Message:
    """One message to write: topic, type, log time [ns] and the message object."""

    topic: str
    msgtype: str
    log_ns: int
    msg: Any


@dataclass(frozen=True)
class Field:
    """A PointCloud2 field: name, byte offset, datatype (sensor_msgs/PointField), count."""

    name: str
    offset: int
    datatype: int = FLOAT32
    count: int = 1


XYZI = (Field("x", 0), Field("y", 4), Field("z", 8), Field("intensity", 12))


def _time(ts: Any, t_ns: int) -> Any:
    sec, nsec = divmod(int(t_ns), NS)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def header(ts: Any, t_ns: int, frame_id: str) -> Any:
    """A std_msgs/Header for the typestore ``ts`` (ROS 1 headers have a seq)."""
    cls = ts.types["std_msgs/msg/Header"]
    if "seq" in cls.__dataclass_fields__:
        return cls(seq=0, stamp=_time(ts, t_ns), frame_id=frame_id)
    return cls(stamp=_time(ts, t_ns), frame_id=frame_id)


def pointcloud2(
    ts: Any,
    t_ns: int,
    columns: Mapping[str, Any],
    fields: Sequence[Field] = XYZI,
    *,
    point_step: int = 16,
    height: int = 1,
    row_pad: int = 0,
    bigendian: bool = False,
    is_dense: bool = True,
    frame_id: str = "camera",
) -> Any:
    """A PointCloud2 laid out exactly as ``fields`` say, filled from ``columns`` (name -> values).

    Values have one entry per point (height * width, row-major); fields without a column are
    left zero, so they act as padding of known content.
    """
    n = len(next(iter(columns.values())))
    width = n // height
    order = ">" if bigendian else "<"
    row = width * point_step
    buf = np.zeros(height * (row + row_pad), np.uint8)
    for f in fields:
        if f.name not in columns or n == 0:
            continue
        dtype = np.dtype(order + _NUMPY[f.datatype])
        values = np.asarray(columns[f.name]).astype(dtype).reshape(height, width)
        view = np.ndarray(
            (height, width),
            dtype,
            buffer=buf,
            offset=f.offset,
            strides=(row + row_pad, point_step),
        )
        view[...] = values
    pf = ts.types["sensor_msgs/msg/PointField"]
    return ts.types[CLOUD_TYPE](
        header=header(ts, t_ns, frame_id),
        height=height,
        width=width,
        fields=[
            pf(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in fields
        ],
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=row + row_pad,
        data=buf,
        is_dense=is_dense,
    )


def xyz_cloud(ts: Any, t_ns: int, points: Any, **kw: Any) -> Any:
    """A plain float32 x, y, z, intensity cloud (point step 16); intensity = point index."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "intensity": np.arange(len(pts))}
    return pointcloud2(ts, t_ns, cols, XYZI, **kw)


def wrench(ts: Any, t_ns: int, force: Sequence[float], torque: Sequence[float], frame: str) -> Any:
    """A geometry_msgs/WrenchStamped."""
    v3 = ts.types["geometry_msgs/msg/Vector3"]
    w = ts.types["geometry_msgs/msg/Wrench"](
        force=v3(*map(float, force)), torque=v3(*map(float, torque))
    )
    return ts.types[WRENCH_TYPE](header=header(ts, t_ns, frame), wrench=w)


def tf_message(
    ts: Any, items: Iterable[tuple[int, str, str, Sequence[float], Sequence[float]]]
) -> Any:
    """A tf2_msgs/TFMessage from (t_ns, parent, child, translation xyz, rotation xyzw) items."""
    v3 = ts.types["geometry_msgs/msg/Vector3"]
    quat = ts.types["geometry_msgs/msg/Quaternion"]
    tfs = [
        ts.types["geometry_msgs/msg/TransformStamped"](
            header=header(ts, t, parent),
            child_frame_id=child,
            transform=ts.types["geometry_msgs/msg/Transform"](
                translation=v3(*map(float, trans)), rotation=quat(*map(float, rot))
            ),
        )
        for t, parent, child, trans, rot in items
    ]
    return ts.types[TF_TYPE](transforms=tfs)


def cloud_points(i: int, n: int = 20) -> np.ndarray:
    """Deterministic, distinct points of cloud ``i``."""
    k = np.arange(n, dtype=np.float32)
    return np.stack([k * 0.01 + i, k * 0.02, np.full(n, 0.5 + i, np.float32)], axis=1)


T0 = 1_700_000_000 * NS
WRENCH_TOPICS = ("/ft_left/wrench", "/ft_right/wrench")


def recording(
    ts: Any,
    *,
    clouds: int = 3,
    points: int = 20,
    wrench_topics: Sequence[str] = WRENCH_TOPICS,
    wrench_per_cloud: int = 5,
    tf: bool = True,
    cloud_topic: str = "/camera/points",
) -> list[Message]:
    """A small bandage recording: clouds at 10 Hz, wrenches at 50 Hz, tf and tf_static."""
    out: list[Message] = []
    if tf:
        static = tf_message(ts, [(T0, "world", "camera", (0, 0, 1), (0, 0, 0, 1))])
        out.append(Message("/tf_static", TF_TYPE, T0, static))
    for i in range(clouds):
        t = T0 + i * NS // 10
        out.append(
            Message(cloud_topic, CLOUD_TYPE, t + 1000, xyz_cloud(ts, t, cloud_points(i, points)))
        )
        if tf:
            items = [
                (t, "world", "gripper_a", (0.1 * i, 0, 0), (0, 0, 0, 1)),
                (t, "world", "gripper_b", (0, 0.1 * i, 0), (0, 0, 0, 1)),
            ]
            out.append(Message("/tf", TF_TYPE, t + 2000, tf_message(ts, items)))
        for j in range(wrench_per_cloud):
            tw = t + j * NS // (10 * wrench_per_cloud)
            for s, topic in enumerate(wrench_topics):
                msg = wrench(ts, tw, (i, j, s), (0.1 * i, 0.1 * j, 0.1 * s), f"ft_{s}")
                out.append(Message(topic, WRENCH_TYPE, tw + 3000, msg))
    out.sort(key=lambda m: m.log_ns)
    return out


def write_ros2_bag(path: Path, messages: Iterable[Message], storage: str = "mcap") -> Path:
    """Write a rosbag2 folder with the rosbags writer; storage is "mcap" or "sqlite3"."""
    ts = ros2_typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns: dict[tuple[str, str], Any] = {}
        for m in messages:
            key = (m.topic, m.msgtype)
            if key not in conns:
                conns[key] = w.add_connection(m.topic, m.msgtype, typestore=ts)
            w.write(conns[key], m.log_ns, ts.serialize_cdr(m.msg, m.msgtype))
    return path


def write_ros2_raw(
    path: Path, items: Iterable[tuple[str, str, int, bytes]], storage: str = "mcap"
) -> Path:
    """Write a rosbag2 folder from already-serialised (topic, type, log time, CDR bytes)."""
    ts = ros2_typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns: dict[tuple[str, str], Any] = {}
        for topic, msgtype, log_ns, data in items:
            if (topic, msgtype) not in conns:
                conns[topic, msgtype] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic, msgtype], log_ns, data)
    return path


def write_ros1_bag(path: Path, messages: Iterable[Message], compression: str | None = None) -> Path:
    """Write a ROS 1 .bag with the rosbags writer; compression None, "bz2" or "lz4"."""
    ts = ros1_typestore()
    w = Writer1(path)
    if compression:
        w.set_compression(Writer1.CompressionFormat[compression.upper()])
    with w:
        conns: dict[tuple[str, str], Any] = {}
        for m in messages:
            key = (m.topic, m.msgtype)
            if key not in conns:
                conns[key] = w.add_connection(m.topic, m.msgtype, typestore=ts)
            w.write(conns[key], m.log_ns, ts.serialize_ros1(m.msg, m.msgtype))
    return path


# -- converting into real episodes, for the converter tests ---------------------------------------

TS2 = ros2_typestore()
TS1 = ros1_typestore()
META = EpisodeMeta(sample_id="s1", source=Source.REAL, environment=Environment.BANDAGE)


def convert(converter: Any, src: Path, tmp_path: Path, **opts: Any) -> tuple[ConvertReport, Path]:
    """Run a converter into a real EpisodeWriter; on error the writer discards its file."""
    out = tmp_path / "out" / "s1.bandage.mcap"
    try:
        with EpisodeWriter(out, META) as w:
            report = converter(src, w, IngestOptions(**opts))
    except BaseException:
        assert not out.exists()
        raise
    return report, out


def read(path: Path) -> tuple[list[Any], dict[str, Any], list[Any]]:
    """Clouds, wrenches by sensor id and transforms of an episode."""
    with episodes.open(path) as ep:
        return list(ep.clouds()), ep.wrenches(), ep.transforms()


def ros2_bag(tmp_path: Path, msgs: list[Message], storage: str = "mcap") -> Path:
    return write_ros2_bag(tmp_path / f"bag_{storage}", msgs, storage)


def minimal(
    ts: Any,
    *,
    cloud: Any = None,
    clouds: list[Any] | None = None,
    stamps: list[int] | None = None,
    values: Sequence[Sequence[float]] | None = None,
    cloud_topics: tuple[str, ...] = ("/points",),
    wrench_topics: tuple[str, ...] = ("/ft/wrench",),
    tf: Sequence[Message] = (),
) -> list[Message]:
    """One or more clouds and a short wrench series with the given stamps and values."""
    stamps = stamps if stamps is not None else [T0, T0 + 1000, T0 + 2000]
    values = values if values is not None else [(1, 2, 3, 0.1, 0.2, 0.3)] * len(stamps)
    if clouds is None:
        clouds = [cloud if cloud is not None else xyz_cloud(ts, T0, cloud_points(0))]
    out = [Message(t, CLOUD_TYPE, T0 + i, c) for t in cloud_topics for i, c in enumerate(clouds)]
    for topic in wrench_topics:
        for i, (t, v) in enumerate(zip(stamps, values, strict=True)):
            out.append(Message(topic, WRENCH_TYPE, T0 + 10 + i, wrench(ts, t, v[:3], v[3:], "ft")))
    return [*out, *tf]


# -- whole recordings ----------------------------------------------------------------------------


def check_recording(
    report: ConvertReport, out: Path, clouds: int = 3, points: int = 20, *, lossless: bool = True
) -> None:
    got, wrenches, tfs = read(out)
    assert report.clouds == clouds and len(got) == clouds
    for i, c in enumerate(got):
        assert c.t_ns == T0 + i * NS // 10
        assert c.frame_id == "camera"
        np.testing.assert_array_equal(c.points, cloud_points(i, points))
        np.testing.assert_array_equal(c.fields["intensity"], np.arange(points, dtype=np.float32))
    assert sorted(wrenches) == ["ft_left", "ft_right"]
    for s, sensor in enumerate(["ft_left", "ft_right"]):
        w = wrenches[sensor]
        assert len(w) == 5 * clouds and w.sensor_id == sensor and w.frame_id == f"ft_{s}"
        assert np.all(np.diff(w.t_ns) > 0)
        np.testing.assert_allclose(w.force[:, 2], s)
        np.testing.assert_allclose(w.force[:5, 1], np.arange(5))
        np.testing.assert_allclose(w.torque[:, 2], 0.1 * s)
    pairs = {(s.parent, s.child): s for s in tfs}
    assert set(pairs) == {("world", "camera"), ("world", "gripper_a"), ("world", "gripper_b")}
    assert len(pairs["world", "camera"]) == 1
    np.testing.assert_allclose(pairs["world", "camera"].translation, [[0, 0, 1]])
    a = pairs["world", "gripper_a"]
    np.testing.assert_array_equal(a.t_ns, [T0 + i * NS // 10 for i in range(clouds)])
    np.testing.assert_allclose(a.translation[:, 0], 0.1 * np.arange(clouds))
    np.testing.assert_allclose(a.rotation, [[0, 0, 0, 1]] * clouds)
    assert report.topics["cloud"] == "/camera/points"
    assert report.topics["wrench/ft_left"] == "/ft_left/wrench"
    assert report.topics["tf"] == "/tf" and report.topics["tf_static"] == "/tf_static"
    assert report.dropped_points == 0 and (not report.losses) == lossless
