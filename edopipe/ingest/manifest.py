"""Sidecar manifests: the sample id, environment and properties of each recording.

A manifest sits next to the recordings it describes and maps each one to a
:class:`~edopipe.ingest.base.SampleInfo`. A recording is named by its path relative to the
manifest's folder, written with ``/`` (``runs/run_001``, ``day2/cloth.bag``), or by its bare
name (``run_001``), which matches a recording of that name wherever it lies. Absolute paths
and ``..`` are refused. Two formats are read, chosen by the file's suffix.

TOML (``.toml``, parsed with the standard library's safe ``tomllib``)::

    [defaults]                      # optional; applies to every entry, an entry wins
    environment = "bandage"         # pull, lift or bandage
    sensor = { jaw_width = 0.02, jaw_axis = "y", world_frame = "base_link" }

    [[recording]]
    recording = "runs/run_001"      # required: path relative to this file, or a bare name
    sample_id = "cotton-01"         # required: letters, digits, '.', '_', '-'; no '/' or '..'
    environment = "pull"            # required here or in [defaults]
    physical = { elastic_stiffness = 12.5, bending = 0.1, mass = 0.031 }   # finite numbers
    textile = { material = "cotton", weave = "plain" }                     # free-form text
    action = { from = "tf", measure = "separation" }   # the pull: gripper separation [m]

    [[recording]]
    recording = "run_002"
    sample_id = "cotton-02"
    environment = "bandage"
    action = { topic = "/bandage/force_cmd", field = "data", unit = "N" }
    [recording.physical]
    mass = 0.029

CSV (``.csv``, parsed with the ``csv`` module; a header line, then one recording a line)::

    recording,sample_id,environment,physical.mass,textile.material,sensor.jaw_width
    runs/run_001,cotton-01,pull,0.031,cotton,0.02
    run_002,cotton-02,lift,,cotton,0.02

``recording``, ``sample_id`` and ``environment`` are required columns; every other column is
``physical.<name>``, ``textile.<name>``, ``sensor.<name>`` or ``action.<key>``. An empty cell
leaves that value out. Blank lines and lines starting with ``#`` are skipped; a line may hold at
most :data:`MAX_CSV_LINE` characters.

Both formats share the rules:

- ``physical`` values are finite numbers (SI units, e.g. stiffness [N/m], mass [kg]);
- ``textile`` values are free-form descriptors, kept as text;
- ``sensor`` keys are the ones in :data:`SENSOR_KEYS`: ``jaw_width`` (a length > 0 [m]);
  ``jaw_axis`` (the jaws' direction in the world frame) and ``jaw_axis_local`` (in the
  gripper's frame), each ``x``, ``-y``... or three numbers (a TOML array, or ``"0 1 0"`` in a
  CSV cell), kept as a unit vector; ``world_frame``, ``cloud_frame``, ``gripper_a_frame``,
  ``gripper_b_frame`` (frame names); ``camera`` and ``ft_sensor`` (model names, free text);
- ``action`` says where the action of the recording comes from (see
  :class:`edopipe.core.rig.ActionSpec`): a command topic, ``{ topic = "/bandage/force_cmd",
  field = "data", unit = "N" }`` (``field`` a dotted path into the message, default ``data``),
  or derived from what was recorded, ``{ from = "tf", measure = "separation" }`` (the change of
  the grippers' distance [m], for the pull), ``{ from = "tf", measure = "height" }`` (their
  rise [m], for lift) or ``{ from = "wrench", sensor = "a", field = "force.z" }`` (a measured
  force [N]); ``unit`` (``N`` or ``m``) defaults to the environment's: bandage N, lift and pull
  m. An entry's ``action`` replaces the one in ``[defaults]`` whole. In a CSV, the columns are
  ``action.topic``, ``action.field``, ``action.from``, ``action.measure``, ``action.sensor`` and
  ``action.unit``;
- property names are 1-64 letters, digits, ``_`` or ``-``, starting with a letter;
- any other key or column is an error naming the file and the line or entry;
- a recording listed twice is an error, and two recordings claiming the same sample id in
  the same environment raise :class:`~edopipe.errors.DuplicateSampleError` naming both;
- an entry that breaks a rule is rejected alone: the other entries are still used, and the
  error (naming the file and the entry or line) is raised when its recording is looked up, so
  that ingest reports that recording as failed and writes the others. Errors of the file as a
  whole (not TOML or CSV, unknown top-level keys or columns) reject the manifest.
"""

from __future__ import annotations

import contextlib
import csv
import re
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path, PurePosixPath
from typing import Any

