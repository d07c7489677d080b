"""A store on object storage or any other filesystem fsspec reaches (``s3://``, ``gs://``,
``memory://``), as a push or pull destination or source: :class:`ObjectStore`, a
:class:`~edopipe.store.transport.StoreTransport` over an fsspec filesystem.

Object stores have no rename, so a version becomes visible only when its manifest is: every
file it lists is written first, its SHA-256 checked as the bytes stream through and its size
read back from the store, and the manifest object is written last. A version folder without a
manifest is a leftover of an interrupted write, which readers ignore. The store lock is an
object created only if absent (fsspec's exclusive ``xb`` mode), with a lease that expires, so
a writer that died leaves no lock for longer than the lease; a backend that cannot create an
object only if absent refuses to be written to, with a message that says so.

fsspec supplies the filesystems and their configuration (credentials and endpoints from the
environment or a profile, as each backend reads them); this module adds only what the store
needs on top: names checked before they become keys, the manifest last, and the lease.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any, BinaryIO

from edopipe.errors import CorruptFileError, InputError, LockedError
from edopipe.store.files import BLOCK_SIZE, MANIFEST_NAME
from edopipe.store.layout import REFS_DIR, is_safe_name
from edopipe.store.manifest import Manifest
from edopipe.store.transport import (
    REF_SUFFIX,
    Node,
    StoreTransport,
    VersionCopy,
    safe_component,
    safe_relpath,
)

LOCK_NAME = ".edopipe.lock"
LEASE_S = 600.0
"""How long a writer's lock lasts without being renewed [s]; a dead writer's lock then lapses."""


class ObjectStore(StoreTransport):
    """A store under ``root`` of the fsspec filesystem ``fs``; ``label`` is its URL."""

    def __init__(self, fs: Any, root: str, label: str) -> None:
        self.fs = fs
        self.root = root.rstrip("/")
        self.label = label

    def _key(self, *parts: str) -> str:
        return "/".join((self.root, *parts))

    def _names(self, key: str) -> list[str]:
        """The names directly under ``key`` (none when there is nothing there)."""
        try:
            entries = self.fs.ls(key, detail=False)
        except FileNotFoundError:
            return []
        return sorted({str(e).rstrip("/").rsplit("/", 1)[-1] for e in entries})

    def exists(self) -> bool:
        return bool(self.fs.exists(self.root))

    def ref_names(self) -> list[str]:
        return [
            n[: -len(REF_SUFFIX)]
            for n in self._names(self._key(REFS_DIR))
            if n.endswith(REF_SUFFIX) and not n.startswith(".")
        ]

    def read_ref(self, name: str) -> bytes | None:
        safe_component(name, "ref", f"{self.label}/{REFS_DIR}")
        try:
            data: bytes = self.fs.cat_file(self._key(REFS_DIR, name + REF_SUFFIX))
        except FileNotFoundError:
            return None
        return data

    def _folders(self) -> Iterator[Node]:
        """Every (stage, version) folder with safe names, complete or not."""
        for stage in self._names(self.root):
            if stage == REFS_DIR or stage.startswith(".") or not is_safe_name(stage):
                continue
            for vid in self._names(self._key(stage)):
                if is_safe_name(vid):
                    yield stage, vid

    def versions(self) -> list[Node]:
        return [node for node in self._folders() if self.has(*node)]

    def leftovers(self) -> list[tuple[Node, float | None, int]]:
        """The version folders without a manifest (writes that were cut), each with the time
        its newest object was written (seconds since the epoch; None where the backend does
        not say) and its bytes."""
        out: list[tuple[Node, float | None, int]] = []
        for stage, vid in self._folders():
            if self.has(stage, vid):
                continue
            infos = self.fs.find(self._key(stage, vid), detail=True).values()
            times = [t for t in (_modified(i) for i in infos) if t is not None]
            size = sum(int(i.get("size") or 0) for i in infos)
            out.append(((stage, vid), max(times) if times else None, size))
        return out

    def version_bytes(self, stage: str, vid: str) -> int:
        """The bytes of every object of a version."""
        infos = self.fs.find(self._version(stage, vid), detail=True).values()
        return sum(int(i.get("size") or 0) for i in infos)

    def remove_version(self, stage: str, vid: str) -> None:
        """Remove a version: its manifest first, so that a removal cut half-way leaves a
        leftover (which gc clears later), never a version with files missing."""
        base = self._version(stage, vid)
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(f"{base}/{MANIFEST_NAME}")
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(base, recursive=True)

    def _version(self, stage: str, vid: str) -> str:
        safe_component(stage, "stage", self.label)
        safe_component(vid, "version id", f"{self.label}/{stage}")
        return self._key(stage, vid)

    def has(self, stage: str, vid: str) -> bool:
        """Whether the version is there: its manifest is (a folder without one is a leftover)."""
        return bool(self.fs.exists(f"{self._version(stage, vid)}/{MANIFEST_NAME}"))

    def manifest(self, stage: str, vid: str) -> Manifest | None:
        key = f"{self._version(stage, vid)}/{MANIFEST_NAME}"
        try:
            raw = self.fs.cat_file(key)
        except FileNotFoundError:
            return None
        where = f"{self.label}/{stage}/{vid}/{MANIFEST_NAME}"
        m = Manifest.from_bytes(raw, where)
        if (m.stage, m.version_id) != (stage, vid):
            raise CorruptFileError(
                f"{where} is the manifest of {m.stage}/{m.version_id}, not of {stage}/{vid}; "
                "the objects were moved or altered. Push the version again."
            )
        for rel in m.files:
            safe_relpath(rel, where)
        return m

    def open_file(self, stage: str, vid: str, rel: str) -> BinaryIO:
        parts = safe_relpath(rel, f"{self.label}/{stage}/{vid}")
        try:
            f: BinaryIO = self.fs.open("/".join((self._version(stage, vid), *parts)), "rb")
        except FileNotFoundError as err:
            raise InputError(f"{self.label}/{stage}/{vid}/{rel} does not exist.") from err
        return f

    def files_problem(self, stage: str, vid: str, m: Manifest) -> str | None:
        for rel, entry in sorted(m.files.items()):
            try:
                size = int(self.fs.size(f"{self._version(stage, vid)}/{rel}"))
            except FileNotFoundError:
                return f"{rel} is missing"
            if size != entry.size:
                return f"{rel} has {size} bytes, not {entry.size}"
        return None

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the store: a lock object created only if absent, with a lease of
        :data:`LEASE_S`, renewed while it is held; LockedError while another writer's lease
        runs."""
        key = self._key(LOCK_NAME)
        token = uuid.uuid4().hex  # whose lock it is, so that a renewal never takes another's
        holder = {"pid": os.getpid(), "token": token, "expires": time.time() + LEASE_S}
        for _attempt in range(2):
            try:
                with self.fs.open(key, "xb") as f:
                    f.write(json.dumps(holder).encode())
                break
            except FileExistsError:
                if not self._lapsed(key):
                    raise LockedError(
                        f"{self.label} is being written by another push or pull (its lock "
                        f"{LOCK_NAME} is held); wait for it to finish. A lock lapses "
                        f"{LEASE_S:.0f} s after its writer stopped."
                    ) from None
                self.fs.rm(key)
            except (NotImplementedError, ValueError) as err:
                raise LockedError(
                    f"{self.label} cannot be locked: its backend creates no object only if it "
                    "is absent, so edopipe does not write to it; use a store folder or a "
                    "backend that does (s3, gcs, memory)."
                ) from err
        stop = threading.Event()
        renewer = threading.Thread(
            target=self._renew, args=(key, token, stop), name="edopipe-lease", daemon=True
        )
        renewer.start()
        try:
            yield
        finally:
            stop.set()
            renewer.join()
            with contextlib.suppress(FileNotFoundError):
                if self._holder(key).get("token") == token:
                    self.fs.rm(key)

    def _holder(self, key: str) -> dict[str, Any]:
        try:
            held = json.loads(self.fs.cat_file(key))
        except (FileNotFoundError, ValueError):
            return {}
        return held if isinstance(held, dict) else {}

    def _renew(self, key: str, token: str, stop: threading.Event) -> None:
        """Extend the lease every third of it while the lock is held (a pipeline run holds
        its store for hours); never a lock that another writer took after ours lapsed."""
        while not stop.wait(LEASE_S / 3):
            if self._holder(key).get("token") != token:
                return
            holder = {"pid": os.getpid(), "token": token, "expires": time.time() + LEASE_S}
            with contextlib.suppress(OSError):
                self.fs.pipe_file(key, json.dumps(holder).encode())

    def _lapsed(self, key: str) -> bool:
        try:
            held = json.loads(self.fs.cat_file(key))
            return float(held["expires"]) < time.time()
        except (FileNotFoundError, ValueError, KeyError, TypeError):
            return True  # unreadable: a write of the lock itself was cut

    def put_version(self, copy: VersionCopy) -> None:
        """Write every listed file, each checked against its SHA-256 as it streams and its
        size read back, then the manifest last; a file that does not verify leaves the version
        invisible (its files stay, without a manifest, until the next push replaces them)."""
        (stage, vid), manifest, source, advance = (
            copy.node,
            copy.manifest,
            copy.source,
            copy.advance,
        )
        base = self._version(stage, vid)
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(f"{base}/{MANIFEST_NAME}")  # a version being replaced is invisible first
        for rel, entry in sorted(manifest.files.items()):
            parts = safe_relpath(rel, f"{source.label}/{stage}/{vid}")
            key = "/".join((base, *parts))
            h = hashlib.sha256()
            with source.open_file(stage, vid, rel) as r, self.fs.open(key, "wb") as w:
                while block := r.read(BLOCK_SIZE):
                    h.update(block)
                    w.write(block)
                    advance(len(block))
            stored = int(self.fs.size(key))
            if h.hexdigest() != entry.sha256 or stored != entry.size:
                raise CorruptFileError(
                    f"{source.label}/{stage}/{vid}/{rel} does not verify after the copy "
                    f"({stored} bytes stored, {entry.size} listed; SHA-256 "
                    f"{'as listed' if h.hexdigest() == entry.sha256 else 'differs'}), so the "
                    f"version was left out. Rerun the stage in {source.label}, or delete it there."
                )
        with self.fs.open(f"{base}/{MANIFEST_NAME}", "wb") as w:
            w.write(manifest.to_bytes())

    def put_ref(self, name: str, data: bytes) -> None:
        safe_component(name, "ref", f"{self.label}/{REFS_DIR}")
        with self.fs.open(self._key(REFS_DIR, name + REF_SUFFIX), "wb") as w:
            w.write(data)


def _modified(info: dict[str, Any]) -> float | None:
    """When an object was last written, from what its backend reports (S3's LastModified,
    GCS's updated, memory's created, a local file's mtime), in seconds since the epoch."""
    for key in ("LastModified", "last_modified", "updated", "mtime", "created"):
        value = info.get(key)
        if value is None:
            continue
        if hasattr(value, "timestamp"):
            return float(value.timestamp())
        try:
            return float(value)
        except (TypeError, ValueError):
            continue
    return None
