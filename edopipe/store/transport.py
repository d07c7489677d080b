"""How a store is read and written, whatever holds it: :class:`StoreTransport`, the methods
:func:`edopipe.store.remote.transfer` needs of a source and a destination, and
:class:`FolderStore`, the transport of a store folder (a local path or a mounted share).

Nothing read through a transport is trusted: stage, version and ref names must each be one
safe file name (:func:`safe_component`), a file a manifest lists a relative path of such
names (:func:`safe_relpath`), and no symbolic link is followed (``_open_beneath``)."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from edopipe.errors import (
    CorruptFileError,
    EdopipeError,
    InputError,
    UnsafeNameError,
)
from edopipe.io.atomic import fsync_dir, store_lock, write_bytes_atomic
from edopipe.store.files import BLOCK_SIZE, MANIFEST_NAME, check_files
from edopipe.store.gc import files_problem
from edopipe.store.layout import REFS_DIR, is_safe_name
from edopipe.store.manifest import Manifest

REF_SUFFIX = ".json"
Node = tuple[str, str]  # (stage, version id)


def safe_component(value: Any, what: str, where: str) -> str:
    """``value`` when it is one safe file name (a stage, version or ref name); else raise
    UnsafeNameError naming ``where``."""
    if not is_safe_name(value):
        raise UnsafeNameError(
            f"{where}: the {what} {value!r} is not a safe name (1-128 letters, digits, '.', "
            "'_' or '-', no '/' and no '..'), so it was not copied; fix the source store."
        )
    return value


def safe_relpath(value: Any, where: str) -> tuple[str, ...]:
    """The parts of a file's path inside a version, when it cannot leave the version folder;
    else raise UnsafeNameError naming ``where``."""
    parts = tuple(value.split("/")) if isinstance(value, str) else ()
    if (
        not parts
        or len(value) > 4096
        or any(
            not p or p.startswith(".") or "\\" in p or "\x00" in p or len(p) > 255 for p in parts
        )
    ):
        raise UnsafeNameError(
            f"{where}: the file name {value!r} is not a relative path inside the version (an "
            "absolute path, '..', a hidden or empty name), so the version was not copied; fix "
            "the source store."
        )
    return parts


@dataclass(frozen=True)
class VersionCopy:
    """One version to copy: which (``node``: stage and version id), its ``manifest`` as the
    source holds it, the ``source`` store, and ``advance``, called with the bytes of every
    block of the listed files copied."""

    node: Node
    manifest: Manifest
    source: StoreTransport
    advance: Callable[[int], None]


class StoreTransport(ABC):
    """What push and pull need of a store, whichever side of the copy it is on."""

    label: str
    """The store as messages name it (for a folder, its path; ``--keep FOLDER`` is resolved
    against it)."""

    @abstractmethod
    def exists(self) -> bool:
        """Whether the store is there at all."""

    @abstractmethod
    def ref_names(self) -> list[str]:
        """The names of the pipelines whose refs the store holds (``refs/<name>.json``)."""

    @abstractmethod
    def read_ref(self, name: str) -> bytes | None:
        """The bytes of ``refs/<name>.json``; None when there is none."""

    @abstractmethod
    def versions(self) -> list[Node]:
        """Every version folder of every stage (not the hidden ones a write leaves)."""

    @abstractmethod
    def manifest(self, stage: str, vid: str) -> Manifest | None:
        """The checked manifest of a version; None when the store has no such folder.

        Raise an EdopipeError when the folder is there but incomplete or unreadable, or its
        manifest names another version or an unsafe file.
        """

    @abstractmethod
    def open_file(self, stage: str, vid: str, rel: str) -> BinaryIO:
        """Open a file of a version for reading, never through a symbolic link."""

    def incomplete(self, stage: str, vid: str, expected: Manifest | None = None) -> str | None:
        """Why a version the store holds cannot be trusted as complete; None when it can.

        With ``expected`` (the source's manifest of the version, in a push or pull), the
        version must also hold the same content: every file with the SHA-256 the source lists,
        compared manifest to manifest (each store checked its files' hashes as they were
        written), never by sizes alone. Only called for versions :meth:`has` says are there."""
        try:
            m = self.manifest(stage, vid)
        except EdopipeError as err:
            return str(err)
        if m is None:
            return f"{stage}/{vid} is not there"
        if expected is not None:
            mine = {rel: e.sha256 for rel, e in m.files.items()}
            theirs = {rel: e.sha256 for rel, e in expected.files.items()}
            if mine != theirs:
                differ = sorted(
                    r for r in mine.keys() | theirs.keys() if mine.get(r) != theirs.get(r)
                )
                return f"its content differs from the source's ({', '.join(differ[:3])})"
        return self.files_problem(stage, vid, m)

    @abstractmethod
    def files_problem(self, stage: str, vid: str, m: Manifest) -> str | None:
        """Why the files ``m`` lists do not stand in the version as it says (missing, another
        size); None when they do."""

    @abstractmethod
    def has(self, stage: str, vid: str) -> bool:
        """Whether the store holds a folder for the version (complete or not)."""

    @abstractmethod
    def lock(self) -> contextlib.AbstractContextManager[Any]:
        """Hold the store exclusively while it is written (LockedError when it is held)."""

    @abstractmethod
    def put_version(self, copy: VersionCopy) -> None:
        """Copy a version from its source store, verify it here and only then make it
        visible (see :class:`VersionCopy`)."""

    @abstractmethod
    def put_ref(self, name: str, data: bytes) -> None:
        """Write ``refs/<name>.json`` atomically."""


class FolderStore(StoreTransport):
    """A store folder: local, or a mounted share."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.label = str(self.root)

    def exists(self) -> bool:
        return self.root.is_dir()

    def _refs(self) -> Path:
        refs = self.root / REFS_DIR
        if refs.is_symlink():
            raise UnsafeNameError(
                f"{refs} is a symbolic link; a store's refs must be a folder of its own."
            )
        return refs

    def ref_names(self) -> list[str]:
        refs = self._refs()
        if not refs.is_dir():
            return []
        return sorted(
            p.name[: -len(REF_SUFFIX)]
            for p in refs.iterdir()
            if p.name.endswith(REF_SUFFIX) and not p.name.startswith(".")
        )

    def read_ref(self, name: str) -> bytes | None:
        safe_component(name, "ref", f"{self.label}/{REFS_DIR}")
        try:
            with _open_beneath(self.root, (REFS_DIR, name + REF_SUFFIX), self.label) as f:
                return f.read()
        except FileNotFoundError:
            return None

    def versions(self) -> list[Node]:
        out: list[Node] = []
        if not self.root.is_dir():
            return out
        for stage_dir in sorted(self.root.iterdir()):
            name = stage_dir.name
            if name == REFS_DIR or name.startswith(".") or not is_safe_name(name):
                continue
            if stage_dir.is_symlink() or not stage_dir.is_dir():
                continue
            for v in sorted(stage_dir.iterdir()):
                if is_safe_name(v.name) and v.is_dir() and not v.is_symlink():
                    out.append((name, v.name))
        return out

    def _folder(self, stage: str, vid: str) -> Path:
        safe_component(stage, "stage", self.label)
        safe_component(vid, "version id", f"{self.label}/{stage}")
        for p in (self.root / stage, self.root / stage / vid):
            if p.is_symlink():
                raise UnsafeNameError(
                    f"{p} is a symbolic link; a store's stage and version folders must be "
                    "folders of their own, so it is not used; replace the link by the folder."
                )
        return self.root / stage / vid

    def has(self, stage: str, vid: str) -> bool:
        folder = self._folder(stage, vid)
        return folder.exists() or folder.is_symlink()

    def manifest(self, stage: str, vid: str) -> Manifest | None:
        folder = self._folder(stage, vid)
        where = f"{self.label}/{stage}/{vid}"
        if not folder.is_dir():
            return None
        path = folder / MANIFEST_NAME
        if path.is_symlink() or not path.is_file():
            raise InputError(
                f"{where} has no {MANIFEST_NAME}: it is incomplete (a write was interrupted); "
                "rerun the pipeline on that store to rebuild it."
            )
        m = Manifest.read(path)
        if (m.stage, m.version_id) != (stage, vid):
            raise CorruptFileError(
                f"{path} is the manifest of {m.stage}/{m.version_id}, not of {stage}/{vid}; "
                "the folder was moved or altered. Rerun the pipeline on that store."
            )
        for rel in m.files:
            safe_relpath(rel, str(path))
        return m

    def open_file(self, stage: str, vid: str, rel: str) -> BinaryIO:
        self._folder(stage, vid)
        parts = (stage, vid, *safe_relpath(rel, f"{self.label}/{stage}/{vid}"))
        return _open_beneath(self.root, parts, self.label)

    def files_problem(self, stage: str, vid: str, m: Manifest) -> str | None:
        return files_problem(self.root / stage / vid, m)

    def lock(self) -> contextlib.AbstractContextManager[Any]:
        return store_lock(self.root)

    def put_version(self, copy: VersionCopy) -> None:
        (stage, vid), manifest, source, advance = (
            copy.node,
            copy.manifest,
            copy.source,
            copy.advance,
        )
        final = self._folder(stage, vid)
        stage_dir = final.parent
        stage_dir.mkdir(parents=True, exist_ok=True)
        tmp = stage_dir / f".{vid}.partial-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        try:
            folders = {tmp}
            for rel in [*sorted(manifest.files), MANIFEST_NAME]:
                target = tmp / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                folders.add(target.parent)
                counted = rel != MANIFEST_NAME  # the progress total is the files' bytes
                with source.open_file(stage, vid, rel) as r, open(target, "xb") as w:
                    while block := r.read(BLOCK_SIZE):
                        w.write(block)
                        if counted:
                            advance(len(block))
                    w.flush()
                    os.fsync(w.fileno())
            for folder in sorted(folders, reverse=True):
                fsync_dir(folder)
            copied = Manifest.read(tmp / MANIFEST_NAME)
            problems = (
                [f"its manifest is of {copied.stage}/{copied.version_id}"]
                if (copied.stage, copied.version_id) != (stage, vid)
                else check_files(tmp, copied.files, allowed=(MANIFEST_NAME,))
            )
            if problems:
                more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
                raise CorruptFileError(
                    f"{source.label}/{stage}/{vid} does not verify after the copy, so it was "
                    f"left out: {' '.join(problems[:3])}{more} Rerun the stage in "
                    f"{source.label}, or delete the version there."
                )
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        old = stage_dir / f".{vid}.old-{os.getpid()}"
        replaced = final.exists() or final.is_symlink()
        if replaced:
            os.replace(final, old)
        os.replace(tmp, final)
        fsync_dir(stage_dir)
        if replaced:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink()

    def put_ref(self, name: str, data: bytes) -> None:
        safe_component(name, "ref", f"{self.label}/{REFS_DIR}")
        refs = self._refs()
        write_bytes_atomic(refs / (name + REF_SUFFIX), data, overwrite=True)


def _open_beneath(root: Path, parts: Sequence[str], label: str) -> BinaryIO:
    """Open ``root/parts...`` for reading, one component at a time, following no link."""
    shown = f"{label}/{'/'.join(parts)}"
    fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        for part in parts[:-1]:
            nxt = os.open(part, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW, dir_fd=fd)
            os.close(fd)
            fd = nxt
        ffd = os.open(parts[-1], os.O_RDONLY | os.O_NOFOLLOW, dir_fd=fd)
    except OSError as err:
        if err.errno in (errno.ELOOP, errno.ENOTDIR):
            raise UnsafeNameError(
                f"{shown} is, or lies under, a symbolic link; links are never followed out of "
                "a store, so it was not copied."
            ) from err
        raise
    finally:
        os.close(fd)
    if not stat.S_ISREG(os.fstat(ffd).st_mode):
        os.close(ffd)
        raise UnsafeNameError(f"{shown} is not a plain file, so it was not copied.")
    return os.fdopen(ffd, "rb")
