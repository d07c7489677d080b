"""A pipeline whose store is a URL (``store = "s3://bucket/store"``): the runner works in a local
copy of it and keeps the URL's store complete.

Stages read and write files, so every stage runs into a folder on this machine, the store's
local copy under edopipe's cache folder (:func:`edopipe.runtime.cachedir.cache_dir`, one folder
per URL). The store at the URL stays the one of record:

- a stage whose version the URL's store holds complete (the same SHA-256 for every file as its
  manifest lists) is not run, here or anywhere; its files are fetched into the local copy only
  when a later stage that must run reads them;
- a stage that runs, or that only the local copy held, is pushed to the URL as soon as it is
  done, every file before its manifest (:meth:`ObjectStore.put_version`), so that a run cut
  short leaves every finished stage at the URL and a rerun from any machine resumes there;
- the pipeline's ref is written last, to both.

The URL's store is held by its leased lock for the whole run, so a second ``edopipe run`` on
it is refused while the first runs. Endpoints and credentials are those of the backend's own
configuration, with the ``[pipeline]`` table's ``endpoint_url`` (for MinIO and kin); none is
written into a store, a card or a log.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from edopipe.errors import EdopipeError
from edopipe.runtime.cachedir import cache_dir
from edopipe.store.layout import REFS_DIR
from edopipe.store.manifest import Manifest
from edopipe.store.transport import FolderStore, StoreTransport, VersionCopy
from edopipe.store.urls import open_store

STORES_DIR = "stores"
"""Folder of the cache holding the local copy of each store addressed by URL."""


def local_copy(url: str) -> Path:
    """The folder of this machine that holds the local copy of the store at ``url``."""
    return cache_dir() / STORES_DIR / hashlib.sha256(url.encode()).hexdigest()[:16]


@contextmanager
def _reaching(url: str, what: str) -> Iterator[None]:
    """A failure to reach the URL's store (network, credentials, permissions) as one
    sentence naming the URL and what was being done, never a traceback."""
    try:
        yield
    except EdopipeError:
        raise
    except OSError as err:
        raise EdopipeError(
            f"Could not {what} {url} ({type(err).__name__}: {err}). Check the network, the "
            "credentials (the backend's own configuration, such as AWS_* for S3) and "
            "endpoint_url; the stages already pushed are kept, so run the pipeline again."
        ) from err


class StoreMirror:
    """The store at a URL and its local copy, as one pipeline run uses them."""

    def __init__(self, url: str, local: Path, options: Mapping[str, str] | None = None) -> None:
        self.url = url
        self.remote: StoreTransport = open_store(url, options)
        self.local = FolderStore(local)
        self.root = local

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the URL's store for the run (its leased lock)."""
        with _reaching(self.url, "lock"), self.remote.lock():
            yield

    def complete(self, stage: str, vid: str) -> Manifest | None:
        """The manifest of the version when the URL's store holds it complete, else None."""
        with _reaching(self.url, f"read {stage}/{vid} at"):
            if not self.remote.has(stage, vid):
                return None
            m = self.remote.manifest(stage, vid)
            if m is None or self.remote.incomplete(stage, vid, m) is not None:
                return None
            return m

    def fetch(self, stage: str, vid: str, manifest: Manifest) -> None:
        """Copy a version from the URL into the local copy (checked file by file as it comes,
        put in place only once every file verifies), unless the copy holds it already."""
        if self.local.has(stage, vid) and self.local.incomplete(stage, vid, manifest) is None:
            return
        with _reaching(self.url, f"fetch {stage}/{vid} from"):
            copy = VersionCopy((stage, vid), manifest, self.remote, lambda n: None)
            self.local.put_version(copy)

    def publish(self, stage: str, vid: str, manifest: Manifest) -> bool:
        """Push a version of the local copy to the URL unless it holds it with the same
        content; whether it was pushed."""
        with _reaching(self.url, f"push {stage}/{vid} to"):
            there = self.remote.has(stage, vid)
            if there and self.remote.incomplete(stage, vid, manifest) is None:
                return False
            copy = VersionCopy((stage, vid), manifest, self.local, lambda n: None)
            self.remote.put_version(copy)
            return True

    def put_ref(self, name: str) -> None:
        """Copy the pipeline's ref from the local copy to the URL."""
        data = (self.root / REFS_DIR / f"{name}.json").read_bytes()
        try:
            self.remote.put_ref(name, data)
        except OSError as err:
            raise EdopipeError(
                f"The ref {name} could not be written to {self.url} ({err}); every stage is "
                "there: run the pipeline again to write it."
            ) from err
