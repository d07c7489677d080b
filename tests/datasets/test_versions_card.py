"""`verify` of an export without manifest.json: card edits (re-digested) and every shard."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from edopipe.datasets.card import CARD_NAME
from edopipe.datasets.versions import verify
from edopipe.io.jsonio import digest, dump_json
from edopipe.store.files import file_entry


def edit_card(d: Path, change: object) -> None:
    """Apply ``change`` to the card of ``d`` and re-digest it, as a careful forger would."""
    card = json.loads((d / CARD_NAME).read_text())
    change(card)  # type: ignore[operator]
    card["digest"] = digest(card)
    (d / CARD_NAME).write_bytes(dump_json(card))


def test_an_edited_and_redigested_card_is_caught(sim_export: Path, tmp_path: Path) -> None:
    d = tmp_path / "export"
    shutil.copytree(sim_export, d)
    edit_card(d, lambda c: c["params"].__setitem__("datapoints", 99))
    (problem,) = verify(d)
    assert "dataset.json was edited after export: what it records (parameters, statistics" in (
        problem
    )
    assert "Re-run `edopipe export`" in problem


def test_both_a_tampered_card_and_a_tampered_shard_are_reported(
    sim_export: Path, tmp_path: Path
) -> None:
    d = tmp_path / "export"
    shutil.copytree(sim_export, d)
    card = json.loads((d / CARD_NAME).read_text())
    card["statistics"]["split"] = "val"  # edited, not re-digested
    (d / CARD_NAME).write_bytes(dump_json(card))
    shard = d / "test" / "interactions-00000.arrow"
    data = bytearray(shard.read_bytes())
    data[100] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = verify(d)
    assert any("was altered after export (its digest does not match)" in p for p in problems)
    assert any(p.startswith("test/interactions-00000.arrow") for p in problems)


def test_rows_the_card_claims_are_counted_in_the_shards(sim_export: Path, tmp_path: Path) -> None:
    d = tmp_path / "export"
    shutil.copytree(sim_export, d)
    edit_card(d, lambda c: c["splits"]["train"].__setitem__("shard_rows", [1]))
    problems = verify(d)
    assert any(
        "gives the train shard train/interactions-00000.arrow 1 rows, but it holds" in p
        for p in problems
    )


def test_a_card_in_a_store_entry_of_another_version_is_caught(
    sim_export: Path, tmp_path: Path
) -> None:
    d = tmp_path / "0123456789abcdef"
    shutil.copytree(sim_export, d)
    problems = verify(d)
    assert problems and "its folder is the store entry 0123456789abcdef" in problems[0]


def test_a_store_entry_is_checked_against_its_store_key(sim_export: Path, tmp_path: Path) -> None:
    key = "00112233445566ff"
    d = tmp_path / key
    shutil.copytree(sim_export, d)
    edit_card(d, lambda c: c.__setitem__("store_key", key))
    assert verify(d) == []  # the store key is not content: the dataset keeps its id
    moved = tmp_path / "ffeeddccbbaa9988"
    shutil.copytree(d, moved)
    (problem,) = verify(moved)
    assert f"records the store key {key}, but its folder is the store entry ffeeddccbbaa9988" in (
        problem
    )


def test_an_edited_lineage_or_file_record_is_caught(sim_export: Path, tmp_path: Path) -> None:
    d = tmp_path / "export"
    shutil.copytree(sim_export, d)
    edit_card(d, lambda c: c["lineage"]["episodes"][0].__setitem__("content_hash", "0" * 64))
    (problem,) = verify(d)
    assert "gives the content id" in problem
    e = tmp_path / "export2"
    shutil.copytree(sim_export, e)
    shard = e / "val" / "params.arrow"
    shard.write_bytes(shard.read_bytes().replace(b"s0", b"x0"))  # a sample renamed in place
    edit_card(e, lambda c: c["files"]["val/params.arrow"].update(file_entry(shard).to_json()))
    (problem,) = verify(e)
    assert "was edited after export" in problem and "gives the content id" in problem
