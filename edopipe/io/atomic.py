"""Atomic outputs: temporary file, fsync, rename; and an exclusive lock on an output store."""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterable, Iterator
from enum import Enum
from pathlib import Path
from typing import BinaryIO

from edopipe.errors import LockedError, OutputExistsError


def temp_path(final: Path) -> Path:
    """Temporary sibling of ``final``; never mistaken for a finished output."""
    return final.with_name(f".{final.name}.partial-{os.getpid()}")


def fsync_dir(path: Path) -> None:
    """Flush a directory entry to disk so a rename survives a crash."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Sync(Enum):
    """How much of an atomic write is flushed to disk."""

    FULL = "full"  # the file before its rename, then the directory entry
    FILE = "file"  # the file only: the caller syncs the directory after a later rename in it
    NONE = "none"  # nothing: scratch files that are read back and deleted
    DEFER = "defer"  # neither synced nor renamed: the finished temporary file awaits commit()


@contextlib.contextmanager
def atomic_output(
    final: Path, *, overwrite: bool = False, sync: Sync = Sync.FULL
) -> Iterator[BinaryIO]:
    """Open a temporary file that replaces ``final`` only when the block finishes cleanly.

    With ``Sync.DEFER`` the finished file stays at :func:`temp_path` for :func:`commit`.
    """
    final = Path(final)
    if final.exists() and not overwrite:
        raise OutputExistsError(
            f"{final} already exists; remove it or pass --overwrite to replace it."
        )
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(final)
    f = open(tmp, "wb")
    try:
        yield f
        f.flush()
        if sync in (Sync.FULL, Sync.FILE):
            os.fsync(f.fileno())
        f.close()
        if sync is Sync.DEFER:
            return
        os.replace(tmp, final)
        if sync is Sync.FULL:
            fsync_dir(final.parent)
    except BaseException:
        f.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def commit(tmp: Path, final: Path, *, sync_dir: bool = True) -> None:
    """Finish a deferred atomic write: fsync ``tmp``, rename it onto ``final``, sync the folder.

    Any process may commit a file another one wrote. On failure the temporary file is removed.
    """
    try:
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            Path(tmp).unlink()
        raise
    if sync_dir:
        fsync_dir(Path(final).parent)


def write_bytes_atomic(
    final: Path, data: bytes, *, overwrite: bool = False, sync: Sync = Sync.FULL
) -> None:
    """Write ``data`` to ``final`` atomically."""
    with atomic_output(final, overwrite=overwrite, sync=sync) as f:
        f.write(data)


def clear_stale_temps(folder: Path, names: Iterable[str]) -> None:
    """Remove the temporary files of ``folder/NAME`` left by processes that are gone.

    One listing of the folder, however many names: a killed run leaves them behind.
    """
    wanted = set(names)
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return
    for entry in entries:
        if not entry.name.startswith(".") or ".partial-" not in entry.name:
            continue
        name, pid = entry.name[1:].rsplit(".partial-", 1)
        if name in wanted and pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs (or may run: another user's); False only when provably gone.

    A zombie (dead, not yet reaped) counts as gone.
    """
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except OSError as err:
        return err.errno == errno.EPERM
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[-1].split()[:1]
    except OSError:
        return True
    return state != [b"Z"]


LOCK_NAME = ".edopipe.lock"


def lock_holder(directory: Path) -> int | None:
    """The pid recorded in ``directory``'s lock file (informational; the lock is the flock)."""
    try:
        text = (Path(directory) / LOCK_NAME).read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return int(text) if text.isdigit() else None


@contextlib.contextmanager
def store_lock(directory: Path) -> Iterator[Path]:
    """Hold ``directory/.edopipe.lock`` exclusively; refuse when another process holds it.

    The lock is an ``flock`` taken through :mod:`filelock`: atomic, and released by the kernel
    when its holder exits or is killed, so there is no stale lock to clear (a killed holder
    leaves the file, which is no lock). The file records the holder's pid, for messages only,
    and is removed on release.
    """
    from filelock import FileLock, Timeout

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_NAME
    lock = FileLock(path, timeout=0, is_singleton=False, thread_local=False)
    try:
        lock.acquire()
    except Timeout:
        pid = lock_holder(directory)
        who = f" (pid {pid})" if pid else ""
        raise LockedError(
            f"{directory} is locked by a running edopipe process{who}; wait for it to finish "
            "and run again, or write to another folder."
        ) from None
    try:
        with open(path, "r+", encoding="ascii") as f:
            f.write(str(os.getpid()))
            f.truncate()
        yield path
    finally:
        # Unlinked while still held: a taker that opened it just before sees a file with no
        # name left once it gets the flock, and filelock then does not count it as taken.
        with contextlib.suppress(OSError):
            path.unlink()
        lock.release()
