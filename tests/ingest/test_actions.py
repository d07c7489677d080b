"""Actions of real recordings: command topics of many types, derived actions, and bad input."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edopipe.core.records import ActionKind
from edopipe.core.rig import (
    ActionFrom,
    ActionSpec,
    SensorConfig,
    TfMeasure,
    Unit,
    parse_action_option,
)
from edopipe.errors import ConfigError, InputError
from edopipe.ingest import IngestOptions, SampleInfo, ingest, ingest_one
from edopipe.ingest.actions import action_series
from edopipe.ingest.manifest import load_manifest, lookup
from edopipe.io import episodes

from . import rosfixtures as fx

NS = fx.NS
T0 = fx.T0


def _cmd(ts: Any, msgtype: str, t: int, value: float) -> Any:
    """A command message of ``msgtype`` carrying ``value`` where the tests' field paths say."""
    types = ts.types
    vec = types["geometry_msgs/msg/Vector3"]
    if msgtype.startswith("std_msgs"):
        return types[msgtype](data=value if "Float" in msgtype else int(value))
    if msgtype == "geometry_msgs/msg/WrenchStamped":
        w = types["geometry_msgs/msg/Wrench"](
            force=vec(x=0.0, y=0.0, z=value), torque=vec(x=0.0, y=0.0, z=0.0)
        )
        return types[msgtype](header=fx.header(ts, t, "tool"), wrench=w)
    if msgtype == "geometry_msgs/msg/PointStamped":
        p = types["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=value)
        return types[msgtype](header=fx.header(ts, t, "base"), point=p)
    if msgtype == "geometry_msgs/msg/PoseStamped":
        pose = types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=value),
            orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        return types[msgtype](header=fx.header(ts, t, "base"), pose=pose)
    raise AssertionError(msgtype)


