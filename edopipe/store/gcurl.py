"""``edopipe gc`` for a store on object storage (``s3://``, ``gs://``, ``memory://``).

The same rule as :func:`edopipe.store.gc.gc` (what no ref and no ``--keep`` reaches goes, with
the one walk upstream, :func:`~edopipe.store.gc.reach`), over the objects of an
:class:`~edopipe.store.objectstore.ObjectStore`. Object stores have no rename, so two things
differ from a folder: a version loses its manifest first, and a version folder without a
manifest (a write that was cut) goes only once it is older than a grace period, since a write
in progress has none either until its last object is written.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

from edopipe.errors import CorruptFileError, InputError
from edopipe.store.gc import (
    GcReport,
    Removal,
    gc,
    keep_version,
    reach,
    upstream_versions,
)
from edopipe.store.layout import REFS_DIR
from edopipe.store.objectstore import ObjectStore
from edopipe.store.urls import open_store

LEFTOVER_GRACE_S = 24 * 3600.0
"""How old a version without its manifest on object storage must be before gc removes it [s]:
a write in progress has no manifest either, until its last object is written."""


def gc_url(
    url: str,
    *,
    keep: Sequence[str] = (),
    dry_run: bool = False,
    grace_s: float = LEFTOVER_GRACE_S,
    now: float | None = None,
) -> GcReport:
    """:func:`gc` for a store on object storage (``s3://``, ``gs://``, ``memory://``): the
    versions no ref and no ``keep`` reaches go, and so do versions without a manifest (writes
    that were cut) once their newest object is older than ``grace_s``. The store's lock
    (create-if-absent, leased) is held while it removes; a version loses its manifest first.
    """
    store = open_store(url)
    if not isinstance(store, ObjectStore):
        return gc(Path(url.removeprefix("file://")), keep=keep, dry_run=dry_run)
    if not store.exists():
        raise InputError(f"The store {url} does not exist; give the URL `edopipe push` wrote.")
    clock = time.time() if now is None else now

    def plan() -> tuple[list[Removal], int]:
        versions = store.versions()
        roots: set[tuple[str, str]] = set()
        for name in store.ref_names():
            try:
                data = json.loads(store.read_ref(name) or b"")
                roots |= {(str(s["stage"]), str(s["version_id"])) for s in data["stages"]}
            except (ValueError, KeyError, TypeError) as err:
                raise CorruptFileError(
                    f"The ref {url}/{REFS_DIR}/{name}.json is unreadable ({err}); gc removes "
                    "nothing while it cannot tell what the ref keeps. Fix or delete it."
                ) from err
        roots |= {keep_version(k, versions, Path(url)) for k in keep}

        def ups(node: tuple[str, str]) -> list[tuple[str, str]]:
            m = store.manifest(*node) if node in versions else None
            return [] if m is None else upstream_versions(m)

        reached = reach(roots, ups)
        out = [
            Removal(
                f"{s}/{v}", store.version_bytes(s, v), "no pipeline ref and no --keep reaches it"
            )
            for s, v in versions
            if (s, v) not in reached
        ]
        for (s, v), written, size in store.leftovers():
            if written is not None and clock - written < grace_s:
                continue  # perhaps a write in progress
            age = (
                "at an unknown time" if written is None else f"{(clock - written) / 3600:.1f} h ago"
            )
            out.append(Removal(f"{s}/{v}", size, f"no manifest: a write cut {age}"))
        return out, len(versions) - sum(1 for s, v in versions if (s, v) not in reached)

    if dry_run:
        removals, kept = plan()
        return GcReport(url, tuple(removals), kept, True)
    with store.lock():
        removals, kept = plan()
        for r in removals:
            stage, vid = r.path.split("/", 1)
            store.remove_version(stage, vid)
    return GcReport(url, tuple(removals), kept, False)