from edopipe.core.choices import ENVIRONMENTS
from edopipe.core.records import check_name as _records_check_name
from edopipe.core.rig import ActionSpec, SensorConfig, number, text
from edopipe.errors import (
    ConfigError,
    DuplicateSampleError,
    EdopipeError,
    UnsafeNameError,
    did_you_mean,
)
from edopipe.ingest.base import SampleInfo

MAX_MANIFEST_BYTES = 16 << 20
"""Largest manifest file read [bytes]."""

MAX_CSV_LINE = 1 << 16
"""Longest CSV line read, in characters, for manifests and the CSVs of cloud folders."""


_PROPERTY_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_\-]{0,63}")
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._\-]{0,127}")


def check_name(name: str, what: str) -> str:
    """``name`` when it is safe as one path component, else raise UnsafeNameError.

    The whole name must match (``re.fullmatch``): a final newline, which ``$`` lets through,
    is refused like any other character outside letters, digits, '.', '_' and '-'.
    """
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or ".." in name:
        raise UnsafeNameError(
            f"The {what} {name!r} is not allowed: use 1-128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit, with no path separators, no '..' and no "
            "newline."
        )
    return _records_check_name(name, what)


_ENTRY_KEYS = ("recording", "sample_id", "environment", "physical", "textile", "sensor", "action")
_DEFAULT_KEYS = ("environment", "physical", "textile", "sensor", "action")
_GROUPS = ("physical", "textile", "sensor", "action")


class Manifest(dict[str, SampleInfo]):
    """Samples by recording key, remembering the manifest file (and so the folder) they name.

    An entry that does not validate does not reject the others: ``rejected`` maps its
    recording key to the reason (raised again when that recording is looked up), and
    ``problems`` holds the reasons of entries whose recording cannot even be named.
    """

    def __init__(
        self,
        path: Path,
        entries: Mapping[str, SampleInfo],
        rejected: Mapping[str, EdopipeError] | None = None,
        problems: tuple[str, ...] = (),
    ) -> None:
        super().__init__(entries)
        self.path = path
        self.root = path.parent
        self.rejected = dict(rejected or {})
        self.problems = problems


def iter_csv(
    path: Path, what: str, error: type[EdopipeError], *, max_line: int = MAX_CSV_LINE
) -> Iterator[tuple[int, list[str]]]:
    """Yield (line, stripped cells) of a CSV file; the first item is the header."""

    def lines(f: Any) -> Iterator[str]:
        n = 0
        while True:
            raw = f.readline(max_line + 1)
            if not raw:
                return
            n += 1
            if len(raw) > max_line:
                raise error(
                    f"{path}, line {n}: the {what} has a line longer than {max_line} "
                    "characters; this is not a CSV file edopipe reads. Check the file."
                )
            try:
                yield raw.decode("utf-8-sig" if n == 1 else "utf-8")
            except UnicodeDecodeError as err:
                raise error(
                    f"{path}, line {n}: the {what} is not UTF-8 text ({err.reason}); save it "
                    "as UTF-8."
                ) from err

    try:
        f = path.open("rb")
    except OSError as err:
        raise error(f"Cannot open the {what} {path} ({err.strerror}); check the path.") from err
    width = -1
    with f:
        reader = csv.reader(lines(f), strict=True)
        try:
            for cells in reader:
                if not cells or all(not c.strip() for c in cells):
                    continue
                if cells[0].lstrip().startswith("#"):
                    continue
                cells = [c.strip() for c in cells]
                if width < 0:
                    width = len(cells)
                elif len(cells) != width:
                    raise error(
                        f"{path}, line {reader.line_num}: {len(cells)} fields where the header "
                        f"has {width}; fix the {what} so that every line has the header's columns."
                    )
                yield reader.line_num, cells
        except csv.Error as err:
            raise error(
                f"{path}, line {reader.line_num}: the {what} is not valid CSV ({err}); "
                "fix the quoting on that line."
            ) from err
    if width < 0:
        raise error(f"The {what} {path} is empty; it needs a header line and data lines.")


def _fail(where: str, message: str) -> ConfigError:
    return ConfigError(f"{where}: {message}")


def _property_name(name: Any, group: str, where: str) -> str:
    if not isinstance(name, str) or not _PROPERTY_NAME.fullmatch(name):
        raise _fail(
            where,
            f"the {group} name {name!r} is not allowed; use 1-64 letters, digits, '_' or '-', "
            "starting with a letter.",
        )
    return name


def _group_value(group: str, name: str, value: Any, where: str) -> Any:
    what = f"{group}.{name}"
    if group == "physical":
        return number(value, what, where)
    return text(value, what, where)


