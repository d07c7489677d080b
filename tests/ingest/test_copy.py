"""Ingesting an edopipe episode: salvage keeps only what is proven intact and counts the rest."""

from __future__ import annotations

from pathlib import Path

import pytest

from edopipe.cli.app import main
from edopipe.io import episodes
from edopipe.io.mcapfile import McapFile
from edopipe.io.mcapinfo import validate
from tests.conftest import write_episode


def _messages(path: Path) -> set[tuple[str, int, bytes]]:
    with McapFile(path) as f:
        return {
            (f.channels[r.channel_id].topic, r.log_time, r.data)
            for k, r in f.walk(salvage=True)
            if k == "message"
        }


def test_salvage_drops_a_flipped_chunk_whole_and_says_what_it_lost(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = write_episode(tmp_path / "src" / "e.mcap")
    with McapFile(src) as f:
        f.check()
        assert f._chunks is not None
        at, chunk = sorted(f._chunks.items())[-1]  # the last light topic's chunk
        topic = f.channels[next(iter(chunk.index))].topic
        n = sum(len(e) for _o, e in chunk.index.values())
    data = bytearray(src.read_bytes())
    data[at + chunk.length - 5] ^= 0x20  # one bit of its compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert (
        main(["ingest", str(bad), "--sample-id", "s001", "--env", "bandage", "--out", str(out)])
        == 1
    )
    assert f"byte {at}" in capsys.readouterr().err
    rc = main(
        [
            "ingest",
            str(bad),
            "--sample-id",
            "s001",
            "--env",
            "bandage",
            "--salvage",
            "--out",
            str(out),
        ]
    )
    assert rc == 3
    err = " ".join(capsys.readouterr().err.split())  # as one line, however rich wraps it
    assert f"lost {n} message(s) ({topic}: {n})" in err and "kept" in err
    copy = out / "s001.bandage.mcap"
    assert validate(copy) == []
    kept = _messages(copy)
    original = _messages(src)
    assert kept < original and len(original - kept) == n
    assert all(t == topic for t, _ts, _d in original - kept)
    with episodes.open(copy) as ep:
        notes = ep.meta.config["ingest"]["notes"]
    assert any("not proven intact" in note for note in notes)  # the metadata was rebuilt


def test_nothing_recoverable_is_an_error_and_writes_nothing(tmp_path: Path) -> None:
    src = write_episode(tmp_path / "src" / "e.mcap")
    with McapFile(src) as f:
        f.check()
        assert f._chunks is not None
        first = min(f._chunks)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: first + 20])  # header, metadata, a chunk's first bytes
    out = tmp_path / "out"
    assert (
        main(
            [
                "ingest",
                str(cut),
                "--sample-id",
                "s001",
                "--env",
                "bandage",
                "--salvage",
                "--out",
                str(out),
            ]
        )
        == 1
    )
    assert not out.exists() or not list(out.glob("*.mcap"))


def test_a_cut_episode_keeps_its_metadata_and_complete_messages(tmp_path: Path) -> None:
    src = write_episode(tmp_path / "src" / "e.mcap")
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    assert main(["ingest", str(cut), "--salvage", "--out", str(out)]) == 3  # named by its meta
    copy = out / "s001.bandage.mcap"
    assert _messages(copy) <= _messages(src)
    with episodes.open(copy) as ep, episodes.open(src) as orig:
        assert ep.meta.physical == orig.meta.physical
