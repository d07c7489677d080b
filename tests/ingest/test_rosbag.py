"""The ROS converters, on real bags written with the rosbags writers (rosbag2 MCAP and sqlite3,
bare ROS 2 .mcap, ROS 1 .bag), read into a real EpisodeWriter and back with episodes.open."""

from __future__ import annotations

import contextlib
import mmap
import random
import shutil
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edopipe import episodes
from edopipe.episodes import EpisodeWriter
from edopipe.errors import CorruptFileError, EdopipeError, InputError, UnsafeNameError
from edopipe.ingest.base import ConvertReport, IngestOptions, SourceKind
from edopipe.ingest.rosbag import (
    CLOUD_TYPE,
    TF_TYPE,
    WRENCH_TYPE,
    check_ros1_layout,
    convert_ros1_bag,
    convert_ros2_bag,
    convert_ros2_mcap,
    resolve_topics,
    ros1_typestore,
    ros2_typestore,
    sensor_id_from_topic,
)
from edopipe.io.mcapfile import Limits
from edopipe.records import Environment, EpisodeMeta, Source, check_name

from . import rosfixtures as fx

TS2 = ros2_typestore()
TS1 = ros1_typestore()
META = EpisodeMeta(sample_id="s1", source=Source.REAL, environment=Environment.BANDAGE)
T0 = fx.T0
NS = fx.NS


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


def ros2_bag(tmp_path: Path, msgs: list[fx.Message], storage: str = "mcap") -> Path:
    return fx.write_ros2_bag(tmp_path / f"bag_{storage}", msgs, storage)


def minimal(
    ts: Any,
    *,
    cloud: Any = None,
    clouds: list[Any] | None = None,
    stamps: list[int] | None = None,
    values: Sequence[Sequence[float]] | None = None,
    cloud_topics: tuple[str, ...] = ("/points",),
    wrench_topics: tuple[str, ...] = ("/ft/wrench",),
    tf: Sequence[fx.Message] = (),
) -> list[fx.Message]:
    """One or more clouds and a short wrench series with the given stamps and values."""
    stamps = stamps if stamps is not None else [T0, T0 + 1000, T0 + 2000]
    values = values if values is not None else [(1, 2, 3, 0.1, 0.2, 0.3)] * len(stamps)
    if clouds is None:
        clouds = [cloud if cloud is not None else fx.xyz_cloud(ts, T0, fx.cloud_points(0))]
    out = [fx.Message(t, CLOUD_TYPE, T0 + i, c) for t in cloud_topics for i, c in enumerate(clouds)]
    for topic in wrench_topics:
        for i, (t, v) in enumerate(zip(stamps, values, strict=True)):
            out.append(
                fx.Message(topic, WRENCH_TYPE, T0 + 10 + i, fx.wrench(ts, t, v[:3], v[3:], "ft"))
            )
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
        np.testing.assert_array_equal(c.points, fx.cloud_points(i, points))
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


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_ros2_bag_both_storages(tmp_path: Path, storage: str) -> None:
    msgs = fx.recording(TS2)
    bag = ros2_bag(tmp_path, msgs, storage)
    report, out = convert(convert_ros2_bag, bag, tmp_path)
    assert report.kind is SourceKind.ROS2_BAG
    assert report.messages == len(msgs)
    check_recording(report, out)


@pytest.mark.parametrize("compression", [None, "lz4", "bz2"])
def test_ros1_bag(tmp_path: Path, compression: str | None) -> None:
    msgs = fx.recording(TS1)
    bag = fx.write_ros1_bag(tmp_path / "rec.bag", msgs, compression)
    report, out = convert(convert_ros1_bag, bag, tmp_path)
    assert report.kind is SourceKind.ROS1_BAG and report.messages == len(msgs)
    check_recording(report, out)


def test_bare_ros2_mcap_without_metadata(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, fx.recording(TS2))
    bare = tmp_path / "bare.mcap"
    shutil.copy(bag / f"{bag.name}.mcap", bare)
    report, out = convert(convert_ros2_mcap, bare, tmp_path)
    assert report.kind is SourceKind.ROS2_MCAP
    check_recording(report, out)


def test_rosbag2_split_into_two_mcap_files(tmp_path: Path) -> None:
    msgs = fx.recording(TS2)
    half = len(msgs) // 2
    bag = fx.write_ros2_bag(tmp_path / "a", msgs[:half])
    other = fx.write_ros2_bag(tmp_path / "b", msgs[half:])
    (other / "b.mcap").rename(bag / "b.mcap")
    _edit_metadata(
        bag, "relative_file_paths:\n  - a.mcap", "relative_file_paths:\n  - a.mcap\n  - b.mcap"
    )
    report, out = convert(convert_ros2_bag, bag, tmp_path)
    assert report.messages == len(msgs)
    check_recording(report, out)


