"""Record encodings that edopipe writes without the protobuf library."""

from __future__ import annotations

from collections.abc import Iterator
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from edopipe import records
from edopipe.records import (
    TransformSeries,
    WrenchSeries,
    decode_transforms,
    encode_transforms,
    encode_transforms_protobuf,
)


@pytest.fixture(autouse=True, scope="module")
def _rows_for_every_size() -> Iterator[None]:
    """Short series go through protobuf for speed; here the row encoders take every size."""
    with mock.patch.object(records, "ROWS_MIN", 0):
        yield


specials = st.sampled_from([0.0, -0.0, float("nan"), float("inf"), float("-inf"), 5e-324])
values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), specials)


@settings(max_examples=60, deadline=None)
@given(
    times=st.lists(st.integers(0, 2**63 - 1), min_size=1, max_size=20, unique=True),
    data=st.data(),
    sensor=st.sampled_from(["", "a", "left_gripper", "é"]),
    frame=st.sampled_from(["", "tool0", "x" * 200]),
)
def test_wrench_encoding_is_byte_identical_to_protobuf(
    times: list[int], data: st.DataObject, sensor: str, frame: str
) -> None:
    t = np.sort(np.array(times, np.int64))
    t[0] = data.draw(st.sampled_from([0, 1, 10**9, int(t[0])]))
    t = np.unique(t)
    fq = data.draw(hnp.arrays(np.float64, (len(t), 6), elements=values))
    series = WrenchSeries(sensor, frame, t, fq[:, :3], fq[:, 3:])
    assert list(series.encode()) == list(series.encode_protobuf())


def test_negative_times_fall_back_to_protobuf() -> None:
    series = WrenchSeries("a", "f", np.array([-5, 3]), np.ones((2, 3)), np.zeros((2, 3)))
    assert list(series.encode()) == list(series.encode_protobuf())


def test_encoded_wrenches_decode_to_the_same_series() -> None:
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.integers(1, 10**7, 500))
    series = WrenchSeries("a", "f", t, rng.normal(size=(500, 3)), rng.normal(size=(500, 3)))
    back = WrenchSeries.decode([p for _, p in series.encode()])
    assert np.array_equal(back.t_ns, t)
    assert np.array_equal(back.force, series.force) and np.array_equal(back.torque, series.torque)


@st.composite
def transform_series(draw: st.DrawFn, name: str) -> TransformSeries:
    """A series with shared or own times, any values, and names up to the longest allowed."""
    times = draw(st.lists(st.integers(0, 40), min_size=0, max_size=8, unique=True))
    t = np.array(sorted(times), np.int64) * draw(st.sampled_from([1, 10**9, 10**9 + 7]))
    n = len(t)
    trans = draw(hnp.arrays(np.float64, (n, 3), elements=values))
    rot = draw(hnp.arrays(np.float64, (n, 4), elements=values))
    parent = draw(st.sampled_from(["world", "w" * 128, "a"]))
    return TransformSeries(parent, name, t, trans, rot)


@settings(max_examples=80, deadline=None)
@given(
    data=st.data(),
    names=st.lists(st.sampled_from(["a", "gripper_b", "c" * 120, "sphere"]), max_size=4),
)
def test_transform_encoding_is_byte_identical_to_protobuf(
    data: st.DataObject, names: list[str]
) -> None:
    series = [data.draw(transform_series(name)) for name in names]
    assert list(encode_transforms(series)) == list(encode_transforms_protobuf(series))


def test_transforms_at_negative_times_fall_back_to_protobuf() -> None:
    s = TransformSeries("w", "c", np.array([-5, 3]), np.ones((2, 3)), np.zeros((2, 4)))
    assert list(encode_transforms([s])) == list(encode_transforms_protobuf([s]))
    back = decode_transforms([p for _, p in encode_transforms([s])])
    assert back[0].t_ns.tolist() == [-5, 3]


def test_short_series_are_encoded_by_protobuf() -> None:
    t = np.arange(3, dtype=np.int64)
    series = WrenchSeries("a", "f", t, np.ones((3, 3)), np.zeros((3, 3)))
    with mock.patch.object(records, "Rows", side_effect=AssertionError("Rows used")):
        with mock.patch.object(records, "ROWS_MIN", 4):
            assert list(series.encode()) == list(series.encode_protobuf())
        with mock.patch.object(records, "ROWS_MIN", 3), pytest.raises(AssertionError):
            series.encode()
