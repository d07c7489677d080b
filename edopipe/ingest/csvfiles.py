"""The tables of a cloud folder (:mod:`edopipe.ingest.folder`): the wrench CSV (long or wide
form) and the transforms CSV, and the time stamps their rows carry (integer nanoseconds, or
decimal seconds parsed exactly)."""

from __future__ import annotations

import decimal
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edopipe.core.series import TransformSeries, WrenchSeries
from edopipe.errors import InputError, UnsafeNameError
from edopipe.ingest.base import (
    IngestOptions,
    check_finite,
    check_times,
)
from edopipe.ingest.manifest import check_name, iter_csv

_INT64_MAX = (1 << 63) - 1


TIME_UNITS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}


_STAMP_S = re.compile(r"[0-9]{1,20}(?:\.[0-9]{0,30})?(?:[eE][+-]?[0-9]{1,3})?")


_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


_WIDE = re.compile(r"(?P<sensor>.+?)[_.](?P<axis>[ft][xyz])")


_TF_COLUMNS = ("parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw")


def scaled_ns(value: decimal.Decimal, unit_ns: int, text: str, where: str) -> int:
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
    return scaled_ns(decimal.Decimal(text), 1_000_000_000, text, where)


def time_column(header: Sequence[str], path: Path, line: int) -> tuple[int, str]:
    """Index and name of the one time column (``t_ns`` or ``stamp_s``) of a CSV header."""
    found = [c for c in ("t_ns", "stamp_s") if c in header]
    if len(found) != 1:
        raise InputError(
            f"{path}, line {line}: the header needs exactly one time column, t_ns (integer "
            f"nanoseconds) or stamp_s (decimal seconds); it has {', '.join(found) or 'none'}."
        )
    return header.index(found[0]), found[0]


def parse_time(column: str, text: str, where: str) -> int:
    return parse_t_ns(text, where) if column == "t_ns" else parse_stamp_s(text, where)


def _float(text: str, column: str, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{where}: {column} {text!r} is not a number.") from None


def checked_name(value: str, what: str, where: str) -> str:
    try:
        return check_name(value, what)
    except UnsafeNameError as err:
        raise UnsafeNameError(f"{where}: {err}") from err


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
    path: Path,
    options: IngestOptions,
    *,
    sensors: Mapping[str, str] | None = None,
    frames: Mapping[str, str] | None = None,
    notes: list[str] | None = None,
) -> list[WrenchSeries]:
    """Read a wrench CSV (long or wide form) into one WrenchSeries per sensor."""
    rows = iter_csv(path, "wrench CSV", InputError)
    line, header = next(rows)
    col_t, t_name = time_column(header, path, line)
    cols, used, col_sensor = _wrench_columns(header, path, line)
    col_frame = header.index("frame") if col_sensor is not None and "frame" in header else None
    extra = [c for i, c in enumerate(header) if i not in used and i != col_t]
    if extra and notes is not None:
        notes.append(f"{path.name}: ignored column(s) {', '.join(extra)}")
    samples: dict[str, _Samples] = {}
    for line, cells in rows:
        where = f"{path}, line {line}"
        t = parse_time(t_name, cells[col_t], where)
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
    names = {**(sensors or {}), **options.wrench_topics}
    out: list[WrenchSeries] = []
    seen: dict[str, str] = {}
    for raw, s in sorted(samples.items()):
        where = f"{path} (sensor {raw!r}, from line {s.line})"
        sensor_id = checked_name(names.get(raw, raw), "sensor id", where)
        if sensor_id in seen:
            raise InputError(
                f"{path}: sensors {seen[sensor_id]!r} and {raw!r} both map to sensor id "
                f"{sensor_id!r}; give each its own."
            )
        seen[sensor_id] = raw
        frame = s.frame or (frames or {}).get(sensor_id) or f"ft_{sensor_id}"
        frame = checked_name(frame, "frame name", where)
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
    col_t, t_name = time_column(header, path, line)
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
        t = parse_time(t_name, cells[col_t], where)
        parent = checked_name(cells[idx[0]], "frame name", where)
        child = checked_name(cells[idx[1]], "frame name", where)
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