def test_ros1_frames_with_leading_slash(tmp_path: Path) -> None:
    tf = [
        fx.Message(
            "/tf",
            TF_TYPE,
            T0,
            fx.tf_message(TS1, [(T0, "/world", "/gripper_a", (1, 2, 3), (0, 0, 0, 1))]),
        )
    ]
    cloud = fx.xyz_cloud(TS1, T0, fx.cloud_points(0), frame_id="/camera")
    bag = fx.write_ros1_bag(tmp_path / "r.bag", minimal(TS1, cloud=cloud, tf=tf))
    _, out = convert(convert_ros1_bag, bag, tmp_path)
    clouds, _, tfs = read(out)
    assert clouds[0].frame_id == "camera"
    assert [(s.parent, s.child) for s in tfs] == [("world", "gripper_a")]


def test_wrench_topics_option_names_sensors(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, fx.recording(TS2))
    mapping = {"/ft_left/wrench": "a", "/ft_right/wrench": "b"}
    report, out = convert(convert_ros2_bag, bag, tmp_path, wrench_topics=mapping)
    _, wrenches, _ = read(out)
    assert sorted(wrenches) == ["a", "b"]
    assert report.topics["wrench/a"] == "/ft_left/wrench"


def test_one_of_two_wrench_topics_by_option(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, fx.recording(TS2))
    _, out = convert(convert_ros2_bag, bag, tmp_path, wrench_topics={"/ft_right/wrench": "right"})
    _, wrenches, _ = read(out)
    assert list(wrenches) == ["right"]


def test_single_wrench_sensor_and_no_tf(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, fx.recording(TS2, wrench_topics=["/wrench"], tf=False))
    report, out = convert(convert_ros2_bag, bag, tmp_path)
    _, wrenches, tfs = read(out)
    assert list(wrenches) == ["wrench"] and tfs == []
    assert "tf" not in report.topics


def test_repeated_identical_static_transform_is_dropped(tmp_path: Path) -> None:
    static = fx.tf_message(TS2, [(T0, "world", "camera", (0, 0, 1), (0, 0, 0, 1))])
    tf = [fx.Message("/tf_static", TF_TYPE, T0 + k, static) for k in range(3)]
    bag = ros2_bag(tmp_path, minimal(TS2, tf=tf))
    report, out = convert(convert_ros2_bag, bag, tmp_path)
    _, _, tfs = read(out)
    assert len(tfs) == 1 and len(tfs[0]) == 1
    assert any("identical repeated transform" in n for n in report.notes)


# -- point cloud layouts -------------------------------------------------------------------------

N = 12


def _xyz(n: int = N) -> np.ndarray:
    k = np.arange(n, dtype=np.float64)
    return np.stack([k + 0.25, -k * 0.5, k * 1e-3 + 7], axis=1)


def _cols(pts: np.ndarray, **extra: Any) -> dict[str, Any]:
    return {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], **extra}


def one_cloud(tmp_path: Path, msg: Any, ts: Any = TS2) -> tuple[ConvertReport, Any]:
    """Write ``msg`` as the only cloud of a bag, convert it, return the report and the cloud."""
    if ts is TS1:
        bag = fx.write_ros1_bag(tmp_path / "c.bag", minimal(ts, cloud=msg))
        report, out = convert(convert_ros1_bag, bag, tmp_path)
    else:
        report, out = convert(
            convert_ros2_bag, ros2_bag(tmp_path, minimal(ts, cloud=msg)), tmp_path
        )
    clouds, _, _ = read(out)
    assert len(clouds) == 1
    return report, clouds[0]


def test_cloud_float64_reordered_offsets_point_step_32(tmp_path: Path) -> None:
    pts = _xyz()
    fields = (
        fx.Field("z", 0, fx.FLOAT64),
        fx.Field("x", 8, fx.FLOAT64),
        fx.Field("intensity", 16, fx.UINT16),
        fx.Field("y", 24, fx.FLOAT64),
    )
    cols = _cols(pts, intensity=np.arange(N) * 3)
    msg = fx.pointcloud2(TS2, T0, cols, fields, point_step=32)
    _, c = one_cloud(tmp_path, msg)
    np.testing.assert_array_equal(c.points, pts.astype(np.float32))
    np.testing.assert_array_equal(c.fields["intensity"], np.arange(N) * 3)


def test_cloud_padding_and_packed_rgb_bits_kept(tmp_path: Path) -> None:
    pts = _xyz()
    rgb = np.array([0xFF102030 + i for i in range(N)], np.uint32)  # alpha 255: a NaN as float
    fields = (fx.Field("x", 0), fx.Field("y", 4), fx.Field("z", 8), fx.Field("rgb", 16))
    cols = _cols(pts, rgb=rgb.view(np.float32))
    msg = fx.pointcloud2(TS2, T0, cols, fields, point_step=32)
    report, c = one_cloud(tmp_path, msg)
    np.testing.assert_array_equal(c.points, pts.astype(np.float32))
    np.testing.assert_array_equal(c.fields["rgb"].view(np.uint32), rgb)
    assert report.dropped_points == 0


