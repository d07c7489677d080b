"""Ingest a folder of PLY/PCD point clouds plus a force/torque CSV.

A cloud folder looks like this (every name can be changed in ``folder.toml``)::

    run_001/
      folder.toml        optional: names the parts and frames, see below
      *.ply, *.pcd       the clouds, read with open3d (ascii, binary, binary_compressed PCD)
      clouds.csv         optional index of the clouds: columns file,t_ns or file,stamp_s
      wrench.csv         required: the force/torque samples of one or two sensors
      tf.csv             optional: gripper and sensor frames

**Cloud times.** With a ``clouds.csv`` index (in the recording folder), each line names a
cloud file (relative to the clouds folder) and its time: ``t_ns`` (integer nanoseconds) or
``stamp_s`` (decimal seconds, e.g. ``1699999999.123456``, rounded to the nearest ns). Its
lines must be in strictly increasing time; files not listed are ignored. Without an index,
every ``.ply``/``.pcd`` file of the clouds folder (not hidden, not in subfolders) is used,
and its time is the number that ends its name (see :func:`parse_filename_stamp`):

- ``cloud_000123456789.ply``, ``000123456789.pcd``: an integer is nanoseconds;
- ``1699999999.123456.pcd``, ``scan-1699999999.5.ply``: a number with a fraction is seconds;
- ``filename_unit`` in ``folder.toml`` (``ns``, ``us``, ``ms`` or ``s``) makes every number of
  a name count in that unit instead, e.g. ``ms`` for ``frame_1699999999123.ply``.

Clouds are read in time order. Two clouds with the same time, an empty cloud (no points, or
no finite point) and a file open3d cannot read are errors naming the file. NaN/inf points
are dropped and counted. Colours are kept as ``red``, ``green`` and ``blue`` fields in
[0, 1]; normals are not kept.

**Wrench CSV** (``wrench.csv``), primary "long" form, one sample a line::

    t_ns,sensor,fx,fy,fz,tx,ty,tz[,frame]
    1699999999000000000,a,0.1,0.0,-2.5,0.0,0.01,0.0

``stamp_s`` may replace ``t_ns``. ``sensor`` names the sensor (``a``/``b`` for the two
grippers); ``frame`` optionally gives the frame of its samples (one per sensor). Forces are
in N, torques in N m. The "wide" form has one line per time and six columns per sensor,
prefixed ``<sensor>_`` (or ``<sensor>.``); six columns without a prefix are sensor ``a``::

    t_ns,a_fx,a_fy,a_fz,a_tx,a_ty,a_tz,b_fx,b_fy,b_fz,b_tx,b_ty,b_tz

In the wide form a sensor's six cells may all be empty on a line where it has no sample.
Each sensor's times must increase strictly, in file order; NaN or inf is an error.

**Transforms** (``tf.csv``), one sample a line, translation [m] and unit quaternion::

    t_ns,parent,child,x,y,z,qx,qy,qz,qw

``stamp_s`` may replace ``t_ns``. Each (parent, child) pair's times must increase strictly.
Quaternions within 1 % of unit length are normalised; others are errors.

All CSVs: a header line, UTF-8, blank lines and lines starting with ``#`` skipped, at most
:data:`~edopipe.ingest.manifest.MAX_CSV_LINE` characters a line; extra columns are ignored
and listed in the report's notes. Parse errors name the file and line.

**folder.toml** (optional, read with ``tomllib``; every key optional)::

    clouds = "clouds"              # folder of the cloud files, relative; default "."
    cloud_index = "clouds.csv"     # default: clouds.csv when present
    cloud_frame = "camera"         # frame_id of the clouds; default "camera"
    filename_unit = "auto"         # auto, ns, us, ms or s; see above
    wrench = "wrench.csv"          # default wrench.csv
    tf = "tf.csv"                  # default: tf.csv when present
    sensors = { left = "a", right = "b" }        # CSV sensor name -> sensor id
    wrench_frames = { a = "ft_a", b = "ft_b" }   # sensor id -> frame; default "ft_<id>"

Paths must stay inside the recording folder. ``IngestOptions.wrench_topics`` maps CSV sensor
names to sensor ids too, and wins over ``sensors``.

**Bounds.** Before open3d sees a file, its header is parsed: a PLY's ``element vertex N`` or
a PCD's ``POINTS`` must fit in the file's size and ``12 N`` bytes in
``IngestOptions.limits.max_message_bytes``. An ascii body must start with its ``N`` points,
one a line, all numbers, so that a truncated or garbled file is an error rather than a cloud
of garbage (open3d reads on past a bad value).
"""

