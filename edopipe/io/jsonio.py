"""JSON of split files, dataset cards and manifests: plain data, digests, content ids, bytes.

Every JSON file edopipe writes for a dataset is deterministic (sorted keys, no NaN, short lists
on one line) and carries a ``digest``: the SHA-256 of its canonical JSON without that field, so
an edit that was not re-digested is caught on reading. A content id (:func:`content_id`) is the
short hash of what a file says about its data, without the fields that name the software that
wrote it: the same data gives the same id under any edopipe version.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from edopipe import __version__
from edopipe.core.records import canonical_json
from edopipe.errors import CorruptFileError, InputError, SchemaVersionError

ID_LENGTH = 16
"""Hex digits of a version id or content id (64 bits)."""
STORE_KEY_ABOUT = (
    "store_key: the pipeline cache key, the store folder name: covers inputs, parameters and code."
)
"""What a split file's or card's ``store_key`` identifies (their ``id_descriptions``)."""


def jsonable(value: Any) -> Any:
    """Plain JSON data of ``value``: tuples as lists, enums as values, paths as strings."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, Enum):
        return jsonable(value.value)
    if isinstance(value, Path):
        return value.as_posix()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def digest(data: Mapping[str, Any], key: str = "digest") -> str:
    """SHA-256 of the canonical JSON of ``data`` without its ``key`` field."""
    rest = {k: v for k, v in data.items() if k != key}
    return hashlib.sha256(canonical_json(jsonable(rest)).encode()).hexdigest()


# --------------------------------------------------------------------------------------------
# Manifests


def content_id(kind: str, data: Mapping[str, Any], exclude: Iterable[str]) -> str:
    """The content id of ``data``: a hash of its canonical JSON without the ``exclude`` fields.

    ``kind`` (``"dataset"``, ``"split"``) keeps ids of different kinds of file apart; the
    excluded fields are the id itself, its digest and whatever names the software or the store
    (versions, cache keys), so the id changes exactly when the data does.
    """
    skip = set(exclude)
    rest = {k: v for k, v in data.items() if k not in skip}
    try:
        text = canonical_json(jsonable(rest))
    except (TypeError, ValueError) as err:
        raise InputError(f"The {kind} holds a value that is not plain JSON data ({err}).") from err
    payload = b"edopipe-content-v1\0" + kind.encode() + b"\0" + text.encode()
    return hashlib.sha256(payload).hexdigest()[:ID_LENGTH]


def episode_stages(lineages: Iterable[Sequence[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """Distinct (stage, params) of episode ``meta.lineage`` lists, in first-seen chain order.

    This is what split files (``upstream``) and cards (``lineage.stages``) record of the
    stages that made their episodes, with the number of episodes each entry covers.
    """
    seen: dict[str, dict[str, Any]] = {}
    for chain in lineages:
        for entry in chain:
            stage = str(entry.get("stage", "?"))
            params = entry.get("params")
            if params is None:
                params = {k: v for k, v in entry.items() if k not in ("stage", "input_hash")}
            key = canonical_json(jsonable({"stage": stage, "params": params}))
            if key not in seen:
                seen[key] = {"stage": stage, "params": jsonable(params), "episodes": 0}
            seen[key]["episodes"] += 1
    return list(seen.values())


def _flat(value: Any) -> bool:
    if isinstance(value, list):
        return all(_flat(v) and not isinstance(v, dict) for v in value) and all(
            not isinstance(v, list) or all(not isinstance(x, list | dict) for x in v) for v in value
        )
    return not isinstance(value, dict)


def _dump(value: Any, indent: int, out: list[str]) -> None:
    pad = " " * indent
    if isinstance(value, dict) and value:
        out.append("{\n")
        items = sorted(value.items())
        for i, (k, v) in enumerate(items):
            out.append(f"{pad} {json.dumps(str(k))}: ")
            _dump(v, indent + 1, out)
            out.append(",\n" if i + 1 < len(items) else "\n")
        out.append(pad + "}")
    elif isinstance(value, list) and value and not _flat(value):
        out.append("[\n")
        for i, v in enumerate(value):
            out.append(pad + " ")
            _dump(v, indent + 1, out)
            out.append(",\n" if i + 1 < len(value) else "\n")
        out.append(pad + "]")
    else:
        out.append(json.dumps(value, sort_keys=True, separators=(", ", ": "), allow_nan=False))


def dump_json(data: Any) -> bytes:
    """Deterministic, readable JSON bytes: sorted keys, short lists on one line, no NaN."""
    out: list[str] = []
    try:
        _dump(jsonable(data), 0, out)
    except ValueError as err:
        raise InputError(f"A value cannot be stored as JSON ({err}).") from err
    return ("".join(out) + "\n").encode()


def read_json(path: Path, what: str) -> dict[str, Any]:
    """Read a JSON object; raise CorruptFileError naming ``path`` when it is not one."""
    try:
        data = json.loads(Path(path).read_bytes())
    except FileNotFoundError as err:
        raise InputError(f"{path} does not exist; expected a {what} file.") from err
    except (OSError, ValueError) as err:
        raise CorruptFileError(f"{path} is not a valid {what} file ({err}).") from err
    if not isinstance(data, dict):
        raise CorruptFileError(f"{path} is not a valid {what} file (not a JSON object).")
    return data


def major(version: str, path: Path) -> int:
    """The major number of schema version ``version`` of ``path``."""
    try:
        return int(version.split(".")[0])
    except ValueError as err:
        raise CorruptFileError(f"{path}: schema version {version!r} is malformed.") from err


def check_major(version: str, ours: str, path: Path) -> None:
    """Raise SchemaVersionError when ``version`` has a newer major than ``ours``."""
    if major(version, path) > major(ours, path):
        raise SchemaVersionError(
            f"{path} has schema version {version}, newer than the {ours} this edopipe "
            f"{__version__} reads; upgrade edopipe."
        )