def test_cloud_rgba_uint32_bits_kept(tmp_path: Path) -> None:
    rgba = np.array([0x11223344 + 7 * i for i in range(N)], np.uint32)
    fields = (*fx.XYZI[:3], fx.Field("rgba", 12, fx.UINT32))
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz(), rgba=rgba), fields, point_step=16)
    _, c = one_cloud(tmp_path, msg)
    np.testing.assert_array_equal(c.fields["rgba"].view(np.uint32), rgba)


def test_cloud_unaligned_offsets(tmp_path: Path) -> None:
    fields = (fx.Field("x", 1), fx.Field("y", 5), fx.Field("z", 9))
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz()), fields, point_step=13)
    _, c = one_cloud(tmp_path, msg)
    np.testing.assert_array_equal(c.points, _xyz().astype(np.float32))
    assert c.fields == {}


def test_organised_cloud_with_row_padding(tmp_path: Path) -> None:
    pts = _xyz(20)
    msg = fx.pointcloud2(TS2, T0, _cols(pts, intensity=np.arange(20)), height=4, row_pad=7)
    assert msg.height == 4 and msg.width == 5 and msg.row_step == 5 * 16 + 7
    _, c = one_cloud(tmp_path, msg)
    np.testing.assert_array_equal(c.points, pts.astype(np.float32))  # row-major
    np.testing.assert_array_equal(c.fields["intensity"], np.arange(20))


def test_not_dense_cloud_drops_and_counts_nan_points(tmp_path: Path) -> None:
    pts = _xyz()
    bad = [1, 4, 5, 11]
    pts[bad[0], 0] = np.nan
    pts[bad[1], 1] = np.inf
    pts[bad[2]] = np.nan
    pts[bad[3], 2] = -np.inf
    msg = fx.pointcloud2(TS2, T0, _cols(pts, intensity=np.arange(N)), is_dense=False)
    report, c = one_cloud(tmp_path, msg)
    keep = np.setdiff1d(np.arange(N), bad)
    assert report.dropped_points == len(bad)
    np.testing.assert_array_equal(c.points, pts[keep].astype(np.float32))
    np.testing.assert_array_equal(c.fields["intensity"], keep)


def test_organised_not_dense_cloud(tmp_path: Path) -> None:
    pts = _xyz(20)
    pts[[0, 7, 19]] = np.nan
    msg = fx.pointcloud2(TS2, T0, _cols(pts), fx.XYZI[:3], point_step=12, height=4, is_dense=False)
    report, c = one_cloud(tmp_path, msg)
    assert report.dropped_points == 3 and len(c) == 17


@pytest.mark.parametrize("datatype", [fx.FLOAT32, fx.FLOAT64])
def test_big_endian_cloud(tmp_path: Path, datatype: int) -> None:
    size = 4 if datatype == fx.FLOAT32 else 8
    fields = tuple(fx.Field(a, i * size, datatype) for i, a in enumerate("xyz"))
    fields += (fx.Field("intensity", 3 * size, fx.UINT16),)
    cols = _cols(_xyz(), intensity=np.arange(N) + 300)
    msg = fx.pointcloud2(TS2, T0, cols, fields, point_step=4 * size, bigendian=True)
    _, c = one_cloud(tmp_path, msg)
    np.testing.assert_array_equal(c.points, _xyz().astype(np.float32))
    np.testing.assert_array_equal(c.fields["intensity"], np.arange(N) + 300)


def test_ros1_cloud_layout(tmp_path: Path) -> None:
    fields = (fx.Field("x", 8, fx.FLOAT64), fx.Field("y", 0, fx.FLOAT32), fx.Field("z", 4))
    msg = fx.pointcloud2(TS1, T0, _cols(_xyz()), fields, point_step=24, height=3, row_pad=4)
    _, c = one_cloud(tmp_path, msg, TS1)
    np.testing.assert_array_equal(c.points, _xyz().astype(np.float32))


def test_unusable_fields_are_skipped_with_a_note(tmp_path: Path) -> None:
    fields = (
        *fx.XYZI[:3],
        fx.Field("normal", 12, fx.FLOAT32, count=3),
        fx.Field("weird", 24, 9),
        fx.Field("_", 28, fx.UINT8, count=4),
        fx.Field("ring", 32, fx.UINT16),
    )
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz(), ring=np.arange(N) % 4), fields, point_step=40)
    report, c = one_cloud(tmp_path, msg)
    assert list(c.fields) == ["ring"]
    notes = " ".join(report.notes)
    assert "'normal' (count 3" in notes and "'weird' (unsupported datatype 9)" in notes
    assert "'_' (padding)" in notes


def test_count_zero_fields_read_as_single_values(tmp_path: Path) -> None:
    fields = tuple(fx.Field(a, 4 * i, count=0) for i, a in enumerate("xyz"))
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz()), fields, point_step=12)
    _, c = one_cloud(tmp_path, msg)
    assert len(c) == N


