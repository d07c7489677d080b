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

Paths must stay inside the recording folder, symlinks followed: a part, or a cloud file, that
is a link to a file outside it is refused, and a symlink loop is an error naming the link.
``IngestOptions.wrench_topics`` maps CSV sensor names to sensor ids too, and wins over
``sensors``.

**Bounds.** Before open3d sees a file, its header is parsed and bounded
(:mod:`edopipe.ingest.clouds`): a PLY's ``element vertex N`` or a PCD's ``POINTS`` (which
must equal its ``WIDTH`` x ``HEIGHT``) must fit in the file's size, and the memory that
reading the cloud takes (88 bytes a point for x, y, z: open3d's doubles, which may double
while they grow, and the float32 copies) must fit in ``IngestOptions.limits.max_message_bytes``,
so that neither a lying header nor a sparse file can make one cloud take more. An ascii body
must start with its ``N`` points, one a line, all numbers, so that a truncated or garbled file
is an error rather than a cloud of garbage (open3d reads on past a bad value).
"""

from __future__ import annotations

import decimal
import itertools
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edopipe.core.records import TransformSeries, WrenchSeries
from edopipe.errors import ConfigError, InputError, UnsafeNameError
from edopipe.ingest.base import (
    ConvertReport,
    IngestOptions,
    Sink,
    SourceKind,
    check_finite,
    check_times,
)
from edopipe.ingest.clouds import (
    check_cloud_file,
    empty_cloud,
    read_cloud,
)
from edopipe.ingest.manifest import check_name, iter_csv

CLOUD_SUFFIXES = (".ply", ".pcd")
LAYOUT_FILE = "folder.toml"
MAX_LAYOUT_BYTES = 1 << 20
"""Largest ``folder.toml`` read [bytes]."""

_INT64_MAX = (1 << 63) - 1
_UNITS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}
_STEM_STAMP = re.compile(r"(?:.*?[^0-9.])?(?P<int>[0-9]{1,20})(?:\.(?P<frac>[0-9]{1,30}))?")
_STAMP_S = re.compile(r"[0-9]{1,20}(?:\.[0-9]{0,30})?(?:[eE][+-]?[0-9]{1,3})?")
_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
_WIDE = re.compile(r"(?P<sensor>.+?)[_.](?P<axis>[ft][xyz])")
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
    if not _STAMP_S.fullmatch(text):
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
    match = _STEM_STAMP.fullmatch(stem)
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
    _contained(path, folder, "layout file")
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


def _resolved(path: Path, what: str) -> Path:
    """``path`` with every symlink followed; an InputError for a loop or an unreadable link."""
    try:
        return path.resolve(strict=False)
    except (OSError, RuntimeError) as err:  # Python 3.11 raises RuntimeError for a loop
        raise InputError(
            f"{path}: the {what} cannot be resolved ({err}); it is a symlink loop or an "
            "unreadable link. Replace it with the real file or folder."
        ) from None


def _inside(root: Path, rel: str, what: str) -> Path:
    """``root / rel``, refusing absolute paths and paths (or symlinks) that leave ``root``."""
    if not rel or Path(rel).is_absolute():
        raise ConfigError(f"{root}: the {what} {rel!r} must be a path relative to the folder.")
    path = root / rel
    if not _resolved(path, what).is_relative_to(_resolved(root, "recording folder")):
        raise UnsafeNameError(
            f"{root}: the {what} {rel!r} points outside the recording folder (a '..' or a "
            "symlink); keep every part of a recording inside its folder."
        )
    return path


def _contained(path: Path, root: Path, what: str) -> Path:
    """``path`` when it (a symlink followed) lies inside ``root``; else UnsafeNameError."""
    target = _resolved(path, what)
    if not target.is_relative_to(_resolved(root, "recording folder")):
        raise UnsafeNameError(
            f"{path}: the {what} is a symlink to {target}, outside the recording folder {root}; "
            "copy the file into the folder instead of linking to it."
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


# --- the cloud list ------------------------------------------------------------------------


def _cloud_index(index: Path, clouds: Path, root: Path) -> list[tuple[int, Path]]:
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
        path = _contained(_inside(clouds, name, "cloud file"), root, "cloud file")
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


def _cloud_files(clouds: Path, unit: str, root: Path) -> list[tuple[int, Path]]:
    found: list[tuple[int, Path]] = []
    for path in clouds.iterdir():
        if path.name.startswith(".") or path.suffix.lower() not in CLOUD_SUFFIXES:
            continue
        _contained(path, root, "cloud file")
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
        _cloud_index(index, clouds, source)
        if index.is_file()
        else _cloud_files(clouds, layout.filename_unit, source)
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
        elif m := _WIDE.fullmatch(name):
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
            raise empty_cloud(path, t)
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
