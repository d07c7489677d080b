"""A store named by a path or a URL: a folder (a plain path, or ``file://``) is a
:class:`~edopipe.store.transport.FolderStore`; any other URL fsspec knows (``s3://``,
``gs://``, ``memory://``) is an :class:`~edopipe.store.objectstore.ObjectStore` over the
filesystem fsspec opens for it.

fsspec, not ``pyarrow.fs``: it reaches more backends (memory, GCS, Azure, SFTP, ...) through one
interface, reads each backend's standard configuration (credentials and endpoints from the
environment or a profile), and offers the create-if-absent write the store lock needs; pyarrow's
filesystems have no such write.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from edopipe.errors import UsageError
from edopipe.store.objectstore import ObjectStore
from edopipe.store.transport import FolderStore, StoreTransport

EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}
"""The extra of edopipe that installs each scheme's backend (``pip install 'edopipe[s3]'``)."""


def is_url(spec: str | Path) -> bool:
    """Whether ``spec`` is a URL (``scheme://...``) rather than a path."""
    return "://" in str(spec)


def open_store(spec: str | Path, options: Mapping[str, Any] | None = None) -> StoreTransport:
    """The store ``spec`` names; UsageError, before anything is read or created, for a scheme
    that is unknown or whose backend is not installed (naming the extra to install).
    ``options`` go to the backend (``endpoint_url`` for MinIO, ...); never into a store."""
    text = str(spec)
    if not is_url(text):
        return FolderStore(Path(text))
    scheme = text.split("://", 1)[0].lower()
    if scheme == "file":
        return FolderStore(Path(text[len("file://") :]))
    import fsspec

    try:
        # fsspec hands back the filesystem it made for the same arguments earlier in this
        # process, with the endpoint and credentials of the environment *then*; a store is
        # opened with those in force now (a new endpoint, rotated keys in a long-lived worker).
        fs, root = fsspec.core.url_to_fs(text, skip_instance_cache=True, **dict(options or {}))
    except ImportError as err:
        extra = EXTRAS.get(scheme)
        how = f"pip install 'edopipe[{extra}]'" if extra else f"install fsspec's {scheme} backend"
        raise UsageError(
            f"The store {text} needs the {scheme}:// backend, which is not installed: {how}."
        ) from err
    except ValueError as err:
        raise UsageError(
            f"The store {text} has an unknown scheme {scheme!r}; give a folder, or a URL such "
            "as s3://bucket/store, gs://bucket/store or memory://store."
        ) from err
    return ObjectStore(fs, root, text)


def version_at(url: str) -> tuple[StoreTransport, tuple[str, str]] | None:
    """The store and (stage, version id) that ``STORE/STAGE/VERSION-ID`` names, when that
    store holds the version (its manifest); None otherwise."""
    base, _, vid = url.rstrip("/").rpartition("/")
    root, _, stage = base.rpartition("/")
    if not (root and stage and vid) or not is_url(root):
        return None
    store = open_store(root)
    if not store.exists() or not store.has(stage, vid):
        return None
    return store, (stage, vid)