# -- malformed clouds ----------------------------------------------------------------------------


def test_empty_cloud(tmp_path: Path) -> None:
    empty = fx.pointcloud2(TS2, T0 + 5, _cols(np.zeros((0, 3))))
    bag = ros2_bag(tmp_path, minimal(TS2, cloud=empty))
    with pytest.raises(
        InputError,
        match=r"bag_mcap\.mcap /points at t = 1700000000000000005 ns: the cloud is empty",
    ):
        convert(convert_ros2_bag, bag, tmp_path)


def test_all_nan_cloud_is_empty(tmp_path: Path) -> None:
    pts = np.full((N, 3), np.nan)
    msg = fx.pointcloud2(TS2, T0, _cols(pts), is_dense=False)
    bag = ros2_bag(tmp_path, minimal(TS2, cloud=msg))
    with pytest.raises(InputError, match=r"/points at t = .* no valid point \(all 12 are NaN"):
        convert(convert_ros2_bag, bag, tmp_path)


def test_cloud_without_z(tmp_path: Path) -> None:
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz()), fx.XYZI[:2], point_step=8)
    bag = ros2_bag(tmp_path, minimal(TS2, cloud=msg))
    with pytest.raises(InputError, match=r"/points at t = .*no z field"):
        convert(convert_ros2_bag, bag, tmp_path)


def test_cloud_field_outside_point_step(tmp_path: Path) -> None:
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz()), fx.XYZI[:3], point_step=12)
    msg.fields[2].offset = 10
    bag = ros2_bag(tmp_path, minimal(TS2, cloud=msg))
    with pytest.raises(CorruptFileError, match=r"field 'z' at offset 10 .* point step of 12"):
        convert(convert_ros2_bag, bag, tmp_path)


def test_cloud_data_shorter_than_declared(tmp_path: Path) -> None:
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz()), fx.XYZI[:3], point_step=12)
    msg.data = msg.data[:-5]
    bag = ros2_bag(tmp_path, minimal(TS2, cloud=msg))
    with pytest.raises(CorruptFileError, match=r"144 bytes, but holds only 139"):
        convert(convert_ros2_bag, bag, tmp_path)


def test_cloud_xyz_with_count_3_is_refused(tmp_path: Path) -> None:
    fields = (fx.Field("x", 0, count=3), fx.Field("y", 4), fx.Field("z", 8))
    msg = fx.pointcloud2(TS2, T0, _cols(_xyz()), fields, point_step=12)
    bag = ros2_bag(tmp_path, minimal(TS2, cloud=msg))
    with pytest.raises(InputError, match=r"field 'x' has count 3"):
        convert(convert_ros2_bag, bag, tmp_path)


@pytest.mark.parametrize("dup", [True, False])
def test_cloud_stamps_not_increasing(tmp_path: Path, dup: bool) -> None:
    second = T0 if dup else T0 - 1
    clouds = [fx.xyz_cloud(TS2, t, fx.cloud_points(0)) for t in (T0, second)]
    bag = ros2_bag(tmp_path, minimal(TS2, clouds=clouds))
    kind = "duplicated" if dup else "going backwards"
    with pytest.raises(
        InputError, match=rf"bag_mcap\.mcap /points: cloud header stamps are {kind}"
    ):
        convert(convert_ros2_bag, bag, tmp_path)


# -- wrenches ------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_in_wrench(tmp_path: Path, bad: float) -> None:
    values = [(1, 2, 3, 0, 0, 0), (1, 2, bad, 0, 0, 0), (1, 2, 3, 0, 0, 0)]
    bag = ros2_bag(tmp_path, minimal(TS2, values=values))
    with pytest.raises(InputError, match=r"bag_mcap /ft/wrench: the wrench holds NaN or inf at t"):
        convert(convert_ros2_bag, bag, tmp_path)


@pytest.mark.parametrize(
    ("stamps", "kind"),
    [([T0, T0 + 5, T0 + 5], "duplicated"), ([T0, T0 + 5, T0 + 2], "going backwards")],
)
@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_wrench_stamps_not_increasing(
    tmp_path: Path, stamps: list[int], kind: str, storage: str
) -> None:
    if storage == "ros1":
        bag = fx.write_ros1_bag(tmp_path / "w.bag", minimal(TS1, stamps=stamps))
        conv = convert_ros1_bag
    else:
        bag, conv = ros2_bag(tmp_path, minimal(TS2, stamps=stamps), storage), convert_ros2_bag
    with pytest.raises(InputError, match=rf"/ft/wrench: timestamps are {kind} at sample 2"):
        convert(conv, bag, tmp_path)


def test_sensor_ids_from_topics_are_safe() -> None:
    cases = {
        "/ft_left/wrench": "ft_left",
        "/robot/left/ft/wrench": "left",
        "/wrench": "wrench",
        "/../wrench": "wrench",
        "/a b/wrench_stamped": "a_b",
        "/arm.1/..hidden/data": "hidden",
    }
    for topic, want in cases.items():
        got = sensor_id_from_topic(topic)
        assert got == want and check_name(got, "sensor id") == got


