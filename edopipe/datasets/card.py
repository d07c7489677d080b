"""The read side of an export: the dataset card (``dataset.json``), its ids and the shard format.

Layout of an export directory (see docs/datasets.md)::

    dataset.json                      the dataset card, written last
    <split>/interactions-00000.arrow  one datapoint per row (lift and bandage levels)
    <split>/exploration.arrow         one sample per row: its pull sequence of graphs and forces
    <split>/params.arrow              one sample per row: ground-truth physical parameters

Every shard is an uncompressed Arrow IPC *stream* holding exactly one record batch: a reader
maps it and takes rows without decoding anything, and Hugging Face ``datasets`` opens it as it
is (``datasets.Dataset.from_file``). Shard format 2.0 is the stream; 1.0 was the Arrow IPC
file format, which ``datasets`` cannot read.

A card names two ids (each described in the card's ``id_descriptions``):

- ``version_id``, the dataset's content id: a hash of everything the card says about the data
  (its shards' SHA-256, statistics, splits, parameters and lineage), without the fields that
  name the software (``edopipe_version``) or the store (``store_key``). A code change that
  leaves the bytes alone keeps the id; any change to the data gives a new one.
- ``store_key`` (only in a pipeline store): the pipeline cache key, the store folder's name;
  it covers the inputs, the parameters and the code of the stages that made the export.

This module imports nothing of the episode store: the trainer and evaluation read exports
through it (and :mod:`edopipe.datasets.torchdata`) only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from edopipe.core.choices import ENVIRONMENTS  # codes of the environment column index into it
from edopipe.errors import CorruptFileError, DuplicateSampleError, InputError, UsageError, choice
from edopipe.io.jsonio import check_major, content_id, digest, major, read_json
from edopipe.store.files import FileEntry, sha256_file

CARD_NAME = "dataset.json"
CARD_SCHEMA = "edopipe.dataset"
CARD_SCHEMA_VERSION = "2.0"  # 2: Arrow IPC stream shards, content-based version ids
SHARD_SCHEMA_VERSION = "2.0"  # 2: the Arrow IPC stream format (1: the file format)
SHARD_KINDS = ("interactions", "exploration", "params")
INTERACTION_ENVS = ("lift", "bandage")
EXPLORATION_ENV = "pull"
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")

VERSION_ID_ABOUT = (
    "version_id: the dataset's content id, a hash of the shards' bytes and of what this card "
    "says about them (statistics, splits, parameters, lineage), the same under any edopipe "
    "version that writes the same data."
)
NOT_CONTENT = (
    "digest",
    "version_id",
    "store_key",
    "id_descriptions",
    "edopipe_version",
    "code_version",
)
"""Card fields the content id leaves out: the id itself, and what names the software or store."""


def dataset_id(card: Mapping[str, Any]) -> str:
    """The content id of a card's data (its ``version_id``): see the module docstring.

    Left out besides :data:`NOT_CONTENT`: the lineage's ``edopipe_version`` and the split
    file's name (``lineage.split.file``), which say nothing about the data.
    """
    data = dict(card)
    lineage = data.get("lineage")
    if isinstance(lineage, Mapping):
        lineage = {k: v for k, v in lineage.items() if k != "edopipe_version"}
        if isinstance(lineage.get("split"), Mapping):
            lineage["split"] = {k: v for k, v in lineage["split"].items() if k != "file"}
        data["lineage"] = lineage
    return content_id("dataset", data, NOT_CONTENT)


def check_env(env: str | None, what: str = "environment") -> int | None:
    """The code of environment ``env`` (None for all); an unknown one is a UsageError."""
    if env is None:
        return None
    return ENVIRONMENTS.index(choice(env, ENVIRONMENTS, what, error=UsageError))


@dataclass(frozen=True)
class DatasetCard:
    """A dataset card (``dataset.json``) as read back and checked."""

    path: Path
    data: Mapping[str, Any]

    @property
    def version_id(self) -> str:
        """The dataset's content id."""
        return str(self.data["version_id"])

    @property
    def store_key(self) -> str | None:
        """The pipeline cache key the export was stored under; None outside a store."""
        key = self.data.get("store_key")
        return None if key is None else str(key)

    @property
    def splits(self) -> Mapping[str, Mapping[str, Any]]:
        """Per split: samples, counts and shard file names."""
        return self.data["splits"]  # type: ignore[no-any-return]

    @property
    def files(self) -> dict[str, FileEntry]:
        """Every shard's size and SHA-256."""
        where = str(self.path / CARD_NAME)
        return {k: FileEntry.from_json(v, where=where) for k, v in self.data["files"].items()}

    @property
    def statistics(self) -> Mapping[str, Any]:
        """Normalisation statistics (train split only)."""
        return self.data["statistics"]  # type: ignore[no-any-return]

    @property
    def graph(self) -> Mapping[str, int]:
        """rows, cols and nodes of the graphs."""
        return self.data["graph"]  # type: ignore[no-any-return]

    def split(self, name: str) -> Mapping[str, Any]:
        """The entry of one split; raise UsageError naming the splits there are."""
        if name not in self.splits:
            raise UsageError(f"{self.path} has no split {name!r}; it has {', '.join(self.splits)}.")
        return self.splits[name]


