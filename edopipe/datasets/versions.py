"""Checking and describing any version in a store: verify, lineage and diff.

Every stage output in a store is identified by its version id (:mod:`edopipe.store.ids`) and
holds, written last, ``manifest.json`` with every file's record (:mod:`edopipe.store.manifest`).
These functions read every kind of version, which is why they sit above the store, beside the
dataset formats they need: :func:`verify` rehashes everything and names what changed; it also
checks an export by its
dataset card, a split file, and a folder of episodes by their hash records. Datasets and
splits carry their own content ids besides (:mod:`edopipe.datasets.card`,
:mod:`edopipe.datasets.splitfile`).

Store layout (see docs/datasets.md): ``<store>/<stage>/<version-id>/...``.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from edopipe.datasets.card import CARD_NAME, read_card
from edopipe.datasets.cardcheck import verify_export
from edopipe.datasets.provenance import Lineage, LineageStep, Origin, card_steps
from edopipe.datasets.splitfile import SPLIT_NAME, check_split_file, read_split
from edopipe.errors import CorruptFileError, InputError
from edopipe.io import episodes as ep_mod
from edopipe.io.jsonio import (
    episode_stages,
    jsonable,
)
from edopipe.store.files import (
    MANIFEST_NAME,
    check_files,
)
from edopipe.store.manifest import InputRef, Manifest
from edopipe.store.urls import is_url, version_at

__all__ = ["DatasetDiff", "ParamChange", "diff", "lineage", "verify"]


def verify(path: Path) -> list[str]:
    """Rehash a versioned output and return one message per problem; empty when intact.

    ``path`` is a stage output or export directory (with ``manifest.json`` or ``dataset.json``),
    a split file, or a folder of episodes with their hash records (``<episode>.sha256``).
    Messages name the file and the first changed byte, or the episode whose content changed.
    """
    path = Path(path)
    if path.is_file():
        if path.name == CARD_NAME or path.name == MANIFEST_NAME:
            return verify(path.parent)
        return check_split_file(path)
    if not path.is_dir():
        raise InputError(f"{path} does not exist; give a stage output directory or a split file.")
    if (path / MANIFEST_NAME).is_file():
        try:
            m = Manifest.read(path / MANIFEST_NAME)
        except CorruptFileError as err:
            return [str(err)]
        return check_files(path, m.files, allowed=(MANIFEST_NAME, CARD_NAME))
    if (path / CARD_NAME).is_file():
        return verify_export(path)
    episodes = sorted(path.glob("*" + ep_mod.EPISODE_SUFFIX))
    if episodes:
        return _verify_episodes(episodes)
    raise InputError(
        f"{path} has no {MANIFEST_NAME}, {CARD_NAME} or episodes, so there is nothing to verify "
        "(an interrupted stage writes its manifest last); give a stage output, an export, a "
        "split file or a folder of episodes."
    )


def _verify_episodes(paths: Sequence[Path]) -> list[str]:
    """Each episode's content hash against its hash record, written after the episode."""
    problems: list[str] = []
    for p in paths:
        want = ep_mod.read_hash_record(p)
        record = ep_mod.hash_record_path(p).name
        if want is None:
            there = (p.parent / record).exists()
            why = "is unreadable or of another hash definition" if there else "is missing"
            problems.append(
                f"{p.name}: its hash record {record} {why}, so the episode cannot be checked; "
                "re-run the command that wrote it."
            )
            continue
        try:
            with ep_mod.open(p) as ep:
                got = ep.content_hash()
        except InputError as err:
            problems.append(f"{p.name} does not read: {err}")
            continue
        if got != want:
            problems.append(
                f"{p.name}: its content hash {got[:16]} differs from {want[:16]} in {record}; "
                "the episode changed after it was written. Re-run the command that wrote it."
            )
    return problems


# --------------------------------------------------------------------------------------------
# Describing versions: lineage and diff


# --------------------------------------------------------------------------------------------
# Describing versions: lineage and diff


def lineage(path: Path | str) -> Lineage:
    """The chain of inputs and stages behind ``path``: a store output, export, split or
    episodes; or a version of a store URL (``s3://bucket/store/STAGE/VERSION-ID``), whose
    chain is read from the manifests of the versions upstream of it in that store."""
    if is_url(path):
        return _url_lineage(str(path))
    path = Path(path)
    if path.is_file() and path.name in (CARD_NAME, MANIFEST_NAME):
        path = path.parent
    steps: list[LineageStep] = []
    done: set[tuple[str, str | None]] = set()
    _lineage_into(path, steps, done)
    return Lineage(path.name, tuple(steps))


