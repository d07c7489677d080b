"""PLY and PCD cloud files: their headers checked and bounded, then read with open3d.

Before open3d sees a file, its header is parsed: a PLY's ``element vertex N`` or a PCD's
``POINTS`` (which must equal its ``WIDTH`` x ``HEIGHT``) must fit in the file's size, and the
memory that reading the cloud takes (:func:`cloud_memory`) must fit in
``Limits.max_message_bytes``, so that neither a lying header nor a sparse file can make one
cloud take more. An ascii body must start with its ``N`` points, one a line, all numbers
(open3d reads on past a bad value). See :mod:`edopipe.ingest.folder` for the folders.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.series import PointCloud
from edopipe.errors import InputError
from edopipe.io.mcapfile import Limits

MAX_HEADER_BYTES = 1 << 16
"""Longest PLY or PCD header read [bytes]."""

_PLY_TYPES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


@dataclass(frozen=True)
class CloudHeader:
    """What a PLY or PCD header declares, checked against the file's size."""

    points: int
    encoding: str  # "ascii", "binary" or "binary_compressed"
    body_offset: int  # bytes of header
    ascii_values: int  # values per point of an ascii body whose points come first, else 0
    field_names: tuple[str, ...] = ()


def _header_lines(path: Path, head: bytes, end: Any) -> tuple[list[str], int]:
    """Header lines up to and including the one ``end`` accepts, and the header's length."""
    lines: list[str] = []
    pos = 0
    while True:
        nl = head.find(b"\n", pos, MAX_HEADER_BYTES)
        if nl < 0:
            raise InputError(
                f"{path}: no end of header in its first {min(len(head), MAX_HEADER_BYTES)} "
                "bytes; the file is truncated or not a PLY/PCD cloud."
            )
        try:
            line = head[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(
                f"{path}: the header holds non-ASCII bytes; the file is corrupt or not a "
                "PLY/PCD cloud."
            ) from None
        lines.append(line)
        pos = nl + 1
        if end(line):
            return lines, pos


def _bad_header(path: Path, line: str) -> InputError:
    return InputError(f"{path}: the header line {line!r} is malformed; re-export the cloud.")


def _ply_header(path: Path, head: bytes, size: int) -> tuple[CloudHeader, int]:
    """Parse a PLY header; returns it and the least number of body bytes it needs."""
    if not head.startswith((b"ply\n", b"ply\r\n")):
        raise InputError(f"{path}: the file does not start with 'ply'; it is not a PLY cloud.")
    lines, offset = _header_lines(path, head, lambda s: s == "end_header")
    encoding = ""
    elements: list[tuple[str, int, list[tuple[str, int, bool]]]] = []
    for line in lines[1:-1]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3:
            encoding = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in _PLY_TYPES:
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]], False))
        elif (
            words[0] == "property"
            and elements
            and len(words) == 5
            and words[1] == "list"
            and words[2] in _PLY_TYPES
            and words[3] in _PLY_TYPES
        ):
            elements[-1][2].append((words[4], _PLY_TYPES[words[2]], True))
        else:
            raise _bad_header(path, line)
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: the PLY format {encoding!r} is not ascii or binary.")
    vertex = [e for e in elements if e[0] == "vertex"]
    if len(vertex) != 1:
        raise InputError(f"{path}: the PLY header declares no single 'element vertex'.")
    _, n, props = vertex[0]
    names = tuple(p[0] for p in props)
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: the PLY vertices have no x, y and z properties.")
    ascii_mode = encoding == "ascii"
    # Least body size: 1 byte per ascii value plus a separator, a list's count in binary.
    need = sum(
        count * sum(2 if ascii_mode else nbytes for _, nbytes, _ in p) for _, count, p in elements
    )
    first_scalar = elements[0][0] == "vertex" and not any(is_list for *_, is_list in props)
    return (
        CloudHeader(
            points=n,
            encoding="ascii" if ascii_mode else "binary",
            body_offset=offset,
            ascii_values=len(props) if ascii_mode and first_scalar else 0,
            field_names=names,
        ),
        max(need - 1, 0) if ascii_mode else need,
    )


