"""Version ids, manifests, verify (naming the changed byte), diff and lineage."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from edopipe.datasets import export, split
from edopipe.datasets.versions import diff, lineage, verify
from edopipe.errors import CorruptFileError, InputError
from edopipe.io import episodes
from edopipe.store.files import BLOCK_SIZE, MANIFEST_NAME
from edopipe.store.ids import version_id
from edopipe.store.manifest import InputRef, Manifest, write_manifest
from tests.datasets.fixtures import write_processed


def test_version_id_depends_on_inputs_params_and_code() -> None:
    base = version_id("export", {"a": "1", "b": "2"}, {"rows": 8}, "1")
    assert base == version_id("export", {"b": "2", "a": "1"}, {"rows": 8}, "1")
    assert len(base) == 16 and int(base, 16) >= 0
    assert base != version_id("export", {"a": "1", "b": "3"}, {"rows": 8}, "1")
    assert base != version_id("export", {"a": "1", "b": "2"}, {"rows": 4}, "1")
    assert base != version_id("export", {"a": "1", "b": "2"}, {"rows": 8}, "2")
    assert base != version_id("split", {"a": "1", "b": "2"}, {"rows": 8}, "1")
    assert version_id("x", ["h2", "h1"], {}, "1") == version_id("x", ["h1", "h2"], {}, "1")
    assert version_id("x", [], {"r": (0.8, 0.2)}, "1") == version_id(
        "x", [], {"r": [0.8, 0.2]}, "1"
    )
    with pytest.raises(InputError, match="not plain JSON"):
        version_id("x", [], {"bad": float("nan")}, "1")


def _output(tmp_path: Path) -> Path:
    d = tmp_path / "out"
    (d / "sub").mkdir(parents=True)
    (d / "small.txt").write_bytes(b"hello world\n")
    (d / "sub" / "big.bin").write_bytes(bytes(range(256)) * (3 * BLOCK_SIZE // 256 + 7))
    write_manifest(
        d,
        stage="demo",
        version_id="0123456789abcdef",
        code_version="1",
        params={"k": 1},
        inputs=[InputRef("up/x", "ab" * 32, "up", "fedcba9876543210", "x")],
    )
    return d


def test_manifest_roundtrip_and_clean_verify(tmp_path: Path) -> None:
    d = _output(tmp_path)
    m = Manifest.read(d / MANIFEST_NAME)
    assert sorted(m.files) == ["small.txt", "sub/big.bin"]
    assert len(m.files["sub/big.bin"].blocks) == 4
    assert m.inputs[0].version_id == "fedcba9876543210" and m.params == {"k": 1}
    assert verify(d) == []
    data = json.loads((d / MANIFEST_NAME).read_text())
    assert {
        "stage",
        "version_id",
        "code_version",
        "params",
        "inputs",
        "files",
        "edopipe_version",
    } <= set(data)


@pytest.mark.parametrize("offset", [0, 5, BLOCK_SIZE - 1, BLOCK_SIZE + 12345, 3 * BLOCK_SIZE + 1])
def test_verify_names_a_flipped_byte(tmp_path: Path, offset: int) -> None:
    d = _output(tmp_path)
    p = d / "sub" / "big.bin"
    data = bytearray(p.read_bytes())
    old = data[offset]
    data[offset] ^= 0x10
    p.write_bytes(bytes(data))
    problems = verify(d)
    assert len(problems) == 1
    assert f"sub/big.bin: the content changed, first difference at byte {offset}: " in problems[0]
    assert (
        f"byte {offset} (0x{offset:x}) changed from 0x{old:02x} to 0x{old ^ 0x10:02x}"
        in problems[0]
    )


def test_verify_names_changed_ranges_missing_and_extra_files(tmp_path: Path) -> None:
    d = _output(tmp_path)
    p = d / "sub" / "big.bin"
    data = bytearray(p.read_bytes())
    data[BLOCK_SIZE + 10] ^= 1
    data[BLOCK_SIZE + 20] ^= 1
    p.write_bytes(bytes(data))
    (d / "small.txt").unlink()
    (d / "stray.txt").write_text("?")
    problems = verify(d)
    assert "small.txt is missing." in problems
    assert "stray.txt is not in the manifest (an unexpected file)." in problems
    big = next(x for x in problems if x.startswith("sub/big.bin"))
    assert f"first difference within bytes {BLOCK_SIZE}-{2 * BLOCK_SIZE - 1}" in big
    assert f"bytes {BLOCK_SIZE}-{2 * BLOCK_SIZE - 1} (block 1) changed" in big
    p.write_bytes(bytes(data[:100]))
    assert any("100 bytes, expected" in x and "truncated" in x for x in verify(d))


def test_an_altered_manifest_is_detected(tmp_path: Path) -> None:
    d = _output(tmp_path)
    data = json.loads((d / MANIFEST_NAME).read_text())
    data["params"]["k"] = 2
    (d / MANIFEST_NAME).write_text(json.dumps(data))
    assert "was altered after it was written" in verify(d)[0]
    with pytest.raises(CorruptFileError, match="altered"):
        Manifest.read(d / MANIFEST_NAME)


def test_verify_an_export_without_manifest(sim_export: Path, tmp_path: Path) -> None:
    d = tmp_path / "export"
    shutil.copytree(sim_export, d)
    assert verify(d) == []
    shard = d / "val" / "interactions-00000.arrow"
    data = bytearray(shard.read_bytes())
    data[777] ^= 0xFF
    shard.write_bytes(bytes(data))
    (problem,) = verify(d)
    assert problem.startswith("val/interactions-00000.arrow") and "byte 777 (0x309)" in problem
    assert verify(sim_export.parent / "split.json") == []
    (tmp_path / "nothing").mkdir()
    with pytest.raises(InputError, match="has no manifest.json, dataset.json or episodes"):
        verify(tmp_path / "nothing")


def test_verify_a_folder_of_episodes_by_their_hash_records(
    sim_episodes: Path, tmp_path: Path
) -> None:
    """A folder a single command wrote (episodes and their hash records, no manifest)."""
    d = tmp_path / "episodes"
    d.mkdir()
    for name in ("s001.pull.mcap", "s001.lift.mcap", "s002.pull.mcap"):
        shutil.copy(sim_episodes / name, d / name)
        with episodes.open(d / name) as ep:
            digest = ep.content_hash()
        record = episodes.hash_record_path(d / name)
        record.write_bytes(
            episodes.hash_record_bytes(d / name, digest, episodes.file_sha256(d / name))
        )
    assert verify(d) == []
    write_processed(d, "s001", "lift", stiffness=77.0, bending=0.5)  # rewritten, record kept
    episodes.hash_record_path(d / "s002.pull.mcap").unlink()
    changed, missing = verify(d)
    assert changed.startswith("s001.lift.mcap: its content hash ") and "differs from" in changed
    assert "the episode changed after it was written" in changed
    assert missing.startswith("s002.pull.mcap: its hash record s002.pull.mcap.sha256 is missing")


def test_diff_of_two_exports(sim_episodes: Path, tmp_path: Path) -> None:
    split([sim_episodes], tmp_path / "a.json", seed=0)
    split([sim_episodes], tmp_path / "b.json", seed=1)
    export([sim_episodes], tmp_path / "a.json", tmp_path / "A")
    export([sim_episodes], tmp_path / "b.json", tmp_path / "B", explore_length=20)
    dd = diff(tmp_path / "A", tmp_path / "B")
    assert not dd.identical
    keys = {p.key: (p.a, p.b) for p in dd.params}
    assert keys["split.seed"] == (0, 1)
    assert keys["export.explore_length"] == (30, 20)
    assert dd.moved and all(a != b for _, a, b in dd.moved)
    assert not dd.episodes_added and not dd.episodes_removed
    assert "positions" in dd.statistics_changed
    assert any(line.startswith("~ split.seed: 0 -> 1") for line in dd.lines())
    assert diff(tmp_path / "A", tmp_path / "A").identical


def test_diff_lists_added_and_removed_episodes(sim_episodes: Path, tmp_path: Path) -> None:
    e = tmp_path / "e"
    shutil.copytree(sim_episodes, e)
    for p in e.glob("s019.*"):
        p.unlink()
    for env in ("pull", "lift", "bandage"):
        write_processed(e, "z100", env, stiffness=30, bending=2)
    split([sim_episodes], tmp_path / "a.json")
    split([e], tmp_path / "b.json")
    dd = diff(tmp_path / "a.json", tmp_path / "b.json")
    assert dd.episodes_added == ("z100.bandage.mcap", "z100.lift.mcap", "z100.pull.mcap")
    assert dd.episodes_removed == ("s019.bandage.mcap", "s019.lift.mcap", "s019.pull.mcap")
    assert ("z100", dict(dd.samples_added)["z100"]) in dd.samples_added
    assert dict(dd.samples_removed).keys() == {"s019"}


def test_lineage_of_export_split_and_episodes(sim_export: Path, sim_episodes: Path) -> None:
    lin = lineage(sim_export)
    assert lin.stages() == ["simulate", "extract-graphs", "smooth-forces", "split", "export"]
    assert (
        lin.steps[-1].version_id
        == json.loads((sim_export / "dataset.json").read_text())["version_id"]
    )
    assert lin.steps[3].params["seed"] == 0
    assert all(isinstance(x, str) for x in lin.lines())
    sp = lineage(sim_export.parent / "split.json")
    assert sp.stages() == ["simulate", "extract-graphs", "smooth-forces", "split"]
    ep = lineage(sim_episodes)
    assert ep.stages() == ["simulate", "extract-graphs", "smooth-forces"]
    assert "60 episodes" in ep.steps[0].note