ManifestOf = Callable[[str, str], Manifest | None]
"""The manifest of ``STAGE/VERSION-ID`` in the store being traced; None where it is not there."""
SourceOf = Callable[[InputRef, list[LineageStep], set[tuple[str, str | None]]], None]
"""Adds the chain behind a folder named as ``sources`` (an input of no store version)."""


def _url_lineage(url: str) -> Lineage:
    found = version_at(url)
    m = found[0].manifest(*found[1]) if found is not None else None
    if found is None or m is None:
        raise InputError(
            f"{url} is no version of a store; give STORE/STAGE/VERSION-ID, as `edopipe verify "
            "STORE` lists them."
        )
    steps: list[LineageStep] = []
    # A store version's chain is in the manifests upstream of it; the card's own lineage
    # (of an export made from episodes outside any store) is not read over a URL.
    _manifest_lineage(m, found[0].manifest, lambda m: [], steps, set())
    return Lineage(found[1][1], tuple(steps))


def _no_source(ref: InputRef, steps: list[LineageStep], done: set[tuple[str, str | None]]) -> None:
    """Over a URL the folders named as sources are on the machine that ran the pipeline."""


def _manifest_lineage(
    m: Manifest,
    manifest_of: ManifestOf,
    card_of: Callable[[Manifest], list[LineageStep]],
    steps: list[LineageStep],
    done: set[tuple[str, str | None]],
    source_of: SourceOf = _no_source,
    folder_of: Callable[[str, str], Path | None] = lambda stage, vid: None,
) -> None:
    """The versions upstream of ``m`` (read with ``manifest_of``), then ``m`` itself; the
    card's chain (``card_of``) for a version that reads no store version, and the chain
    behind each folder it reads as sources (``source_of``)."""
    if (m.stage, m.version_id) in done:
        return
    done.add((m.stage, m.version_id))
    seen_up: set[tuple[str, str]] = set()
    seen_sources: set[str] = set()
    for ref in m.inputs:
        if ref.stage is None and ref.path is not None and ref.path not in seen_sources:
            seen_sources.add(ref.path)
            source_of(ref, steps, done)
        if ref.stage is None or ref.version_id is None:
            continue
        if (ref.stage, ref.version_id) in seen_up:
            continue
        seen_up.add((ref.stage, ref.version_id))
        up = manifest_of(ref.stage, ref.version_id)
        if up is not None:
            _manifest_lineage(up, manifest_of, card_of, steps, done, source_of, folder_of)
        elif (ref.stage, ref.version_id) not in done:
            done.add((ref.stage, ref.version_id))
            steps.append(
                LineageStep(ref.stage, ref.version_id, {}, note="not in the store any more")
            )
    if not seen_up:
        steps.extend(card_of(m))
    sources = tuple(r.path or r.name for r in m.inputs if r.stage is None)
    names = tuple(r.name for r in m.inputs)
    note = f"sources: {', '.join(sources)}" if sources else ""
    folder = folder_of(m.stage, m.version_id)
    steps.append(LineageStep(m.stage, m.version_id, m.params, names, Origin.MANIFEST, note, folder))