def with_commands(
    ts: Any,
    msgtype: str = "std_msgs/msg/Float64",
    *,
    topic: str = "/bandage/force_cmd",
    values: list[float] | None = None,
    times: list[int] | None = None,
    clouds: int = 6,
) -> list[fx.Message]:
    """A recording plus a command topic at 20 Hz: a staircase of 3 levels over 0.6 s."""
    msgs = fx.recording(ts, clouds=clouds)
    times = times if times is not None else [T0 + k * NS // 20 for k in range(2 * clouds)]
    values = values if values is not None else [0.5 * (k // 4) for k in range(len(times))]
    # Logged in order; stamped messages carry ``times`` in their headers, in the given order.
    for t, log, v in zip(times, sorted(times), values, strict=True):
        msgs.append(fx.Message(topic, msgtype, log, _cmd(ts, msgtype, t, v)))
    msgs.sort(key=lambda m: m.log_ns)
    return msgs


def _ingest(src: Path, out: Path, spec: ActionSpec | None, **kw: Any) -> Path:
    info = SampleInfo("t01", "bandage", sensor=SensorConfig(world_frame="world"), action=spec)
    path, _ = ingest_one(src, out, info, IngestOptions(**kw))
    return path


FLOAT_CMD = ActionSpec(ActionFrom.TOPIC, topic="/bandage/force_cmd", field="data")


def test_float64_commands_become_the_action_channel(tmp_path: Path) -> None:
    ts = fx.ros2_typestore()
    src = fx.write_ros2_bag(tmp_path / "bag", with_commands(ts))
    path = _ingest(src, tmp_path / "out", FLOAT_CMD)
    with episodes.open(path) as ep:
        a = ep.actions()
        meta = ep.meta
        assert ep.topics[episodes.TOPIC_ACTION].schema_name == "edopipe.Action"
    assert a is not None and a.kind is ActionKind.FORCE and a.unit == "N"
    assert list(a.t_ns) == [T0 + k * NS // 20 for k in range(12)]
    assert list(a.index) == [k // 4 for k in range(12)] and a.levels == 3
    assert a.max_value == 1.0
    assert meta.config["action"] == {
        "from": "topic",
        "topic": "/bandage/force_cmd",
        "field": "data",
        "unit": "N",
        "describe": "topic /bandage/force_cmd field data",
    }
    assert meta.config["sensor"] == {"world_frame": "world"}


@pytest.mark.parametrize(
    ("msgtype", "field"),
    [
        ("std_msgs/msg/Float32", "data"),
        ("std_msgs/msg/Int32", "data"),
        ("std_msgs/msg/UInt16", "data"),
        ("geometry_msgs/msg/WrenchStamped", "wrench.force.z"),
        ("geometry_msgs/msg/PointStamped", "point.z"),
        ("geometry_msgs/msg/PoseStamped", "pose.position.z"),
    ],
)
@pytest.mark.parametrize("ros", [1, 2])
def test_command_types_and_field_paths(tmp_path: Path, msgtype: str, field: str, ros: int) -> None:
    ts = fx.ros1_typestore() if ros == 1 else fx.ros2_typestore()
    # Stamped messages are stamped 3 ms before they are logged: the header stamp must win.
    times = [T0 + k * NS // 20 for k in range(12)]
    msgs = with_commands(ts, msgtype, values=[float(k // 4) for k in range(12)], times=times)
    if "Stamped" in msgtype:
        msgs = [
            fx.Message(m.topic, m.msgtype, m.log_ns + 3_000_000, m.msg)
            if m.topic == "/bandage/force_cmd"
            else m
            for m in msgs
        ]
    if ros == 1:
        src = fx.write_ros1_bag(tmp_path / "r.bag", msgs)
    else:
        src = fx.write_ros2_bag(tmp_path / "bag", msgs)
    spec = parse_action_option(f"/bandage/force_cmd:{field}", "N")
    with episodes.open(_ingest(src, tmp_path / "out", spec)) as ep:
        a = ep.actions()
    assert a is not None
    assert list(a.t_ns) == times
    assert list(a.value) == [float(k // 4) for k in range(12)]


def test_derived_actions_from_tf_and_wrench(tmp_path: Path) -> None:
    ts = fx.ros2_typestore()
    src = fx.write_ros2_bag(tmp_path / "bag", fx.recording(ts, clouds=4))
    sep = _ingest(src, tmp_path / "a", ActionSpec(ActionFrom.TF, measure=TfMeasure.SEPARATION))
    with episodes.open(sep) as ep:
        a, meta = ep.actions(), ep.meta
    # gripper_a at (0.1 i, 0, 0), gripper_b at (0, 0.1 i, 0): distance 0.1 i sqrt(2).
    assert a is not None and a.kind is ActionKind.DISPLACEMENT
    assert np.allclose(a.value, 0.1 * np.arange(4) * np.sqrt(2))
    assert meta.config["action"]["describe"] == "tf separation of the grippers"
    spec = ActionSpec.parse({"from": "wrench", "sensor": "ft_left", "field": "force.y"}, "m")
    w = _ingest(src, tmp_path / "b", spec)
    with episodes.open(w) as ep:
        a, raw = ep.actions(), ep.wrenches()["ft_left"]
    assert a is not None and a.unit == "N"
    assert np.array_equal(a.t_ns, raw.t_ns) and np.array_equal(a.value, raw.force[:, 1])


def test_ingest_warns_when_gripper_frames_are_missing(tmp_path: Path) -> None:
    ts = fx.ros2_typestore()
    src = fx.write_ros2_bag(tmp_path / "bag", with_commands(ts))
    man = tmp_path / "m.toml"
    man.write_text(
        '[[recording]]\nrecording = "bag"\nsample_id = "t01"\nenvironment = "bandage"\n'
        'sensor = { gripper_a_frame = "left_tool" }\n'
        'action = { topic = "/bandage/force_cmd" }\n'
    )
    table = load_manifest(man)
    report = ingest([src], tmp_path / "out", infos=lambda s: lookup(table, s))
    assert report.written and not report.failed
    ((where, text),) = report.warnings
    assert where == src
    assert text.startswith(
        "the frame 'left_tool' (gripper_a_frame) is not in the recording's tf tree, so "
        "extract-graphs cannot locate the grippers; the frames are: camera, gripper_a, "
        "gripper_b, world."
    )


def test_no_action_is_a_warning_not_a_failure(tmp_path: Path) -> None:
    ts = fx.ros2_typestore()
    src = fx.write_ros2_bag(tmp_path / "bag", fx.recording(ts))
    info = SampleInfo("t01", "bandage")
    report = ingest([src], tmp_path / "out", infos=lambda s: info)
    assert report.written and not report.failed
    assert any("no action source is named" in w for _, w in report.warnings)
    with episodes.open(report.written[0]) as ep:
        assert ep.actions() is None


BAD = [
    (
        dict(spec=parse_action_option("/bandage/force_cmd:data.z")),
        {},
        r"bag\.mcap /bandage/force_cmd \(std_msgs/msg/Float64\) at t = \d+ ns: the message has no "
        r"field 'data\.z'; its numeric fields are: data\. Name one of them",
    ),
    (
        dict(spec=parse_action_option("/bandage/force_cmd:pose.position.q")),
        {"msgtype": "geometry_msgs/msg/PoseStamped"},
        r"no field 'pose\.position\.q'; its numeric fields are: pose\.position\.x, "
        r"pose\.position\.y, pose\.position\.z, pose\.orientation\.x",
    ),
    (
        dict(spec=parse_action_option("/bandage/force_cmd:pose.position")),
        {"msgtype": "geometry_msgs/msg/PoseStamped"},
        r"at t = \d+ ns: the field 'pose\.position' holds geometry_msgs/msg/Point, not a "
        r"number; name a numeric field",
    ),
    (
        dict(spec=FLOAT_CMD),
        {"values": [0.0] * 5 + [float("nan")] + [1.0] * 6},
        r"/bandage/force_cmd: the action is nan at t = 1700000000250000000 ns \(1 such "
        r"sample\(s\)\); actions must be finite",
    ),
    (
        dict(spec=FLOAT_CMD),
        {"times": [T0 + k * NS // 20 for k in range(6)], "values": [0.0] * 6},
        r"bag /bandage/force_cmd: the action stream ends at t = 1700000000250000000 ns, 250 ms "
        r"before the last cloud \(t = 1700000000500000000 ns\); 1 cloud\(s\) have no action in "
        r"force within the tolerance of 200 ms\. Record the command until the end",
    ),
    (
        dict(spec=parse_action_option("/bandage/force_cmd:point.z")),
        {
            "msgtype": "geometry_msgs/msg/PointStamped",
            "times": [T0 + k * NS // 20 for k in (0, 1, 3, 2, *range(4, 12))],
        },
        r"/bandage/force_cmd \(action\): timestamps are going backwards at sample 3",
    ),
    (
        dict(spec=FLOAT_CMD),
        {"topic": "/other"},
        r"the action topic option names /bandage/force_cmd, which the recording does not have; "
        r"it has: .*/other \(std_msgs/msg/Float64\)",
    ),
    (
        dict(spec=FLOAT_CMD),
        {"times": [], "values": []},
        r"the action topic option names /bandage/force_cmd, which the recording does not have",
    ),
]


@pytest.mark.parametrize(("opts", "cmd", "match"), BAD)
def test_bad_actions_are_clear_errors(
    tmp_path: Path, opts: dict[str, Any], cmd: dict[str, Any], match: str
) -> None:
    ts = fx.ros2_typestore()
    src = fx.write_ros2_bag(tmp_path / "bag", with_commands(ts, **cmd))
    with pytest.raises(InputError, match=match):
        _ingest(src, tmp_path / "out", opts["spec"], action_tolerance_ms=200.0)
    assert not list((tmp_path / "out").glob("*.mcap"))


def test_one_bad_recording_does_not_stop_the_others(tmp_path: Path) -> None:
    ts = fx.ros2_typestore()
    good = fx.write_ros2_bag(tmp_path / "good", with_commands(ts))
    bad = fx.write_ros2_bag(tmp_path / "bad", with_commands(ts, topic="/other"))
    ids = {good: "g", bad: "b"}
    report = ingest(
        [bad, good],
        tmp_path / "out",
        infos=lambda s: SampleInfo(ids[s], "bandage", action=FLOAT_CMD),
    )
    assert [p.name for p in report.written] == ["g.bandage.mcap"]
    assert len(report.failed) == 1 and "does not have" in report.failed[0][1]


def test_a_topic_action_on_a_cloud_folder_is_refused(tmp_path: Path) -> None:
    from .test_folder import make_folder

    src = make_folder(tmp_path / "rec")
    info = SampleInfo("t01", "bandage", action=FLOAT_CMD)
    with pytest.raises(InputError, match=r"a cloud-folder has no topics; derive it with"):
        ingest_one(src, tmp_path / "out", info, IngestOptions())


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        ({"topic": "cmd"}, r"action\.topic is 'cmd'; give a topic name like /cmd"),
        ({"topic": "/c", "field": "a..b"}, r"action\.field is 'a\.\.b'; give a dotted path"),
        ({"topic": "/c", "unit": "kg"}, r"action\.unit is 'kg'; use N or m"),
        ({"from": "tf"}, r"action\.measure is ''; use separation or height"),
        ({"from": "imu"}, r"action\.from is 'imu'; use tf or wrench"),
        ({"from": "wrench", "sensor": "a", "field": "force.w"}, r"action\.field is 'force\.w'"),
        ({"from": "wrench", "sensor": "a", "field": "torque.z"}, r"a torque has no N or m unit"),
        ({"from": "tf", "measure": "height", "topic": "/x"}, r"unknown action key\(s\) topic"),
    ],
)
def test_action_specs_are_validated(raw: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ActionSpec.parse(raw, "m.toml, [[recording]] entry 1")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.25, 0.5, 1.0]), min_size=1, max_size=40))
def test_levels_count_changes_of_value(values: list[float]) -> None:
    a = action_series(np.arange(len(values)) * 10, values, Unit.N, "x")
    changes = sum(1 for i in range(1, len(values)) if values[i] != values[i - 1])
    assert a.levels == changes + 1 and a.index[0] == 0 and a.index[-1] == changes
    assert all(np.diff(a.index) >= 0) and np.all(np.diff(a.index) <= 1)
