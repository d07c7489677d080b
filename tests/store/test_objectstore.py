"""A store addressed by URL (fsspec): push to and pull from memory://, a version visible only
with its manifest, the lock's lease, and schemes that are unknown or not installed."""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

import fsspec
import pytest

from edopipe.cli.app import main
from edopipe.errors import LockedError, UsageError
from edopipe.pipeline.runner import RunReport, run
from edopipe.store.objectstore import LOCK_NAME, ObjectStore
from edopipe.store.remote import pull, push
from edopipe.store.urls import open_store
from tests.pipeline.test_runner import toy, toy_file  # noqa: F401 (toy: a fixture)


@pytest.fixture
def memory() -> Iterator[str]:
    """A fresh memory:// bucket, emptied afterwards (fsspec's memory filesystem is global)."""
    fs = fsspec.filesystem("memory")
    url = f"memory://edopipe-test-{time.monotonic_ns()}"
    yield url
    if fs.exists(url):
        fs.rm(url.removeprefix("memory://"), recursive=True)


@pytest.fixture
def store(request: pytest.FixtureRequest, tmp_path: Path) -> tuple[Path, RunReport]:
    """A store with one run of the toy pipeline of tests.pipeline.test_runner."""
    request.getfixturevalue("toy")
    return tmp_path / "store", run(toy_file(tmp_path))


def _files(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    }


def test_push_to_a_url_and_pull_back_give_the_same_bytes(
    store: tuple[Path, RunReport], memory: str, tmp_path: Path
) -> None:
    src, first = store
    r = push(src, memory)
    assert len(r.copied) == len(first.stages) and not r.lossy
    assert push(src, memory).copied == ()  # the remote holds them complete
    back = pull(memory, tmp_path / "back")
    assert not back.lossy
    assert _files(tmp_path / "back") == _files(src)
    remote = open_store(memory)
    assert isinstance(remote, ObjectStore) and remote.ref_names() == ["toy"]


def test_a_version_without_its_manifest_is_not_there(
    store: tuple[Path, RunReport], memory: str
) -> None:
    src, first = store
    push(src, memory)
    remote = open_store(memory)
    stage, vid = first.stages[0].stage, first.stages[0].version_id
    assert remote.has(stage, vid)
    fs = fsspec.filesystem("memory")
    fs.rm(f"{memory.removeprefix('memory://')}/{stage}/{vid}/manifest.json")
    assert not remote.has(stage, vid) and (stage, vid) not in remote.versions()
    again = push(src, memory)
    assert [c.path for c in again.copied] == [f"{stage}/{vid}"]  # copied again, manifest last


def test_the_lock_is_a_lease(memory: str) -> None:
    remote = open_store(memory)
    assert isinstance(remote, ObjectStore)
    key = f"{remote.root}/{LOCK_NAME}"
    with remote.lock():
        with pytest.raises(LockedError, match="is being written by another push or pull"):
            with remote.lock():
                pass
    assert not remote.fs.exists(key)
    with remote.fs.open(key, "wb") as f:  # a writer that died an hour ago
        f.write(json.dumps({"pid": 1, "expires": time.time() - 3600}).encode())
    with remote.lock():
        assert json.loads(remote.fs.cat_file(key))["expires"] > time.time()


def test_unknown_or_missing_schemes_are_usage_errors_that_create_nothing(
    store: tuple[Path, RunReport], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    src, _ = store
    with pytest.raises(UsageError, match=r"unknown scheme 'nosuch'"):
        open_store("nosuch://bucket/x")
    with pytest.raises(UsageError, match=r"needs the gs:// backend.*pip install 'edopipe\[gcs\]'"):
        open_store("gs://bucket/x")  # gcsfs is not installed here
    monkeypatch.chdir(tmp_path)
    assert main(["push", str(src), "nosuch://bucket/x"]) == 2
    assert "unknown scheme 'nosuch'" in capsys.readouterr().err
    assert not (tmp_path / "nosuch:").exists()
    assert open_store("file://" + str(src)).label == str(src)


@contextlib.contextmanager
def _moto_bucket(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """An empty bucket on a new moto S3 server, reached as a lab reaches MinIO: the endpoint and
    credentials from the environment (AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...)."""
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://{host}:{port}")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    bucket = f"edopipe-test-{time.monotonic_ns()}"  # moto's buckets live as long as the process
    fs, _ = fsspec.core.url_to_fs(f"s3://{bucket}", skip_instance_cache=True)
    fs.mkdir(bucket)
    try:
        yield f"s3://{bucket}/store"
    finally:
        server.stop()


@pytest.fixture
def s3(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """An empty bucket on moto's S3 server (:func:`_moto_bucket`)."""
    with _moto_bucket(monkeypatch) as url:
        yield url


def test_a_store_opened_again_reads_the_endpoint_and_credentials_then_in_force(
    store: tuple[Path, RunReport], monkeypatch: pytest.MonkeyPatch
) -> None:
    """fsspec keeps one filesystem per set of arguments; a store opened after the environment
    changed (another endpoint, rotated credentials) must not reach the old one's server."""
    src, first = store
    with _moto_bucket(monkeypatch) as url:
        assert len(push(src, url).copied) == len(first.stages)
    with _moto_bucket(monkeypatch) as url:  # a new server on another port, the old one gone
        assert len(push(src, url).copied) == len(first.stages)


def test_push_to_s3_and_pull_back_with_the_lock_held_by_a_conditional_write(
    store: tuple[Path, RunReport], s3: str, tmp_path: Path
) -> None:
    src, first = store
    r = push(src, s3)
    assert len(r.copied) == len(first.stages) and not r.lossy
    assert push(src, s3).copied == ()
    assert not pull(s3, tmp_path / "back").lossy
    assert _files(tmp_path / "back") == _files(src)
    remote = open_store(s3)
    assert isinstance(remote, ObjectStore)
    with remote.lock():
        with pytest.raises(LockedError, match="is being written by another push or pull"):
            push(src, s3)
    secrets = (os.environ["AWS_ENDPOINT_URL"], os.environ["AWS_SECRET_ACCESS_KEY"] * 2, "AWS_")
    fs, root = fsspec.core.url_to_fs(s3)
    for key in fs.find(root):  # nothing of the endpoint or the credentials is in the store
        data = fs.cat_file(key)
        assert not any(x.encode() in data for x in secrets), key