def test_colliding_sensor_ids_fall_back_to_the_whole_topic() -> None:
    topics = {
        "/p": {CLOUD_TYPE},
        "/l/sensor/wrench": {WRENCH_TYPE},
        "/r/sensor/wrench": {WRENCH_TYPE},
    }
    roles, _ = resolve_topics(topics, IngestOptions(), "rec")
    assert dict(roles.wrenches) == {
        "/l/sensor/wrench": "l_sensor_wrench",
        "/r/sensor/wrench": "r_sensor_wrench",
    }


# -- topics: unknown, missing, ambiguous, wrong type ---------------------------------------------


def test_ambiguous_cloud_topics(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2, cloud_topics=("/cam1/points", "/cam2/points")))
    with pytest.raises(
        InputError, match=r"2 .*PointCloud2 topics .*: /cam1/points, /cam2/points\. .*cloud_topic"
    ):
        convert(convert_ros2_bag, bag, tmp_path)
    report, _ = convert(convert_ros2_bag, bag, tmp_path, cloud_topic="/cam2/points")
    assert report.topics["cloud"] == "/cam2/points"
    assert any("ignored the point-cloud topic /cam1/points" in n for n in report.notes)


def test_too_many_wrench_topics(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2, wrench_topics=("/a/wrench", "/b/wrench", "/c/wrench")))
    with pytest.raises(
        InputError,
        match=r"3 .*WrenchStamped topics .*/a/wrench, /b/wrench, /c/wrench.*wrench_topics",
    ):
        convert(convert_ros2_bag, bag, tmp_path)


def test_missing_cloud_topic(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2, cloud_topics=()))
    with pytest.raises(
        InputError,
        match=r"no sensor_msgs/msg/PointCloud2 topic; it has: "
        r"/ft/wrench \(geometry_msgs/msg/WrenchStamped\)",
    ):
        convert(convert_ros2_bag, bag, tmp_path)


def test_missing_wrench_topic(tmp_path: Path) -> None:
    bag = fx.write_ros1_bag(tmp_path / "r.bag", minimal(TS1, wrench_topics=()))
    with pytest.raises(
        InputError, match=r"no geometry_msgs/msg/WrenchStamped topic; it has: /points"
    ):
        convert(convert_ros1_bag, bag, tmp_path)


@pytest.mark.parametrize(
    ("opts", "match"),
    [
        (
            {"cloud_topic": "/nope"},
            r"cloud_topic option names /nope, which the recording does not have; "
            r"it has: /ft/wrench",
        ),
        ({"wrench_topics": {"/nope": "a"}}, r"wrench_topics option names /nope, which"),
        ({"tf_topics": ("/robot/tf",)}, r"tf_topics option names /robot/tf, which"),
        (
            {"cloud_topic": "/ft/wrench"},
            r"topic /ft/wrench, named by the cloud_topic option as the cloud, "
            r"carries geometry_msgs/msg/WrenchStamped",
        ),
        (
            {"wrench_topics": {"/points": "a"}},
            r"topic /points, named by the wrench_topics .* carries sensor_msgs/msg/PointCloud2",
        ),
    ],
)
def test_unknown_or_wrong_topics_in_options(
    tmp_path: Path, opts: dict[str, Any], match: str
) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2))
    with pytest.raises(InputError, match=match):
        convert(convert_ros2_bag, bag, tmp_path, **opts)


def test_unsafe_sensor_id_in_options(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2))
    with pytest.raises(UnsafeNameError, match=r"sensor id '\.\./x'"):
        convert(convert_ros2_bag, bag, tmp_path, wrench_topics={"/ft/wrench": "../x"})


def test_unsafe_frame_name(tmp_path: Path) -> None:
    tf = [
        fx.Message(
            "/tf",
            TF_TYPE,
            T0,
            fx.tf_message(TS2, [(T0, "world", "../etc", (0, 0, 0), (0, 0, 0, 1))]),
        )
    ]
    bag = ros2_bag(tmp_path, minimal(TS2, tf=tf))
    with pytest.raises(
        UnsafeNameError,
        match=r"bag_mcap\.mcap /tf at t = 1700000000000000000 ns: .*frame name '\.\./etc'",
    ):
        convert(convert_ros2_bag, bag, tmp_path)


def test_transform_stamps_going_backwards(tmp_path: Path) -> None:
    items = [
        (T0 + 10, "world", "g", (0, 0, 0), (0, 0, 0, 1)),
        (T0, "world", "g", (0, 0, 0), (0, 0, 0, 1)),
    ]
    tf = [
        fx.Message("/tf", TF_TYPE, T0 + i, fx.tf_message(TS2, [it])) for i, it in enumerate(items)
    ]
    bag = ros2_bag(tmp_path, minimal(TS2, tf=tf))
    with pytest.raises(
        InputError, match=r"/tf transform world -> g: timestamps are going backwards"
    ):
        convert(convert_ros2_bag, bag, tmp_path)