def read_shard(source: Any, path: Path) -> pa.RecordBatch:
    """The one record batch of the shard ``path``, read from ``source`` (a buffer or file).

    Reading from a buffer copies nothing: the batch's columns point into it.
    """
    try:
        reader = pa.ipc.open_stream(source)
        batches = list(reader)
    except (pa.ArrowInvalid, OSError) as err:
        raise CorruptFileError(
            f"{path} is not a readable Arrow IPC stream ({err}); re-run `edopipe export`."
        ) from err
    if len(batches) != 1:
        raise CorruptFileError(
            f"{path} holds {len(batches)} record batches, not one; it was not written by "
            "`edopipe export`."
        )
    return batches[0]


def read_card(directory: Path, *, check: bool = True, sha256: bool = False) -> DatasetCard:
    """Read ``dataset.json`` of an export and refuse anything that is not a complete export.

    With ``check`` every shard must exist with its recorded size; with ``sha256`` its bytes are
    rehashed too. Raises InputError subclasses with a message saying what to do.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory} does not exist or is not a folder; give an export folder.")
    path = directory / CARD_NAME
    if not path.is_file():
        raise InputError(
            f"{directory} is not a complete export: it has no {CARD_NAME} (written last, so the "
            "export was interrupted, or this is not an export folder). Re-run `edopipe export`."
        )
    data = read_json(path, "dataset card")
    if data.get("schema") != CARD_SCHEMA:
        raise CorruptFileError(
            f"{path} is not an edopipe dataset card (its 'schema' is {data.get('schema')!r})."
        )
    version = str(data.get("schema_version", ""))
    check_major(version, CARD_SCHEMA_VERSION, path)
    if major(version, path) < major(CARD_SCHEMA_VERSION, path):
        raise CorruptFileError(
            f"{path} has card schema {version}, written by an older edopipe (Arrow IPC file "
            f"shards, ids versioned by code); this one reads {CARD_SCHEMA_VERSION}. Re-run "
            "`edopipe export`."
        )
    splits = data.get("splits")
    if not isinstance(splits, dict):
        raise CorruptFileError(f"{path} has no 'splits' table; re-run `edopipe export`.")
    home: dict[str, str] = {}
    names = [n for n in data.get("split_names", []) if n in splits]
    for name, entry in [(n, splits[n]) for n in names + [n for n in splits if n not in names]]:
        for sid in entry.get("samples", []) if isinstance(entry, dict) else []:
            if sid in home:
                raise DuplicateSampleError(
                    f"{path}: sample {sid!r} is in both the {home[sid]!r} and the {name!r} split; "
                    "training on it would leak test data. Re-export from a clean split file."
                )
            home[sid] = name
    if data.get("digest") != digest(data):
        raise CorruptFileError(
            f"{path} was altered after export (its digest does not match); re-run "
            "`edopipe export`, or restore the file."
        )
    card = DatasetCard(directory, data)
    if check:
        problems = []
        for rel, entry in sorted(card.files.items()):
            p = directory / rel
            if not p.is_file():
                problems.append(f"{rel} is missing")
            elif p.stat().st_size != entry.size:
                problems.append(f"{rel} has {p.stat().st_size} bytes, not {entry.size}")
            elif sha256 and sha256_file(p) != entry.sha256:
                problems.append(f"{rel} changed (its SHA-256 differs)")
        if problems:
            raise CorruptFileError(
                f"{directory} is not a complete, unchanged export: {'; '.join(problems)}. "
                "Run `edopipe verify` for details and re-run `edopipe export`."
            )
    return card
