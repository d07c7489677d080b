"""Where a pipeline stands in its store: `status`, `dag` and `run --dry-run`.

:func:`status` computes every stage's version id exactly as :func:`edopipe.pipeline.runner.run`
does (:func:`edopipe.pipeline.runner.stage_key`), from what is in the store, and says for each
stage whether
its output is **cached**, **stale** (the pipeline's ref, ``<store>/refs/<name>.json``, records
another version of it) or **never run**, and why: which parameter, input, upstream stage or code
version differs from the version the ref last recorded. It validates every parameter first
and writes nothing, so it is also ``run --dry-run``. A cached output is checked cheaply (its
manifest's digest and every file's size); ``run`` rehashes it before reusing it.

Removing what no ref reaches is :func:`edopipe.store.gc.gc`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edopipe.errors import (
    CorruptFileError,
    InputError,
)
from edopipe.io.jsonio import jsonable
from edopipe.pipeline.file import Pipeline, StageDecl, load_pipeline
from edopipe.pipeline.runner import (
    StageOutput,
    mirror_of,
    stage_key,
    stages_until,
    upstream_ids,
    validate,
)
from edopipe.pipeline.spec import StageSpec
from edopipe.store.files import MANIFEST_NAME
from edopipe.store.gc import files_problem, manifest_or_none
from edopipe.store.layout import REFS_DIR
from edopipe.store.manifest import Manifest

if TYPE_CHECKING:
    from edopipe.pipeline.mirror import StoreMirror

STATUS_SCHEMA = "edopipe.status"
STATUS_SCHEMA_VERSION = "1.0"
_MORE = 3  # changed inputs named one by one before "and N more"


class State(StrEnum):
    """Where a stage's output stands."""

    CACHED = "cached"
    STALE = "stale"
    NEVER_RUN = "never-run"


class Why(StrEnum):
    """The kind of a reason a stage would run."""

    PARAM = "param"
    CODE = "code"
    INPUT = "input"
    UPSTREAM = "upstream"
    MISSING = "missing"
    CORRUPT = "corrupt"
    FORCED = "forced"
    NEW = "new"
    REF = "ref"


@dataclass(frozen=True)
class Reason:
    """One reason a stage would run, as a sentence."""

    kind: Why
    text: str

    def to_json(self) -> dict[str, str]:
        """``{"kind": ..., "text": ...}``."""
        return {"kind": self.kind.value, "text": self.text}


