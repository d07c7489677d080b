"""The protobuf wire format of light records, read and written as numpy arrays.

A 1 kHz wrench stream is thousands of tiny messages; the protobuf library spends microseconds
on each. These functions handle all messages of a topic at once, field by field in lockstep.
The decoder covers exactly the layouts it understands and returns None for anything else
(unknown fields, long tags, truncation, differing names), so the caller can fall back to the
protobuf library, which then decides, or raises, as it always has.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from edopipe.payloads import Payloads

_MAX_FIELDS = 64  # more fields than this in one message is not a layout we take on
_SHIFTS = (np.arange(10) * 7).astype(np.uint64)
_XYZ_AT = np.array([0, 9, 18])
_XYZ_TAGS = np.array([0x09, 0x11, 0x19], np.uint8)
_F8 = np.arange(1, 9)  # the 8 bytes of a double after its tag
_NS = 1_000_000_000
_MAX_SECONDS = (2**63 - 1) // _NS - 1  # sec * 1e9 + nanos stays inside int64


def varint_field_rows(
    fields: Sequence[tuple[int, NDArray[np.int64]]],
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Rows (N, 6 per field) of tag + varint for non-negative values < 2**35; zeros omitted."""
    rows, keep = [], []
    shifts = np.arange(5) * 7
    for field_no, values in fields:
        v = values.astype(np.uint64)[:, None]
        groups = (v >> shifts.astype(np.uint64)) & np.uint64(0x7F)
        more = (v >> (shifts + 7).astype(np.uint64)) != 0
        body = (groups | (more.astype(np.uint64) << np.uint64(7))).astype(np.uint8)
        present = values != 0
        used = np.concatenate([np.ones((len(v), 1), bool), more[:, :-1]], axis=1)
        rows.append(np.concatenate([np.full((len(v), 1), field_no << 3, np.uint8), body], axis=1))
        keep.append(np.concatenate([present[:, None], used & present[:, None]], axis=1))
    return np.concatenate(rows, axis=1), np.concatenate(keep, axis=1)


