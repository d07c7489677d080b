"""A stage output's manifest: what produced it and every file it holds, written last.

``manifest.json`` in ``<store>/<stage>/<version-id>/`` records the stage, its version id,
parameters, code version and inputs (each by content hash), and every file's record
(:mod:`edopipe.store.files`). A folder without one is not a version: an interrupted stage
writes it last."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edopipe import __version__
from edopipe.errors import CorruptFileError
from edopipe.io.atomic import write_bytes_atomic
from edopipe.io.jsonio import (
    check_major,
    digest,
    dump_json,
    jsonable,
    read_json,
)
from edopipe.store.files import (
    MANIFEST_NAME,
    FileEntry,
    hash_files,
    tree_files,
)

MANIFEST_SCHEMA = "edopipe.manifest"


MANIFEST_SCHEMA_VERSION = "1.0"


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
        return cls.parse(read_json(path, "manifest"), Path(path))

    @classmethod
    def from_bytes(cls, raw: bytes, where: str) -> Manifest:
        """Check the bytes of a ``manifest.json`` read from elsewhere (an object store);
        ``where`` names it in messages."""
        try:
            data = json.loads(raw)
        except ValueError as err:
            raise CorruptFileError(f"{where} is not a valid manifest file ({err}).") from err
        if not isinstance(data, dict):
            raise CorruptFileError(f"{where} is not a valid manifest file (not a JSON object).")
        return cls.parse(data, Path(where))

    @classmethod
    def parse(cls, data: dict[str, Any], path: Path) -> Manifest:
        """A manifest from its parsed JSON, checked: its schema, version and digest."""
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
