"""Verify a store addressed by a path or URL, object by object: every file of every version
rehashed against its manifest, and every ref checked to name versions the store holds.

:func:`edopipe.datasets.verify` checks one version folder on a local disk with what it knows
of each kind of output (shards, cards, runs); this module checks what any
:class:`~edopipe.store.transport.StoreTransport` offers, a version's manifest and its files as
byte streams, so that a store on object storage (``s3://``, ``gs://``) can be checked where it
lies, without copying it. A file is read at most one byte past the size its manifest lists.
"""

from __future__ import annotations

import hashlib
import json

from edopipe.errors import EdopipeError, UsageError
from edopipe.store.files import BLOCK_SIZE
from edopipe.store.layout import REFS_DIR
from edopipe.store.transport import REF_SUFFIX, Node, StoreTransport
from edopipe.store.urls import open_store, version_at


def _file_problem(t: StoreTransport, node: Node, rel: str, sha256: str, size: int) -> str | None:
    stage, vid = node
    h = hashlib.sha256()
    n = 0
    try:
        with t.open_file(stage, vid, rel) as f:
            while n <= size and (block := f.read(min(BLOCK_SIZE, size + 1 - n))):
                h.update(block)
                n += len(block)
    except (EdopipeError, OSError) as err:
        return f"{rel} cannot be read ({err})"
    if n != size:
        more = "more than" if n > size else str(n)
        return f"{rel} has {more} bytes where the manifest lists {size}"
    if h.hexdigest() != sha256:
        return f"{rel} changed: its SHA-256 is not the manifest's"
    return None


def verify_version(t: StoreTransport, node: Node) -> list[str]:
    """The problems of one version of store ``t``: its manifest, then every file it lists."""
    stage, vid = node
    where = f"{t.label}/{stage}/{vid}"
    try:
        m = t.manifest(stage, vid)
    except EdopipeError as err:
        return [f"{where}: {err}"]
    if m is None:
        return [f"{where}: there is no such version (no manifest)."]
    out = []
    for rel, entry in sorted(m.files.items()):
        problem = _file_problem(t, node, rel, entry.sha256, entry.size)
        if problem is not None:
            out.append(f"{where}: {problem}; push or rerun that version again.")
    return out


def _ref_problems(t: StoreTransport, held: set[Node]) -> list[str]:
    out = []
    for name in t.ref_names():
        where = f"{t.label}/{REFS_DIR}/{name}{REF_SUFFIX}"
        try:
            raw = t.read_ref(name)
            stages = json.loads(raw or b"")["stages"]
            nodes = [(str(s["stage"]), str(s["version_id"])) for s in stages]
        except (EdopipeError, ValueError, KeyError, TypeError) as err:
            out.append(
                f"{where}: the ref cannot be read ({type(err).__name__}); run the pipeline again."
            )
            continue
        out += [
            f"{where} names {stage}/{vid}, which the store does not hold complete."
            for stage, vid in nodes
            if (stage, vid) not in held
        ]
    return out


def verify_store(spec: str) -> list[str]:
    """The problems of the store (or the single version ``STORE/STAGE/VERSION-ID``) that the
    path or URL ``spec`` names; an empty list when every file matches its manifest and every
    ref names versions the store holds. UsageError when nothing is there."""
    t = open_store(spec)
    held = set(t.versions()) if t.exists() else set()
    if held:
        out = []
        for node in sorted(held):
            out += verify_version(t, node)
        return out + _ref_problems(t, held)
    found = version_at(spec)
    if found is not None:
        return verify_version(*found)
    raise UsageError(
        f"{spec} holds no store version; give a store (a folder or URL with stage folders) or "
        "one of its versions, STORE/STAGE/VERSION-ID."
    )
