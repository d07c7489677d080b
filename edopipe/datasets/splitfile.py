"""The read side of a split file (``split.json``): which sample is in which split, and its id.

A split file names two ids (each described in its ``id_descriptions``):

- ``id``, the split's content id: a hash of the assignment, the episodes it saw (their content
  hashes), the samples' physical parameters, the ratios, seed and options, without the fields
  that name the software (``edopipe_version``) or the store (``store_key``);
- ``store_key`` (only in a pipeline store): the pipeline cache key, the store folder's name.

A hand-made split file (no ``digest``) is accepted as it is; its id is then the hash of its
content. This module reads no episodes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edopipe import __version__
from edopipe.errors import CorruptFileError, DuplicateSampleError, InputError
from edopipe.io.jsonio import content_id, digest, major, read_json

SPLIT_NAME = "split.json"
SPLIT_SCHEMA = "edopipe.split"
SPLIT_SCHEMA_VERSION = "2.0"  # 2: the id is a content id (1: versioned by a code constant)
SPLIT_ID_ABOUT = (
    "id: the split's content id, a hash of which sample is in which split and of the episodes, "
    "parameters and seed it was made from, the same under any edopipe version."
)
NOT_CONTENT = ("digest", "id", "store_key", "id_descriptions", "edopipe_version", "code_version")
"""Split file fields its content id leaves out."""


def split_id(data: Mapping[str, Any]) -> str:
    """The content id of a split file's data (its ``id``): see the module docstring."""
    return content_id("split", data, NOT_CONTENT)


@dataclass(frozen=True)
class EpisodeRecord:
    """An episode the split saw: file name, sample, environment and content hash."""

    file: str
    sample_id: str
    environment: str
    content_hash: str

    def to_json(self) -> dict[str, str]:
        """JSON-ready data."""
        return {
            "file": self.file,
            "sample_id": self.sample_id,
            "environment": self.environment,
            "content_hash": self.content_hash,
        }


@dataclass(frozen=True)
class SplitFile:
    """A split file as read back: which sample is in which split, and what it was made from."""

    id: str
    source: str
    ratios: tuple[float, ...]
    seed: int
    options: Mapping[str, Any]
    splits: Mapping[str, tuple[str, ...]]
    episodes: tuple[EpisodeRecord, ...]
    physical: Mapping[str, Mapping[str, float]]
    upstream: tuple[Mapping[str, Any], ...] = ()
    store_key: str | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """Split names in order (train first)."""
        return tuple(self.splits)

    def params(self) -> dict[str, Any]:
        """The parameters that made this split: ratios, seed and options."""
        return {"ratios": list(self.ratios), "seed": self.seed, "options": dict(self.options)}

    def split_of(self) -> dict[str, str]:
        """Split name by sample id."""
        return {sid: name for name, ids in self.splits.items() for sid in ids}

    @property
    def counts(self) -> dict[str, int]:
        """Number of samples per split."""
        return {k: len(v) for k, v in self.splits.items()}


def check_disjoint(splits: Mapping[str, Any], where: str) -> None:
    """Raise DuplicateSampleError when a sample id is in two of ``splits``."""
    home: dict[str, str] = {}
    for name, ids in splits.items():
        for sid in ids:
            if sid in home:
                raise DuplicateSampleError(
                    f"{where}: sample {sid!r} is in both the {home[sid]!r} and the {name!r} "
                    "split; a sample (all of its episodes) must be in exactly one split. "
                    "Re-run `edopipe split`, or remove it from one of them."
                )
            home[sid] = name


def from_data(data: Mapping[str, Any], path: Path) -> SplitFile:
    """The SplitFile of the JSON ``data`` of ``path``; raise CorruptFileError when malformed."""
    try:
        names = [str(n) for n in data.get("names", list(data["splits"]))]
        splits = {n: tuple(str(s) for s in data["splits"].get(n, [])) for n in names}
        samples = data.get("samples", {})
        key = data.get("store_key")
        return SplitFile(
            id=str(data["id"]) if "id" in data else split_id(data),
            source=str(data.get("source", "")),
            ratios=tuple(float(x) for x in data.get("ratios", [])),
            seed=int(data.get("seed", 0)),
            options=dict(data.get("options", {})),
            splits=splits,
            episodes=tuple(
                EpisodeRecord(
                    str(e["file"]),
                    str(e["sample_id"]),
                    str(e["environment"]),
                    str(e["content_hash"]),
                )
                for e in data.get("episodes", [])
            ),
            physical={
                str(k): {str(p): float(x) for p, x in v.get("physical", {}).items()}
                for k, v in samples.items()
            },
            upstream=tuple(data.get("upstream", [])),
            store_key=None if key is None else str(key),
        )
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise CorruptFileError(
            f"{path} is not a valid split file ({err!r}); re-create it with `edopipe split`."
        ) from err


def check_split_file(path: Path) -> list[str]:
    """Problems with a split file: duplicate samples, edits after writing, a wrong id."""
    try:
        read_split(path)
    except InputError as err:
        return [str(err)]
    return []


def read_split(path: Path) -> SplitFile:
    """Read a split file; raise DuplicateSampleError when a sample is in two splits."""
    path = Path(path)
    if path.is_dir():
        path = path / SPLIT_NAME
    data = read_json(path, "split")
    if data.get("schema") != SPLIT_SCHEMA:
        raise CorruptFileError(
            f"{path} is not an edopipe split file (its 'schema' is {data.get('schema')!r})."
        )
    version = str(data.get("schema_version", ""))
    if not version.split(".")[0].isdigit() or major(version, path) > major(
        SPLIT_SCHEMA_VERSION, path
    ):
        raise CorruptFileError(
            f"{path}: split schema version {version!r} is not one this edopipe {__version__} "
            "reads; upgrade edopipe."
        )
    if not isinstance(data.get("splits"), dict):
        raise CorruptFileError(f"{path} has no 'splits' table; re-create it with `edopipe split`.")
    order = [n for n in data.get("names", []) if n in data["splits"]]
    order += [n for n in data["splits"] if n not in order]
    check_disjoint({n: data["splits"][n] for n in order}, str(path))
    if "digest" in data and data["digest"] != digest(data):
        raise CorruptFileError(
            f"{path} was edited after `edopipe split` wrote it (its digest does not match); "
            "re-run the split, or delete the 'digest' field to use a hand-made split."
        )
    if "digest" in data and major(version, path) < major(SPLIT_SCHEMA_VERSION, path):
        raise CorruptFileError(
            f"{path} has split schema {version}, written by an older edopipe whose split ids "
            f"were versioned by code; this one reads {SPLIT_SCHEMA_VERSION}. Re-run "
            "`edopipe split`."
        )
    sf = from_data(data, path)
    if "digest" in data and split_id(data) != sf.id:
        raise CorruptFileError(f"{path}: the split id {sf.id} does not match its content.")
    return sf