def _pcd_header(path: Path, head: bytes, size: int) -> tuple[CloudHeader, int]:
    """Parse a PCD header; returns it and the least number of body bytes it needs."""
    lines, offset = _header_lines(path, head, lambda s: s.startswith("DATA"))
    fields: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        fields[words[0].upper()] = words[1:]
    try:
        names = fields["FIELDS"]
        sizes = [int(s) for s in fields["SIZE"]]
        counts = [int(c) for c in fields.get("COUNT", ["1"] * len(names))]
        width, height = int(fields["WIDTH"][0]), int(fields.get("HEIGHT", ["1"])[0])
        n = int(fields["POINTS"][0]) if "POINTS" in fields else width * height
        encoding = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise InputError(
            f"{path}: the PCD header is incomplete or malformed ({err!r}); re-export the cloud."
        ) from err
    if n != width * height:
        raise InputError(
            f"{path}: the PCD header declares POINTS {n}, but WIDTH x HEIGHT is {width} x "
            f"{height} = {width * height}; the header lies about its size. Re-export the cloud."
        )
    if len(sizes) != len(names) or len(counts) != len(names) or n < 0 or min([*sizes, 1]) < 1:
        raise InputError(f"{path}: the PCD header's FIELDS, SIZE and COUNT do not agree.")
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: the PCD fields have no x, y and z.")
    row = sum(s * c for s, c in zip(sizes, counts, strict=True))
    values = sum(counts)
    if encoding == "ascii":
        need = max(2 * n * values - 1, 0)
    elif encoding == "binary":
        need = n * row
    elif encoding == "binary_compressed":
        need = 8
        if size >= offset + 8 and n:
            packed, unpacked = np.frombuffer(head[offset : offset + 8], "<u4").tolist()
            if unpacked != n * row or packed > size - offset - 8:
                raise InputError(
                    f"{path}: the compressed PCD declares {packed} bytes packing {unpacked}, but "
                    f"{n} points need {n * row} and the file holds {size - offset - 8}; it is "
                    "truncated or crafted."
                )
            need += packed
    else:
        raise InputError(f"{path}: the PCD DATA kind {encoding!r} is not one open3d reads.")
    header = CloudHeader(
        points=n,
        encoding=encoding,
        body_offset=offset,
        ascii_values=values if encoding == "ascii" else 0,
        field_names=tuple(
            name if count == 1 else f"{name}[{j}]"
            for name, count in zip(names, counts, strict=True)
            for j in range(count)
        ),
    )
    return header, need


def cloud_memory(header: CloudHeader) -> int:
    """The most memory [bytes] reading a cloud of ``header`` takes, bounded from above.

    open3d keeps 3 doubles a point for the points, and as many for colours and for normals
    when the file has them, in vectors that may double while they grow; the float32 points,
    the finite mask, the kept points and colours then take 40 bytes more a point.
    """
    names = set(header.field_names)
    vectors = 1 + bool(names & {"red", "rgb", "rgba"}) + bool(names & {"nx", "normal_x"})
    return header.points * (2 * 24 * vectors + 40)


def check_cloud_file(path: Path, limits: Limits) -> CloudHeader:
    """Parse a cloud file's header and bound it by the file's size and ``limits``."""
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(MAX_HEADER_BYTES + 8)
    except OSError as err:
        raise InputError(f"Cannot read the cloud {path} ({err.strerror}).") from err
    reader = _ply_header if path.suffix.lower() == ".ply" else _pcd_header
    header, need = reader(path, head, size)
    body = size - header.body_offset
    if 12 * header.points > limits.max_message_bytes:
        raise InputError(
            f"{path}: the header declares {header.points} points, more than the "
            f"{limits.max_message_bytes // 12} a cloud may hold; the file is crafted or the "
            "limit too low."
        )
    peak = cloud_memory(header)
    if peak > limits.max_message_bytes:
        raise InputError(
            f"{path}: reading its {header.points} points would take about {peak >> 20} MiB of "
            f"memory, more than the {limits.max_message_bytes >> 20} MiB one cloud may use "
            "(IngestOptions.limits.max_message_bytes); downsample the cloud, split it, or "
            "raise the limit."
        )
    if need > body:
        raise InputError(
            f"{path}: the header declares {header.points} points, which need at least {need} "
            f"bytes, but only {body} follow the header; the file is truncated or crafted."
        )
    if header.encoding == "ascii" and body > limits.max_message_bytes:
        raise InputError(
            f"{path}: the ascii cloud is {size} bytes, more than the "
            f"{limits.max_message_bytes} edopipe reads; convert it to binary."
        )
    return header