def _environment(value: Any, where: str) -> str:
    if not isinstance(value, str) or value.strip().lower() not in ENVIRONMENTS:
        raise _fail(
            where,
            f"the environment {value!r} is not one of {', '.join(ENVIRONMENTS)}."
            f"{did_you_mean(value, ENVIRONMENTS)}",
        )
    return value.strip().lower()


def _sample_id(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(where, f"the sample id {value!r} must be a non-empty text.")
    try:
        return check_name(value, "sample id")
    except UnsafeNameError as err:
        raise UnsafeNameError(f"{where}: {err}") from err


def recording_key(value: Any, where: str = "recording") -> str:
    """Normalise a recording name or relative path into a manifest key (``a/b``, no ``..``)."""
    if not isinstance(value, str) or not value.strip():
        raise _fail(where, f"the recording {value!r} must be a non-empty relative path or name.")
    text = value.strip()
    pure = PurePosixPath(text)
    if pure.is_absolute() or "\\" in text or re.match(r"[A-Za-z]:", text):
        raise _fail(
            where,
            f"the recording {text!r} must be a path relative to the manifest's folder, "
            "written with '/', or a bare name.",
        )
    parts = [p for p in pure.parts if p != "."]
    if not parts or ".." in parts:
        raise _fail(
            where,
            f"the recording {text!r} must not use '..'; place the manifest in a folder "
            "above its recordings.",
        )
    return "/".join(parts)


def _merge(defaults: Mapping[str, Any], entry: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(defaults)
    for key, value in entry.items():
        # An entry's action replaces the default one whole: its keys depend on its source.
        if (
            key in ("physical", "textile", "sensor")
            and isinstance(value, Mapping)
            and isinstance(out.get(key), Mapping)
        ):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


def _sample(fields: Mapping[str, Any], where: str) -> tuple[str, SampleInfo]:
    """Validate one recording's merged fields into (key, SampleInfo)."""
    for name in ("recording", "sample_id", "environment"):
        if name not in fields:
            raise _fail(where, f"the {name!r} is missing; every recording needs one.")
    key = recording_key(fields["recording"], where)
    groups: dict[str, dict[str, Any]] = {}
    for group in ("physical", "textile"):
        raw = fields.get(group, {})
        if not isinstance(raw, Mapping):
            raise _fail(where, f"{group} must be a table of name = value, not {raw!r}.")
        groups[group] = {
            _property_name(n, group, where): _group_value(group, n, v, where)
            for n, v in sorted(raw.items())
        }
    info = SampleInfo(
        sample_id=_sample_id(fields["sample_id"], where),
        environment=_environment(fields["environment"], where),
        physical=groups["physical"],
        textile=groups["textile"],
        sensor=SensorConfig.parse(fields.get("sensor", {}), where),
        action=ActionSpec.parse(fields["action"], where) if fields.get("action") else None,
    )
    return key, info


def _check_keys(table: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise _fail(
            where,
            f"unknown key(s) {', '.join(map(repr, unknown))}; the allowed keys are "
            f"{', '.join(allowed)}.",
        )


def _read_toml(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """The entries of a TOML manifest: (where, merged fields); an entry with unknown keys
    carries them under ``_unknown``, for its own error."""
    try:
        with path.open("rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: the manifest is not valid TOML ({err}); fix it.") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: the manifest is not UTF-8 text; save it as UTF-8.") from err
    _check_keys(doc, ("defaults", "recording"), f"{path}, top level")
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise ConfigError(f"{path}: [defaults] must be a table.")
    _check_keys(defaults, _DEFAULT_KEYS, f"{path}, [defaults]")
    entries = doc.get("recording", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise ConfigError(f"{path}: 'recording' must be an array of tables, [[recording]].")
    out = []
    for i, entry in enumerate(entries, 1):
        name = entry.get("recording")
        where = f"{path}, [[recording]] entry {i}" + (f" ({name!r})" if name else "")
        fields = _merge(defaults, entry)
        unknown = sorted(set(entry) - set(_ENTRY_KEYS))
        if unknown:
            fields["_unknown"] = unknown
        out.append((where, fields))
    return out


def _read_csv(path: Path) -> list[tuple[str, dict[str, Any]]]:
    rows = iter_csv(path, "manifest", ConfigError)
    line, header = next(rows)
    columns: list[tuple[str, str | None]] = []  # (group or field, property name)
    for col in header:
        group, dot, name = col.partition(".")
        if dot and group in _GROUPS:
            columns.append((group, name))
        elif not dot and col in ("recording", "sample_id", "environment"):
            columns.append((col, None))
        else:
            raise ConfigError(
                f"{path}, line {line}: unknown column {col!r}; use recording, sample_id, "
                "environment and physical.<name>, textile.<name>, sensor.<name> or action.<key> "
                "columns."
            )
    if len(set(header)) != len(header):
        dup = sorted({c for c in header if header.count(c) > 1})
        raise ConfigError(f"{path}, line {line}: column(s) {', '.join(dup)} appear twice.")
    missing = [c for c in ("recording", "sample_id", "environment") if c not in header]
    if missing:
        raise ConfigError(f"{path}, line {line}: the header lacks column(s) {', '.join(missing)}.")
    out = []
    for line, cells in rows:
        fields: dict[str, Any] = {g: {} for g in _GROUPS}
        for (group, prop), cell in zip(columns, cells, strict=True):
            if prop is None:
                fields[group] = cell
            elif cell:
                fields[group][prop] = cell
        out.append((f"{path}, line {line}", fields))
    return out


def load_manifest(path: Path) -> Manifest:
    """Read a TOML or CSV manifest into SampleInfo by recording key, validating every entry."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as err:
        raise ConfigError(
            f"Cannot read the manifest {path} ({err.strerror}); check the path."
        ) from err
    if size > MAX_MANIFEST_BYTES:
        raise ConfigError(
            f"The manifest {path} is {size} bytes, more than the {MAX_MANIFEST_BYTES} edopipe "
            "reads; split it."
        )
    suffix = path.suffix.lower()
    if suffix == ".toml":
        entries = _read_toml(path)
    elif suffix == ".csv":
        entries = _read_csv(path)
    else:
        raise ConfigError(f"The manifest {path} must be a .toml or a .csv file.")
    samples: dict[str, SampleInfo] = {}
    origin: dict[str, str] = {}
    claims: dict[tuple[str, str], str] = {}
    rejected: dict[str, EdopipeError] = {}
    problems: list[str] = []
    for where, fields in entries:
        try:
            if "recording" not in fields:
                raise _fail(where, "the 'recording' is missing; every recording needs one.")
            key = recording_key(fields["recording"], where)
        except EdopipeError as err:
            problems.append(str(err))
            continue
        try:
            if "_unknown" in fields:
                _check_keys({k: None for k in fields["_unknown"]}, _ENTRY_KEYS, where)
            _, info = _sample(fields, where)
            if key in samples or key in rejected:
                first = origin.get(key, "an earlier entry")
                raise ConfigError(
                    f"{where}: the recording {key!r} is listed a second time (first at "
                    f"{first}); keep one entry per recording."
                )
            claim = (info.sample_id, info.environment)
            if claim in claims:
                other = claims[claim]
                raise DuplicateSampleError(
                    f"{path}: recordings {other!r} ({origin[other]}) and {key!r} ({where}) "
                    f"both claim sample {info.sample_id!r} in environment "
                    f"{info.environment!r}; give each recording its own sample id."
                )
        except EdopipeError as err:
            if key in samples and "listed a second time" in str(err):
                del samples[key]  # which of the two is right is not known: neither is used
            rejected[key] = err
            continue
        samples[key], origin[key], claims[claim] = info, where, key
    return Manifest(path, samples, rejected, tuple(problems))


def lookup(manifest: Mapping[str, SampleInfo], source: Path) -> SampleInfo:
    """The SampleInfo of ``source``: by its path relative to the manifest's folder, or by name."""
    source = Path(source)
    keys: list[str] = []
    root = getattr(manifest, "root", None)
    if isinstance(root, Path):
        with contextlib.suppress(ValueError):
            keys.append(source.resolve().relative_to(root.resolve()).as_posix())
    elif not source.is_absolute():
        keys.append(PurePosixPath(*[p for p in source.parts if p != "."]).as_posix())
    keys.append(source.name)
    rejected: Mapping[str, EdopipeError] = getattr(manifest, "rejected", {})
    for key in keys:
        if key in manifest:
            return manifest[key]
        if key in rejected:
            err = rejected[key]
            raise type(err)(f"{err} Fix that entry of the manifest and ingest again.") from err
    where = getattr(manifest, "path", "the manifest")
    known = ", ".join(sorted(manifest)) or "none"
    problems: tuple[str, ...] = getattr(manifest, "problems", ())
    broken = f" Entries that could not be read: {' '.join(problems)}" if problems else ""
    raise ConfigError(
        f"The recording {source} is not in {where}; add a [[recording]] entry or CSV line "
        f"for it (by its path relative to the manifest's folder or by name). "
        f"Known recordings: {known}.{broken}"
    )