from __future__ import annotations

import decimal
import itertools
import re
import tomllib
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.errors import ConfigError, InputError, UnsafeNameError
from edopipe.ingest.base import (
    ConvertReport,
    IngestOptions,
    Sink,
    SourceKind,
    check_finite,
    check_times,
)
from edopipe.ingest.manifest import iter_csv
from edopipe.io.mcapfile import Limits
from edopipe.records import PointCloud, TransformSeries, WrenchSeries, check_name

CLOUD_SUFFIXES = (".ply", ".pcd")
LAYOUT_FILE = "folder.toml"
MAX_LAYOUT_BYTES = 1 << 20
"""Largest ``folder.toml`` read [bytes]."""
MAX_HEADER_BYTES = 1 << 16
"""Longest PLY or PCD header read [bytes]."""

_INT64_MAX = (1 << 63) - 1
_UNITS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}
_STEM_STAMP = re.compile(r"^(?:.*?[^0-9.])?(?P<int>[0-9]{1,20})(?:\.(?P<frac>[0-9]{1,30}))?$")
_STAMP_S = re.compile(r"^[0-9]{1,20}(?:\.[0-9]{0,30})?(?:[eE][+-]?[0-9]{1,3})?$")
_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
_WIDE = re.compile(r"^(?P<sensor>.+?)[_.](?P<axis>[ft][xyz])$")
_TF_COLUMNS = ("parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw")
_LAYOUT_KEYS = (
    "clouds",
    "cloud_index",
    "cloud_frame",
    "filename_unit",
    "wrench",
    "tf",
    "sensors",
    "wrench_frames",
)
_PLY_TYPES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


# --- time stamps -------------------------------------------------------------------------


def _scaled(value: decimal.Decimal, unit_ns: int, text: str, where: str) -> int:
    """``value`` in units of ``unit_ns`` nanoseconds, rounded to the nearest ns and bounded."""
    if not value.is_finite() or value < 0:
        raise InputError(f"{where}: the time {text!r} is not a non-negative number.")
    with decimal.localcontext() as ctx:
        ctx.prec = 80
        ns = int((value * unit_ns).to_integral_value(decimal.ROUND_HALF_EVEN))
    if ns > _INT64_MAX:
        raise InputError(
            f"{where}: the time {text!r} is beyond the year 2262 in nanoseconds; check its unit."
        )
    return ns


def parse_t_ns(text: str, where: str) -> int:
    """Parse a ``t_ns`` cell: a non-negative integer number of nanoseconds."""
    if not text.isascii() or not text.isdigit() or len(text) > 19:
        raise InputError(
            f"{where}: t_ns {text!r} is not a non-negative integer of nanoseconds; use a "
            "stamp_s column for decimal seconds."
        )
    value = int(text)
    if value > _INT64_MAX:
        raise InputError(f"{where}: t_ns {text!r} does not fit in 64 bits.")
    return value


def parse_stamp_s(text: str, where: str) -> int:
    """Parse a ``stamp_s`` cell (decimal seconds) into nanoseconds, rounding to the nearest."""
    if not _STAMP_S.match(text):
        raise InputError(
            f"{where}: stamp_s {text!r} is not a non-negative decimal number of seconds."
        )
    return _scaled(decimal.Decimal(text), 1_000_000_000, text, where)


def parse_filename_stamp(name: str, unit: str = "auto") -> int | None:
    """The time [ns] a cloud file's name ends with, or None when its name holds no number."""
    stem = name
    for suffix in CLOUD_SUFFIXES:
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    match = _STEM_STAMP.match(stem)
    if not match:
        return None
    text = match.group("int") + ("." + match.group("frac") if match.group("frac") else "")
    if unit == "auto":
        unit = "s" if match.group("frac") else "ns"
    if unit not in _UNITS:
        raise ConfigError(f"The file-name unit {unit!r} is not one of auto, ns, us, ms or s.")
    return _scaled(decimal.Decimal(text), _UNITS[unit], text, f"cloud file {name}")


def _time_column(header: Sequence[str], path: Path, line: int) -> tuple[int, str]:
    """Index and name of the one time column (``t_ns`` or ``stamp_s``) of a CSV header."""
    found = [c for c in ("t_ns", "stamp_s") if c in header]
    if len(found) != 1:
        raise InputError(
            f"{path}, line {line}: the header needs exactly one time column, t_ns (integer "
            f"nanoseconds) or stamp_s (decimal seconds); it has {', '.join(found) or 'none'}."
        )
    return header.index(found[0]), found[0]


