"""Copying versions between two stores: ``edopipe push STORE REMOTE`` and ``pull REMOTE STORE``.

A remote is another store folder (a local path or a mounted share: DVC's "local remote").
:func:`transfer` is the one algorithm, over two :class:`StoreTransport` objects; push and pull
only say which is the source. :class:`FolderStore` is the transport of a store folder; another
kind of remote (an object store) would implement the same methods.

What is copied: every version folder reachable from the named pipelines' refs (default: all
refs) and from ``keep``, with everything upstream of them (the walk ``gc`` keeps,
:func:`edopipe.store.gc.reach`), that the destination lacks, then those refs. Versions are
content-addressed: a version the destination holds complete (its manifest reads, names that
version, and every file it lists has its size) is not copied again; a folder without its
manifest, or with a file missing or of another size, is incomplete and is replaced.

Nothing read from the source is trusted. Stage, version and ref names must each be one safe
file name, a file a manifest lists a relative path of such names (no ``..``, no absolute
path, no hidden file), and no symbolic link is followed. Each version is copied into
``<stage>/.<version>.partial-<pid>`` at the destination, every file fsynced, then rehashed
there against the copied manifest (:func:`edopipe.store.files.check_files`) and only then
renamed into place: a damaged file is named and its version left out, and the others go on.
The destination is held under the store lock throughout. Refs are written last, and only
those whose every version reached the destination; a ref the destination holds with other
content is replaced only with ``overwrite_refs``.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shutil
import stat
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, BinaryIO

from edopipe.errors import (
    CorruptFileError,
    EdopipeError,
    InputError,
    LossyResult,
    UnknownChoiceError,
    UnsafeNameError,
    did_you_mean,
)
from edopipe.io.atomic import fsync_dir, store_lock, write_bytes_atomic
from edopipe.store.files import BLOCK_SIZE, MANIFEST_NAME, check_files
from edopipe.store.gc import files_problem, human_size, keep_version, reach, upstream_versions
from edopipe.store.layout import REFS_DIR, is_safe_name
from edopipe.store.manifest import Manifest

log = logging.getLogger(__name__)

TRANSFER_SCHEMA = "edopipe.transfer"
TRANSFER_SCHEMA_VERSION = "1.0"
_REF_SUFFIX = ".json"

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


# --------------------------------------------------------------------------------------------
# Transports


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

    @abstractmethod
    def incomplete(self, stage: str, vid: str) -> str | None:
        """Why a version the store holds cannot be trusted as complete; None when it can.

        Only called for versions :meth:`has` says are there."""

    @abstractmethod
    def has(self, stage: str, vid: str) -> bool:
        """Whether the store holds a folder for the version (complete or not)."""

    @abstractmethod
    def lock(self) -> contextlib.AbstractContextManager[Any]:
        """Hold the store exclusively while it is written (LockedError when it is held)."""

    @abstractmethod
    def put_version(
        self,
        stage: str,
        vid: str,
        manifest: Manifest,
        source: StoreTransport,
        advance: Callable[[int], None],
    ) -> None:
        """Copy a version from ``source``, verify it here and only then make it visible.

        ``advance`` is called with the bytes of every block of the listed files copied.
        """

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
            p.name[: -len(_REF_SUFFIX)]
            for p in refs.iterdir()
            if p.name.endswith(_REF_SUFFIX) and not p.name.startswith(".")
        )

    def read_ref(self, name: str) -> bytes | None:
        safe_component(name, "ref", f"{self.label}/{REFS_DIR}")
        try:
            with _open_beneath(self.root, (REFS_DIR, name + _REF_SUFFIX), self.label) as f:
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

    def incomplete(self, stage: str, vid: str) -> str | None:
        try:
            m = self.manifest(stage, vid)
        except EdopipeError as err:
            return str(err)
        if m is None:
            return f"{stage}/{vid} is not a folder"
        return files_problem(self.root / stage / vid, m)

    def lock(self) -> contextlib.AbstractContextManager[Any]:
        return store_lock(self.root)

    def put_version(
        self,
        stage: str,
        vid: str,
        manifest: Manifest,
        source: StoreTransport,
        advance: Callable[[int], None],
    ) -> None:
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
        write_bytes_atomic(refs / (name + _REF_SUFFIX), data, overwrite=True)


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


# --------------------------------------------------------------------------------------------
# Reports


class Direction(StrEnum):
    """Which way a transfer goes."""

    PUSH = "push"
    PULL = "pull"


class RefAction(StrEnum):
    """What a transfer did with one ref at the destination."""

    WRITTEN = "written"  # the destination had none
    REPLACED = "replaced"  # it had another one, and overwrite_refs was given
    UNCHANGED = "unchanged"  # it had the same bytes
    KEPT = "kept"  # it had another one, left as it is (overwrite_refs not given)
    SKIPPED = "skipped"  # not written: a version it needs did not arrive, or it is unreadable


@dataclass(frozen=True)
class Copied:
    """A version copied (or, in a dry run, to be copied)."""

    path: str  # <stage>/<version-id>
    bytes: int
    files: int
    replaced: str | None = None  # why the destination's folder of it was incomplete

    def to_json(self) -> dict[str, Any]:
        """``{"path", "bytes", "files", "replaced"}``."""
        return {
            "path": self.path,
            "bytes": self.bytes,
            "files": self.files,
            "replaced": self.replaced,
        }


@dataclass(frozen=True)
class RefResult:
    """A ref and what happened to it at the destination."""

    name: str
    action: RefAction

    @property
    def path(self) -> str:
        """``refs/<name>.json``."""
        return f"{REFS_DIR}/{self.name}{_REF_SUFFIX}"


@dataclass(frozen=True)
class Failure:
    """A version or ref that was not transferred, and why (a full sentence)."""

    path: str
    message: str


@dataclass(frozen=True)
class TransferReport:
    """What a push or pull copied, found already there, and could not transfer."""

    direction: Direction
    source: str
    destination: str
    dry_run: bool
    copied: tuple[Copied, ...]
    present: tuple[str, ...]
    refs: tuple[RefResult, ...]
    failed: tuple[Failure, ...]

    @property
    def bytes(self) -> int:
        """Bytes copied (or that would be)."""
        return sum(c.bytes for c in self.copied)

    @property
    def lossy(self) -> bool:
        """Whether something asked for did not reach the destination."""
        return bool(self.failed)

    def lines(self) -> list[str]:
        """One line per version and ref copied, one per failure, and a summary."""
        verb = "would copy" if self.dry_run else "copied"
        out = []
        for c in self.copied:
            why = f" (replacing an incomplete one: {c.replaced})" if c.replaced else ""
            out.append(f"{verb} {c.path} ({human_size(c.bytes)}, {c.files} files){why}")
        for r in self.refs:
            if r.action in (RefAction.WRITTEN, RefAction.REPLACED):
                action = ("would write" if self.dry_run else "wrote") + (
                    " (replacing another)" if r.action is RefAction.REPLACED else ""
                )
                out.append(f"{action} {r.path}")
        out += [f"failed {f.path}: {f.message}" for f in self.failed]
        written = sum(r.action in (RefAction.WRITTEN, RefAction.REPLACED) for r in self.refs)
        out.append(
            f"{self.direction.value} {self.source} -> {self.destination}: {len(self.copied)} "
            f"version(s) {verb} ({human_size(self.bytes)}), {len(self.present)} already there, "
            f"{written} ref(s) {'to write' if self.dry_run else 'written'}, "
            f"{len(self.failed)} failed"
        )
        return out

    def to_json(self) -> dict[str, Any]:
        """The documented JSON shape of ``edopipe push/pull --json`` (docs/cli-json.md)::

        {"schema": "edopipe.transfer", "schema_version": "1.0",
         "direction": "push" | "pull", "source": STORE, "destination": STORE,
         "dry_run": BOOL, "ok": BOOL, "bytes": INT,
         "copied": [{"path": "STAGE/VERSION", "bytes": INT, "files": INT,
                     "replaced": SENTENCE | null}, ...],
         "present": ["STAGE/VERSION", ...],
         "refs": [{"name": PIPELINE, "path": "refs/NAME.json", "action": ACTION}, ...],
         "failed": [{"path": PATH, "message": SENTENCE}, ...]}
        """
        return {
            "schema": TRANSFER_SCHEMA,
            "schema_version": TRANSFER_SCHEMA_VERSION,
            "direction": self.direction.value,
            "source": self.source,
            "destination": self.destination,
            "dry_run": self.dry_run,
            "ok": not self.lossy,
            "bytes": self.bytes,
            "copied": [c.to_json() for c in self.copied],
            "present": list(self.present),
            "refs": [{"name": r.name, "path": r.path, "action": r.action.value} for r in self.refs],
            "failed": [{"path": f.path, "message": f.message} for f in self.failed],
        }

    def raise_for_failures(self) -> None:
        """Raise LossyResult (exit 3) naming every version and ref that did not arrive."""
        if not self.failed:
            return
        listed = " ".join(f"{f.path}: {f.message}" for f in self.failed[:5])
        more = f" And {len(self.failed) - 5} more." if len(self.failed) > 5 else ""
        raise LossyResult(
            f"{self.direction.value} finished with {len(self.failed)} failure(s); the rest was "
            f"transferred. {listed}{more}"
        )


@dataclass(frozen=True)
class TransferProgress:
    """How far a transfer is, for a progress bar."""

    done_bytes: int
    total_bytes: int
    done_versions: int
    total_versions: int
    current: str  # the version being copied


# --------------------------------------------------------------------------------------------
# The transfer


def _parse_ref(name: str, data: bytes) -> list[Node]:
    """The (stage, version) a ref names, each checked to be a safe name."""
    where = f"{REFS_DIR}/{name}{_REF_SUFFIX}"
    try:
        doc = json.loads(data)
        stages = doc["stages"]
        if not isinstance(stages, list):
            raise TypeError("'stages' is not a list")
        items = [(s["stage"], s["version_id"], s.get("path")) for s in stages]
    except (UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise CorruptFileError(
            f"the ref is unreadable ({err}), so it was not copied; rerun the pipeline in the "
            "source store to write it anew."
        ) from err
    out = []
    for stage, vid, path in items:
        safe_component(stage, "stage", where)
        safe_component(vid, "version id", where)
        if path is not None and path != f"{stage}/{vid}":
            raise UnsafeNameError(
                f"{where}: the path {path!r} is not {stage}/{vid}, the version it names, so the "
                "ref was not copied; fix or delete the ref in the source store."
            )
        out.append((stage, vid))
    return out


def transfer(
    source: StoreTransport,
    destination: StoreTransport,
    *,
    direction: Direction,
    pipelines: Sequence[str] = (),
    keep: Sequence[str | Path] = (),
    dry_run: bool = False,
    overwrite_refs: bool = False,
    progress: Callable[[TransferProgress], None] | None = None,
) -> TransferReport:
    """Copy the versions the named refs (default: all) and ``keep`` reach, then the refs.

    See the module docstring for what is checked. Raises InputError when the source store
    does not exist, UnknownChoiceError for a pipeline it has no ref of, ConfigError for a
    ``keep`` that names no version, LockedError while another process writes the
    destination; a version or ref that cannot be transferred is a :class:`Failure` of the
    report (``raise_for_failures`` raises LossyResult).
    """
    if not source.exists():
        raise InputError(
            f"The store {source.label} does not exist; give the folder `edopipe run` uses "
            f"(the source of the {direction.value})."
        )
    t = _Transfer(source, destination, direction, overwrite_refs)
    t.read_refs(pipelines)
    versions = source.versions()
    t.reach_from([keep_version(k, versions, Path(source.label)) for k in keep])
    if dry_run:
        todo, present = t.plan()
        copied = [Copied(f"{s}/{v}", _size(m), len(m.files), why) for (s, v), m, why in todo]
        arrived = {n for n, _, _ in todo} | set(present)
        return t.report(copied, present, t.ref_results(arrived), dry_run=True)
    with destination.lock():
        todo, present = t.plan()
        copied, arrived = t.copy(todo, present, progress)
        results = t.ref_results(arrived)
        for r in results:
            if r.action in (RefAction.WRITTEN, RefAction.REPLACED):
                destination.put_ref(r.name, t.refs[r.name][0])
        return t.report(copied, present, results, dry_run=False)


def _size(m: Manifest) -> int:
    return sum(e.size for e in m.files.values())


@dataclass
class _Transfer:
    """One push or pull in its steps: read the refs, reach their versions, plan what the
    destination lacks, copy it, then decide each ref; every problem becomes a Failure."""

    source: StoreTransport
    destination: StoreTransport
    direction: Direction
    overwrite_refs: bool
    failed: list[Failure] = field(default_factory=list)
    refs: dict[str, tuple[bytes, list[Node]]] = field(default_factory=dict)
    manifests: dict[Node, Manifest] = field(default_factory=dict)
    problems: dict[Node, str] = field(default_factory=dict)
    needs: dict[str, set[Node]] = field(default_factory=dict)
    wanted: set[Node] = field(default_factory=set)

    def read_refs(self, pipelines: Sequence[str]) -> None:
        """The refs to transfer (the named ones, default all) and the versions they name."""
        names = self.source.ref_names()
        for p in pipelines:
            if p not in names:
                raise UnknownChoiceError(
                    f"{self.source.label} has no ref of the pipeline {p!r} ({REFS_DIR}/{p}.json); "
                    f"its refs are {', '.join(names) or 'none'}.{did_you_mean(p, names)} Run the "
                    "pipeline there first, or name another."
                )
        for name in list(dict.fromkeys(pipelines)) or names:
            try:
                data = self.source.read_ref(name)
                if data is None:
                    raise InputError("the ref disappeared while it was read.")
                self.refs[name] = (data, _parse_ref(name, data))
            except (EdopipeError, OSError) as err:
                self.failed.append(Failure(f"{REFS_DIR}/{name}{_REF_SUFFIX}", str(err)))

    def upstream(self, node: Node) -> list[Node]:
        """The versions ``node``'s manifest records as inputs (none when it does not read)."""
        if node in self.problems:
            return []
        if node not in self.manifests:
            try:
                m = self.source.manifest(*node)
            except (EdopipeError, OSError) as err:
                self.problems[node] = str(err)
                return []
            if m is None:
                self.problems[node] = f"{self.source.label} has no version {node[0]}/{node[1]}."
                return []
            self.manifests[node] = m
        return upstream_versions(self.manifests[node])

    def reach_from(self, kept: list[Node]) -> None:
        """What each ref needs, and every version wanted: those and what ``kept`` reaches."""
        self.needs = {name: reach(nodes, self.upstream) for name, (_, nodes) in self.refs.items()}
        roots = [n for nodes in self.needs.values() for n in nodes] + kept
        self.wanted = reach(roots, self.upstream)

    def plan(self) -> tuple[list[tuple[Node, Manifest, str | None]], list[Node]]:
        """The versions to copy (with why a version there is replaced) and those present."""
        todo: list[tuple[Node, Manifest, str | None]] = []
        present: list[Node] = []
        for node in sorted(self.wanted):
            if node in self.problems:
                continue
            try:
                there = self.destination.has(*node)
                why = self.destination.incomplete(*node) if there else "absent"
            except (EdopipeError, OSError) as err:
                self.problems[node] = str(err)
                continue
            if why is None:
                present.append(node)
            else:
                todo.append((node, self.manifests[node], None if why == "absent" else why))
        return todo, present

    def copy(
        self,
        todo: list[tuple[Node, Manifest, str | None]],
        present: list[Node],
        progress: Callable[[TransferProgress], None] | None,
    ) -> tuple[list[Copied], set[Node]]:
        """Copy each planned version; what was copied, and every version now at the
        destination."""
        total = sum(_size(m) for _, m, _ in todo)
        done = 0
        copied: list[Copied] = []
        arrived = set(present)
        for i, ((stage, vid), m, why) in enumerate(todo):
            where = f"{stage}/{vid}"

            def advance(n: int, *, i: int = i, where: str = where) -> None:
                nonlocal done
                done += n
                if progress is not None:
                    progress(TransferProgress(done, total, i, len(todo), where))

            try:
                self.destination.put_version(stage, vid, m, self.source, advance)
            except (EdopipeError, OSError) as err:
                self.problems[(stage, vid)] = str(err)
                log.debug("%s not copied: %s", where, err)
                continue
            copied.append(Copied(where, _size(m), len(m.files), why))
            arrived.add((stage, vid))
            log.debug("copied %s (%s)", where, human_size(_size(m)))
        return copied, arrived

    def ref_results(self, arrived: set[Node]) -> list[RefResult]:
        """What becomes of each ref: written only when every version it needs arrived, and
        another ref of the same name at the destination replaced only when asked."""
        out = []
        for name, (data, _) in self.refs.items():
            path = f"{REFS_DIR}/{name}{_REF_SUFFIX}"
            missing = sorted(n for n in self.needs[name] if n not in arrived)
            if missing:
                shown = ", ".join(f"{s}/{v}" for s, v in missing[:3])
                self.failed.append(
                    Failure(
                        path,
                        f"not written, since {len(missing)} version(s) it needs did not "
                        f"arrive ({shown}).",
                    )
                )
                out.append(RefResult(name, RefAction.SKIPPED))
                continue
            there = self.destination.read_ref(name)
            if there == data:
                out.append(RefResult(name, RefAction.UNCHANGED))
            elif there is None:
                out.append(RefResult(name, RefAction.WRITTEN))
            elif self.overwrite_refs:
                out.append(RefResult(name, RefAction.REPLACED))
            else:
                self.failed.append(
                    Failure(
                        path,
                        f"{self.destination.label} holds another ref of {name!r}, which was "
                        "kept; pass --overwrite to replace it.",
                    )
                )
                out.append(RefResult(name, RefAction.KEPT))
        return out

    def report(
        self, copied: list[Copied], present: list[Node], refs: list[RefResult], *, dry_run: bool
    ) -> TransferReport:
        """The report, its failures sorted (versions first, then refs)."""
        failed = self.failed + [
            Failure(f"{s}/{v}", self.problems[(s, v)])
            for s, v in sorted(self.problems)
            if (s, v) in self.wanted
        ]
        failed.sort(key=lambda f: (f.path.startswith(REFS_DIR + "/"), f.path))
        return TransferReport(
            self.direction,
            self.source.label,
            self.destination.label,
            dry_run,
            tuple(copied),
            tuple(f"{s}/{v}" for s, v in present),
            tuple(refs),
            tuple(failed),
        )


