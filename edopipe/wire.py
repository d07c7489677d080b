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

ARRAY_MIN = 128  # messages; measured crossover with protobuf decoding is about 100
ROWS_MIN = 40  # messages; below this protobuf encodes faster than Rows (measured crossover ~40)
_MAX_FIELDS = 64  # more fields than this in one message is not a layout we take on
_SHIFTS = (np.arange(10) * 7).astype(np.uint64)
_XYZ_AT = np.array([0, 9, 18])
_XYZ_TAGS = np.array([0x09, 0x11, 0x19], np.uint8)
_F8 = np.arange(1, 9)  # the 8 bytes of a double after its tag
_NS = 1_000_000_000
_MAX_SECONDS = (2**63 - 1) // _NS - 1  # sec * 1e9 + nanos stays inside int64


def varint(n: int) -> bytes:
    """The varint encoding of a non-negative integer."""
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


class Rows:
    """N messages being laid out side by side: fixed-width byte rows and the bytes each keeps.

    Fields are appended left to right, each in a fixed number of columns; bytes a message does
    not have (proto3 leaves out zeros, short varints) are masked away at the end. Each message's
    size is counted as fields are added, so nested lengths cost no pass over the rows. Fields
    are written through strided views of the row buffer, one numpy operation per field and not
    per byte column.
    """

    def __init__(self, n: int, width: int) -> None:
        # Every column a field claims is written, rows and mask alike, so neither is zeroed.
        self.rows = np.empty((n, width), np.uint8)
        self.keep = np.empty((n, width), bool)
        self.size = np.zeros(n, np.int64)
        self.col = 0

    def _cols(self, width: int) -> slice:
        at = slice(self.col, self.col + width)
        if at.stop > self.rows.shape[1]:
            raise ValueError("the rows are narrower than the fields added")
        self.col = at.stop
        return at

    def _strided(self, buf: NDArray[Any], start: int, count: int, dtype: Any) -> NDArray[Any]:
        """``count`` values of ``dtype`` per row, 9 bytes apart, from column ``start``."""
        n, width = self.rows.shape
        if n == 0:
            return np.empty((0, count), dtype)
        return np.ndarray((n, count), dtype, buffer=buf, offset=start, strides=(width, 9))

    def text(self, field_no: int, text: str) -> None:
        """A string field, the same in every message (left out when empty)."""
        raw = text.encode()
        if raw:
            field = bytes([field_no << 3 | 2]) + varint(len(raw)) + raw
            at = self._cols(len(field))
            self.rows[:, at] = np.frombuffer(field, np.uint8)
            self.keep[:, at] = True
            self.size += len(field)

    def varints(self, field_no: int, values: NDArray[np.int64]) -> None:
        """A varint field of non-negative values below 2**35 (zeros left out)."""
        at = self._cols(6)
        groups = values.astype(np.uint64)[None, :] >> _SHIFTS[:5, None]  # (5, N): value >> 7j
        used = groups != 0  # byte j is written; byte 0 only for a non-zero value
        body = (groups & np.uint64(0x7F)).astype(np.uint8)
        body[:4] |= used[1:].view(np.uint8) << 7  # continuation bit: another byte follows
        self.rows[:, at.start] = field_no << 3
        self.rows[:, at.start + 1 : at.stop] = body.T
        self.keep[:, at.start] = used[0]
        self.keep[:, at.start + 1 : at.stop] = used.T
        self.size += used.sum(axis=0) + used[0]

    def doubles(self, values: NDArray[np.float64]) -> None:
        """Double fields 1..k from the k columns of ``values``; fields of all-zero bits left out.

        proto3 leaves out +0.0 but writes -0.0, whose sign bit is set: the test is on the bits.
        """
        n, k = values.shape
        v = np.ascontiguousarray(values, "<f8")
        present = v.view(np.uint64) != 0
        at = self._cols(9 * k)
        self._strided(self.rows, at.start, k, np.uint8)[:] = (
            np.arange(1, k + 1, dtype=np.uint8) << 3 | 1
        )
        self._strided(self.rows, at.start + 1, k, "<f8")[:] = v
        if present.all():
            self.keep[:, at] = True
            self.size += 9 * k
        else:
            self.keep[:, at].reshape(n, k, 9)[:] = present[:, :, None]
            self.size += 9 * present.sum(axis=1)

    def timestamp(self, field_no: int, t_ns: NDArray[np.int64]) -> None:
        """A google.protobuf.Timestamp field for t_ns >= 0, always present."""
        sec, nanos = np.divmod(t_ns, _NS)

        def body(r: Rows) -> None:
            r.varints(1, sec)
            r.varints(2, nanos)

        self.message(field_no, body)

    def message(self, field_no: int, body: Callable[[Rows], object]) -> None:
        """A length-delimited field whose body ``body(self)`` adds (below 2**14 bytes)."""
        head = self._cols(3)
        before = self.size.copy()
        body(self)
        inner = self.size - before
        top = int(inner.max()) if len(inner) else 0
        if top >= 1 << 14:
            raise ValueError("a message body is too long for a two-byte length")
        self.rows[:, head.start] = field_no << 3 | 2
        self.keep[:, head.start : head.start + 2] = True
        if top < 0x80:  # one length byte for every message
            self.rows[:, head.start + 1] = inner
            self.keep[:, head.start + 2] = False
            self.size += 2
            return
        long = inner >= 0x80
        self.rows[:, head.start + 1] = (inner & 0x7F) | (long << 7)
        self.rows[:, head.start + 2] = inner >> 7
        self.keep[:, head.start + 2] = long
        self.size += 2 + long

    def payloads(self, t_ns: NDArray[np.int64]) -> Payloads:
        """One payload per message, stamped ``t_ns``."""
        used = slice(0, self.col)
        offsets = np.zeros(len(self.size) + 1, np.int64)
        np.cumsum(self.size, out=offsets[1:])
        return Payloads(
            np.ascontiguousarray(t_ns, np.int64), self.rows[:, used][self.keep[:, used]], offsets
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


def decode_wrenches(
    payloads: Sequence[bytes] | Payloads, *, at_least: int = ARRAY_MIN
) -> WrenchRows | None:
    """Decode edopipe.Wrench messages as arrays; None when the protobuf library must decide.

    Fewer than ``at_least`` messages are left to protobuf too: below that its per-message cost
    is less than the fixed cost of the array passes.
    """
    n = len(payloads)
    if n == 0 or n < at_least:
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