def _parse_time(column: str, text: str, where: str) -> int:
    return parse_t_ns(text, where) if column == "t_ns" else parse_stamp_s(text, where)


def _float(text: str, column: str, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{where}: {column} {text!r} is not a number.") from None


def _name(value: str, what: str, where: str) -> str:
    try:
        return check_name(value, what)
    except UnsafeNameError as err:
        raise UnsafeNameError(f"{where}: {err}") from err


# --- folder.toml -------------------------------------------------------------------------


@dataclass(frozen=True)
class FolderLayout:
    """Where the parts of a cloud folder are and what their frames are (from ``folder.toml``)."""

    clouds: str = "."
    cloud_index: str | None = None  # None: clouds.csv when present
    cloud_frame: str = "camera"
    filename_unit: str = "auto"
    wrench: str = "wrench.csv"
    tf: str | None = None  # None: tf.csv when present
    sensors: Mapping[str, str] = field(default_factory=dict)  # CSV sensor name -> sensor id
    wrench_frames: Mapping[str, str] = field(default_factory=dict)  # sensor id -> frame


def read_layout(folder: Path) -> FolderLayout:
    """Read ``folder.toml`` of a cloud folder, or the default layout when it has none."""
    path = folder / LAYOUT_FILE
    if not path.is_file():
        return FolderLayout()
    if path.stat().st_size > MAX_LAYOUT_BYTES:
        raise ConfigError(f"{path} is larger than {MAX_LAYOUT_BYTES} bytes; it is not a layout.")
    try:
        with path.open("rb") as f:
            doc = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path} is not valid TOML ({err}); fix it.") from err
    unknown = sorted(set(doc) - set(_LAYOUT_KEYS))
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {', '.join(map(repr, unknown))}; the allowed keys are "
            f"{', '.join(_LAYOUT_KEYS)}."
        )
    for key in ("clouds", "cloud_index", "cloud_frame", "filename_unit", "wrench", "tf"):
        if key in doc and not isinstance(doc[key], str):
            raise ConfigError(f"{path}: {key} must be a text, not {doc[key]!r}.")
    tables: dict[str, dict[str, str]] = {}
    for key, what in (("sensors", "sensor id"), ("wrench_frames", "frame name")):
        table = doc.get(key, {})
        if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
            raise ConfigError(f"{path}: {key} must be a table of texts, e.g. {{ a = 'ft_a' }}.")
        tables[key] = {k: _name(v, what, str(path)) for k, v in table.items()}
    unit = doc.get("filename_unit", "auto")
    if unit != "auto" and unit not in _UNITS:
        raise ConfigError(f"{path}: filename_unit {unit!r} is not one of auto, ns, us, ms or s.")
    return FolderLayout(
        clouds=doc.get("clouds", "."),
        cloud_index=doc.get("cloud_index"),
        cloud_frame=_name(doc.get("cloud_frame", "camera"), "frame name", str(path)),
        filename_unit=unit,
        wrench=doc.get("wrench", "wrench.csv"),
        tf=doc.get("tf"),
        sensors=tables["sensors"],
        wrench_frames=tables["wrench_frames"],
    )


def _inside(root: Path, rel: str, what: str) -> Path:
    """``root / rel``, refusing absolute paths and paths that leave ``root``."""
    if not rel or Path(rel).is_absolute():
        raise ConfigError(f"{root}: the {what} {rel!r} must be a path relative to the folder.")
    path = root / rel
    if not path.resolve().is_relative_to(root.resolve()):
        raise UnsafeNameError(
            f"{root}: the {what} {rel!r} points outside the recording folder; keep every part "
            "of a recording inside its folder."
        )
    return path


def is_cloud_folder(path: Path) -> bool:
    """Whether ``path`` looks like a cloud folder: a folder.toml, or a wrench.csv beside clouds."""
    path = Path(path)
    if not path.is_dir():
        return False
    if (path / LAYOUT_FILE).is_file():
        return True
    return (path / "wrench.csv").is_file() and any(
        p.suffix.lower() in CLOUD_SUFFIXES for p in path.iterdir()
    )


# --- cloud files: header checks and reading ------------------------------------------------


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


def _empty(path: Path, t_ns: int) -> InputError:
    return InputError(
        f"{path} (t = {t_ns} ns) is an empty cloud: its header declares 0 points. Remove the "
        "file or fix the recording."
    )


