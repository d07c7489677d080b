"""A store addressed by URL is verified where it lies: every file of every version against its
manifest, every ref against the versions held; one version alone by its URL."""

from __future__ import annotations

import json
from pathlib import Path

import fsspec
import pytest

from edopipe.cli.app import main
from edopipe.errors import UsageError
from edopipe.pipeline.runner import RunReport
from edopipe.store.remote import push
from edopipe.store.verify import verify_store
from tests.pipeline.test_runner import toy, toy_file  # noqa: F401 (toy: a fixture)
from tests.store.test_objectstore import memory, store  # noqa: F401 (fixtures)


def test_a_pushed_store_verifies_and_every_damage_is_named(
    store: tuple[Path, RunReport],  # noqa: F811
    memory: str,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    src, first = store
    push(src, memory)
    assert verify_store(memory) == []
    assert main(["verify", memory]) == 0
    assert "every file matches its recorded hash" in capsys.readouterr().out
    fs = fsspec.filesystem("memory")
    root = memory.removeprefix("memory://")
    out = first.stages[-1]
    version = f"{out.stage}/{out.version_id}"
    files = sorted(k for k in fs.find(f"{root}/{version}") if not k.endswith("manifest.json"))
    assert files, version
    victim = files[0]
    data = bytearray(fs.cat_file(victim))
    data[len(data) // 2] ^= 0x01  # one bit, same size
    fs.pipe_file(victim, bytes(data))
    rel = victim.split(f"{version}/", 1)[1]
    problems = verify_store(memory)
    assert problems == [
        f"{memory}/{version}: {rel} changed: its SHA-256 is not the manifest's; push or rerun "
        "that version again."
    ]
    assert verify_store(f"{memory}/{version}") == problems  # the version alone
    fs.pipe_file(victim, bytes(data) + b"tail")
    assert "bytes where the manifest lists" in verify_store(memory)[0]
    assert main(["verify", memory, "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and report["path"] == memory and len(report["problems"]) == 1


def test_a_ref_to_a_version_the_store_lacks_is_named(
    store: tuple[Path, RunReport],  # noqa: F811
    memory: str,  # noqa: F811
) -> None:
    src, first = store
    push(src, memory)
    fs = fsspec.filesystem("memory")
    root = memory.removeprefix("memory://")
    gone = first.stages[0]
    fs.rm(f"{root}/{gone.stage}/{gone.version_id}/manifest.json")  # an interrupted write
    problems = verify_store(memory)
    assert problems == [
        f"{memory}/refs/toy.json names {gone.stage}/{gone.version_id}, which the store does "
        "not hold complete."
    ]


def test_a_url_with_nothing_there_is_a_usage_error(memory: str) -> None:  # noqa: F811
    with pytest.raises(UsageError, match=r"holds no store version; give a store"):
        verify_store(f"{memory}/nothing/here")


def test_the_lineage_of_a_version_on_a_url_is_the_local_one(
    store: tuple[Path, RunReport],  # noqa: F811
    memory: str,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    from edopipe.datasets import lineage
    from edopipe.errors import InputError

    src, first = store
    push(src, memory)
    last = first.stages[-1]
    here = lineage(src / last.stage / last.version_id)
    there = lineage(f"{memory}/{last.stage}/{last.version_id}")
    assert there.lines() == here.lines() and len(there.steps) == len(first.stages)
    assert main(["lineage", f"{memory}/{last.stage}/{last.version_id}"]) == 0
    assert capsys.readouterr().out.split() == " ".join(here.lines()).split()
    with pytest.raises(InputError, match=r"is no version of a store; give STORE/STAGE/VERSION-ID"):
        lineage(f"{memory}/{last.stage}/0000000000000000")


def test_two_exports_at_a_url_diff_as_they_do_on_disk(
    sim_episodes: Path,
    memory: str,  # noqa: F811
    tmp_path: Path,
) -> None:
    from edopipe.datasets import diff, export, split
    from edopipe.store.manifest import write_manifest
    from edopipe.store.transport import FolderStore, VersionCopy
    from edopipe.store.urls import open_store

    local = tmp_path / "store"
    for vid, seed, length in (("aaaaaaaaaaaaaaaa", 0, 30), ("bbbbbbbbbbbbbbbb", 1, 20)):
        split([sim_episodes], tmp_path / f"{vid}.json", seed=seed)
        folder = local / "export" / vid
        export([sim_episodes], tmp_path / f"{vid}.json", folder, explore_length=length)
        m = write_manifest(folder, stage="export", version_id=vid, code_version="1", params={})
        open_store(memory).put_version(
            VersionCopy(("export", vid), m, FolderStore(local), lambda n: None)
        )
    here = diff(local / "export" / "aaaaaaaaaaaaaaaa", local / "export" / "bbbbbbbbbbbbbbbb")
    there = diff(f"{memory}/export/aaaaaaaaaaaaaaaa", f"{memory}/export/bbbbbbbbbbbbbbbb")
    assert not there.identical and there.params == here.params and there.moved == here.moved
    assert there.statistics_changed == here.statistics_changed
    assert diff(
        f"{memory}/export/aaaaaaaaaaaaaaaa", local / "export" / "aaaaaaaaaaaaaaaa"
    ).identical
    from edopipe.errors import InputError

    with pytest.raises(InputError, match=r"is no version of a store; give STORE/STAGE/VERSION-ID"):
        diff(f"{memory}/export/cccccccccccccccc", local / "export" / "aaaaaaaaaaaaaaaa")
