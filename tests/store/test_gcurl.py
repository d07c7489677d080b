"""gc on object storage: what no ref and no --keep reaches goes, manifest first; a version
folder without its manifest goes only once it is older than the grace period; the lock holds."""

from __future__ import annotations

import time
from pathlib import Path

import fsspec
import pytest

from edopipe.cli.app import main
from edopipe.errors import LockedError
from edopipe.pipeline.runner import RunReport
from edopipe.store.gcurl import LEFTOVER_GRACE_S, gc_url
from edopipe.store.remote import push
from edopipe.store.urls import open_store
from tests.pipeline.test_runner import toy, toy_file  # noqa: F401 (toy: a fixture)
from tests.store.test_objectstore import memory, store  # noqa: F401 (fixtures)


def test_gc_keeps_what_the_refs_reach_and_removes_the_rest(
    store: tuple[Path, RunReport],  # noqa: F811
    memory: str,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    src, first = store
    push(src, memory)
    nodes = [(s.stage, s.version_id) for s in first.stages]
    report = gc_url(memory)
    assert report.removed == () and report.kept == len(nodes)
    fs = fsspec.filesystem("memory")
    fs.rm(f"{memory.removeprefix('memory://')}/refs/toy.json")
    last = f"{nodes[-1][0]}/{nodes[-1][1]}"
    kept = gc_url(memory, keep=[last], dry_run=True)
    assert kept.removed == () and kept.kept == len(nodes)  # the last one and all upstream of it
    assert main(["gc", memory, "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert f"would remove {last} (" in text and "no pipeline ref and no --keep reaches it" in text
    assert f"{memory}: {len(nodes)} folder(s), would free" in text
    assert set(open_store(memory).versions()) == set(nodes)  # a dry run removes nothing
    gone = gc_url(memory)
    assert sorted(r.path for r in gone.removed) == sorted(f"{s}/{v}" for s, v in nodes)
    assert open_store(memory).versions() == []
    assert not any(
        f"/{s}/{v}/" in k for k in fs.find(memory.removeprefix("memory://")) for s, v in nodes
    )


def test_a_version_without_its_manifest_goes_only_after_the_grace_period(
    store: tuple[Path, RunReport],  # noqa: F811
    memory: str,  # noqa: F811
) -> None:
    src, first = store
    push(src, memory)
    stage, vid = first.stages[0].stage, first.stages[0].version_id
    fs = fsspec.filesystem("memory")
    root = memory.removeprefix("memory://")
    fs.rm(f"{root}/{stage}/{vid}/manifest.json")  # a write that was cut before its manifest
    assert gc_url(memory).removed == ()  # perhaps a write in progress
    later = time.time() + LEFTOVER_GRACE_S + 3600
    report = gc_url(memory, now=later)
    assert [r.path for r in report.removed] == [f"{stage}/{vid}"]
    assert report.removed[0].why.startswith("no manifest: a write cut 25.0 h ago")
    assert not fs.exists(f"{root}/{stage}/{vid}")


def test_gc_waits_for_no_writer(
    store: tuple[Path, RunReport],  # noqa: F811
    memory: str,  # noqa: F811
) -> None:
    src, _ = store
    push(src, memory)
    with open_store(memory).lock():  # type: ignore[attr-defined]
        with pytest.raises(LockedError, match="is being written by another"):
            gc_url(memory)