def _lineage_into(path: Path, steps: list[LineageStep], done: set[tuple[str, str | None]]) -> None:
    if path.is_dir() and (path / MANIFEST_NAME).is_file():
        store = path.parent.parent

        def manifest_of(stage: str, vid: str) -> Manifest | None:
            up = store / stage / vid / MANIFEST_NAME
            return Manifest.read(up) if up.is_file() else None

        def card_of(_: Manifest) -> list[LineageStep]:
            if not (path / CARD_NAME).is_file():
                return []
            return card_steps(read_card(path, check=False), done, include_self=False)

        _manifest_lineage(
            Manifest.read(path / MANIFEST_NAME),
            manifest_of,
            card_of,
            steps,
            done,
            _local_source,
            lambda stage, vid: store / stage / vid,
        )
        return
    if path.is_dir() and (path / CARD_NAME).is_file():
        _card_lineage(path, steps, done, include_self=True)
        return
    if path.is_file() and path.suffix == ".json":
        sf = read_split(path)
        for s in sf.upstream:
            steps.append(LineageStep(s["stage"], None, s["params"], (), Origin.EPISODES))
        steps.append(
            LineageStep(
                "split",
                sf.id,
                sf.params(),
                tuple(e.file for e in sf.episodes),
                Origin.SPLIT,
            )
        )
        return
    if path.is_dir():
        eps = sorted(path.glob("*" + ep_mod.EPISODE_SUFFIX))
        if not eps:
            raise InputError(
                f"{path} holds no manifest, dataset card, split file or episodes; nothing to trace."
            )
        chains = []
        for p in eps:
            with ep_mod.open(p) as ep:
                chains.append(list(ep.meta.lineage))
        for s in episode_stages(chains):
            steps.append(
                LineageStep(
                    s["stage"], None, s["params"], (), Origin.EPISODES, f"{s['episodes']} episodes"
                )
            )
        return
    raise InputError(f"{path} does not exist; give a store output, export, split file or folder.")


def _local_source(
    ref: InputRef, steps: list[LineageStep], done: set[tuple[str, str | None]]
) -> None:
    """The chain behind a folder named as sources that is a store version on this machine,
    traced through its own store. The runner records a source's path relative to the
    pipeline file, which a manifest does not name, so only a path that resolves as it stands
    (an absolute one, or one relative to the working folder) is followed; the others stay a
    note on the step that read them."""
    where = Path(str(ref.path))
    if where.is_dir() and (where / MANIFEST_NAME).is_file():
        _lineage_into(where, steps, done)


def _card_lineage(
    path: Path, steps: list[LineageStep], done: set[tuple[str, str | None]], *, include_self: bool
) -> None:
    steps.extend(card_steps(read_card(path, check=False), done, include_self=include_self))


@dataclass(frozen=True)
class ParamChange:
    """A parameter that differs between two versions (None where one side lacks it)."""

    key: str
    a: Any
    b: Any


@dataclass(frozen=True)
class DatasetDiff:
    """What differs between two dataset versions (exports or split files)."""

    a: str
    b: str
    episodes_added: tuple[str, ...] = ()
    episodes_removed: tuple[str, ...] = ()
    episodes_changed: tuple[str, ...] = ()
    params: tuple[ParamChange, ...] = ()
    moved: tuple[tuple[str, str, str], ...] = ()
    samples_added: tuple[tuple[str, str], ...] = ()
    samples_removed: tuple[tuple[str, str], ...] = ()
    statistics_changed: tuple[str, ...] = field(default=())

    @property
    def identical(self) -> bool:
        """Whether nothing differs."""
        return not (
            self.episodes_added
            or self.episodes_removed
            or self.episodes_changed
            or self.params
            or self.moved
            or self.samples_added
            or self.samples_removed
            or self.statistics_changed
        )

    def lines(self) -> list[str]:
        """Human-readable lines."""
        if self.identical:
            return [f"{self.a} and {self.b} hold the same data."]
        out = [f"{self.a} -> {self.b}:"]
        out += [f"+ episode {e}" for e in self.episodes_added]
        out += [f"- episode {e}" for e in self.episodes_removed]
        out += [f"~ episode {e} (content changed)" for e in self.episodes_changed]
        out += [f"~ {p.key}: {json.dumps(p.a)} -> {json.dumps(p.b)}" for p in self.params]
        out += [f"~ sample {s}: {x} -> {y}" for s, x, y in self.moved]
        out += [f"+ sample {s} in {x}" for s, x in self.samples_added]
        out += [f"- sample {s} from {x}" for s, x in self.samples_removed]
        out += [f"~ statistics {k}" for k in self.statistics_changed]
        return out


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, Mapping) and value:
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = jsonable(value)


@dataclass(frozen=True)
class _Described:
    name: str
    episodes: dict[str, str]
    params: dict[str, Any]
    membership: dict[str, str]
    statistics: dict[str, Any]