def double_rows(values: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Rows (N, 9 k) of the double fields 1..k (k columns); fields whose bits are all zero omitted.

    proto3 leaves out +0.0 but writes -0.0, whose sign bit is set: the test is on the bits.
    """
    n, k = values.shape
    v = np.ascontiguousarray(values, "<f8")
    present = v.view(np.uint64) != 0  # (N, k)
    tags = (np.arange(1, k + 1, dtype=np.uint8) << 3 | 1)[:, None]
    rows = np.concatenate(
        [np.broadcast_to(tags, (n, k, 1)), v.view(np.uint8).reshape(n, k, 8)], axis=2
    )
    return rows.reshape(n, 9 * k), np.repeat(present, 9, axis=1)


def vector3_rows(vec: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Rows (N, 27) of the x, y, z double fields of a foxglove.Vector3; all-zero bits omitted."""
    return double_rows(vec)


def timestamp_rows(t_ns: NDArray[np.int64]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Rows (N, 12) of a google.protobuf.Timestamp body for t_ns >= 0 (zero fields omitted)."""
    sec, nanos = np.divmod(t_ns, 1_000_000_000)
    return varint_field_rows([(1, sec), (2, nanos)])


def message_rows(
    field_no: int, rows: NDArray[np.uint8], keep: NDArray[np.bool_]
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Rows of a length-delimited field (tag, length, body) holding each row's kept bytes."""
    size = keep.sum(axis=1)
    if len(size) and int(size.max()) >= 1 << 14:
        raise ValueError("a row is too long for a two-byte length")
    long = size >= 0x80
    head = np.stack(
        [np.full(len(size), field_no << 3 | 2), (size & 0x7F) | (long << 7), size >> 7], axis=1
    ).astype(np.uint8)
    head_keep = np.stack([np.ones(len(size), bool), np.ones(len(size), bool), long], axis=1)
    return np.concatenate([head, rows], axis=1), np.concatenate([head_keep, keep], axis=1)


def text_rows(field_no: int, text: str, n: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Rows (N, L) of one string field repeated in every message (omitted when empty)."""
    raw = text.encode()
    one = np.frombuffer(bytes([field_no << 3 | 2]) + varint(len(raw)) + raw, np.uint8)
    if not raw:
        one = one[:0]
    return np.broadcast_to(one, (n, len(one))), np.ones((n, len(one)), bool)


def varint(n: int) -> bytes:
    """The varint encoding of a non-negative integer."""
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def join_rows(
    parts: Sequence[tuple[NDArray[np.uint8], NDArray[np.bool_]]],
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """The fields of ``parts`` side by side, in order: one message per row."""
    return np.concatenate([r for r, _ in parts], axis=1), np.concatenate(
        [k for _, k in parts], axis=1
    )


class WrenchRows(NamedTuple):
    """Decoded edopipe.Wrench messages: times (N,), force and torque (N, 6), shared names."""

    t_ns: NDArray[np.int64]
    force_torque: NDArray[np.float64]
    frame_id: str
    sensor_id: str


def _varints(
    data: NDArray[np.uint8], at: NDArray[np.int64]
) -> tuple[NDArray[np.uint64], NDArray[np.int64]] | None:
    """Values and byte sizes of the varints starting at ``at``; None when one is malformed."""
    value = np.zeros(len(at), np.uint64)
    size = np.ones(len(at), np.int64)
    reading = np.arange(len(at))
    for j in range(10):  # byte j of the varints still being read; most stop after one or two
        b = data[at[reading] + j]
        value[reading] |= (b & 0x7F).astype(np.uint64) << _SHIFTS[j]
        more = b >= 0x80
        if not more.any():
            return value, size
        reading = reading[more]
        size[reading] += 1
    return None


Visit = Callable[[NDArray[np.int64], NDArray[np.int64]], "NDArray[np.int64] | None"]


def _scan(start: NDArray[np.int64], stop: NDArray[np.int64], visit: Visit) -> bool:
    """Walk the fields of the bodies [start, stop) in lockstep, one field of each per round.

    ``visit(rows, at)`` handles the field starting at ``at`` in each of ``rows`` and returns
    where the next one starts, or None to give up. False when a body is not walked cleanly.
    """
    p = start.copy()
    everyone = np.arange(len(p))
    for _ in range(_MAX_FIELDS):
        going = p < stop
        rows = everyone if going.all() else np.flatnonzero(going)
        if not len(rows):
            return True
        after = visit(rows, p[rows])
        if after is None or (after > stop[rows]).any():
            return False
        p[rows] = after
    return False


def _timestamps(
    data: NDArray[np.uint8],
    start: NDArray[np.int64],
    stop: NDArray[np.int64],
    sec: NDArray[np.int64],
    nanos: NDArray[np.int64],
) -> bool:
    """Merge google.protobuf.Timestamp bodies [start, stop) into sec and nanos (rows alike)."""

    def visit(rows: NDArray[np.int64], at: NDArray[np.int64]) -> NDArray[np.int64] | None:
        tag = data[at]
        is_sec = tag == 0x08
        if not (is_sec | (tag == 0x10)).all():
            return None
        got = _varints(data, at + 1)
        if got is None:
            return None
        value, size = got
        sec[rows[is_sec]] = value[is_sec].view(np.int64)
        is_ns = ~is_sec
        nanos[rows[is_ns]] = (value[is_ns] & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32)
        return at + 1 + size

    return _scan(start, stop, visit)


def _vector3s(
    data: NDArray[np.uint8],
    start: NDArray[np.int64],
    stop: NDArray[np.int64],
    out: NDArray[np.float64],
) -> bool:
    """Merge foxglove.Vector3 bodies [start, stop) into the (k, 3) rows of ``out``."""
    at = start[:, None] + _XYZ_AT
    if (stop - start == 27).all() and (data[at] == _XYZ_TAGS).all():
        # x, y and z all present in order, as every writer emits non-zero vectors: one gather
        out[:] = np.ascontiguousarray(data[at[:, :, None] + _F8]).view("<f8")[:, :, 0]
        return True

    def visit(rows: NDArray[np.int64], at: NDArray[np.int64]) -> NDArray[np.int64] | None:
        tag = data[at]
        axis = (tag >> 3).astype(np.int64) - 1
        if not (((tag & 7) == 1) & (axis >= 0) & (axis < 3)).all():
            return None
        out[rows, axis] = np.ascontiguousarray(data[at[:, None] + _F8]).view("<f8")[:, 0]
        return at + 9

    return _scan(start, stop, visit)


def _same_text(
    data: NDArray[np.uint8], start: NDArray[np.int64], size: NDArray[np.int64]
) -> str | None:
    """The one UTF-8 string that every message holds at (start, size); None when they differ."""
    width = int(size[0])
    if (size != width).any():
        return None
    if width == 0:
        return ""
    rows = data[start[:, None] + np.arange(width)]
    if (rows != rows[0]).any():
        return None
    try:
        return rows[0].tobytes().decode("utf-8")
    except UnicodeDecodeError:
        return None


def decode_wrenches(payloads: Sequence[bytes] | Payloads) -> WrenchRows | None:
    """Decode edopipe.Wrench messages as arrays; None when the protobuf library must decide."""
    n = len(payloads)
    if n == 0:
        return None
    if isinstance(payloads, Payloads):
        lengths = payloads.lengths
        data = np.concatenate([payloads.data, np.zeros(16, np.uint8)])
    else:
        lengths = np.fromiter(map(len, payloads), np.int64, n)
        data = np.frombuffer(b"".join(payloads) + bytes(16), np.uint8)
    # (16 bytes of padding: a field read may run past the last message before it is refused)
    ends = np.cumsum(lengths)
    sec = np.zeros(n, np.int64)
    nanos = np.zeros(n, np.int64)
    fq = np.zeros((n, 6))
    text_at = np.zeros((2, n), np.int64)
    text_len = np.zeros((2, n), np.int64)
    text_seen = np.zeros((2, n), bool)

    def visit(live: NDArray[np.int64], at: NDArray[np.int64]) -> NDArray[np.int64] | None:
        tag = data[at]
        field = (tag >> 3).astype(np.int64)
        if not (((tag & 7) == 2) & (field >= 1) & (field <= 5)).all():
            return None
        got = _varints(data, at + 1)
        if got is None:
            return None
        size = got[0].astype(np.int64)
        body = at + 1 + got[1]
        stop = body + size
        if ((size < 0) | (stop > ends[live])).any():
            return None
        # Messages of one writer share a field order, so each round is usually one field.
        first = int(field[0])
        if (field == first).all():
            groups: list[tuple[int, Any]] = [(first, slice(None))]
        else:
            groups = [(no, field == no) for no in range(1, 6)]
        for no, sel in groups:
            rows, b, e = live[sel], body[sel], stop[sel]
            if not len(rows):
                continue
            if no == 1:
                s, ns = sec[rows], nanos[rows]
                if not _timestamps(data, b, e, s, ns):
                    return None
                sec[rows], nanos[rows] = s, ns
            elif no in (4, 5):
                col = 0 if no == 4 else 3
                part = fq[rows, col : col + 3]
                if not _vector3s(data, b, e, part):
                    return None
                fq[rows, col : col + 3] = part
            else:
                if text_seen[no - 2, rows].any():
                    return None  # a repeated string: protobuf checks every copy, so let it
                text_seen[no - 2, rows] = True
                text_at[no - 2, rows] = b
                text_len[no - 2, rows] = e - b
        return stop

    if not _scan(ends - lengths, ends, visit):
        return None
    if ((sec > _MAX_SECONDS) | (sec < -_MAX_SECONDS)).any():  # np.abs(-2**63) < 0
        return None
    frame = _same_text(data, text_at[0], text_len[0])
    sensor = _same_text(data, text_at[1], text_len[1])
    if frame is None or sensor is None:
        return None
    return WrenchRows(sec * _NS + nanos, fq, frame, sensor)
