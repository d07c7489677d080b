"""Removing what no pipeline ref and no ``--keep`` reaches: ``edopipe gc``, and the one walk of a
store's versions upstream, which ``push`` and ``pull`` share (:mod:`edopipe.store.remote`).

A version is reached when a ref or ``keep`` names it, or when a reached version's manifest
records it as an input: everything upstream of a kept version stays. gc holds the store lock
while it removes, and removes a ``.partial-<pid>`` folder only when its owner is dead.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from edopipe.errors import (
    ConfigError,
    CorruptFileError,
    InputError,
    did_you_mean,
)
from edopipe.io.atomic import pid_alive, store_lock
from edopipe.store.files import MANIFEST_NAME
from edopipe.store.layout import REFS_DIR, leftover_owner
from edopipe.store.manifest import Manifest

UNREACHED = "no pipeline ref and no --keep reaches it"
"""Why gc removes a version that nothing keeps."""


def manifest_or_none(folder: Path) -> Manifest | None:
    """The manifest of the version in ``folder``; None when it has none or it does not read."""
    try:
        return Manifest.read(folder / MANIFEST_NAME)
    except (OSError, InputError):
        return None


def files_problem(folder: Path, m: Manifest) -> str | None:
    """Why the files ``m`` lists do not stand in ``folder`` as it says (missing, not a plain
    file, another size); None when they do. Sizes only, the cheap check of a cached or
    already-copied version: ``verify`` rehashes."""
    for rel, entry in sorted(m.files.items()):
        p = folder / rel
        if p.is_symlink() or not p.is_file():
            return f"{rel} is missing"
        size = p.stat().st_size
        if size != entry.size:
            return f"{rel} has {size} bytes, not {entry.size}"
    return None


@dataclass(frozen=True)
class Removal:
    """One folder gc removes (or, in a dry run, would remove)."""

    path: str  # relative to the store: ``<stage>/<version>``
    bytes: int
    why: str

    def line(self, dry_run: bool) -> str:
        """``[would remove] path (size): why``."""
        verb = "would remove" if dry_run else "removed"
        return f"{verb} {self.path} ({human_size(self.bytes)}): {self.why}"


@dataclass(frozen=True)
class GcReport:
    """What gc removed, or would remove."""

    store: Path | str  # a folder, or a URL
    removed: tuple[Removal, ...]
    kept: int
    dry_run: bool

    @property
    def bytes(self) -> int:
        """Bytes freed (or that would be)."""
        return sum(r.bytes for r in self.removed)

    def lines(self) -> list[str]:
        """One line per folder and a summary."""
        verb = "would free" if self.dry_run else "freed"
        return [
            *(r.line(self.dry_run) for r in self.removed),
            f"{self.store}: {len(self.removed)} folder(s), {verb} {human_size(self.bytes)}; "
            f"{self.kept} version(s) kept",
        ]


def human_size(n: int) -> str:
    """``n`` bytes as B, kB, MB or GB (powers of 1000)."""
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def _tree_bytes(folder: Path) -> int:
    total = 0
    for root, _, files in os.walk(folder):
        for f in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(root, f)).st_size
    return total


def _versions(store: Path) -> list[tuple[str, str]]:
    """(stage, folder name) of every folder of every stage in the store, hidden ones too."""
    out = []
    for stage_dir in sorted(store.iterdir()):
        if not stage_dir.is_dir() or stage_dir.is_symlink() or stage_dir.name == REFS_DIR:
            continue
        if stage_dir.name.startswith("."):
            continue
        for v in sorted(stage_dir.iterdir()):
            if v.is_dir() and not v.is_symlink():
                out.append((stage_dir.name, v.name))
    return out


def _roots(store: Path, keep: Sequence[str | Path]) -> set[tuple[str, str]]:
    roots: set[tuple[str, str]] = set()
    refs = store / REFS_DIR
    for ref in sorted(refs.glob("*.json")) if refs.is_dir() else []:
        try:
            data = json.loads(ref.read_text(encoding="utf-8"))
            roots |= {(str(s["stage"]), str(s["version_id"])) for s in data["stages"]}
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
            raise CorruptFileError(
                f"The ref {ref} is unreadable ({err}); gc removes nothing while it cannot tell "
                "what the ref keeps. Fix the file, or delete it to release what it kept."
            ) from err
    versions = [v for v in _versions(store) if not v[1].startswith(".")]
    for k in keep:
        roots.add(keep_version(k, versions, store))
    return roots


def keep_version(
    k: str | Path, versions: Sequence[tuple[str, str]], store: Path
) -> tuple[str, str]:
    """The (stage, version) a ``--keep`` item names among ``versions`` of ``store``.

    ``k`` is ``<stage>/<version-id>``, a version id, or the folder of a version in ``store``.
    Raise ConfigError, with a suggestion, when it names none.
    """
    text = str(k)
    p = Path(text)
    if p.is_dir():
        try:
            rel = p.resolve().relative_to(store.resolve())
        except ValueError:
            rel = None
        if rel is not None and len(rel.parts) == 2:
            return rel.parts[0], rel.parts[1]
    parts = tuple(text.strip("/").split("/"))
    if len(parts) == 2 and parts in versions:
        return parts[0], parts[1]
    match = [v for v in versions if v[1] == text]
    if len(match) == 1:
        return match[0]
    names = [f"{s}/{v}" for s, v in versions]
    raise ConfigError(
        f"--keep {text!r} names no version in {store}; give <stage>/<version-id>, a version id "
        f"or the folder of one.{did_you_mean(text, names)}"
        + (" That version id is in several stages; add the stage." if len(match) > 1 else "")
    )


def upstream_versions(m: Manifest) -> list[tuple[str, str]]:
    """The (stage, version) of every upstream output a manifest records as an input."""
    return [(r.stage, r.version_id) for r in m.inputs if r.stage and r.version_id]


def reach(
    roots: Iterable[tuple[str, str]],
    upstream: Callable[[tuple[str, str]], Iterable[tuple[str, str]]],
) -> set[tuple[str, str]]:
    """The roots and everything upstream of them: ``upstream((stage, version))`` gives the
    versions that version's manifest records as inputs (none when it has no manifest).

    The one walk of a store's versions, for ``gc`` here and for ``push`` and ``pull``
    (:mod:`edopipe.store.remote`, which reads the manifests through its transport).
    """
    seen: set[tuple[str, str]] = set()
    todo = list(roots)
    while todo:
        node = todo.pop()
        if node in seen:
            continue
        seen.add(node)
        todo += upstream(node)
    return seen


def _reach(store: Path, roots: Iterable[tuple[str, str]]) -> set[tuple[str, str]]:
    """The roots and everything upstream of them, by the inputs their manifests record."""

    def ups(node: tuple[str, str]) -> list[tuple[str, str]]:
        m = manifest_or_none(store / node[0] / node[1])
        return [] if m is None else upstream_versions(m)

    return reach(roots, ups)


def _plan_gc(store: Path, keep: Sequence[str | Path]) -> tuple[list[Removal], int]:
    reach = _reach(store, _roots(store, keep))
    removals: list[Removal] = []
    kept = 0
    for stage, name in _versions(store):
        folder = store / stage / name
        if name.startswith("."):
            pid = leftover_owner(name)
            if pid is None or pid == os.getpid() or pid_alive(pid):
                continue  # not ours to judge, or its owner is still writing it
            why = f"left by an interrupted run (pid {pid}, gone)"
        elif (stage, name) in reach:
            kept += 1
            continue
        else:
            why = UNREACHED
        removals.append(Removal(f"{stage}/{name}", _tree_bytes(folder), why))
    return removals, kept


def gc(store: Path, *, keep: Sequence[str | Path] = (), dry_run: bool = False) -> GcReport:
    """Remove the versions in ``store`` that no ref (``refs/*.json``) and no ``keep`` reaches.

    A version is reached when a ref or ``keep`` names it, or when a reached version's manifest
    records it as an input: everything upstream of a kept version stays. ``keep`` items are
    ``<stage>/<version-id>``, a version id or a version's folder. Folders an interrupted run
    left (``.<version>.partial-<pid>``) go too, but only when their owner is dead. With
    ``dry_run`` nothing is removed; otherwise the store lock is held throughout (LockedError
    while a run writes).
    """
    store = Path(store)
    if not store.is_dir():
        raise InputError(f"The store {store} does not exist; give the folder `edopipe run` uses.")
    if dry_run:
        removals, kept = _plan_gc(store, keep)
        return GcReport(store, tuple(removals), kept, True)
    with store_lock(store):
        removals, kept = _plan_gc(store, keep)
        for r in removals:
            folder = store / r.path
            stage, name = r.path.split("/", 1)
            # Renamed first: a gc killed half-way leaves a leftover the next run clears, never
            # a version folder with files missing.
            doomed = (
                folder if name.startswith(".") else store / stage / f".{name}.old-{os.getpid()}"
            )
            if doomed != folder:
                os.replace(folder, doomed)
            shutil.rmtree(doomed)
    return GcReport(store, tuple(removals), kept, False)