def _describe(path: Path) -> _Described:
    path = Path(path)
    if path.is_dir() and (path / CARD_NAME).is_file():
        card = read_card(path, check=False)
        lin = card.data["lineage"]
        episodes = {e["file"]: e["content_hash"] for e in lin["episodes"]}
        params: dict[str, Any] = {}
        _flatten("export", card.data["params"], params)
        sp = lin["split"]
        _flatten("split", {k: sp[k] for k in ("ratios", "seed", "options") if k in sp}, params)
        for s in lin.get("stages", []):
            _flatten(str(s["stage"]), s["params"], params)
        membership = {sid: name for name, sp_ in card.splits.items() for sid in sp_["samples"]}
        stats: dict[str, Any] = {}
        _flatten("", card.data["statistics"], stats)
        name = f"{path.name} ({card.version_id})"
        return _Described(name, episodes, params, membership, stats)
    if path.is_file():
        sf = read_split(path)
        params = {}
        _flatten("split", sf.params(), params)
        for s in sf.upstream:
            _flatten(str(s["stage"]), s["params"], params)
        membership = {sid: name for name, ids in sf.splits.items() for sid in ids}
        episodes = {e.file: e.content_hash for e in sf.episodes}
        return _Described(f"{path.name} ({sf.id})", episodes, params, membership, {})
    if path.is_dir() and (path / SPLIT_NAME).is_file():
        return _describe(path / SPLIT_NAME)
    raise InputError(
        f"{path} is neither an export (with {CARD_NAME}) nor a split file; diff compares two "
        "of those."
    )


def diff(a: Path | str, b: Path | str) -> DatasetDiff:
    """What differs between dataset versions ``a`` and ``b``: episodes, parameters, splits.
    Either may be a version of a store URL (``s3://bucket/store/export/VERSION-ID``), whose
    card or split file is read there (checked against its manifest)."""
    with tempfile.TemporaryDirectory(prefix="edopipe-diff-") as tmp:
        da = _describe_url(str(a), Path(tmp) / "a") if is_url(a) else _describe(Path(a))
        db = _describe_url(str(b), Path(tmp) / "b") if is_url(b) else _describe(Path(b))
    return _compare(da, db)


def _describe_url(url: str, into: Path) -> _Described:
    """:func:`_describe` of a version at a URL, from its card or split file alone (the only
    files a diff reads), each checked against the version's manifest as it arrives."""
    found = version_at(url)
    m = found[0].manifest(*found[1]) if found is not None else None
    if found is None or m is None:
        raise InputError(f"{url} is no version of a store; give STORE/STAGE/VERSION-ID.")
    store, (stage, vid) = found
    name = next((n for n in (CARD_NAME, SPLIT_NAME) if n in m.files), None)
    if name is None:
        raise InputError(f"{url} holds no dataset card or split file to compare.")
    entry = m.files[name]
    with store.open_file(stage, vid, name) as f:
        data = f.read(entry.size + 1)
    if len(data) != entry.size or hashlib.sha256(data).hexdigest() != entry.sha256:
        raise CorruptFileError(f"{url}/{name} does not match its manifest; push it again.")
    into.mkdir(parents=True)
    (into / name).write_bytes(data)
    d = _describe(into if name == CARD_NAME else into / name)
    shown = d.name.split(" ", 1)[1]  # "(<its own id>)"
    return replace(d, name=f"{url} {shown}")


def _compare(da: _Described, db: _Described) -> DatasetDiff:
    ea, eb = da.episodes, db.episodes
    keys = sorted(set(da.params) | set(db.params))
    changes = tuple(
        ParamChange(k, da.params.get(k), db.params.get(k))
        for k in keys
        if da.params.get(k) != db.params.get(k)
    )
    ma, mb = da.membership, db.membership
    moved = tuple((s, ma[s], mb[s]) for s in sorted(set(ma) & set(mb)) if ma[s] != mb[s])
    stats_changed = tuple(
        sorted(
            {
                k.rsplit(".", 1)[0]
                for k in set(da.statistics) | set(db.statistics)
                if da.statistics.get(k) != db.statistics.get(k)
            }
        )
    )
    return DatasetDiff(
        a=da.name,
        b=db.name,
        episodes_added=tuple(sorted(set(eb) - set(ea))),
        episodes_removed=tuple(sorted(set(ea) - set(eb))),
        episodes_changed=tuple(sorted(k for k in set(ea) & set(eb) if ea[k] != eb[k])),
        params=changes,
        moved=moved,
        samples_added=tuple((s, mb[s]) for s in sorted(set(mb) - set(ma))),
        samples_removed=tuple((s, ma[s]) for s in sorted(set(ma) - set(mb))),
        statistics_changed=stats_changed,
    )
