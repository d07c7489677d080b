"""Atomic outputs and the output-store lock."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from edopipe.errors import LockedError, OutputExistsError
from edopipe.io import atomic
from edopipe.io.atomic import Sync, atomic_output, store_lock, temp_path, write_bytes_atomic


def test_nothing_appears_until_the_block_finishes(tmp_path: Path) -> None:
    final = tmp_path / "out.bin"
    with atomic_output(final) as f:
        f.write(b"abc")
        assert not final.exists() and temp_path(final).exists()
    assert final.read_bytes() == b"abc" and not temp_path(final).exists()


def test_a_failed_block_leaves_neither_output_nor_temporary(tmp_path: Path) -> None:
    final = tmp_path / "out.bin"
    final.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_output(final, overwrite=True) as f:
        f.write(b"new")
        raise RuntimeError("stop")
    assert final.read_bytes() == b"old" and not temp_path(final).exists()


def test_an_existing_output_is_never_replaced_silently(tmp_path: Path) -> None:
    final = tmp_path / "out.bin"
    final.write_bytes(b"old")
    with pytest.raises(OutputExistsError, match=r"out\.bin already exists; remove it or pass"):
        write_bytes_atomic(final, b"new")
    write_bytes_atomic(final, b"new", overwrite=True)
    assert final.read_bytes() == b"new"


@pytest.mark.parametrize(
    ("sync", "files", "dirs"), [(Sync.FULL, 1, 1), (Sync.FILE, 1, 0), (Sync.NONE, 0, 0)]
)
def test_sync_flushes_what_it_says(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sync: Sync, files: int, dirs: int
) -> None:
    synced: list[str] = []
    fsync = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: synced.append("file") or fsync(fd))
    monkeypatch.setattr(atomic, "fsync_dir", lambda path: synced.append("dir"))
    write_bytes_atomic(tmp_path / "x", b"1", sync=sync)
    assert (synced.count("file"), synced.count("dir")) == (files, dirs)
    assert (tmp_path / "x").read_bytes() == b"1"


def test_a_store_held_by_a_live_process_is_refused(tmp_path: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / ".edopipe.lock").write_text(str(holder.pid))
        with pytest.raises(
            LockedError, match=rf"is locked by a running edopipe process \(pid {holder.pid}\)"
        ):
            with store_lock(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_is_cleared_and_the_lock_released(tmp_path: Path) -> None:
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    (tmp_path / ".edopipe.lock").write_text(dead.stdout.strip())
    with store_lock(tmp_path) as lock:
        assert lock.read_text() == str(os.getpid())
    assert not lock.exists()


def test_stale_temps_of_gone_processes_are_cleared_and_the_rest_kept(tmp_path: Path) -> None:
    import os

    from edopipe.io.atomic import clear_stale_temps

    gone = tmp_path / ".a.mcap.partial-999999999"
    alive = tmp_path / f".a.mcap.partial-{os.getppid()}"  # a running process
    other = tmp_path / ".b.mcap.partial-999999999"  # not asked for
    for p in (gone, alive, other):
        p.write_bytes(b"half")
    clear_stale_temps(tmp_path, ["a.mcap"])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([alive.name, other.name])
    clear_stale_temps(tmp_path / "missing", ["a.mcap"])  # no folder: nothing to do
