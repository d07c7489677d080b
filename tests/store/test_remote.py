"""edopipe.store.remote: push and pull between store folders, on a real store of toy stages."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from edopipe.cli.app import main
from edopipe.errors import (
    ConfigError,
    InputError,
    LockedError,
    LossyResult,
    UnknownChoiceError,
    UnsafeNameError,
)
from edopipe.pipeline.runner import RunReport, run
from edopipe.pipeline.status import State, status
from edopipe.store.remote import RefAction, TransferOptions, TransferProgress, pull, push
from edopipe.store.transport import safe_relpath
from tests.pipeline.test_runner import toy, toy_file  # noqa: F401 (toy: a fixture)


@pytest.fixture
def stages(request: pytest.FixtureRequest) -> None:
    """The three toy stages of tests.pipeline.test_runner (gen -> double -> total), registered."""
    request.getfixturevalue("toy")


def _files(root: Path) -> dict[str, bytes]:
    """Every plain file under ``root`` and its bytes."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.is_symlink()
    }


@pytest.fixture
def store(stages: None, tmp_path: Path) -> tuple[Path, RunReport]:
    """A store with one pipeline run (3 versions) and a ref of it."""
    report = run(toy_file(tmp_path))
    return tmp_path / "store", report


def test_push_then_pull_gives_the_same_bytes_and_a_repush_copies_nothing(
    store: tuple[Path, RunReport], tmp_path: Path
) -> None:
    src, first = store
    remote, fresh = tmp_path / "remote", tmp_path / "fresh"
    seen: list[TransferProgress] = []
    r = push(src, remote, TransferOptions(progress=seen.append))
    assert [c.path for c in r.copied] == sorted(f"{s.stage}/{s.version_id}" for s in first.stages)
    assert [(x.name, x.action) for x in r.refs] == [("toy", RefAction.WRITTEN)] and not r.lossy
    assert seen[-1].done_bytes == seen[-1].total_bytes > 0
    assert _files(remote) == _files(src)
    again = push(src, remote)
    assert again.copied == () and len(again.present) == 3
    assert again.refs[0].action is RefAction.UNCHANGED and not again.lossy
    p = pull(remote, fresh)
    assert len(p.copied) == 3 and not p.lossy
    assert _files(fresh) == _files(src)
    # the pulled store is what a run would have left: every stage cached
    st = status(toy_file(tmp_path), store=fresh)
    assert [s.state for s in st.stages] == [State.CACHED] * 3 and st.ref