def read_cloud(path: Path, t_ns: int, frame_id: str, limits: Limits) -> tuple[PointCloud, int]:
    """Read one PLY/PCD file with open3d; returns the cloud and how many points were dropped."""
    import open3d as o3d  # deferred: importing open3d takes a second

    header = check_cloud_file(path, limits)
    if header.points == 0:
        raise _empty(path, t_ns)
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


# --- the cloud list ------------------------------------------------------------------------


def _cloud_index(index: Path, clouds: Path) -> list[tuple[int, Path]]:
    rows = iter_csv(index, "cloud index", InputError)
    line, header = next(rows)
    if "file" not in header:
        raise InputError(f"{index}, line {line}: the header needs a 'file' column.")
    col_file = header.index("file")
    col_t, t_name = _time_column(header, index, line)
    out: list[tuple[int, Path]] = []
    last_line = 0
    for line, cells in rows:
        where = f"{index}, line {line}"
        name = cells[col_file]
        path = _inside(clouds, name, "cloud file")
        if path.suffix.lower() not in CLOUD_SUFFIXES or not path.is_file():
            raise InputError(f"{where}: {name!r} is not a .ply or .pcd file of {clouds}.")
        t = _parse_time(t_name, cells[col_t], where)
        if out and t <= out[-1][0]:
            kind = "the same as" if t == out[-1][0] else "before"
            raise InputError(
                f"{where}: cloud {name} at t = {t} ns is {kind} line {last_line}'s "
                f"{out[-1][1].name} at {out[-1][0]} ns; cloud times must increase strictly."
            )
        out.append((t, path))
        last_line = line
    return out


def _cloud_files(clouds: Path, unit: str) -> list[tuple[int, Path]]:
    found: list[tuple[int, Path]] = []
    for path in clouds.iterdir():
        if path.name.startswith(".") or path.suffix.lower() not in CLOUD_SUFFIXES:
            continue
        if not path.is_file():
            continue
        t = parse_filename_stamp(path.name, unit)
        if t is None:
            raise InputError(
                f"{path}: the file name holds no time stamp. Name clouds like "
                "cloud_000123456789.ply (integer ns) or 1699999999.123456.pcd (seconds), or "
                "list them with their times in a clouds.csv (columns file,t_ns)."
            )
        found.append((t, path))
    found.sort(key=lambda item: (item[0], item[1].name))
    for (t0, p0), (t1, p1) in itertools.pairwise(found):
        if t0 == t1:
            raise InputError(
                f"{clouds}: the clouds {p0.name} and {p1.name} have the same time t = {t0} ns; "
                "timestamps must not repeat. Remove one, or give the times in a clouds.csv."
            )
    return found


def list_clouds(source: Path, layout: FolderLayout) -> tuple[list[tuple[int, Path]], Path]:
    """The (t_ns, path) of every cloud of a folder in time order, and what gave their times."""
    clouds = _inside(source, layout.clouds, "clouds folder")
    if not clouds.is_dir():
        raise InputError(f"{source}: the clouds folder {layout.clouds!r} does not exist.")
    index = _inside(source, layout.cloud_index or "clouds.csv", "cloud index")
    if layout.cloud_index is not None and not index.is_file():
        raise InputError(f"{source}: the cloud index {layout.cloud_index!r} does not exist.")
    items = (
        _cloud_index(index, clouds)
        if index.is_file()
        else _cloud_files(clouds, layout.filename_unit)
    )
    if not items:
        raise InputError(
            f"{source}: no .ply or .pcd clouds found in {clouds}; a cloud folder needs at "
            "least one."
        )
    return items, index if index.is_file() else clouds


# --- wrench and transforms CSVs ------------------------------------------------------------


@dataclass
class _Samples:
    line: int  # first line
    frame: str | None = None
    t: list[int] = field(default_factory=list)
    values: list[list[float]] = field(default_factory=list)