def test_undecodable_cdr_message(tmp_path: Path) -> None:
    good = minimal(TS2)
    items = [(m.topic, m.msgtype, m.log_ns, TS2.serialize_cdr(m.msg, m.msgtype)) for m in good]
    items[0] = (items[0][0], items[0][1], items[0][2], b"\x00\x01\x00\x00garbage")
    bag = fx.write_ros2_raw(tmp_path / "raw", items)
    with pytest.raises(
        CorruptFileError,
        match=r"PointCloud2 message on /points at log time \d+ ns does not deserialise",
    ):
        convert(convert_ros2_bag, bag, tmp_path)


# -- damaged ROS 2 bags and salvage --------------------------------------------------------------


POINTS = 20_000


def truncated_bag(tmp_path: Path, fraction: float = 0.6) -> tuple[Path, Path, int]:
    msgs = fx.recording(TS2, clouds=10, points=POINTS)  # about three 1 MiB chunks
    bag = ros2_bag(tmp_path, msgs)
    mcap = bag / f"{bag.name}.mcap"
    size = mcap.stat().st_size
    with mcap.open("r+b") as f:
        f.truncate(int(size * fraction))
    return bag, mcap, len(msgs)


def test_truncated_ros2_mcap_strict_is_an_error(tmp_path: Path) -> None:
    bag, mcap, _ = truncated_bag(tmp_path)
    with pytest.raises(
        CorruptFileError, match=r"bag_mcap\.mcap: corrupt MCAP at byte \d+.*--salvage"
    ):
        convert(convert_ros2_bag, bag, tmp_path)
    with pytest.raises(CorruptFileError, match=r"corrupt MCAP"):
        convert(convert_ros2_mcap, mcap, tmp_path)


def test_truncated_ros2_mcap_salvage_recovers_messages(tmp_path: Path) -> None:
    bag, _, total = truncated_bag(tmp_path)
    report, out = convert(convert_ros2_bag, bag, tmp_path, salvage=True)
    assert len(report.losses) == 1
    loss = report.losses[0]
    assert loss.lost_messages > 0 and not loss.unknown_tail
    assert report.messages + loss.lost_messages == total
    clouds, wrenches, tfs = read(out)
    assert 1 <= len(clouds) < 10 and len(clouds) == report.clouds
    for i, c in enumerate(clouds):
        np.testing.assert_array_equal(c.points, fx.cloud_points(i, POINTS))
    assert sorted(wrenches) == ["ft_left", "ft_right"] and tfs


def test_truncated_bare_mcap_salvage(tmp_path: Path) -> None:
    _, mcap, _ = truncated_bag(tmp_path, 0.8)
    report, out = convert(convert_ros2_mcap, mcap, tmp_path, salvage=True)
    assert len(report.losses) == 1 and report.losses[0].unknown_tail
    assert "lost an unknown number of messages" in report.losses[0].describe()
    assert report.clouds == len(read(out)[0]) >= 1


def test_salvage_of_a_bag_cut_before_any_cloud(tmp_path: Path) -> None:
    bag, _, _ = truncated_bag(tmp_path, 0.02)
    with pytest.raises(
        InputError,
        match=r"(no messages \(what salvage recovered\)|no sensor_msgs|no geometry_msgs)",
    ):
        convert(convert_ros2_bag, bag, tmp_path, salvage=True)


def _edit_metadata(bag: Path, old: str, new: str) -> None:
    path = bag / "metadata.yaml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def test_rosbag2_metadata_problems(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2))
    _edit_metadata(bag, "compression_mode: ''", "compression_mode: file")
    with pytest.raises(InputError, match=r"compressed in 'file' mode.*ros2 bag convert"):
        convert(convert_ros2_bag, bag, tmp_path)
    _edit_metadata(bag, "compression_mode: file", "compression_mode: ''")
    _edit_metadata(bag, "storage_identifier: mcap", "storage_identifier: rocks")
    with pytest.raises(InputError, match=r"storage plugin 'rocks'"):
        convert(convert_ros2_bag, bag, tmp_path)
    _edit_metadata(bag, "storage_identifier: rocks", "storage_identifier: mcap")
    (bag / f"{bag.name}.mcap").rename(bag / "elsewhere.mcap")
    with pytest.raises(InputError, match=r"files that are missing: bag_mcap\.mcap"):
        convert(convert_ros2_bag, bag, tmp_path)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    with pytest.raises(
        CorruptFileError,
        match=r"metadata.yaml: the rosbag2 metadata is missing the key 'storage_identifier'",
    ):
        convert(convert_ros2_bag, bag, tmp_path)
    (bag / "metadata.yaml").write_text("[unclosed\n")
    with pytest.raises(CorruptFileError, match=r"metadata is malformed"):
        convert(convert_ros2_bag, bag, tmp_path)


