"""``sensor_msgs/msg/PointCloud2`` to :class:`~edopipe.core.series.PointCloud`, any field layout.

The layout (fields, steps, sizes) is checked against the message's bytes before any view is made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.series import PointCloud
from edopipe.errors import CorruptFileError, InputError

__all__ = ["CloudConversion", "cloud_from_pointcloud2"]

_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_PACKED_COLOURS = frozenset({"rgb", "rgba", "bgr", "bgra", "argb"})


@dataclass(frozen=True)
class CloudConversion:
    """A converted cloud, how many non-finite points it lost, and the fields it could not keep."""

    cloud: PointCloud
    dropped: int
    skipped: tuple[str, ...] = ()


def cloud_from_pointcloud2(msg: Any, t_ns: int, *, where: str) -> CloudConversion:
    """Convert a PointCloud2 of any layout into a PointCloud, dropping non-finite points.

    Every field is read through a strided numpy view of the message's bytes (no per-point
    Python): x, y, z of any numeric type and offset; extra single-valued numeric fields become
    float32 (packed colours such as ``rgb`` keep their 32 bits); ``is_bigendian`` is honoured,
    and organised clouds (height > 1, padded rows) are flattened row by row.
    """
    height, width = int(msg.height), int(msg.width)
    step = int(msg.point_step)
    data = msg.data if isinstance(msg.data, np.ndarray) else np.frombuffer(msg.data, np.uint8)
    n = height * width
    stride = _checked_layout(msg, data, where)
    order = ">" if msg.is_bigendian else "<"
    columns, skipped = _fields(msg, order, step, where)
    fast = _packed_fast_path(msg, columns, data, n, step, stride, width, t_ns)
    if fast is not None:
        return fast

    def view(offset: int, dtype: np.dtype[Any]) -> NDArray[Any]:
        return np.ndarray(
            (height, width), dtype, buffer=data, offset=offset, strides=(stride, step)
        )

    points = np.empty((height, width, 3), np.float32)
    for i, axis in enumerate(("x", "y", "z")):
        offset, dtype, _ = columns[axis]
        points[..., i] = view(offset, dtype)
    flat = points.reshape(n, 3)
    if np.isfinite(flat).all():  # the common case; a flat reduction is the fast one
        keep, kept = None, n
    else:
        valid = np.isfinite(flat[:, 0]) & np.isfinite(flat[:, 1]) & np.isfinite(flat[:, 2])
        keep = np.flatnonzero(valid)  # take() with indices is far faster than a 2-D mask
        kept = len(keep)
    if kept == 0:
        raise InputError(
            f"{where}: the cloud holds no valid point (all {n} are NaN or inf); an episode needs "
            "points in every cloud, so drop this message from the recording or re-record it."
        )
    extra: dict[str, NDArray[np.float32]] = {}
    for name, (offset, dtype, _kind) in columns.items():
        if name in ("x", "y", "z"):
            continue
        col = view(offset, dtype)
        values: NDArray[np.float32]
        if name.lower() in _PACKED_COLOURS and dtype.itemsize == 4:
            # Packed colours are bit patterns: keep the 32 bits, not the numeric value.
            values = col.view(order + "u4").astype(np.uint32).view(np.float32).reshape(n)
        else:
            values = col.astype(np.float32).reshape(n)
        extra[name] = values if keep is None else values.take(keep)
    pts = flat if keep is None else flat.take(keep, axis=0)
    frame = str(msg.header.frame_id).lstrip("/")
    return CloudConversion(PointCloud(t_ns, frame, pts, extra), n - kept, tuple(skipped))


def _checked_layout(msg: Any, data: NDArray[np.uint8], where: str) -> int:
    """The byte stride between rows, once the message's sizes are checked against its bytes."""
    height, width = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    if height * width == 0:
        raise InputError(
            f"{where}: the cloud is empty ({width} x {height} points); an episode needs points "
            "in every cloud, so drop this message from the recording or re-record it."
        )
    if step <= 0:
        raise CorruptFileError(f"{where}: the cloud's point step is {step}; it must be positive.")
    stride = row_step if height > 1 or row_step >= width * step else width * step
    if stride < width * step:
        raise CorruptFileError(
            f"{where}: the cloud's row step {row_step} is smaller than {width} points of "
            f"{step} bytes; the message is malformed."
        )
    need = (height - 1) * stride + width * step
    if data.size < need:
        raise CorruptFileError(
            f"{where}: the cloud declares {height} x {width} points of {step} bytes (row step "
            f"{row_step}), {need} bytes, but holds only {data.size}; the message is malformed."
        )
    return stride


def _fields(
    msg: Any, order: str, step: int, where: str
) -> tuple[dict[str, tuple[int, np.dtype[Any], int]], list[str]]:
    """The fields kept (name -> offset, dtype, datatype), x, y and z among them, and why each
    other field was left out."""
    columns: dict[str, tuple[int, np.dtype[Any], int]] = {}
    skipped: list[str] = []
    for f in msg.fields:
        name, offset, kind, count = str(f.name), int(f.offset), int(f.datatype), int(f.count)
        essential = name in ("x", "y", "z")
        if name in columns:
            skipped.append(f"{name!r} (listed twice; the first is kept)")
            continue
        problem = ""
        if not name or name.startswith("_"):
            problem = "padding"
        elif kind not in _FIELD_DTYPES:
            problem = f"unsupported datatype {kind}"
        elif count > 1:
            problem = f"count {count}; only single values are kept"
        if problem:
            if essential:
                raise InputError(
                    f"{where}: the cloud's field {name!r} has {problem}; x, y and z must be "
                    "single numbers."
                )
            skipped.append(f"{name!r} ({problem})")
            continue
        dtype = np.dtype(order + _FIELD_DTYPES[kind])
        if offset < 0 or offset + dtype.itemsize > step:
            raise CorruptFileError(
                f"{where}: the cloud's field {name!r} at offset {offset} ({dtype.itemsize} bytes) "
                f"does not fit in the point step of {step} bytes; the message is malformed."
            )
        columns[name] = (offset, dtype, kind)
    missing = [c for c in ("x", "y", "z") if c not in columns]
    if missing:
        raise InputError(
            f"{where}: the cloud has no {', '.join(missing)} field (it has "
            f"{', '.join(repr(str(f.name)) for f in msg.fields) or 'none'}); it cannot be ingested."
        )
    return columns, skipped


def _packed_fast_path(
    msg: Any,
    columns: dict[str, tuple[int, np.dtype[Any], int]],
    data: NDArray[np.uint8],
    n: int,
    step: int,
    stride: int,
    width: int,
    t_ns: int,
) -> CloudConversion | None:
    """Wrap the message bytes without copying when they already are an episode cloud's layout.

    That is: little-endian float32 x, y, z at offsets 0, 4, 8, then only float32 fields
    packed after them, no padding, rows not padded, and every point finite.
    """
    names = list(columns)
    f32 = np.dtype("<f4")
    if (
        msg.is_bigendian
        or names[:3] != ["x", "y", "z"]
        or step != 4 * len(names)
        or stride != width * step
        or len(msg.fields) != len(names)
        or any(
            off != 4 * i or dt != f32 or name.lower() in _PACKED_COLOURS
            for i, (name, (off, dt, _)) in enumerate(columns.items())
        )
    ):
        return None
    packed = np.frombuffer(data, dtype=f32, count=n * len(names)).reshape(n, len(names))
    if not np.isfinite(packed[:, :3]).all():
        return None
    frame = str(msg.header.frame_id).lstrip("/")
    return CloudConversion(PointCloud.from_packed(t_ns, frame, packed, names), 0, ())
