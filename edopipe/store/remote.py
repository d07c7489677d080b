"""Copying versions between two stores: ``edopipe push STORE REMOTE`` and ``pull REMOTE STORE``.

A remote is another store folder (a local path or a mounted share: DVC's "local remote").
:func:`transfer` is the one algorithm, over two
:class:`~edopipe.store.transport.StoreTransport` objects; push and pull only say which is the
source. :class:`~edopipe.store.transport.FolderStore` is the transport of a store folder,
:class:`~edopipe.store.objectstore.ObjectStore` that of a store URL.

What is copied: every version folder reachable from the named pipelines' refs (default: all
refs) and from ``keep``, with everything upstream of them (the walk ``gc`` keeps,
:func:`edopipe.store.gc.reach`), that the destination lacks, then those refs. Versions are
content-addressed: a version the destination holds complete (its manifest reads, names that
version, lists the same files with the same SHA-256 as the source's, and every file it lists
has its size) is not copied again; a folder without its manifest, with other content, or with
a file missing or of another size, is incomplete and is replaced.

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

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from edopipe.errors import (
    CorruptFileError,
    EdopipeError,
    InputError,
    LossyResult,
    UnknownChoiceError,
    UnsafeNameError,
    did_you_mean,
)
from edopipe.store.gc import human_size, keep_version, reach, upstream_versions
from edopipe.store.layout import REFS_DIR
from edopipe.store.manifest import Manifest
from edopipe.store.transport import (
    REF_SUFFIX,
    Node,
    StoreTransport,
    VersionCopy,
    safe_component,
)
from edopipe.store.urls import open_store

log = logging.getLogger(__name__)

TRANSFER_SCHEMA = "edopipe.transfer"
TRANSFER_SCHEMA_VERSION = "1.0"


# --------------------------------------------------------------------------------------------
# Transports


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
        return f"{REFS_DIR}/{self.name}{REF_SUFFIX}"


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
    where = f"{REFS_DIR}/{name}{REF_SUFFIX}"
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


@dataclass(frozen=True)
class TransferOptions:
    """What a push or pull copies and how.

    ``pipelines`` name the refs whose versions are copied (default: every ref); ``keep``
    names more versions (``stage/version`` or a version folder); ``dry_run`` plans and copies
    nothing; ``overwrite_refs`` replaces a ref the destination holds with other content;
    ``progress`` is called as the bytes arrive.
    """

    pipelines: tuple[str, ...] = ()
    keep: tuple[str | Path, ...] = ()
    dry_run: bool = False
    overwrite_refs: bool = False
    progress: Callable[[TransferProgress], None] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "pipelines", tuple(self.pipelines))
        object.__setattr__(self, "keep", tuple(self.keep))


def transfer(
    source: StoreTransport,
    destination: StoreTransport,
    direction: Direction,
    options: TransferOptions = TransferOptions(),
) -> TransferReport:
    """Copy the versions the named refs (default: all) and ``keep`` reach, then the refs
    (:class:`TransferOptions` says which and how).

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
    t = _Transfer(source, destination, direction, options.overwrite_refs)
    t.read_refs(options.pipelines)
    versions = source.versions()
    t.reach_from([keep_version(k, versions, Path(source.label)) for k in options.keep])
    if options.dry_run:
        todo, present = t.plan()
        copied = [Copied(f"{s}/{v}", _size(m), len(m.files), why) for (s, v), m, why in todo]
        arrived = {n for n, _, _ in todo} | set(present)
        return t.report(copied, present, t.ref_results(arrived), dry_run=True)
    with destination.lock():
        todo, present = t.plan()
        copied, arrived = t.copy(todo, present, options.progress)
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
                self.failed.append(Failure(f"{REFS_DIR}/{name}{REF_SUFFIX}", str(err)))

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
                expected = self.manifests[node]
                why = self.destination.incomplete(*node, expected) if there else "absent"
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
                copy = VersionCopy((stage, vid), m, self.source, advance)
                self.destination.put_version(copy)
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
            path = f"{REFS_DIR}/{name}{REF_SUFFIX}"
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
    store: Path | str, remote: Path | str, options: TransferOptions = TransferOptions()
) -> TransferReport:
    """Copy the versions of ``store`` that the refs reach, and the refs, to ``remote``: a
    store folder or a URL (:func:`edopipe.store.urls.open_store`; see :func:`transfer`)."""
    return transfer(open_store(store), open_store(remote), Direction.PUSH, options)


def pull(
    remote: Path | str, store: Path | str, options: TransferOptions = TransferOptions()
) -> TransferReport:
    """Copy the versions of ``remote`` (a store folder or a URL) that the refs reach, and the
    refs, into ``store`` (see :func:`transfer`)."""
    return transfer(open_store(remote), open_store(store), Direction.PULL, options)
