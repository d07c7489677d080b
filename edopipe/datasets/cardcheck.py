"""`edopipe verify` of an export that has no manifest: the dataset card and every shard."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa

from edopipe.datasets.card import CARD_NAME, dataset_id, read_card, read_shard
from edopipe.errors import InputError
from edopipe.io.jsonio import read_json
from edopipe.store.files import MANIFEST_NAME, FileEntry, check_files
from edopipe.store.ids import is_id


def verify_export(path: Path) -> list[str]:
    """Every problem of an export without a manifest: the card and every shard.

    A card is only as good as what it can be checked against, since its digest is its own: so
    its content id is recomputed from what it records (an edited parameter, statistic, lineage
    or file record, re-digested, no longer gives it), its folder's name is compared with its
    store key (or its id) when that name is an id (a store entry), and the rows it gives each
    shard are counted in the shards. Every shard is rehashed even when the card fails.
    """
    card_file = path / CARD_NAME
    try:
        data = read_json(card_file, "dataset card")
    except InputError as err:
        return [str(err)]
    problems: list[str] = []
    try:
        read_card(path, check=False)
    except InputError as err:
        problems.append(str(err))
    try:
        files = {
            str(k): FileEntry.from_json(v, where=str(card_file))
            for k, v in dict(data["files"]).items()
        }
    except (KeyError, TypeError, ValueError, InputError) as err:
        return [*problems, f"{card_file} has no readable 'files' table ({err}); re-export."]
    problems.extend(check_files(path, files, allowed=(CARD_NAME, MANIFEST_NAME)))
    problems.extend(_card_consistency(path, data))
    return problems


def _card_consistency(path: Path, data: Mapping[str, Any]) -> list[str]:
    """What a re-digested card gets wrong: its content id, its folder name, its row counts."""
    card_file = path / CARD_NAME
    problems: list[str] = []
    vid = str(data.get("version_id"))
    try:
        again = dataset_id(data)
    except InputError as err:
        return [f"{card_file} cannot be given its content id ({err}); re-export."]
    if again != vid:
        problems.append(
            f"{card_file} was edited after export: what it records (parameters, statistics, "
            f"lineage, file records) gives the content id {again}, but it records {vid}. "
            "Re-run `edopipe export`."
        )
    name = path.name
    key = data.get("store_key")
    if is_id(name) and name != (vid if key is None else str(key)):
        names = f"the version id {vid}" if key is None else f"the store key {key}"
        problems.append(
            f"{card_file} records {names}, but its folder is the store entry {name}; the card "
            "was replaced or edited. Rebuild the entry."
        )
    problems.extend(_row_counts(path, data))
    return problems


def _row_counts(path: Path, data: Mapping[str, Any]) -> list[str]:
    """Compare the rows the card gives each interaction shard with the rows it holds."""
    problems: list[str] = []
    splits = data.get("splits")
    for name, entry in (splits or {}).items() if isinstance(splits, dict) else ():
        if not isinstance(entry, dict):
            continue
        shards, rows = entry.get("interactions") or [], entry.get("shard_rows") or []
        for shard, declared in zip(shards, rows, strict=False):
            try:
                with pa.memory_map(str(path / shard)) as source:
                    held = read_shard(source, path / shard).num_rows
            except (OSError, InputError):
                continue  # missing or corrupt: check_files has said so
            if held != declared:
                problems.append(
                    f"{path / CARD_NAME} gives the {name} shard {shard} {declared} rows, but it "
                    f"holds {held}; the card or the shard was edited. Re-run `edopipe export`."
                )
    return problems