def _wrench_columns(
    header: list[str], path: Path, line: int
) -> tuple[dict[str, list[int]], set[int], int | None]:
    """Wide form: sensor -> the six column indices, the used columns, and the sensor column."""
    if "sensor" in header:
        missing = [a for a in _AXES if a not in header]
        if missing:
            raise InputError(
                f"{path}, line {line}: the long-form wrench header lacks {', '.join(missing)}; "
                "it needs t_ns (or stamp_s), sensor, fx, fy, fz, tx, ty, tz."
            )
        cols = {"": [header.index(a) for a in _AXES]}
        used = {*cols[""], header.index("sensor")}
        if "frame" in header:
            used.add(header.index("frame"))
        return cols, used, header.index("sensor")
    by_sensor: dict[str, dict[str, int]] = {}
    for i, name in enumerate(header):
        if name in _AXES:
            by_sensor.setdefault("a", {})[name] = i
        elif m := _WIDE.match(name):
            by_sensor.setdefault(m.group("sensor"), {})[m.group("axis")] = i
    if not by_sensor:
        raise InputError(
            f"{path}, line {line}: no wrench columns found. Use t_ns,sensor,fx,fy,fz,tx,ty,tz "
            "(one sample a line) or t_ns,a_fx,...,a_tz,b_fx,...,b_tz (one time a line)."
        )
    cols = {}
    for sensor, axes in sorted(by_sensor.items()):
        missing = [a for a in _AXES if a not in axes]
        if missing:
            raise InputError(
                f"{path}, line {line}: sensor {sensor!r} lacks the column(s) "
                f"{', '.join(f'{sensor}_{a}' for a in missing)}."
            )
        cols[sensor] = [axes[a] for a in _AXES]
    return cols, {i for c in cols.values() for i in c}, None


def read_wrench_csv(
    path: Path, layout: FolderLayout, options: IngestOptions, notes: list[str] | None = None
) -> list[WrenchSeries]:
    """Read a wrench CSV (long or wide form) into one WrenchSeries per sensor."""
    rows = iter_csv(path, "wrench CSV", InputError)
    line, header = next(rows)
    col_t, t_name = _time_column(header, path, line)
    cols, used, col_sensor = _wrench_columns(header, path, line)
    col_frame = header.index("frame") if col_sensor is not None and "frame" in header else None
    extra = [c for i, c in enumerate(header) if i not in used and i != col_t]
    if extra and notes is not None:
        notes.append(f"{path.name}: ignored column(s) {', '.join(extra)}")
    samples: dict[str, _Samples] = {}
    for line, cells in rows:
        where = f"{path}, line {line}"
        t = _parse_time(t_name, cells[col_t], where)
        if col_sensor is not None:
            sensor = cells[col_sensor]
            if not sensor:
                raise InputError(f"{where}: the sensor cell is empty; name the sensor (a or b).")
            todo = [(sensor, cols[""])]
        else:
            todo = list(cols.items())
        for sensor, idx in todo:
            texts = [cells[i] for i in idx]
            if col_sensor is None and not any(texts):
                continue  # wide form: this sensor has no sample at this time
            s = samples.get(sensor)
            if s is None:
                s = samples[sensor] = _Samples(line)
            if col_frame is not None and cells[col_frame]:
                frame = cells[col_frame]
                if s.frame not in (None, frame):
                    raise InputError(
                        f"{where}: sensor {sensor!r} changes frame from {s.frame!r} to "
                        f"{frame!r}; one sensor has one frame."
                    )
                s.frame = frame
            s.t.append(t)
            s.values.append([_float(x, header[i], where) for x, i in zip(texts, idx, strict=True)])
    if not samples:
        raise InputError(f"{path} holds no wrench samples; a cloud folder needs them.")
    names = {**layout.sensors, **options.wrench_topics}
    out: list[WrenchSeries] = []
    seen: dict[str, str] = {}
    for raw, s in sorted(samples.items()):
        where = f"{path} (sensor {raw!r}, from line {s.line})"
        sensor_id = _name(names.get(raw, raw), "sensor id", where)
        if sensor_id in seen:
            raise InputError(
                f"{path}: sensors {seen[sensor_id]!r} and {raw!r} both map to sensor id "
                f"{sensor_id!r}; give each its own."
            )
        seen[sensor_id] = raw
        frame = s.frame or layout.wrench_frames.get(sensor_id) or f"ft_{sensor_id}"
        frame = _name(frame, "frame name", where)
        t_ns = np.array(s.t, np.int64)
        values = np.array(s.values, np.float64).reshape(-1, 6)
        check_finite(values, t_ns, where)
        check_times(t_ns, where)
        out.append(WrenchSeries(sensor_id, frame, t_ns, values[:, :3], values[:, 3:]))
    return out


