"""Records round-trip through their protobuf encoding."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from edopipe._proto.edopipe import Wrench_pb2
from edopipe.core.records import check_name
from edopipe.core.series import (
    PointCloud,
    TransformSeries,
    WrenchSeries,
    decode_transforms,
    encode_transforms,
)
from edopipe.errors import UnsafeNameError

specials = st.sampled_from([0.0, -0.0, float("nan"), float("inf"), float("-inf"), 5e-324])
values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), specials)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()  # bit for bit, NaN and -0.0 too


@settings(max_examples=60, deadline=None)
@given(
    times=st.lists(st.integers(-(2**40), 2**62), min_size=1, max_size=20, unique=True),
    data=st.data(),
    sensor=st.sampled_from(["", "a", "left_gripper", "é"]),
    frame=st.sampled_from(["", "tool0", "x" * 200]),
)
def test_wrenches_round_trip(
    times: list[int], data: st.DataObject, sensor: str, frame: str
) -> None:
    t = np.array(sorted(times), np.int64)
    fq = data.draw(hnp.arrays(np.float64, (len(t), 6), elements=values))
    series = WrenchSeries(sensor, frame, t, fq[:, :3], fq[:, 3:])
    encoded = list(series.encode())
    assert [x for x, _ in encoded] == t.tolist()
    back = WrenchSeries.decode([p for _, p in encoded])
    assert (back.sensor_id, back.frame_id) == (sensor, frame)
    assert _same(back.t_ns, t) and _same(back.force, series.force)
    assert _same(back.torque, series.torque)
    first = Wrench_pb2.Wrench.FromString(encoded[0][1])
    assert first.force.x == series.force[0, 0] or np.isnan(series.force[0, 0])


@st.composite
def transform_series(draw: st.DrawFn, name: str) -> TransformSeries:
    """A series with shared or own times, any values, and names up to the longest allowed."""
    times = draw(st.lists(st.integers(-3, 40), min_size=0, max_size=8, unique=True))
    t = np.array(sorted(times), np.int64) * draw(st.sampled_from([1, 10**9, 10**9 + 7]))
    n = len(t)
    trans = draw(hnp.arrays(np.float64, (n, 3), elements=values))
    rot = draw(hnp.arrays(np.float64, (n, 4), elements=values))
    parent = draw(st.sampled_from(["world", "w" * 128, "a"]))
    return TransformSeries(parent, name, t, trans, rot)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), names=st.lists(st.sampled_from(["a", "gripper_b", "c" * 120]), max_size=3))
def test_transforms_round_trip_one_message_per_stamp(data: st.DataObject, names: list[str]) -> None:
    series = [data.draw(transform_series(name)) for name in dict.fromkeys(names)]
    encoded = list(encode_transforms(series))
    stamps = sorted({int(t) for s in series for t in s.t_ns})
    assert [t for t, _ in encoded] == stamps
    back = {(s.parent, s.child): s for s in decode_transforms([p for _, p in encoded])}
    for s in series:
        if len(s):
            got = back[(s.parent, s.child)]
            assert _same(got.t_ns, s.t_ns) and _same(got.translation, s.translation)
            assert _same(got.rotation, s.rotation)


def test_clouds_round_trip_packed_and_unpacked() -> None:
    rng = np.random.default_rng(0)
    packed = rng.normal(size=(50, 4)).astype("<f4")
    a = PointCloud.from_packed(7, "cam", packed, ["x", "y", "z", "intensity"])
    b = PointCloud(7, "cam", packed[:, :3].copy(), {"intensity": packed[:, 3].copy()})
    assert a.encode() == b.encode()
    back = PointCloud.decode(a.encode())
    assert _same(back.points, a.points) and _same(back.fields["intensity"], packed[:, 3].copy())


def test_a_name_with_a_trailing_newline_is_not_safe() -> None:
    assert check_name("t01", "sample id") == "t01"
    for bad in ("t01\n", "t01\r", "../t01", ".t01"):
        with pytest.raises(UnsafeNameError, match="sample id"):
            check_name(bad, "sample id")
