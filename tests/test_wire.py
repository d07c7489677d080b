"""The numpy wire-format decoder against the protobuf library, message for message."""

from __future__ import annotations

import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from edopipe._proto.edopipe import Wrench_pb2
from edopipe.records import WrenchSeries
from edopipe.wire import Rows, decode_wrenches, varint


def _varint(n: int) -> bytes:
    return varint(n & ((1 << 64) - 1))  # negative ints go on the wire as 64-bit two's complement


def _field(no: int, body: bytes) -> bytes:
    return _varint(no << 3 | 2) + _varint(len(body)) + body


doubles = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 5e-324])
)
ints = st.one_of(st.integers(-(2**63), 2**63 - 1), st.integers(-5, 2**31), st.just(0))


@st.composite
def vector3(draw: st.DrawFn) -> bytes:
    """A foxglove.Vector3 body with any subset of x, y, z, in any order, maybe repeated."""
    axes = draw(st.lists(st.integers(1, 3), max_size=5))
    return b"".join(bytes([a << 3 | 1]) + np.float64(draw(doubles)).tobytes() for a in axes)


@st.composite
def timestamp(draw: st.DrawFn) -> bytes:
    """A Timestamp body with any of seconds and nanos, in any order, maybe repeated."""
    fields = draw(st.lists(st.integers(1, 2), max_size=3))
    return b"".join(bytes([f << 3]) + _varint(draw(ints)) for f in fields)


@st.composite
def wrench(draw: st.DrawFn, names: tuple[str, str]) -> bytes:
    """A Wrench message whose fields come in any order; any may be missing, messages repeated."""
    fields = draw(st.lists(st.sampled_from([1, 4, 5]), max_size=6))
    fields += draw(st.lists(st.sampled_from([2, 3]), unique=True))
    parts = []
    for no in draw(st.permutations(fields)):
        if no == 1:
            parts.append(_field(1, draw(timestamp())))
        elif no in (2, 3):
            parts.append(_field(no, names[no - 2].encode()))
        else:
            parts.append(_field(no, draw(vector3())))
    return b"".join(parts)


def _reference(payloads: list[bytes]) -> WrenchSeries | None:
    try:
        return WrenchSeries.decode_protobuf(payloads)
    except (DecodeError, OverflowError):
        return None


def _same(a: WrenchSeries, b: WrenchSeries) -> bool:
    return (
        (a.sensor_id, a.frame_id) == (b.sensor_id, b.frame_id)
        and np.array_equal(a.t_ns, b.t_ns)
        and np.array_equal(a.force.view(np.uint64), b.force.view(np.uint64))
        and np.array_equal(a.torque.view(np.uint64), b.torque.view(np.uint64))
    )


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    names=st.tuples(st.sampled_from(["", "tool0", "é", "x" * 200]), st.sampled_from(["", "a"])),
)
def test_any_layout_decodes_bit_for_bit_as_protobuf_does(
    data: st.DataObject, names: tuple[str, str]
) -> None:
    payloads = data.draw(st.lists(wrench(names), min_size=1, max_size=12))
    rows = decode_wrenches(payloads, at_least=1)
    ref = _reference(payloads)
    if rows is None:
        return  # the caller falls back to protobuf
    assert ref is not None, "decoded what protobuf refuses"
    fq = rows.force_torque
    ours = WrenchSeries(rows.sensor_id, rows.frame_id, rows.t_ns, fq[:, :3], fq[:, 3:])
    assert _same(ours, ref)


@settings(max_examples=300, deadline=None)
@given(
    good=st.lists(wrench(("f", "s")), min_size=1, max_size=4),
    cut=st.integers(0, 40),
    noise=st.binary(max_size=12),
    where=st.integers(0, 3),
)
def test_damaged_messages_are_never_decoded_where_protobuf_refuses(
    good: list[bytes], cut: int, noise: bytes, where: int
) -> None:
    damaged = list(good)
    i = where % len(damaged)
    damaged[i] = damaged[i][: max(0, len(damaged[i]) - cut)] + noise
    rows = decode_wrenches(damaged, at_least=1)
    ref = _reference(damaged)
    if rows is not None:
        assert ref is not None, "decoded what protobuf refuses"
        fq = rows.force_torque
        assert _same(
            WrenchSeries(rows.sensor_id, rows.frame_id, rows.t_ns, fq[:, :3], fq[:, 3:]), ref
        )


def test_our_encoding_takes_the_array_path() -> None:
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.integers(1, 10**7, 300))
    force = rng.normal(size=(300, 3))
    force[::7] = 0.0  # proto3 leaves these out
    series = WrenchSeries("left", "tool0", t, force, rng.normal(size=(300, 3)))
    payloads = [p for _, p in series.encode()]
    rows = decode_wrenches(payloads, at_least=1)
    assert rows is not None
    assert _same(WrenchSeries.decode(payloads), WrenchSeries.decode_protobuf(payloads))
    assert _same(WrenchSeries.decode(payloads), series)


@pytest.mark.parametrize(
    ("why", "payloads"),
    [
        ("unknown field", [_field(9, b"x")]),
        ("names differ", [_field(3, b"a"), _field(3, b"b")]),
        ("repeated name", [_field(3, b"a") + _field(3, b"a")]),
        ("invalid UTF-8", [_field(2, b"\xff")]),
        ("truncated", [_field(4, bytes([0x09]) + bytes(8))[:-1]]),
        ("no messages", []),
        ("seconds of -2**63", [_field(1, b"\x08" + _varint(-(2**63)))]),
    ],
)
def test_unusual_input_is_left_to_protobuf(why: str, payloads: list[bytes]) -> None:
    assert decode_wrenches(payloads, at_least=1) is None, why


def test_differing_names_keep_the_last_as_before() -> None:
    msgs = [Wrench_pb2.Wrench(sensor_id=s).SerializeToString() for s in ("a", "b")]
    assert WrenchSeries.decode(msgs).sensor_id == "b"


def test_few_messages_are_left_to_protobuf() -> None:
    series = WrenchSeries("a", "f", np.arange(1, 11), np.ones((10, 3)), np.ones((10, 3)))
    payloads = [p for _, p in series.encode()]
    assert decode_wrenches(payloads) is None  # below ARRAY_MIN
    assert decode_wrenches(payloads, at_least=1) is not None
    assert _same(WrenchSeries.decode(payloads), series)


def test_rows_keep_only_the_bytes_a_message_has() -> None:
    r = Rows(2, 30)
    r.varints(1, np.array([0, 300]))  # a zero is left out, 300 takes two bytes
    r.doubles(np.array([[0.0], [-0.0]]))  # +0.0 is left out, -0.0 is kept
    got = list(r.payloads(np.array([5, 7])))
    assert got == [(5, b""), (7, b"\x08\xac\x02" + b"\x09" + np.float64(-0.0).tobytes())]