def read_tf_csv(path: Path, notes: list[str] | None = None) -> list[TransformSeries]:
    """Read a transforms CSV into one TransformSeries per (parent, child) pair."""
    rows = iter_csv(path, "transforms CSV", InputError)
    line, header = next(rows)
    col_t, t_name = _time_column(header, path, line)
    missing = [c for c in _TF_COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"{path}, line {line}: the header lacks {', '.join(missing)}; it needs t_ns (or "
            "stamp_s), parent, child, x, y, z, qx, qy, qz, qw."
        )
    idx = [header.index(c) for c in _TF_COLUMNS]
    extra = [c for i, c in enumerate(header) if i not in idx and i != col_t]
    if extra and notes is not None:
        notes.append(f"{path.name}: ignored column(s) {', '.join(extra)}")
    pairs: dict[tuple[str, str], _Samples] = {}
    for line, cells in rows:
        where = f"{path}, line {line}"
        t = _parse_time(t_name, cells[col_t], where)
        parent = _name(cells[idx[0]], "frame name", where)
        child = _name(cells[idx[1]], "frame name", where)
        vals = [_float(cells[i], c, where) for i, c in zip(idx[2:], _TF_COLUMNS[2:], strict=True)]
        arr = np.array(vals)
        if not np.isfinite(arr).all():
            raise InputError(
                f"{where}: the transform {parent} -> {child} at t = {t} ns holds NaN or inf."
            )
        norm = float(np.linalg.norm(arr[3:]))
        if abs(norm - 1.0) > 0.01:
            raise InputError(
                f"{where}: the quaternion of {parent} -> {child} at t = {t} ns has length "
                f"{norm:.4g}, not 1; check the column order qx, qy, qz, qw."
            )
        s = pairs.setdefault((parent, child), _Samples(line))
        s.t.append(t)
        s.values.append([*vals[:3], *(arr[3:] / norm).tolist()])
    out = []
    for (parent, child), s in sorted(pairs.items()):
        t_ns = np.array(s.t, np.int64)
        check_times(t_ns, f"{path} (transform {parent} -> {child})")
        v = np.array(s.values, np.float64)
        out.append(TransformSeries(parent, child, t_ns, v[:, :3], v[:, 3:]))
    return out


# --- the converter -------------------------------------------------------------------------


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix() or "."
    except ValueError:
        return path.name


def convert_folder(source: Path, sink: Sink, options: IngestOptions) -> ConvertReport:
    """Read a folder of PLY/PCD clouds plus wrench.csv (and tf.csv) into ``sink``."""
    source = Path(source)
    if not source.is_dir():
        raise InputError(f"{source} is not a folder; a cloud folder holds .ply/.pcd files.")
    layout = read_layout(source)
    report = ConvertReport(kind=SourceKind.CLOUD_FOLDER)
    clouds, timing = list_clouds(source, layout)
    for t, path in clouds:  # fail fast, before the slow reads
        if check_cloud_file(path, options.limits).points == 0:
            raise _empty(path, t)
    report.topics["cloud"] = _rel(timing, source)

    wrench_path = _inside(source, layout.wrench, "wrench CSV")
    if not wrench_path.is_file():
        raise InputError(
            f"{source}: the wrench CSV {layout.wrench!r} does not exist; a cloud folder needs "
            "one (see edopipe.ingest.folder for its columns), or name it in folder.toml."
        )
    wrenches = read_wrench_csv(wrench_path, layout, options, report.notes)
    tf_path = _inside(source, layout.tf or "tf.csv", "transforms CSV")
    if layout.tf is not None and not tf_path.is_file():
        raise InputError(f"{source}: the transforms CSV {layout.tf!r} does not exist.")
    transforms = read_tf_csv(tf_path, report.notes) if tf_path.is_file() else []
    if transforms and options.world_frame is not None:
        parents = sorted({s.parent for s in transforms})
        if options.world_frame not in parents:
            raise InputError(
                f"{tf_path}: no transform has the world frame {options.world_frame!r} as "
                f"parent; the parents are {', '.join(parents)}. Fix the world frame option."
            )

    for series in wrenches:
        sink.add_wrench(series)
        report.topics[f"wrench/{series.sensor_id}"] = _rel(wrench_path, source)
        report.messages += len(series)
    if transforms:
        sink.add_transforms(transforms)
        report.topics["tf"] = _rel(tf_path, source)
        report.messages += sum(len(s) for s in transforms)
    for t, path in clouds:
        cloud, dropped = read_cloud(path, t, layout.cloud_frame, options.limits)
        sink.add_cloud(cloud)
        report.clouds += 1
        report.messages += 1
        report.dropped_points += dropped
    return report
