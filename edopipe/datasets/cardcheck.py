"""`edopipe verify` of an export that has no manifest: the dataset card and every shard."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from edopipe.datasets.export import read_card
from edopipe.datasets.versioning import (
    CARD_NAME,
    ID_LENGTH,
    FileEntry,
    check_files,
    read_json,
    version_id,
)
from edopipe.errors import InputError


def verify_export(path: Path) -> list[str]:
    """Every problem of an export without a manifest: the card and every shard.

    A card is only as good as what it can be checked against, since its digest is its own: so
    its version id is recomputed from the inputs, parameters and code version it records (an
    edited parameter or lineage, re-digested, no longer gives it), compared with the folder's
    name when that is a version id (a store entry), and the rows it gives each shard are
    counted in the shards. Every shard is rehashed even when the card fails.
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
    problems.extend(check_files(path, files))
    problems.extend(_card_consistency(path, data))
    return problems


def _card_consistency(path: Path, data: Mapping[str, Any]) -> list[str]:
    """What a re-digested card gets wrong: its version id, its folder name, its row counts."""
    card_file = path / CARD_NAME
    problems: list[str] = []
    vid = str(data.get("version_id"))
    try:
        lineage = data["lineage"]
        inputs = {str(e["file"]): str(e["content_hash"]) for e in lineage["episodes"]}
        inputs["split"] = str(lineage["split"]["id"])
        again = version_id("export", inputs, data["params"], str(data["code_version"]))
    except (KeyError, TypeError, InputError) as err:
        return [f"{card_file} lacks what its version id is made of ({err!r}); re-export."]
    if again != vid:
        problems.append(
            f"{card_file} was edited after export: its inputs, parameters and code version give "
            f"the version id {again}, but it records {vid}. Re-run `edopipe export`."
        )
    name = path.name
    if len(name) == ID_LENGTH and all(c in "0123456789abcdef" for c in name) and name != vid:
        problems.append(
            f"{card_file} records the version id {vid}, but its folder is the store entry "
            f"{name}; the card was replaced or edited. Rebuild the entry."
        )
    problems.extend(_row_counts(path, data))
    return problems


def _row_counts(path: Path, data: Mapping[str, Any]) -> list[str]:
    """Compare the rows the card gives each interaction shard with the rows it holds."""
    import pyarrow as pa

    problems: list[str] = []
    splits = data.get("splits")
    for name, entry in (splits or {}).items() if isinstance(splits, dict) else ():
        if not isinstance(entry, dict):
            continue
        shards, rows = entry.get("interactions") or [], entry.get("shard_rows") or []
        for shard, declared in zip(shards, rows, strict=False):
            try:
                with pa.memory_map(str(path / shard)) as source:
                    reader = pa.ipc.open_file(source)
                    held = sum(
                        reader.get_batch(i).num_rows for i in range(reader.num_record_batches)
                    )
            except (OSError, pa.ArrowException):
                continue  # missing or corrupt: check_files has said so
            if held != declared:
                problems.append(
                    f"{path / CARD_NAME} gives the {name} shard {shard} {declared} rows, but it "
                    f"holds {held}; the card or the shard was edited. Re-run `edopipe export`."
                )
    return problems