def test_dry_run_lists_and_copies_nothing(
    store: tuple[Path, RunReport], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src, first = store
    remote = tmp_path / "remote"
    r = push(src, remote, TransferOptions(dry_run=True))
    assert len(r.copied) == 3 and r.refs[0].action is RefAction.WRITTEN and r.dry_run
    assert not remote.exists()
    assert main(["push", str(src), str(remote), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" (")[0] for line in lines[:3]] == sorted(
        f"would copy {s.stage}/{s.version_id}" for s in first.stages
    )
    assert lines[3] == "would write refs/toy.json"
    assert "3 version(s) would copy" in lines[-1] and "0 failed" in lines[-1]
    assert not remote.exists()


def test_a_damaged_file_at_the_remote_is_refused_on_pull_and_named(
    store: tuple[Path, RunReport], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src, first = store
    remote, fresh = tmp_path / "remote", tmp_path / "fresh"
    push(src, remote)
    gen_dir = remote / "gen" / first.stages[0].version_id
    data = bytearray((gen_dir / "item2.txt").read_bytes())
    data[0] ^= 0x01
    (gen_dir / "item2.txt").write_bytes(bytes(data))
    r = pull(remote, fresh)
    gen_path = f"gen/{first.stages[0].version_id}"
    assert [f.path for f in r.failed] == [gen_path, "refs/toy.json"]
    assert "item2.txt: the content changed, first difference at byte 0" in r.failed[0].message
    # the others arrived; nothing of the damaged one is visible, and no ref points at it
    assert len(r.copied) == 2 and not (fresh / gen_path).exists()
    assert [p.name for p in (fresh / "gen").iterdir()] == []
    assert not (fresh / "refs" / "toy.json").exists()
    with pytest.raises(LossyResult, match=f"{gen_path}: .*item2.txt: the content changed"):
        r.raise_for_failures()
    assert main(["pull", str(remote), str(tmp_path / "other")]) == 3
    assert "item2.txt" in capsys.readouterr().err


def test_a_ref_path_with_dotdot_is_refused(store: tuple[Path, RunReport], tmp_path: Path) -> None:
    src, _ = store
    ref = json.loads((src / "refs" / "toy.json").read_text())
    ref["stages"][0]["path"] = "../../escape"
    (src / "refs" / "evil.json").write_text(json.dumps(ref))
    ref["stages"][0]["stage"] = ".."
    (src / "refs" / "evil2.json").write_text(json.dumps(ref))
    remote = tmp_path / "remote"
    r = push(src, remote)
    failed = {f.path: f.message for f in r.failed}
    assert "the path '../../escape' is not gen/" in failed["refs/evil.json"]
    assert "the stage '..' is not a safe name" in failed["refs/evil2.json"]
    assert sorted(p.name for p in (remote / "refs").iterdir()) == ["toy.json"]
    assert not (tmp_path / "escape").exists() and r.lossy


def test_unsafe_names_and_links_in_a_manifest_are_refused(
    store: tuple[Path, RunReport], tmp_path: Path
) -> None:
    src, first = store
    total_dir = src / "total" / first.stages[2].version_id
    outside = tmp_path / "secret.txt"
    outside.write_text("6\n")
    (total_dir / "total.txt").unlink()
    os.symlink(outside, total_dir / "total.txt")
    r = push(src, tmp_path / "remote")
    assert [f.path for f in r.failed] == [f"total/{first.stages[2].version_id}", "refs/toy.json"]
    assert "symbolic link" in r.failed[0].message and len(r.copied) == 2


def test_an_incomplete_version_at_the_destination_is_replaced(
    store: tuple[Path, RunReport], tmp_path: Path
) -> None:
    src, first = store
    remote = tmp_path / "remote"
    push(src, remote)
    vid = first.stages[1].version_id
    (remote / "double" / vid / "manifest.json").unlink()
    (remote / "double" / vid / "junk.txt").write_text("left over")
    r = push(src, remote)
    assert [c.path for c in r.copied] == [f"double/{vid}"]
    assert "has no manifest.json" in (r.copied[0].replaced or "")
    assert _files(remote) == _files(src)
    assert sorted(p.name for p in (remote / "double").iterdir()) == [vid]


def test_pipelines_keep_and_a_differing_ref(
    stages: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src, remote = tmp_path / "store", tmp_path / "remote"
    old = run(toy_file(tmp_path))
    new = run(toy_file(tmp_path, double={"factor": 3}))
    with pytest.raises(UnknownChoiceError, match="no ref of the pipeline 'tyo'.*Did you mean"):
        push(src, remote, TransferOptions(pipelines=["tyo"]))
    with pytest.raises(ConfigError, match="--keep 'total/nope' names no version in"):
        push(src, remote, TransferOptions(keep=["total/nope"]))
    r = push(src, remote, TransferOptions(pipelines=["toy"]))
    assert sorted(c.path for c in r.copied) == sorted(
        f"{s.stage}/{s.version_id}" for s in new.stages
    )
    # --keep reaches an old version and what is upstream of it
    old_total = f"total/{old.stages[2].version_id}"
    r = push(src, remote, TransferOptions(keep=[old_total]))
    assert sorted(c.path for c in r.copied) == sorted(
        f"{s.stage}/{s.version_id}" for s in old.stages[1:]
    )
    # the remote's ref differs from the local one: kept unless --overwrite
    ref = remote / "refs" / "toy.json"
    ref.write_bytes((src / "refs" / "toy.json").read_bytes().replace(b'"complete"', b'"completed"'))
    r = push(src, remote)
    assert r.refs[0].action is RefAction.KEPT and "pass --overwrite" in r.failed[0].message
    assert main(["push", str(src), str(remote), "--json"]) == 3
    data = json.loads(capsys.readouterr().out)
    assert data["schema"] == "edopipe.transfer" and data["ok"] is False
    assert set(data) == {
        "schema",
        "schema_version",
        "direction",
        "source",
        "destination",
        "dry_run",
        "ok",
        "bytes",
        "copied",
        "present",
        "refs",
        "failed",
    }
    assert data["refs"] == [{"name": "toy", "path": "refs/toy.json", "action": "kept"}]
    assert main(["push", str(src), str(remote), "--overwrite"]) == 0
    assert ref.read_bytes() == (src / "refs" / "toy.json").read_bytes()


def test_a_locked_destination_is_refused_and_left_as_it_was(
    store: tuple[Path, RunReport], tmp_path: Path
) -> None:
    from tests.io.test_atomic import hold

    src, _ = store
    remote = tmp_path / "remote"
    remote.mkdir()
    holder = hold(remote)
    try:
        with pytest.raises(
            LockedError, match=f"is locked by a running edopipe process \\(pid {holder.pid}\\)"
        ):
            push(src, remote)
    finally:
        holder.kill()
        holder.wait()
    assert sorted(p.name for p in remote.iterdir()) in ([], [".edopipe.lock"])
    with pytest.raises(InputError, match="The store .*nope does not exist"):
        pull(tmp_path / "nope", src)


@given(st.text(alphabet="ab./\\\x00-_ ", max_size=12))
def test_a_file_name_from_a_manifest_never_leaves_the_version(rel: str) -> None:
    root = Path("/store/stage/version")
    try:
        parts = safe_relpath(rel, "test")
    except UnsafeNameError:
        return
    path = root.joinpath(*parts)
    assert os.path.normpath(path) == str(path) and path.is_relative_to(root) and path != root
    assert not any(p.startswith(".") for p in parts)


def test_the_progress_bar_appears_for_more_than_a_few_versions() -> None:
    import io

    from rich.console import Console

    from edopipe.cli.output import transfer_bar

    for versions, drawn in ((3, False), (4, True)):
        buf = io.StringIO()
        with transfer_bar(Console(file=buf, width=100)) as bar:
            bar(TransferProgress(10, 20, 0, versions, "gen/abc"))
            bar(TransferProgress(20, 20, versions - 1, versions, "total/def"))
        assert ("copy" in buf.getvalue()) is drawn, buf.getvalue()


def test_a_version_with_other_content_at_the_destination_is_replaced_even_at_equal_sizes(
    store: tuple[Path, RunReport], tmp_path: Path
) -> None:
    """Complete is judged by content hashes: a destination whose version lists other SHA-256s
    than the source's (files of the same sizes, made by other code under the same id) is
    replaced, not taken as holding the version."""
    import dataclasses

    from edopipe.store.files import MANIFEST_NAME, file_entry
    from edopipe.store.manifest import Manifest

    src, first = store
    remote = tmp_path / "remote"
    push(src, remote)
    vid = first.stages[1].version_id
    folder = remote / "double" / vid
    m = Manifest.read(folder / MANIFEST_NAME)
    rel = sorted(m.files)[0]
    data = bytearray((folder / rel).read_bytes())
    data[0] ^= 0x01  # the same size, another byte
    (folder / rel).write_bytes(bytes(data))
    files = {**m.files, rel: file_entry(folder / rel)}
    (folder / MANIFEST_NAME).write_bytes(dataclasses.replace(m, files=files).to_bytes())
    r = push(src, remote)
    assert [c.path for c in r.copied] == [f"double/{vid}"]
    assert f"its content differs from the source's ({rel})" in (r.copied[0].replaced or "")
    assert _files(remote) == _files(src)