@dataclass(frozen=True)
class StageState:
    """A stage of a pipeline and where its output stands."""

    id: str
    stage: str
    state: State
    version_id: str | None  # None when an upstream stage runs first, so it is not known yet
    recorded: str | None  # the version the pipeline's ref records for this stage
    reasons: tuple[Reason, ...] = ()

    @property
    def runs(self) -> bool:
        """Whether ``run`` would run this stage."""
        return self.state is not State.CACHED

    def line(self) -> str:
        """``id (stage) state [version]: reasons``."""
        vid = self.version_id or "(new version)"
        why = "; ".join(r.text for r in self.reasons)
        return f"{self.id} ({self.stage}) {self.state.value} {vid}" + (f": {why}" if why else "")

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data (see :meth:`PipelineStatus.to_json`)."""
        return {
            "id": self.id,
            "stage": self.stage,
            "state": self.state.value,
            "version_id": self.version_id,
            "recorded_version_id": self.recorded,
            "reasons": [r.to_json() for r in self.reasons],
        }


@dataclass(frozen=True)
class PipelineStatus:
    """Every stage of a pipeline and where its output stands."""

    pipeline: str
    path: Path
    store: Path
    stages: tuple[StageState, ...]
    ref: bool  # whether the store holds a ref of this pipeline

    @property
    def would_run(self) -> list[str]:
        """Ids of the stages ``run`` would run."""
        return [s.id for s in self.stages if s.runs]

    def lines(self) -> list[str]:
        """One line per stage, after a head line."""
        head = f"{self.pipeline} ({self.path}), store {self.store}"
        if not self.ref:
            head += ": no run of it recorded"
        return [head, *(s.line() for s in self.stages)]

    def dry_run_lines(self) -> list[str]:
        """What ``run`` would do, stage by stage, and a summary."""
        out = []
        for s in self.stages:
            if s.runs:
                why = "; ".join(r.text for r in s.reasons)
                out.append(f"would run {s.id} ({s.stage})" + (f": {why}" if why else ""))
            else:
                out.append(f"would skip {s.id} ({s.stage}) {s.version_id}: cached")
        n = len(self.would_run)
        out.append(f"{self.pipeline}: {n} stage(s) would run, {len(self.stages) - n} skipped")
        return out

    def to_json(self) -> dict[str, Any]:
        """The documented JSON shape of ``edopipe status --json``::

            {"schema": "edopipe.status", "schema_version": "1.0",
             "pipeline": NAME, "path": FILE, "store": DIR, "ref": BOOL,
             "stages": [{"id": ID, "stage": NAME,
                         "state": "cached" | "stale" | "never-run",
                         "version_id": ID | null,            # null: an upstream stage runs first
                         "recorded_version_id": ID | null,   # what the ref records
                         "reasons": [{"kind": KIND, "text": SENTENCE}, ...]}, ...]}

        ``kind`` is one of param, code, input, upstream, missing, corrupt, forced, new, ref.
        A minor schema version adds fields only.
        """
        return {
            "schema": STATUS_SCHEMA,
            "schema_version": STATUS_SCHEMA_VERSION,
            "pipeline": self.pipeline,
            "path": str(self.path),
            "store": str(self.store),
            "ref": self.ref,
            "stages": [s.to_json() for s in self.stages],
        }


def _read_ref(pipe: Pipeline, mirror: StoreMirror | None) -> dict[str, str] | None:
    path = pipe.store / REFS_DIR / f"{pipe.name}.json"
    where: str | Path = path
    try:
        if mirror is not None:  # the URL's ref is the one of record
            where = f"{mirror.url}/{REFS_DIR}/{pipe.name}.json"
            raw = mirror.remote.read_ref(pipe.name)
            if raw is None:
                return None
        elif not path.is_file():
            return None
        else:
            raw = path.read_bytes()
        data = json.loads(raw.decode("utf-8"))
        return {str(s["id"]): str(s["version_id"]) for s in data["stages"]}
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
        raise CorruptFileError(
            f"The ref {where} is unreadable ({err}); delete it, and the next run writes it anew."
        ) from err


def _intact(folder: Path) -> str | None:
    """Why a cached output cannot be reused (its manifest and file sizes); None when it can."""
    if not (folder / MANIFEST_NAME).is_file():
        return f"{folder.name} has no {MANIFEST_NAME}"
    try:
        m = Manifest.read(folder / MANIFEST_NAME)
    except (OSError, InputError) as err:
        return str(err)
    return files_problem(folder, m)


def _show(value: Any) -> str:
    return json.dumps(jsonable(value), sort_keys=True)


def _param_reasons(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[Reason]:
    out = []
    for k in sorted(set(old) | set(new)):
        if k not in new:
            out.append(Reason(Why.PARAM, f"parameter `{k}` was removed (was {_show(old[k])})"))
        elif k not in old:
            out.append(Reason(Why.PARAM, f"parameter `{k}` = {_show(new[k])} is new"))
        elif jsonable(old[k]) != jsonable(new[k]):
            out.append(
                Reason(
                    Why.PARAM, f"parameter `{k}` changed from {_show(old[k])} to {_show(new[k])}"
                )
            )
    return out


def _code_reason(old: Manifest, spec: StageSpec) -> list[Reason]:
    if old.code_version == spec.code_version:
        return []
    return [
        Reason(
            Why.CODE,
            f"its code changed (code version {old.code_version} -> {spec.code_version})",
        )
    ]


def _input_reasons(old: Manifest, refs: Iterable[Any], spec: StageSpec) -> list[Reason]:
    was = {r.name: r.hash for r in old.inputs}
    now = {r.name: r.hash for r in refs}
    changed = sorted(n for n in set(was) & set(now) if was[n] != now[n])
    added = sorted(set(now) - set(was))
    removed = sorted(set(was) - set(now))
    out = []
    # a file a parameter names (simulate's grid, ingest's manifest) is said as such
    params = {f"{fp.name}:" for fp in spec.file_params}
    for name in [n for n in changed if any(n.startswith(p) for p in params)]:
        param, value = name.split(":", 1)
        out.append(Reason(Why.INPUT, f"its {param} {value} changed"))
        changed.remove(name)
    for what, names in (("changed", changed), ("is new", added), ("is gone", removed)):
        if not names:
            continue
        shown = ", ".join(names[:_MORE]) + (
            f" and {len(names) - _MORE} more" if len(names) > _MORE else ""
        )
        verb = (
            what
            if len(names) == 1
            else {"is new": "are new", "is gone": "are gone"}.get(what, what)
        )
        out.append(Reason(Why.INPUT, f"input {shown} {verb}"))
    return out


def _upstream_reasons(
    old: Manifest, outputs: Mapping[str, StageOutput], ups: Sequence[str]
) -> list[Reason]:
    was = {r.name.split("/", 1)[0]: r.version_id for r in old.inputs if r.stage is not None}
    out = []
    for u in ups:
        now = outputs[u].manifest.version_id
        if u in was and was[u] != now:
            out.append(Reason(Why.UPSTREAM, f"upstream stage {u!r} is version {now}, not {was[u]}"))
    return out


def status(
    pipeline_toml: str | Path,
    *,
    store: str | Path | None = None,
    force: bool = False,
    until: str | None = None,
) -> PipelineStatus:
    """Where every stage of a pipeline stands, and why a stage would run; writes nothing.

    Every parameter is validated first (as ``run`` does). ``force`` and ``until`` mean what
    they mean to :func:`edopipe.pipeline.runner.run`, so this is also what ``run --dry-run`` shows.
    """
    pipe = load_pipeline(pipeline_toml, store=store)
    decls = stages_until(pipe, until)
    specs = validate(pipe)
    mirror = mirror_of(pipe)

    def manifest(stage: str, vid: str) -> Manifest | None:
        """The version's manifest, from the local store or copy, else from the URL."""
        m = manifest_or_none(pipe.store / stage / vid)
        return m if m is not None or mirror is None else mirror.complete(stage, vid)

    ref = _read_ref(pipe, mirror)
    recorded = ref or {}
    outputs: dict[str, StageOutput] = {}
    runs: set[str] = set()
    states: list[StageState] = []
    for i, d in enumerate(decls):
        spec = specs[d.id]
        ups = upstream_ids(d, spec, decls[:i], specs)
        rec = recorded.get(d.id)
        old = manifest(d.stage, rec) if rec else None
        pending = [u for u in ups if u in runs]
        if pending:
            reasons = [Reason(Why.UPSTREAM, f"upstream stage {u!r} runs first") for u in pending]
            if old is not None:
                reasons += _code_reason(old, spec)
                reasons += _param_reasons(old.params, _key_params(d, spec))
            states.append(_stale(d, None, rec, reasons))
            runs.add(d.id)
            continue
        key = stage_key(pipe, d, spec, [outputs[u] for u in ups])
        vid = key.version_id
        final = pipe.store / d.stage / vid
        problem = _intact(final) if final.exists() else None
        at_url = None
        if mirror is not None and not force and (problem is not None or not final.exists()):
            at_url = mirror.complete(d.stage, vid)  # run would take it from the URL
        if ((final.exists() and problem is None) or at_url is not None) and not force:
            m = manifest_or_none(final) if at_url is None else at_url
            assert m is not None
            outputs[d.id] = StageOutput(d, spec, final, m)
            note = (
                [Reason(Why.REF, f"the last run recorded version {rec}; this one is cached too")]
                if rec not in (None, vid)
                else []
            )
            states.append(StageState(d.id, d.stage, State.CACHED, vid, rec, tuple(note)))
            continue
        runs.add(d.id)
        if final.exists() and problem is None:
            reasons = [Reason(Why.FORCED, "forced")]
        elif problem is not None:
            reasons = [Reason(Why.CORRUPT, f"the cached output is damaged: {problem}")]
        elif rec is None:
            reasons = [Reason(Why.NEW, "no run of this pipeline has recorded it")]
        elif old is None:
            reasons = [Reason(Why.MISSING, f"the recorded version {rec} is not in the store")]
        else:
            reasons = [
                *_code_reason(old, spec),
                *_param_reasons(old.params, key.params),
                *_upstream_reasons(old, outputs, ups),
                *_input_reasons(old, key.refs, spec),
            ]
            if not reasons:
                reasons = [Reason(Why.NEW, f"its version id is now {vid}, not {rec}")]
        states.append(_stale(d, vid, rec, reasons))
    return PipelineStatus(pipe.name, pipe.path, pipe.store, tuple(states), ref is not None)


