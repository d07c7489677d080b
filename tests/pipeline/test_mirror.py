"""A pipeline whose store is a URL: the stages run into a local copy, every finished version is
pushed to the URL (manifest last), a stage the URL holds complete is not run again from any
machine, what a running stage reads is fetched first, and the URL's lock refuses a second run."""

from __future__ import annotations

from pathlib import Path

import fsspec
import pytest

from edopipe.errors import LockedError
from edopipe.pipeline.runner import StageStatus, run
from edopipe.store.urls import open_store
from tests.pipeline.test_runner import toy, toy_file  # noqa: F401 (toy: a fixture)
from tests.store.test_objectstore import memory, s3  # noqa: F401 (fixtures)


def _objects(url: str) -> dict[str, bytes]:
    fs, root = fsspec.core.url_to_fs(url)
    return {k.removeprefix(root).lstrip("/"): fs.cat_file(k) for k in fs.find(root)}


def _folder(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    }


def _fresh_cache(monkeypatch: pytest.MonkeyPatch, where: Path) -> None:
    """Another machine: an empty local cache of every store."""
    monkeypatch.setenv("EDOPIPE_CACHE_DIR", str(where))


def test_a_url_store_gets_the_bytes_of_a_folder_store_and_serves_every_machine(
    toy: list[str],  # noqa: F811
    memory: str,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    here = run(toy_file(tmp_path))  # into the folder store beside the file
    toy.clear()
    _fresh_cache(monkeypatch, tmp_path / "cache-a")
    first = run(toy_file(tmp_path), store=memory)
    assert first.ran == ["gen", "double", "total"] and toy == ["gen", "double", "total"]
    assert [s.version_id for s in first.stages] == [s.version_id for s in here.stages]
    assert _objects(memory) == _folder(tmp_path / "store")  # the same bytes, refs included
    # another machine: nothing runs, nothing is fetched
    toy.clear()
    _fresh_cache(monkeypatch, tmp_path / "cache-b")
    again = run(toy_file(tmp_path), store=memory)
    assert again.skipped == ["gen", "double", "total"] and toy == []
    assert all(f"held complete at {memory}" in line for line in again.lines())
    assert not any((tmp_path / "cache-b").rglob("total.txt"))
    # the last version lost at the URL: only it runs, after what it reads is fetched
    fs = fsspec.filesystem("memory")
    last = first.stages[-1]
    fs.rm(f"{memory.removeprefix('memory://')}/{last.stage}/{last.version_id}/manifest.json")
    toy.clear()
    _fresh_cache(monkeypatch, tmp_path / "cache-c")
    third = run(toy_file(tmp_path), store=memory)
    assert third.ran == ["total"] and toy == ["total"]
    assert [s.status for s in third.stages][:2] == [StageStatus.SKIPPED] * 2
    assert _objects(memory) == _folder(tmp_path / "store")


def test_a_second_run_on_a_url_store_is_refused_while_one_holds_it(
    toy: list[str],  # noqa: F811
    memory: str,  # noqa: F811
    tmp_path: Path,
) -> None:
    with open_store(memory).lock():
        with pytest.raises(LockedError, match="is being written by another"):
            run(toy_file(tmp_path), store=memory)
    assert toy == [] and open_store(memory).versions() == []


def test_a_pipeline_names_an_s3_store_and_its_endpoint(
    toy: list[str],  # noqa: F811
    s3: str,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import os

    endpoint = os.environ["AWS_ENDPOINT_URL"]
    monkeypatch.delenv("AWS_ENDPOINT_URL")  # the pipeline file names it, as for MinIO
    _fresh_cache(monkeypatch, tmp_path / "cache")
    path = toy_file(tmp_path)
    text = path.read_text().replace(
        'store = "store"', f'store = "{s3}"\nendpoint_url = "{endpoint}"'
    )
    path.write_text(text)
    report = run(path)
    assert report.ran == ["gen", "double", "total"]
    remote = open_store(s3, {"endpoint_url": endpoint})
    assert sorted(remote.versions()) == sorted((s.stage, s.version_id) for s in report.stages)
    assert remote.ref_names() == ["toy"]
    fs, root = fsspec.core.url_to_fs(s3, endpoint_url=endpoint)
    for key in fs.find(root):  # the endpoint is in no object
        assert endpoint.encode() not in fs.cat_file(key), key


def test_status_of_a_url_store_is_read_at_the_url(
    toy: list[str],  # noqa: F811
    memory: str,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from edopipe.pipeline.status import State, status

    _fresh_cache(monkeypatch, tmp_path / "cache-a")
    first = run(toy_file(tmp_path), store=memory)
    _fresh_cache(monkeypatch, tmp_path / "cache-b")  # another machine, with no local copy
    st = status(toy_file(tmp_path), store=memory)
    assert [s.state for s in st.stages] == [State.CACHED] * 3 and st.ref
    last = first.stages[-1]
    fs = fsspec.filesystem("memory")
    fs.rm(f"{memory.removeprefix('memory://')}/{last.stage}/{last.version_id}/manifest.json")
    st = status(toy_file(tmp_path), store=memory)
    assert [s.state for s in st.stages] == [State.CACHED, State.CACHED, State.STALE]
    assert "is not in the store" in st.stages[-1].reasons[0].text


def test_a_store_url_out_of_reach_is_one_sentence_naming_it(
    toy: list[str],  # noqa: F811
    memory: str,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from edopipe.errors import EdopipeError
    from edopipe.store.objectstore import ObjectStore

    def refused(*_: object) -> bool:
        raise PermissionError("Access Denied")

    monkeypatch.setattr(ObjectStore, "has", refused)
    _fresh_cache(monkeypatch, tmp_path / "cache")
    with pytest.raises(EdopipeError, match=rf"Could not read gen/\w+ at {memory} \(Permission"):
        run(toy_file(tmp_path), store=memory)


def test_an_upload_cut_during_a_run_leaves_no_version_half_there_and_a_rerun_completes(
    toy: list[str],  # noqa: F811
    memory: str,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from edopipe.errors import EdopipeError
    from edopipe.store.objectstore import ObjectStore

    clean = run(toy_file(tmp_path))  # the bytes a finished run gives, in a folder store
    real = ObjectStore.put_version

    def cut(self: ObjectStore, copy: object) -> None:  # the network goes after one file
        if getattr(copy, "node", ("",))[0] != "double":
            return real(self, copy)  # type: ignore[arg-type]
        opened = self.fs.open
        files = []

        def open_(key: str, mode: str = "rb", **kw: object) -> object:
            if "w" in mode:
                files.append(key)
                if len(files) > 1:
                    raise ConnectionResetError(104, "Connection reset by peer")
            return opened(key, mode, **kw)

        monkeypatch.setattr(self.fs, "open", open_)
        try:
            return real(self, copy)  # type: ignore[arg-type]
        finally:
            monkeypatch.setattr(self.fs, "open", opened)

    monkeypatch.setattr(ObjectStore, "put_version", cut)
    _fresh_cache(monkeypatch, tmp_path / "cache-a")
    toy.clear()
    with pytest.raises(EdopipeError, match=rf"Could not push double/\w+ to {memory} "):
        run(toy_file(tmp_path), store=memory)
    url = open_store(memory)
    # what was cut is not there: no manifest, so no reader sees it; no ref was written
    assert [stage for stage, _ in url.versions()] == ["gen"]
    assert [stage for (stage, _), _, _ in url.leftovers()] == ["double"]  # gc's, once old
    assert not any(k.startswith("refs/") for k in _objects(memory))
    assert any(k.startswith("double/") for k in _objects(memory))  # its first file only
    # the network back, another machine: gen is held complete, the rest runs and is pushed
    monkeypatch.setattr(ObjectStore, "put_version", real)
    _fresh_cache(monkeypatch, tmp_path / "cache-b")
    toy.clear()
    again = run(toy_file(tmp_path), store=memory)
    assert again.skipped == ["gen"] and toy == ["double", "total"]
    assert [s.version_id for s in again.stages] == [s.version_id for s in clean.stages]
    assert _objects(memory) == _folder(tmp_path / "store")


KILLED_DRIVER = """
import sys
from pathlib import Path

from edopipe.pipeline.runner import run
from edopipe.pipeline.spec import registered
from tests.pipeline import test_runner as toy

toy.KILL["total"] = True  # the stage kills its own process: a driver killed mid-stage
with (
    registered("gen", toy.gen, "1", consumes=(), produces="raw"),
    registered("double", toy.double, "1", consumes=("raw",), produces="mid"),
    registered("total", toy.total, "1", consumes=("mid",), produces="final"),
):
    run(Path(sys.argv[1]), store=sys.argv[2])
"""


def test_a_driver_killed_mid_stage_keeps_what_it_pushed_and_its_lease_runs_out(
    toy: list[str],  # noqa: F811
    s3: str,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import json
    import os
    import subprocess
    import sys
    import time

    from edopipe.store.objectstore import LOCK_NAME
    from tests.pipeline.test_runner import ROOT

    clean = run(toy_file(tmp_path))  # the bytes a finished run gives, in a folder store
    script = tmp_path / "driver.py"
    script.write_text(KILLED_DRIVER)
    env = {**os.environ, "EDOPIPE_CACHE_DIR": str(tmp_path / "cache-a"), "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, str(script), str(toy_file(tmp_path)), s3],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == -9, done.stderr[-2000:]
    url = open_store(s3)
    # what finished before the kill is at the URL, complete; the stage it was in is not
    assert sorted(stage for stage, _ in url.versions()) == ["double", "gen"]
    assert url.ref_names() == []
    # the dead driver's lease still holds the store: a rerun is refused and says for how long
    _fresh_cache(monkeypatch, tmp_path / "cache-b")
    toy.clear()
    with pytest.raises(LockedError, match="A lock lapses 600 s after its writer stopped"):
        run(toy_file(tmp_path), store=s3)
    assert toy == []
    # the lease runs out (as ten minutes would): the rerun runs only the stage that was cut
    key = f"{url.root}/{LOCK_NAME}"
    held = json.loads(url.fs.cat_file(key))
    url.fs.pipe_file(key, json.dumps({**held, "expires": time.time() - 1}).encode())
    again = run(toy_file(tmp_path), store=s3)
    assert again.skipped == ["gen", "double"] and toy == ["total"]
    assert [s.version_id for s in again.stages] == [s.version_id for s in clean.stages]
    assert sorted(url.versions()) == sorted((s.stage, s.version_id) for s in clean.stages)
    assert url.ref_names() == ["toy"] and not url.fs.exists(key)