def push(
    store: Path,
    remote: Path,
    *,
    pipelines: Sequence[str] = (),
    keep: Sequence[str | Path] = (),
    dry_run: bool = False,
    overwrite_refs: bool = False,
    progress: Callable[[TransferProgress], None] | None = None,
) -> TransferReport:
    """Copy the versions of ``store`` that the refs reach, and the refs, to the store folder
    ``remote`` (see :func:`transfer`)."""
    return transfer(
        FolderStore(store),
        FolderStore(remote),
        direction=Direction.PUSH,
        pipelines=pipelines,
        keep=keep,
        dry_run=dry_run,
        overwrite_refs=overwrite_refs,
        progress=progress,
    )


def pull(
    remote: Path,
    store: Path,
    *,
    pipelines: Sequence[str] = (),
    keep: Sequence[str | Path] = (),
    dry_run: bool = False,
    overwrite_refs: bool = False,
    progress: Callable[[TransferProgress], None] | None = None,
) -> TransferReport:
    """Copy the versions of the store folder ``remote`` that the refs reach, and the refs,
    into ``store`` (see :func:`transfer`)."""
    return transfer(
        FolderStore(remote),
        FolderStore(store),
        direction=Direction.PULL,
        pipelines=pipelines,
        keep=keep,
        dry_run=dry_run,
        overwrite_refs=overwrite_refs,
        progress=progress,
    )