def test_metadata_paths_cannot_escape_the_bag(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2))
    _edit_metadata(bag, "- bag_mcap.mcap", "- ../../bag_mcap/bag_mcap.mcap")
    report, _ = convert(convert_ros2_bag, bag, tmp_path)  # read as the bag's own file
    assert report.clouds == 1


def test_damaged_sqlite3_bag(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, minimal(TS2), "sqlite3")
    (bag / "bag_sqlite3.db3").write_bytes(b"not a database at all" * 100)
    with pytest.raises(
        CorruptFileError, match=r"bag_sqlite3: the rosbag2 sqlite3 bag cannot be opened"
    ):
        convert(convert_ros2_bag, bag, tmp_path)


def test_truncated_sqlite3_bag(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, fx.recording(TS2, clouds=10, points=400), "sqlite3")
    db = bag / "bag_sqlite3.db3"
    with db.open("r+b") as f:
        f.truncate(db.stat().st_size // 2)
    with pytest.raises(CorruptFileError, match=r"bag_sqlite3: .*sqlite3 bag"):
        convert(convert_ros2_bag, bag, tmp_path)


def test_salvage_is_a_note_for_sqlite3(tmp_path: Path) -> None:
    bag = ros2_bag(tmp_path, fx.recording(TS2, wrench_topics=["/wrench"]), "sqlite3")
    report, _ = convert(convert_ros2_bag, bag, tmp_path, salvage=True, world_frame="base")
    assert any("salvage does not apply to sqlite3" in n for n in report.notes)
    assert any("no transform involves the world frame 'base'" in n for n in report.notes)


# -- damaged ROS 1 bags: bounds and salvage ------------------------------------------------------


def ros1_bag(tmp_path: Path, compression: str | None = None, clouds: int = 3) -> tuple[Path, int]:
    msgs = fx.recording(TS1, clouds=clouds)
    return fx.write_ros1_bag(tmp_path / "rec.bag", msgs, compression), len(msgs)


def _patch(path: Path, marker: bytes, value: bytes, *, after: int = 0) -> None:
    data = bytearray(path.read_bytes())
    at = data.index(marker, after) + len(marker)
    data[at : at + len(value)] = value
    path.write_bytes(bytes(data))


def test_ros1_chunk_declaring_a_huge_size_is_refused_before_reading(tmp_path: Path) -> None:
    bag, _ = ros1_bag(tmp_path, "lz4")
    _patch(bag, b"\x09\x00\x00\x00size=", struct.pack("<I", 0xFFFFFFF0))
    with pytest.raises(
        CorruptFileError,
        match=r"rec\.bag: corrupt ROS 1 bag: the chunk at byte \d+ declares 4294967280 "
        r"uncompressed bytes, over the limit",
    ):
        convert(convert_ros1_bag, bag, tmp_path)


def test_ros1_chunk_limit_comes_from_options(tmp_path: Path) -> None:
    bag, _ = ros1_bag(tmp_path, "bz2")
    with pytest.raises(CorruptFileError, match=r"over the limit of 1000"):
        convert(convert_ros1_bag, bag, tmp_path, limits=Limits(max_chunk_bytes=1000))
    assert check_ros1_layout(bag, Limits())  # the bag itself is fine


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_ros1_chunk_larger_than_declared_is_stopped(tmp_path: Path, compression: str) -> None:
    bag, _ = ros1_bag(tmp_path, compression)
    data = bag.read_bytes()
    at = data.index(b"\x09\x00\x00\x00size=") + 9
    (declared,) = struct.unpack_from("<I", data, at)
    _patch(bag, b"\x09\x00\x00\x00size=", struct.pack("<I", declared - 100))
    with pytest.raises(CorruptFileError, match=r"does not decompress to its declared \d+ bytes"):
        convert(convert_ros1_bag, bag, tmp_path)


def test_ros1_record_length_past_the_end(tmp_path: Path) -> None:
    bag, _ = ros1_bag(tmp_path)
    data = bytearray(bag.read_bytes())
    data[13:17] = struct.pack("<I", 0xFFFFFF00)  # the bag header's header length
    bag.write_bytes(bytes(data))
    with pytest.raises(
        CorruptFileError, match=r"the record at byte 13 declares a 4294967040-byte header"
    ):
        convert(convert_ros1_bag, bag, tmp_path)
    with pytest.raises(CorruptFileError, match=r"4294967040-byte header"):
        convert(convert_ros1_bag, bag, tmp_path, salvage=True)


@pytest.mark.parametrize("salvage", [False, True])
def test_ros1_not_a_bag(tmp_path: Path, salvage: bool) -> None:
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"#ROSBAG V1.2\n" + b"\0" * 64)
    with pytest.raises(CorruptFileError, match=r"x\.bag: not a ROS 1 bag of version 2\.0"):
        convert(convert_ros1_bag, bag, tmp_path, salvage=salvage)
    bag.write_bytes(b"")
    with pytest.raises(CorruptFileError, match=r"x\.bag: too short to be a ROS 1 bag"):
        convert(convert_ros1_bag, bag, tmp_path, salvage=salvage)