def _check_ascii_body(path: Path, header: CloudHeader) -> None:
    """Raise unless an ascii body starts with its points, one a line, all numbers.

    open3d reads on silently past a bad value and returns garbage, so this is checked first.
    """
    n, k = header.points, header.ascii_values
    if not n or not k:
        return
    with path.open("rb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "input contained no data" is handled below
        f.seek(header.body_offset)
        try:
            rows = np.loadtxt(f, dtype=np.float64, comments=None, max_rows=n, ndmin=2)
        except ValueError:
            rows = None
    if rows is None or rows.shape != (n, k):
        _diagnose_ascii(path, header)


def _diagnose_ascii(path: Path, header: CloudHeader) -> None:
    """Find and report the first bad point of an ascii body (the slow path of the check)."""
    n, k = header.points, header.ascii_values
    names = header.field_names
    with path.open("rb") as f:
        head_lines = f.read(header.body_offset).count(b"\n")
        i = 0
        for line_no, line in enumerate(f, head_lines + 1):
            tokens = line.split()
            if not tokens:
                continue
            if len(tokens) != k:
                raise InputError(
                    f"{path}, line {line_no}: point {i} has {len(tokens)} values where the "
                    f"header declares {k}; the file is truncated or was written with a failure."
                )
            for j, token in enumerate(tokens):
                try:
                    float(token)
                except ValueError:
                    name = names[j] if j < len(names) else f"value {j}"
                    raise InputError(
                        f"{path}, line {line_no}: point {i} has {name} = {token[:40]!r}, which "
                        "is not a number; re-export the cloud."
                    ) from None
            i += 1
            if i == n:
                return
    raise InputError(
        f"{path}: the ascii body holds {i} of the {n} points its header declares; the file is "
        "truncated."
    )


def empty_cloud(path: Path, t_ns: int) -> InputError:
    return InputError(
        f"{path} (t = {t_ns} ns) is an empty cloud: its header declares 0 points. Remove the "
        "file or fix the recording."
    )


def read_cloud(path: Path, t_ns: int, frame_id: str, limits: Limits) -> tuple[PointCloud, int]:
    """Read one PLY/PCD file with open3d; returns the cloud and how many points were dropped."""
    import open3d as o3d  # deferred: importing open3d takes a second

    header = check_cloud_file(path, limits)
    if header.points == 0:
        raise empty_cloud(path, t_ns)
    if header.ascii_values:
        _check_ascii_body(path, header)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.io.read_point_cloud(path, format=path.suffix.lower().lstrip("."))
    pts64 = np.asarray(pcd.points)
    if len(pts64) != header.points:
        raise InputError(
            f"{path} (t = {t_ns} ns): open3d read {len(pts64)} of the {header.points} points "
            "its header declares; the file is malformed or truncated. Re-export it."
        )
    with np.errstate(over="ignore", invalid="ignore"):
        pts = pts64.astype(np.float32)
    keep = np.isfinite(pts).all(axis=1)
    dropped = int(len(pts) - keep.sum())
    if dropped == len(pts):
        raise InputError(
            f"{path} (t = {t_ns} ns) is an empty cloud: all its {dropped} points are NaN or "
            "inf. Remove the file or fix the recording."
        )
    fields: dict[str, NDArray[np.float32]] = {}
    if pcd.has_colors():
        rgb = np.asarray(pcd.colors, dtype=np.float32)[keep]
        fields = {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}
    return PointCloud(t_ns=t_ns, frame_id=frame_id, points=pts[keep], fields=fields), dropped
