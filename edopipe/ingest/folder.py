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
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from edopipe.errors import ConfigError, InputError, UnsafeNameError
from edopipe.ingest.base import (
    ConvertReport,
    IngestOptions,
    Sink,
    SourceKind,
)
from edopipe.ingest.clouds import (
    check_cloud_file,
    empty_cloud,
    read_cloud,
)
from edopipe.ingest.csvfiles import (
    TIME_UNITS,
    checked_name,
    parse_time,
    read_tf_csv,
    read_wrench_csv,
    scaled_ns,
    time_column,
)
from edopipe.ingest.manifest import iter_csv

CLOUD_SUFFIXES = (".ply", ".pcd")
LAYOUT_FILE = "folder.toml"
MAX_LAYOUT_BYTES = 1 << 20
"""Largest ``folder.toml`` read [bytes]."""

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
        tables[key] = {k: checked_name(v, what, str(path)) for k, v in table.items()}
    unit = doc.get("filename_unit", "auto")
    if unit != "auto" and unit not in TIME_UNITS:
        raise ConfigError(f"{path}: filename_unit {unit!r} is not one of auto, ns, us, ms or s.")
    return FolderLayout(
        clouds=doc.get("clouds", "."),
        cloud_index=doc.get("cloud_index"),
        cloud_frame=checked_name(doc.get("cloud_frame", "camera"), "frame name", str(path)),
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


_STEM_STAMP = re.compile(r"(?:.*?[^0-9.])?(?P<int>[0-9]{1,20})(?:\.(?P<frac>[0-9]{1,30}))?")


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
    if unit not in TIME_UNITS:
        raise ConfigError(f"The file-name unit {unit!r} is not one of auto, ns, us, ms or s.")
    return scaled_ns(decimal.Decimal(text), TIME_UNITS[unit], text, f"cloud file {name}")


def _cloud_index(index: Path, clouds: Path, root: Path) -> list[tuple[int, Path]]:
    rows = iter_csv(index, "cloud index", InputError)
    line, header = next(rows)
    if "file" not in header:
        raise InputError(f"{index}, line {line}: the header needs a 'file' column.")
    col_file = header.index("file")
    col_t, t_name = time_column(header, index, line)
    out: list[tuple[int, Path]] = []
    last_line = 0
    for line, cells in rows:
        where = f"{index}, line {line}"
        name = cells[col_file]
        path = _contained(_inside(clouds, name, "cloud file"), root, "cloud file")
        if path.suffix.lower() not in CLOUD_SUFFIXES or not path.is_file():
            raise InputError(f"{where}: {name!r} is not a .ply or .pcd file of {clouds}.")
        t = parse_time(t_name, cells[col_t], where)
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
    wrenches = read_wrench_csv(
        wrench_path,
        options,
        sensors=layout.sensors,
        frames=layout.wrench_frames,
        notes=report.notes,
    )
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