def _unindex(bag: Path) -> None:
    with bag.open("r+b") as f, mmap.mmap(f.fileno(), 0) as mm:
        at = mm.find(b"index_pos=") + len(b"index_pos=")
        mm[at : at + 8] = b"\0" * 8


def test_unindexed_ros1_bag(tmp_path: Path) -> None:
    bag, total = ros1_bag(tmp_path)
    _unindex(bag)
    with pytest.raises(
        CorruptFileError, match=r"rec\.bag: the ROS 1 bag has no index .*rosbag reindex.*--salvage"
    ):
        convert(convert_ros1_bag, bag, tmp_path)
    report, out = convert(convert_ros1_bag, bag, tmp_path, salvage=True)
    assert not report.losses and report.messages == total
    check_recording(report, out)


@pytest.mark.parametrize("compression", [None, "lz4"])
def test_ros1_bag_cut_inside_its_chunk(tmp_path: Path, compression: str | None) -> None:
    bag, total = ros1_bag(tmp_path, compression, clouds=6)
    (chunk,) = check_ros1_layout(bag, Limits()).values()
    with bag.open("r+b") as f:
        f.truncate(chunk.data_pos + chunk.data_len // 2)
    with pytest.raises(CorruptFileError, match=r"rec\.bag: corrupt ROS 1 bag: the index position"):
        convert(convert_ros1_bag, bag, tmp_path)
    if compression:  # half an lz4 block decodes to nothing, connections included
        with pytest.raises(InputError, match=r"no sensor_msgs.*only the topics found before"):
            convert(convert_ros1_bag, bag, tmp_path, salvage=True)
        return
    report, out = convert(convert_ros1_bag, bag, tmp_path, salvage=True)
    assert len(report.losses) == 1 and report.losses[0].unknown_tail
    assert 0 < report.messages < total
    clouds, wrenches, _ = read(out)
    assert 1 <= len(clouds) < 6 and sorted(wrenches) == ["ft_left", "ft_right"]
    for i, c in enumerate(clouds):
        np.testing.assert_array_equal(c.points, fx.cloud_points(i))


def test_ros1_bag_cut_in_its_index(tmp_path: Path) -> None:
    bag, total = ros1_bag(tmp_path, "lz4")
    with bag.open("r+b") as f:
        f.truncate(bag.stat().st_size - 10)
    with pytest.raises(
        CorruptFileError, match=r"rec\.bag: corrupt ROS 1 bag: the record at byte \d+"
    ):
        convert(convert_ros1_bag, bag, tmp_path)
    report, out = convert(convert_ros1_bag, bag, tmp_path, salvage=True)
    assert report.messages == total and len(report.losses) == 1
    check_recording(report, out, lossless=False)


def test_ros1_wrong_md5(tmp_path: Path) -> None:
    bag = fx.write_ros1_bag(tmp_path / "r.bag", minimal(TS1))
    want = TS1.generate_msgdef(WRENCH_TYPE)[1].encode()
    data = bag.read_bytes()
    assert want in data
    bag.write_bytes(data.replace(want, b"0" * 32))
    with pytest.raises(
        InputError,
        match=r"topic /ft/wrench has a geometry_msgs/msg/WrenchStamped definition with md5 0{32}",
    ):
        convert(convert_ros1_bag, bag, tmp_path)


# -- fuzz: whatever the bytes, only EdopipeError escapes ------------------------------------------


@pytest.mark.parametrize("fmt", ["ros1", "ros1-lz4", "mcap", "sqlite3"])
def test_damaged_bytes_only_raise_edopipe_errors(tmp_path: Path, fmt: str) -> None:
    rng = random.Random(fmt)
    if fmt.startswith("ros1"):
        src = fx.write_ros1_bag(tmp_path / "src.bag", fx.recording(TS1), fmt[5:] or None)
        conv = convert_ros1_bag
    else:
        src = fx.write_ros2_bag(tmp_path / "src", fx.recording(TS2), fmt)
        conv = convert_ros2_bag
    for k in range(12):
        work = tmp_path / f"w{k}"
        if src.is_dir():
            shutil.copytree(src, work)
            target = next(p for p in work.iterdir() if p.suffix in (".mcap", ".db3"))
        else:
            shutil.copy(src, work)
            target = work
        data = bytearray(target.read_bytes())
        if k % 3 == 0:
            data = data[: rng.randrange(len(data))]
        else:
            for _ in range(k % 3 * 2):
                data[rng.randrange(len(data))] = rng.randrange(256)
        target.write_bytes(bytes(data))
        for salvage in (False, True):
            out = tmp_path / f"o{k}{salvage}"
            with contextlib.suppress(EdopipeError):
                convert(conv, work, out, salvage=salvage)
