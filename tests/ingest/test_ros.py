"""What the ROS converters share (edopipe.ingest.ros): topic roles, wrench and transform series,
and, for every format, that damaged bytes raise only EdopipeError."""

from __future__ import annotations

import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edopipe.core.records import check_name
from edopipe.errors import CorruptFileError, EdopipeError, InputError, UnsafeNameError
from edopipe.ingest.base import IngestOptions
from edopipe.ingest.ros import (
    CLOUD_TYPE,
    TF_TYPE,
    WRENCH_TYPE,
    resolve_topics,
    sensor_id_from_topic,
)
from edopipe.ingest.ros1 import convert_ros1_bag
from edopipe.ingest.rosbag2 import convert_ros2_bag

from . import rosfixtures as fx
from .rosfixtures import T0, TS1, TS2, convert, minimal, read, ros2_bag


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
    ref = read(convert(conv, src, tmp_path / "ref")[1])
    produced = 0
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
            try:
                _, out = convert(conv, work, tmp_path / f"o{k}{salvage}", salvage=salvage)
            except EdopipeError:
                continue
            produced += 1
            _check_produced(out, ref, truncated=k % 3 == 0, where=f"{fmt} w{k} salvage={salvage}")
    assert produced > 0, f"{fmt}: no damaged bag converted, so nothing checked what they produce"


def _check_produced(
    out: Path, ref: tuple[list[Any], dict[str, Any], list[Any]], *, truncated: bool, where: str
) -> None:
    """A damaged bag that converts gives an episode that reads checked and holds no more than
    the bag did; when the damage was a cut, exactly a part of what the whole bag gives."""
    clouds, wrenches, _ = read(out)  # every check of the episode reader passes
    ref_clouds, ref_wrenches, _ = ref
    assert len(clouds) <= len(ref_clouds), where
    assert set(wrenches) <= set(ref_wrenches), where
    for sensor, w in wrenches.items():
        assert len(w.t_ns) <= len(ref_wrenches[sensor].t_ns), (where, sensor)
        assert np.all(np.diff(w.t_ns) >= 0), (where, sensor)
    if not truncated:
        return
    by_time = {c.t_ns: c for c in ref_clouds}
    for c in clouds:
        assert c.t_ns in by_time, (where, c.t_ns)
        np.testing.assert_array_equal(c.points, by_time[c.t_ns].points, err_msg=where)
    for sensor, w in wrenches.items():
        r = ref_wrenches[sensor]
        idx = np.searchsorted(r.t_ns, w.t_ns)
        assert np.all(idx < len(r.t_ns)) and np.array_equal(r.t_ns[idx], w.t_ns), (where, sensor)
        np.testing.assert_array_equal(w.force, r.force[idx], err_msg=where)
