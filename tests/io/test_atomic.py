"""Atomic outputs and the output-store lock."""

from __future__ import annotations

import os
import subprocess
import sys
import time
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


HOLD = (
    "import sys, time; from pathlib import Path; from edopipe.io.atomic import store_lock\n"
    "with store_lock(Path(sys.argv[1])):\n"
    "    print('held', flush=True); time.sleep(30)\n"
)


def hold(directory: Path) -> subprocess.Popen[str]:
    """A process that holds the store lock of ``directory`` until killed."""
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(directory)], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
    return holder


def test_a_store_held_by_a_live_process_is_refused(tmp_path: Path) -> None:
    holder = hold(tmp_path)
    try:
        with pytest.raises(
            LockedError, match=rf"is locked by a running edopipe process \(pid {holder.pid}\); wait"
        ):
            with store_lock(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait()
    # killed, it holds nothing: the kernel released its lock
    with store_lock(tmp_path) as lock:
        assert lock.read_text() == str(os.getpid())
    assert not lock.exists()  # released: no pid left to mislead a reader


def test_a_lock_file_with_a_dead_pid_is_not_a_lock(tmp_path: Path) -> None:
    (tmp_path / ".edopipe.lock").write_text("999999999")
    with store_lock(tmp_path) as lock:
        assert lock.read_text() == str(os.getpid())


def _race(folder: Path) -> int:
    """Two threads take the lock of ``folder`` at once; the most that were inside together."""
    import threading

    count = threading.Lock()
    inside = [0, 0]  # now, most at once
    start = threading.Barrier(2)

    def take() -> None:
        start.wait()
        try:
            with store_lock(folder):
                with count:
                    inside[0] += 1
                    inside[1] = max(inside)
                time.sleep(0.001)
                with count:
                    inside[0] -= 1
        except LockedError:
            pass

    threads = [threading.Thread(target=take) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return inside[1]


def test_the_lock_is_never_held_twice(tmp_path: Path) -> None:
    """Two takers racing: never both inside (the old two-step lock let both in 16 of 200)."""
    assert all(_race(tmp_path / str(trial)) == 1 for trial in range(200))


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