def _key_params(d: StageDecl, spec: StageSpec) -> dict[str, Any]:
    return spec.keyed_params(d.params)


def _stale(d: StageDecl, vid: str | None, rec: str | None, reasons: list[Reason]) -> StageState:
    state = State.NEVER_RUN if rec is None else State.STALE
    return StageState(d.id, d.stage, state, vid, rec, tuple(reasons))


# --------------------------------------------------------------------------------------------
# dag


@dataclass(frozen=True)
class DagNode:
    """A stage and what it reads."""

    id: str
    stage: str
    inputs: tuple[str, ...]
    sources: tuple[str, ...]
    description: str

    def line(self) -> str:
        """``id (stage) <- inputs; sources: ...``."""
        reads = ", ".join(self.inputs) or "nothing upstream"
        src = f"; sources: {', '.join(self.sources)}" if self.sources else ""
        about = f"  # {self.description}" if self.description else ""
        return f"{self.id} ({self.stage}) <- {reads}{src}{about}"


@dataclass(frozen=True)
class Dag:
    """The stages of a pipeline in order, each with the stages it reads."""

    pipeline: str
    path: Path
    nodes: tuple[DagNode, ...]

    def lines(self) -> list[str]:
        """A head line and one line per stage."""
        return [f"{self.pipeline} ({self.path})", *(n.line() for n in self.nodes)]


def dag(pipeline_toml: str | Path) -> Dag:
    """The stages of a pipeline file and their inputs (after validating it; its sources need
    not exist yet)."""
    pipe = load_pipeline(pipeline_toml)
    specs = validate(pipe, sources=False)
    decls = list(pipe.stages)
    nodes = tuple(
        DagNode(
            d.id,
            d.stage,
            tuple(upstream_ids(d, specs[d.id], decls[:i], specs)),
            d.sources,
            specs[d.id].description,
        )
        for i, d in enumerate(decls)
    )
    return Dag(pipe.name, pipe.path, nodes)


# --------------------------------------------------------------------------------------------
# gc
