"""Content-addressed versions: version ids, manifests, verify, diff and lineage.

Every stage output is identified by ``version_id(stage, inputs, params, code_version)``, a hash of
its inputs' content hashes, its parameters and the stage's code version. An output directory
holds plain files and, written last, ``manifest.json``: each file's size and SHA-256, plus per
block of ``BLOCK_SIZE`` bytes a short hash and two checksums that locate a single changed byte
exactly. :func:`verify` rehashes everything and names what changed. An export directory that was
not made by the pipeline carries the same file records in its ``dataset.json``.

Store layout (see docs/datasets.md): ``<store>/<stage>/<version-id>/...``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from edopipe import __version__
from edopipe.errors import CorruptFileError, InputError
from edopipe.io.atomic import write_bytes_atomic
from edopipe.records import canonical_json

MANIFEST_NAME = "manifest.json"
CARD_NAME = "dataset.json"
SPLIT_NAME = "split.json"
MANIFEST_SCHEMA = "edopipe.manifest"
MANIFEST_SCHEMA_VERSION = "1.0"
BLOCK_SIZE = 1 << 20
"""Bytes per verification block (the last block of a file may be shorter)."""
ID_LENGTH = 16
"""Hex digits of a version id (64 bits)."""

_PRIME = (1 << 31) - 1  # > BLOCK_SIZE, so a byte position is recoverable modulo it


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


def version_id(
    stage: str,
    inputs: Mapping[str, str] | Sequence[str],
    params: Mapping[str, Any],
    code_version: str,
) -> str:
    """Content address of a stage output: hash of input hashes, params and the code version.

    ``inputs`` maps input names to their content hashes (or is a plain list of hashes); the order
    they are given in does not matter.
    """
    if isinstance(inputs, Mapping):
        keyed: list[Any] = sorted([str(k), str(v)] for k, v in inputs.items())
    else:
        keyed = sorted(str(v) for v in inputs)
    payload = {
        "stage": stage,
        "code_version": str(code_version),
        "params": jsonable(params),
        "inputs": keyed,
    }
    try:
        text = canonical_json(payload)
    except (TypeError, ValueError) as err:
        raise InputError(
            f"The parameters of stage {stage!r} are not plain JSON data ({err}); use numbers, "
            "strings, booleans, lists and tables only."
        ) from err
    return hashlib.sha256(b"edopipe-version-v1\0" + text.encode()).hexdigest()[:ID_LENGTH]


# --------------------------------------------------------------------------------------------
# File records


@dataclass(frozen=True)
class Block:
    """One verification block: a short SHA-256 and two checksums that locate a changed byte."""

    sha: str
    s0: int
    s1: int


@dataclass(frozen=True)
class FileEntry:
    """A file's size, SHA-256 and verification blocks."""

    size: int
    sha256: str
    blocks: tuple[Block, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {
            "size": self.size,
            "sha256": self.sha256,
            "blocks": [[b.sha, b.s0, b.s1] for b in self.blocks],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, where: str) -> FileEntry:
        """Parse; raise CorruptFileError on malformed data."""
        try:
            return cls(
                size=int(data["size"]),
                sha256=str(data["sha256"]),
                blocks=tuple(Block(str(b[0]), int(b[1]), int(b[2])) for b in data["blocks"]),
            )
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise CorruptFileError(
                f"{where}: a file record is malformed ({err}); the output cannot be checked, "
                "rebuild it."
            ) from err


def _block_sums(data: bytes) -> tuple[int, int]:
    x = np.frombuffer(data, np.uint8).astype(np.int64)
    s0 = int(x.sum()) % _PRIME
    s1 = int(np.dot(x, np.arange(1, len(x) + 1, dtype=np.int64))) % _PRIME
    return s0, s1


def _read_blocks(path: Path) -> Iterator[bytes]:
    with open(path, "rb") as f:
        while True:
            data = f.read(BLOCK_SIZE)
            if not data:
                return
            yield data


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    for data in _read_blocks(path):
        h.update(data)
    return h.hexdigest()


def file_entry(path: Path) -> FileEntry:
    """Hash a file: size, SHA-256 and its verification blocks."""
    h = hashlib.sha256()
    blocks = []
    size = 0
    for data in _read_blocks(path):
        h.update(data)
        size += len(data)
        s0, s1 = _block_sums(data)
        blocks.append(Block(hashlib.sha256(data).hexdigest()[:16], s0, s1))
    return FileEntry(size, h.hexdigest(), tuple(blocks))


def tree_files(root: Path, *, exclude: Iterable[str] = ()) -> list[str]:
    """Relative POSIX paths of every plain file under ``root``, sorted; hidden files skipped."""
    skip = set(exclude)
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            if name.startswith("."):
                continue
            rel = Path(dirpath, name).relative_to(root).as_posix()
            if rel not in skip:
                out.append(rel)
    return sorted(out)


def hash_files(root: Path, names: Iterable[str]) -> dict[str, FileEntry]:
    """File entries of ``names`` (relative paths) under ``root``."""
    return {n: file_entry(root / n) for n in sorted(names)}


def _locate(path: Path, rel: str, entry: FileEntry) -> list[str]:
    """Name the bytes of ``path`` that differ from ``entry``."""
    problems: list[str] = []
    size = path.stat().st_size
    if size != entry.size:
        problems.append(
            f"{rel}: {size} bytes, expected {entry.size} "
            f"({'truncated' if size < entry.size else 'bytes appended'})."
        )
    ranges: list[tuple[int, int, str]] = []
    for i, data in enumerate(_read_blocks(path)):
        if i >= len(entry.blocks):
            break
        want = entry.blocks[i]
        if hashlib.sha256(data).hexdigest()[:16] == want.sha:
            continue
        start = i * BLOCK_SIZE
        expected_len = min(BLOCK_SIZE, entry.size - start)
        if len(data) == expected_len:
            s0, s1 = _block_sums(data)
            d = (s0 - want.s0) % _PRIME
            if d:
                pos = (s1 - want.s1) * pow(d, -1, _PRIME) % _PRIME - 1
                delta = d - _PRIME if d > _PRIME // 2 else d
                if 0 <= pos < len(data) and 0 <= data[pos] - delta <= 255:
                    old = data[pos] - delta
                    fixed = data[:pos] + bytes([old]) + data[pos + 1 :]
                    if hashlib.sha256(fixed).hexdigest()[:16] == want.sha:
                        off = start + pos
                        ranges.append(
                            (
                                off,
                                off,
                                f"byte {off} (0x{off:x}) changed from 0x{old:02x} to "
                                f"0x{data[pos]:02x}",
                            )
                        )
                        continue
        end = start + len(data) - 1
        detail = f"bytes {start}-{end} (block {i}) changed"
        ranges.append((start, end, detail))
    if ranges:
        lo, hi, _ = ranges[0]
        first = f"at byte {lo}" if lo == hi else f"within bytes {lo}-{hi}"
        listed = "; ".join(r[2] for r in ranges[:5])
        more = f"; and {len(ranges) - 5} more blocks" if len(ranges) > 5 else ""
        problems.append(f"{rel}: the content changed, first difference {first}: {listed}{more}.")
    elif size == entry.size:
        problems.append(f"{rel}: the SHA-256 differs from the recorded {entry.sha256[:16]}...")
    return problems


def check_files(root: Path, files: Mapping[str, FileEntry], *, extras: bool = True) -> list[str]:
    """Rehash ``files`` under ``root``; return one message per missing, changed or extra file."""
    problems: list[str] = []
    for rel, entry in sorted(files.items()):
        path = root / rel
        if not path.is_file():
            problems.append(f"{rel} is missing.")
            continue
        if path.stat().st_size == entry.size and sha256_file(path) == entry.sha256:
            continue
        problems.extend(_locate(path, rel, entry))
    if extras:
        known = {*files, MANIFEST_NAME, CARD_NAME}
        for rel in tree_files(root):
            if rel not in known:
                problems.append(f"{rel} is not in the manifest (an unexpected file).")
    return problems


# --------------------------------------------------------------------------------------------
# Manifests


@dataclass(frozen=True)
class InputRef:
    """One input of a stage: the name used in its version id, its hash, and where it came from.

    ``stage`` and ``version_id`` name the upstream output holding it (``path`` inside it); an
    external source has ``stage`` None and ``path`` relative to the pipeline file.
    """

    name: str
    hash: str
    stage: str | None = None
    version_id: str | None = None
    path: str | None = None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data, without empty fields."""
        out = {"name": self.name, "hash": self.hash}
        for k in ("stage", "version_id", "path"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> InputRef:
        """Parse."""
        return cls(
            name=str(data["name"]),
            hash=str(data["hash"]),
            stage=data.get("stage"),
            version_id=data.get("version_id"),
            path=data.get("path"),
        )


@dataclass(frozen=True)
class Manifest:
    """The record of one stage output, ``manifest.json``, written last in its directory."""

    stage: str
    version_id: str
    code_version: str
    params: Mapping[str, Any]
    inputs: tuple[InputRef, ...]
    files: Mapping[str, FileEntry]
    edopipe_version: str = __version__
    schema_version: str = MANIFEST_SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data including the self-digest."""
        data: dict[str, Any] = {
            "schema": MANIFEST_SCHEMA,
            "schema_version": self.schema_version,
            "stage": self.stage,
            "version_id": self.version_id,
            "code_version": self.code_version,
            "edopipe_version": self.edopipe_version,
            "params": jsonable(self.params),
            "inputs": [i.to_json() for i in self.inputs],
            "files": {k: v.to_json() for k, v in sorted(self.files.items())},
        }
        data["digest"] = digest(data)
        return data

    def to_bytes(self) -> bytes:
        """The bytes of ``manifest.json``: sorted keys, one line per top-level entry."""
        return dump_json(self.to_dict())

    @classmethod
    def read(cls, path: Path) -> Manifest:
        """Read and check a ``manifest.json``; raise CorruptFileError when it was altered."""
        data = read_json(path, "manifest")
        if data.get("schema") != MANIFEST_SCHEMA:
            raise CorruptFileError(f"{path} is not an edopipe manifest (no 'schema' of one).")
        check_major(str(data.get("schema_version", "")), MANIFEST_SCHEMA_VERSION, path)
        if data.get("digest") != digest(data):
            raise CorruptFileError(
                f"{path} was altered after it was written (its digest does not match); rebuild "
                "the output, or restore the manifest."
            )
        try:
            return cls(
                stage=str(data["stage"]),
                version_id=str(data["version_id"]),
                code_version=str(data["code_version"]),
                params=dict(data["params"]),
                inputs=tuple(InputRef.from_json(i) for i in data["inputs"]),
                files={
                    k: FileEntry.from_json(v, where=str(path)) for k, v in data["files"].items()
                },
                edopipe_version=str(data.get("edopipe_version", "")),
                schema_version=str(data["schema_version"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise CorruptFileError(f"{path}: the manifest is malformed ({err}).") from err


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


def check_major(version: str, ours: str, path: Path) -> None:
    """Raise SchemaVersionError when ``version`` has a newer major than ``ours``."""
    try:
        major = int(version.split(".")[0])
    except ValueError as err:
        raise CorruptFileError(f"{path}: schema version {version!r} is malformed.") from err
    if major > int(ours.split(".")[0]):
        from edopipe.errors import SchemaVersionError

        raise SchemaVersionError(
            f"{path} has schema version {version}, newer than the {ours} this edopipe "
            f"{__version__} reads; upgrade edopipe."
        )


def write_manifest(
    directory: Path,
    *,
    stage: str,
    version_id: str,
    code_version: str,
    params: Mapping[str, Any],
    inputs: Sequence[InputRef] = (),
) -> Manifest:
    """Hash every file under ``directory`` and write ``manifest.json`` last, atomically."""
    directory = Path(directory)
    files = hash_files(directory, tree_files(directory, exclude=(MANIFEST_NAME,)))
    m = Manifest(
        stage=stage,
        version_id=version_id,
        code_version=code_version,
        params=jsonable(params),
        inputs=tuple(inputs),
        files=files,
    )
    write_bytes_atomic(directory / MANIFEST_NAME, m.to_bytes(), overwrite=True)
    return m


def verify(path: Path) -> list[str]:
    """Rehash a versioned output and return one message per problem; empty when intact.

    ``path`` is a stage output or export directory (with ``manifest.json`` or ``dataset.json``)
    or a split file. Messages name the file and the first changed byte.
    """
    path = Path(path)
    if path.is_file():
        if path.name == CARD_NAME or path.name == MANIFEST_NAME:
            return verify(path.parent)
        from edopipe.datasets.split import check_split_file

        return check_split_file(path)
    if not path.is_dir():
        raise InputError(f"{path} does not exist; give a stage output directory or a split file.")
    if (path / MANIFEST_NAME).is_file():
        try:
            m = Manifest.read(path / MANIFEST_NAME)
        except CorruptFileError as err:
            return [str(err)]
        return check_files(path, m.files)
    if (path / CARD_NAME).is_file():
        from edopipe.datasets.cardcheck import verify_export

        return verify_export(path)
    raise InputError(
        f"{path} has no {MANIFEST_NAME} or {CARD_NAME}, so it is not a versioned output (or it is "
        "incomplete: an interrupted stage writes its manifest last). Rebuild it."
    )


# --------------------------------------------------------------------------------------------
# Describing versions: lineage and diff


class Origin(Enum):
    """Where a lineage step was read from."""

    MANIFEST = "manifest"
    CARD = "dataset card"
    SPLIT = "split file"
    EPISODES = "episode metadata"


@dataclass(frozen=True)
class LineageStep:
    """One stage in the chain that produced an output."""

    stage: str
    version_id: str | None
    params: Mapping[str, Any]
    inputs: tuple[str, ...] = ()
    origin: Origin = Origin.MANIFEST
    note: str = ""

    def line(self) -> str:
        """One human-readable line."""
        vid = f" {self.version_id}" if self.version_id else ""
        shown = ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(self.params.items()))
        n = f", {len(self.inputs)} inputs" if self.inputs else ""
        note = f" ({self.note})" if self.note else ""
        return f"{self.stage}{vid} [{self.origin.value}{n}] {shown}{note}".rstrip()


@dataclass(frozen=True)
class Lineage:
    """The chain of stages that produced an output, upstream first."""

    path: str
    steps: tuple[LineageStep, ...]

    def lines(self) -> list[str]:
        """Human-readable lines, upstream first."""
        return [s.line() for s in self.steps]

    def stages(self) -> list[str]:
        """Stage names, upstream first."""
        return [s.stage for s in self.steps]


def episode_stages(lineages: Iterable[Sequence[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """Distinct (stage, params) of episode ``meta.lineage`` lists, in first-seen chain order."""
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


def lineage(path: Path) -> Lineage:
    """The chain of inputs and stages behind ``path``: a store output, export, split or episodes."""
    path = Path(path)
    if path.is_file() and path.name in (CARD_NAME, MANIFEST_NAME):
        path = path.parent
    steps: list[LineageStep] = []
    done: set[tuple[str, str | None]] = set()
    _lineage_into(path, steps, done)
    return Lineage(path.name, tuple(steps))


def _lineage_into(path: Path, steps: list[LineageStep], done: set[tuple[str, str | None]]) -> None:
    if path.is_dir() and (path / MANIFEST_NAME).is_file():
        m = Manifest.read(path / MANIFEST_NAME)
        if (m.stage, m.version_id) in done:
            return
        done.add((m.stage, m.version_id))
        store = path.parent.parent
        seen_up: set[tuple[str, str]] = set()
        for ref in m.inputs:
            if ref.stage is None or ref.version_id is None:
                continue
            if (ref.stage, ref.version_id) in seen_up:
                continue
            seen_up.add((ref.stage, ref.version_id))
            up = store / ref.stage / ref.version_id
            if up.is_dir() and (up / MANIFEST_NAME).is_file():
                _lineage_into(up, steps, done)
            elif (ref.stage, ref.version_id) not in done:
                done.add((ref.stage, ref.version_id))
                steps.append(
                    LineageStep(ref.stage, ref.version_id, {}, note="not in the store any more")
                )
        if not seen_up and (path / CARD_NAME).is_file():
            _card_lineage(path, steps, done, include_self=False)
        sources = tuple(r.path or r.name for r in m.inputs if r.stage is None)
        names = tuple(r.name for r in m.inputs)
        note = f"sources: {', '.join(sources)}" if sources else ""
        steps.append(LineageStep(m.stage, m.version_id, m.params, names, Origin.MANIFEST, note))
        return
    if path.is_dir() and (path / CARD_NAME).is_file():
        _card_lineage(path, steps, done, include_self=True)
        return
    if path.is_file() and path.suffix == ".json":
        from edopipe.datasets.split import read_split

        sf = read_split(path)
        for s in sf.upstream:
            steps.append(LineageStep(s["stage"], None, s["params"], (), Origin.EPISODES))
        steps.append(
            LineageStep(
                "split",
                sf.id,
                sf.params(),
                tuple(e.file for e in sf.episodes),
                Origin.SPLIT,
            )
        )
        return
    if path.is_dir():
        from edopipe import episodes as ep_mod

        eps = sorted(path.glob("*" + ep_mod.EPISODE_SUFFIX))
        if not eps:
            raise InputError(
                f"{path} holds no manifest, dataset card, split file or episodes; nothing to trace."
            )
        chains = []
        for p in eps:
            with ep_mod.open(p) as ep:
                chains.append(list(ep.meta.lineage))
        for s in episode_stages(chains):
            steps.append(
                LineageStep(
                    s["stage"], None, s["params"], (), Origin.EPISODES, f"{s['episodes']} episodes"
                )
            )
        return
    raise InputError(f"{path} does not exist; give a store output, export, split file or folder.")


def _card_lineage(
    path: Path, steps: list[LineageStep], done: set[tuple[str, str | None]], *, include_self: bool
) -> None:
    from edopipe.datasets.export import read_card

    card = read_card(path, check=False)
    lin = card.data["lineage"]
    for s in lin.get("stages", []):
        key = (str(s["stage"]), canonical_json(jsonable(s["params"])))
        if key in done:
            continue
        done.add(key)
        steps.append(
            LineageStep(
                s["stage"], None, s["params"], (), Origin.EPISODES, f"{s['episodes']} episodes"
            )
        )
    sp = lin["split"]
    if ("split", sp["id"]) not in done:
        done.add(("split", sp["id"]))
        steps.append(
            LineageStep(
                "split",
                sp["id"],
                {k: sp[k] for k in ("ratios", "seed", "options") if k in sp},
                (),
                Origin.CARD,
            )
        )
    if include_self:
        steps.append(
            LineageStep(
                "export",
                card.version_id,
                card.data["params"],
                tuple(e["file"] for e in lin["episodes"]),
                Origin.CARD,
            )
        )


@dataclass(frozen=True)
class ParamChange:
    """A parameter that differs between two versions (None where one side lacks it)."""

    key: str
    a: Any
    b: Any


@dataclass(frozen=True)
class DatasetDiff:
    """What differs between two dataset versions (exports or split files)."""

    a: str
    b: str
    episodes_added: tuple[str, ...] = ()
    episodes_removed: tuple[str, ...] = ()
    episodes_changed: tuple[str, ...] = ()
    params: tuple[ParamChange, ...] = ()
    moved: tuple[tuple[str, str, str], ...] = ()
    samples_added: tuple[tuple[str, str], ...] = ()
    samples_removed: tuple[tuple[str, str], ...] = ()
    statistics_changed: tuple[str, ...] = field(default=())

    @property
    def identical(self) -> bool:
        """Whether nothing differs."""
        return not (
            self.episodes_added
            or self.episodes_removed
            or self.episodes_changed
            or self.params
            or self.moved
            or self.samples_added
            or self.samples_removed
            or self.statistics_changed
        )

    def lines(self) -> list[str]:
        """Human-readable lines."""
        if self.identical:
            return [f"{self.a} and {self.b} hold the same data."]
        out = [f"{self.a} -> {self.b}:"]
        out += [f"+ episode {e}" for e in self.episodes_added]
        out += [f"- episode {e}" for e in self.episodes_removed]
        out += [f"~ episode {e} (content changed)" for e in self.episodes_changed]
        out += [f"~ {p.key}: {json.dumps(p.a)} -> {json.dumps(p.b)}" for p in self.params]
        out += [f"~ sample {s}: {x} -> {y}" for s, x, y in self.moved]
        out += [f"+ sample {s} in {x}" for s, x in self.samples_added]
        out += [f"- sample {s} from {x}" for s, x in self.samples_removed]
        out += [f"~ statistics {k}" for k in self.statistics_changed]
        return out


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, Mapping) and value:
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = jsonable(value)


@dataclass(frozen=True)
class _Described:
    name: str
    episodes: dict[str, str]
    params: dict[str, Any]
    membership: dict[str, str]
    statistics: dict[str, Any]


def _describe(path: Path) -> _Described:
    path = Path(path)
    if path.is_dir() and (path / CARD_NAME).is_file():
        from edopipe.datasets.export import read_card

        card = read_card(path, check=False)
        lin = card.data["lineage"]
        episodes = {e["file"]: e["content_hash"] for e in lin["episodes"]}
        params: dict[str, Any] = {}
        _flatten("export", card.data["params"], params)
        sp = lin["split"]
        _flatten("split", {k: sp[k] for k in ("ratios", "seed", "options") if k in sp}, params)
        for s in lin.get("stages", []):
            _flatten(str(s["stage"]), s["params"], params)
        membership = {sid: name for name, sp_ in card.splits.items() for sid in sp_["samples"]}
        stats: dict[str, Any] = {}
        _flatten("", card.data["statistics"], stats)
        name = f"{path.name} ({card.version_id})"
        return _Described(name, episodes, params, membership, stats)
    if path.is_file():
        from edopipe.datasets.split import read_split

        sf = read_split(path)
        params = {}
        _flatten("split", sf.params(), params)
        for s in sf.upstream:
            _flatten(str(s["stage"]), s["params"], params)
        membership = {sid: name for name, ids in sf.splits.items() for sid in ids}
        episodes = {e.file: e.content_hash for e in sf.episodes}
        return _Described(f"{path.name} ({sf.id})", episodes, params, membership, {})
    if path.is_dir() and (path / SPLIT_NAME).is_file():
        return _describe(path / SPLIT_NAME)
    raise InputError(
        f"{path} is neither an export (with {CARD_NAME}) nor a split file; diff compares two "
        "of those."
    )


def diff(a: Path, b: Path) -> DatasetDiff:
    """What differs between dataset versions ``a`` and ``b``: episodes, parameters, splits."""
    da, db = _describe(Path(a)), _describe(Path(b))
    ea, eb = da.episodes, db.episodes
    keys = sorted(set(da.params) | set(db.params))
    changes = tuple(
        ParamChange(k, da.params.get(k), db.params.get(k))
        for k in keys
        if da.params.get(k) != db.params.get(k)
    )
    ma, mb = da.membership, db.membership
    moved = tuple((s, ma[s], mb[s]) for s in sorted(set(ma) & set(mb)) if ma[s] != mb[s])
    stats_changed = tuple(
        sorted(
            {
                k.rsplit(".", 1)[0]
                for k in set(da.statistics) | set(db.statistics)
                if da.statistics.get(k) != db.statistics.get(k)
            }
        )
    )
    return DatasetDiff(
        a=da.name,
        b=db.name,
        episodes_added=tuple(sorted(set(eb) - set(ea))),
        episodes_removed=tuple(sorted(set(ea) - set(eb))),
        episodes_changed=tuple(sorted(k for k in set(ea) & set(eb) if ea[k] != eb[k])),
        params=changes,
        moved=moved,
        samples_added=tuple((s, mb[s]) for s in sorted(set(mb) - set(ma))),
        samples_removed=tuple((s, ma[s]) for s in sorted(set(ma) - set(mb))),
        statistics_changed=stats_changed,
    )
