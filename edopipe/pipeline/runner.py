"""`edopipe run PIPELINE.toml`: run declared stages into a content-addressed store, reusing outputs.

A pipeline file lists stages in order (simulate or ingest -> extract-graphs -> smooth-forces ->
split -> export -> train -> evaluate), each with its parameters::

    [pipeline]
    name = "sim-quick"
    store = "../data/store"          # relative to this file; `run(store=...)` overrides it

    [[stages]]
    stage = "split"                  # a name registered in STAGES
    id = "split"                     # optional, defaults to the stage name; unique
    inputs = ["smooth-forces"]       # optional: ids of earlier stages to read
    sources = ["../recordings"]      # optional: external files or folders (relative to this file)
    [stages.params]
    ratios = [0.8, 0.1, 0.1]

**Stage protocol.** A stage is ``fn(inputs: list[Path], out_dir: Path, params: dict) -> None``:
``inputs`` are the files of its upstream outputs (sorted, without manifests) followed by its
sources; ``out_dir`` is a fresh, empty temporary directory; the function writes plain files
there, deterministically, and nothing elsewhere. The runner then writes ``manifest.json`` and
renames the directory to ``<store>/<stage>/<version-id>``. The version id hashes the inputs'
SHA-256, the version ids of the stages it reads, the params (minus the stage's execution-only
params such as ``workers``), the content of every file a parameter names (a stage's
``file_params``: simulate's grid, ingest's manifest) and the stage's code version
(:mod:`edopipe.pipeline.codeversion`), so an unchanged stage is skipped, a changed one gets a new
directory beside the old, and everything downstream of it reruns. A stage registered
``keyed`` (split and export) is also given its version id, ``store_key=``, to record in what
it writes. The built-in stages live in :mod:`edopipe.pipeline.stages`, one module each, and
:func:`validate` registers them (:func:`edopipe.pipeline.stages.register_builtin`);
:mod:`edopipe.pipeline.status` holds ``status``, ``dag`` and ``gc``.

A cached output is reused only after :func:`edopipe.datasets.versions.verify` passes; a corrupt
one is rebuilt. The store is locked while a run writes (an ``flock``, see
:func:`edopipe.io.atomic.store_lock`); a run that was killed leaves partial directories
(``.<version>.partial-<pid>``, no manifest) that the next run removes, once their owner is
provably gone, before redoing those stages.

**Checked whole first.** :func:`validate` checks the file before any stage runs: the name
(one file name, never a path), every stage name (a typo is a usage error, exit 2, with a
suggestion), every stage's parameters (each registered stage's ``check``: unknown keys with
the valid ones and a suggestion, enum values, every ``runs`` entry of a train stage), the
inputs and the sources.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edopipe.datasets.versions import verify
from edopipe.errors import (
    ConfigError,
    EdopipeError,
    UnknownChoiceError,
    UsageError,
    did_you_mean,
)
from edopipe.io.atomic import fsync_dir, store_lock, write_bytes_atomic
from edopipe.io.jsonio import dump_json
from edopipe.pipeline.file import Pipeline, StageDecl, load_pipeline
from edopipe.pipeline.spec import STAGES, ParamFile, StageSpec
from edopipe.store.files import MANIFEST_NAME, sha256_file, tree_files
from edopipe.store.ids import version_id
from edopipe.store.layout import REFS_DIR, clear_partials, resumable_partial
from edopipe.store.manifest import InputRef, Manifest, write_manifest

if TYPE_CHECKING:
    from edopipe.pipeline.mirror import StoreMirror

log = logging.getLogger(__name__)

STAGE_ORDER = (
    "simulate",
    "ingest",
    "extract-graphs",
    "smooth-forces",
    "split",
    "export",
    "train",
    "evaluate",
)
"""The usual order of stages (documentation; a pipeline declares its own order)."""


class StageError(EdopipeError):
    """A stage that failed while running; earlier stages' outputs are kept."""


class StageStatus(Enum):
    """What the runner did with one stage."""

    RAN = "ran"
    SKIPPED = "skipped"
    REBUILT = "rebuilt"


@dataclass(frozen=True)
class StageRun:
    """The outcome of one stage in a run."""

    id: str
    stage: str
    version_id: str
    status: StageStatus
    out_dir: Path
    seconds: float = 0.0
    note: str = ""

    def line(self) -> str:
        """One human-readable line."""
        note = f": {self.note}" if self.note else ""
        took = f" in {self.seconds:.1f} s" if self.status is not StageStatus.SKIPPED else ""
        return f"{self.id} {self.version_id} {self.status.value}{took}{note}"


@dataclass(frozen=True)
class RunReport:
    """What a run did, stage by stage."""

    pipeline: str
    store: Path
    stages: tuple[StageRun, ...]
    cleared: tuple[str, ...] = field(default=())

    @property
    def ran(self) -> list[str]:
        """Ids of the stages that ran (including rebuilt ones)."""
        return [s.id for s in self.stages if s.status is not StageStatus.SKIPPED]

    @property
    def skipped(self) -> list[str]:
        """Ids of the stages reused from the store."""
        return [s.id for s in self.stages if s.status is StageStatus.SKIPPED]

    def output(self, stage_id: str) -> Path:
        """The output directory of stage ``stage_id``."""
        for s in self.stages:
            if s.id == stage_id:
                return s.out_dir
        raise ConfigError(f"The run of {self.pipeline} has no stage {stage_id!r}.")

    def lines(self) -> list[str]:
        """Human-readable lines."""
        out = [f"removed {c}, left by an interrupted run" for c in self.cleared]
        return out + [s.line() for s in self.stages]


# --------------------------------------------------------------------------------------------
# Running


@dataclass(frozen=True)
class StageOutput:
    """A stage's output in the store, as a downstream stage reads it."""

    decl: StageDecl
    spec: StageSpec
    dir: Path
    manifest: Manifest


@dataclass(frozen=True)
class StageKey:
    """What a stage's version id is made of, and the files it reads."""

    version_id: str
    refs: tuple[InputRef, ...]
    paths: tuple[Path, ...]
    params: Mapping[str, Any]  # without the execution-only ones
    files: Mapping[str, ParamFile] = field(default_factory=dict)  # by parameter name

    def stage_params(self, d: StageDecl) -> dict[str, Any]:
        """The parameters the stage is called with: each file parameter as its found path."""
        return {**d.params, **{k: os.path.abspath(f.path) for k, f in self.files.items()}}


def param_files(pipe: Pipeline, d: StageDecl, spec: StageSpec) -> dict[str, ParamFile]:
    """The files stage ``d``'s file parameters name, found and digested, by parameter name.

    The one place that reads them, for :func:`stage_key` and :func:`validate` alike; a
    ConfigError names the pipeline file and the stage.
    """
    sources = [pipe.data_path(src) for src in d.sources]
    out: dict[str, ParamFile] = {}
    for fp in spec.file_params:
        value = d.params.get(fp.name, fp.default)
        if value is None:
            continue
        try:
            out[fp.name] = fp.resolve(value, pipe.path.parent, sources)
        except ConfigError as err:
            where = f"{pipe.path}, stage {d.id!r}"
            text = str(err)
            raise type(err)(text if text.startswith(where) else f"{where}: {text}") from err
    return out


def stage_key(
    pipe: Pipeline, d: StageDecl, spec: StageSpec, upstream: Sequence[StageOutput]
) -> StageKey:
    """The version id of stage ``d`` given the outputs of the stages it reads.

    It hashes the stage name, its code version, its parameters (minus the execution-only
    ones), the SHA-256 of every file it reads, the digest of every file a parameter names
    (:func:`param_files`) and the version ids of the stages it reads: a
    stage that runs again under a new version id runs everything downstream again, even when
    it wrote the same bytes, so that every output's lineage names the versions the pipeline's
    ref names.
    """
    refs: list[InputRef] = []
    paths: list[Path] = []
    for o in upstream:
        for rel, entry in sorted(o.manifest.files.items()):
            refs.append(
                InputRef(
                    f"{o.decl.id}/{rel}", entry.sha256, o.decl.stage, o.manifest.version_id, rel
                )
            )
            paths.append(o.dir / rel)
    for src in d.sources:
        p = pipe.data_path(src)
        refs.append(InputRef(f"source:{src}", _source_hash(p), path=src))
        paths.append(p)
    files = param_files(pipe, d, spec)
    refs += [InputRef(f"{name}:{f.shown}", f.digest) for name, f in files.items()]
    params = spec.keyed_params(d.params)
    keyed = {r.name: r.hash for r in refs}
    keyed.update({f"stage:{o.decl.id}": o.manifest.version_id for o in upstream})
    vid = version_id(d.stage, keyed, params, spec.code_version)
    return StageKey(vid, tuple(refs), tuple(paths), params, files)


def _spec(d: StageDecl, pipe: Pipeline) -> StageSpec:
    if d.stage not in STAGES:
        raise UnknownChoiceError(
            f"{pipe.path}: stage {d.id!r} uses {d.stage!r}, which is not a registered stage "
            f"(registered: {', '.join(sorted(STAGES)) or 'none'}).{did_you_mean(d.stage, STAGES)}"
            " Fix the name, or register it with edopipe.pipeline.runner.register_stage()."
        )
    return STAGES[d.stage]


def upstream_ids(
    d: StageDecl,
    spec: StageSpec,
    before: Sequence[StageDecl],
    specs: Mapping[str, StageSpec],
    where: str = "The pipeline",
) -> list[str]:
    """The ids of the stages ``d`` reads: its ``inputs``, else the latest producer of each kind
    it consumes among the stages ``before`` it."""
    if d.inputs is not None:
        return list(d.inputs)
    out: list[str] = []
    for kind in spec.consumes:
        found = [b.id for b in before if specs[b.id].produces == kind]
        if not found:
            if d.sources:
                continue
            raise ConfigError(
                f"{where}: stage {d.id!r} ({d.stage}) reads {kind!r}, but no earlier stage "
                "produces it; add one before it, or name its inputs explicitly."
            )
        if found[-1] not in out:
            out.append(found[-1])
    return out


def _source_hash(path: Path) -> str:
    if path.is_file():
        return sha256_file(path)
    h = hashlib.sha256(b"edopipe-tree-v1\0")
    for rel in tree_files(path):
        h.update(rel.encode() + b"\0" + sha256_file(path / rel).encode() + b"\0")
    return h.hexdigest()


def _execute(
    spec: StageSpec, params: dict[str, Any], paths: list[Path], tmp: Path, where: str, vid: str
) -> None:
    fn: Callable[..., None] = spec.fn
    try:
        if spec.keyed:
            fn(paths, tmp, params, store_key=vid)
        else:
            fn(paths, tmp, params)
    except EdopipeError as err:
        raise StageError(
            f"{where} failed: {err} The outputs of the earlier stages are kept in the store; fix "
            "the cause and run the pipeline again to resume from this stage."
        ) from err
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception as err:
        raise StageError(
            f"{where} failed with {type(err).__name__}: {err}. The earlier stages' outputs are "
            "kept; fix the cause and run again to resume from this stage."
        ) from err


def stages_until(pipe: Pipeline, until: str | None) -> list[StageDecl]:
    """The pipeline's stages in order, up to and including the one with id ``until``."""
    decls = list(pipe.stages)
    if until is None:
        return decls
    ids = [d.id for d in decls]
    if until not in ids:
        raise UnknownChoiceError(
            f"{pipe.path} has no stage {until!r} for --until; its stages are "
            f"{', '.join(ids)}.{did_you_mean(until, ids)}"
        )
    return decls[: ids.index(until) + 1]


def run(
    pipeline_toml: str | Path | Pipeline,
    *,
    store: str | Path | None = None,
    force: bool = False,
    until: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> RunReport:
    """Run a pipeline file's stages in order into the store, skipping unchanged verified outputs.

    ``pipeline_toml`` is a file, a built-in by name, or a :class:`Pipeline` already loaded (one
    derived from a file, as each fold of :mod:`edopipe.pipeline.crossval` is), which carries its
    store. ``force`` reruns every stage; ``until`` stops after the stage with that id;
    ``progress`` is called with one line per stage as it finishes.
    """
    if isinstance(pipeline_toml, Pipeline):
        if store is not None:
            raise UsageError(
                f"The pipeline {pipeline_toml.name} was loaded with its store "
                f"({pipeline_toml.store}); give the store when loading it, not to run()."
            )
        pipe = pipeline_toml
    else:
        pipe = load_pipeline(pipeline_toml, store=store)
    decls = stages_until(pipe, until)
    specs = validate(pipe)
    root = pipe.store
    mirror = mirror_of(pipe)
    runs: list[StageRun] = []
    with (
        store_lock(root),
        mirror.lock() if mirror is not None else contextlib.nullcontext(),
        _one_ray(decls),
    ):
        cleared = clear_partials(root, keep={n for n, sp in STAGES.items() if sp.resumable})
        outputs: dict[str, StageOutput] = {}
        at_url: dict[str, Manifest] = {}  # stages whose files are only at the store's URL
        for i, d in enumerate(decls):
            spec = specs[d.id]
            t0 = time.monotonic()
            up_ids = upstream_ids(d, spec, decls[:i], specs)
            ups = [outputs[u] for u in up_ids]
            key = stage_key(pipe, d, spec, ups)
            final = root / d.stage / key.version_id
            status, note = _cached(final, force)
            remote = (
                mirror.complete(d.stage, key.version_id)
                if mirror is not None and status is not StageStatus.SKIPPED and not force
                else None
            )
            if status is StageStatus.SKIPPED:
                manifest = Manifest.read(final / MANIFEST_NAME)
                if mirror is not None:
                    mirror.publish(d.stage, key.version_id, manifest)
                outputs[d.id] = StageOutput(d, spec, final, manifest)
                runs.append(StageRun(d.id, d.stage, key.version_id, status, final, note=note))
            elif remote is not None and mirror is not None:
                outputs[d.id] = StageOutput(d, spec, final, remote)
                at_url[d.id] = remote
                note = f"held complete at {mirror.url}"
                runs.append(
                    StageRun(d.id, d.stage, key.version_id, StageStatus.SKIPPED, final, note=note)
                )
            else:
                for u in up_ids:  # what it reads comes from the URL first
                    if u in at_url and mirror is not None:
                        mirror.fetch(
                            outputs[u].decl.stage, outputs[u].manifest.version_id, at_url.pop(u)
                        )
                manifest = _build(pipe, d, spec, key, final)
                if mirror is not None:
                    mirror.publish(d.stage, key.version_id, manifest)
                outputs[d.id] = StageOutput(d, spec, final, manifest)
                elapsed = time.monotonic() - t0
                runs.append(StageRun(d.id, d.stage, key.version_id, status, final, elapsed, note))
            if progress:
                progress(runs[-1].line())
        _write_ref(pipe, runs, complete=len(decls) == len(pipe.stages))
        if mirror is not None:
            mirror.put_ref(pipe.name)
    return RunReport(pipe.name, root, tuple(runs), tuple(cleared))


def mirror_of(pipe: Pipeline) -> StoreMirror | None:
    """The store at the pipeline's URL with its local copy, or None for a store folder."""
    if pipe.store_url is None:
        return None
    from edopipe.pipeline.mirror import StoreMirror

    options = {"endpoint_url": pipe.endpoint_url} if pipe.endpoint_url else None
    return StoreMirror(pipe.store_url, pipe.store, options)


def _cached(final: Path, force: bool) -> tuple[StageStatus, str]:
    """Whether the stage's output folder can be reused (SKIPPED, after it verifies), or why it
    runs: RAN when there is none, REBUILT when it is corrupt, RAN when forced."""
    if not final.exists():
        return StageStatus.RAN, ""
    problems = (
        verify(final)
        if (final / MANIFEST_NAME).is_file()
        else [f"{final.name} has no {MANIFEST_NAME}"]
    )
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        return StageStatus.REBUILT, f"the cached output was corrupt: {problems[0]}{more}"
    if force:
        return StageStatus.RAN, "forced"
    return StageStatus.SKIPPED, "inputs and parameters unchanged; output verified"


def _build(pipe: Pipeline, d: StageDecl, spec: StageSpec, key: StageKey, final: Path) -> Manifest:
    """Run the stage into a fresh ``.partial-<pid>`` folder, write its manifest last, and
    rename it into place (replacing a corrupt or forced old version); its manifest.

    A resumable stage (the train stage) goes on in what an interrupted attempt at the same
    version left instead (:func:`~edopipe.store.layout.resumable_partial`), and a failure
    leaves its folder for the next attempt; ``gc`` removes it once its writer is gone."""
    vid = key.version_id
    tmp = final.parent / f".{vid}.partial-{os.getpid()}"
    if tmp.exists() and not spec.resumable:
        shutil.rmtree(tmp)
    left = resumable_partial(final.parent, vid) if spec.resumable and not tmp.exists() else None
    if left is not None:
        os.replace(left, tmp)
        log.info(f"{d.id}: resuming the unfinished output {left.name} of an interrupted run")
    tmp.mkdir(parents=True, exist_ok=True)
    where = f"Stage {d.id!r} ({d.stage}, version {vid}) of {pipe.name}"
    try:
        _execute(spec, key.stage_params(d), list(key.paths), tmp, where, vid)
        manifest = write_manifest(
            tmp,
            stage=d.stage,
            version_id=vid,
            code_version=spec.code_version,
            params=key.params,
            inputs=key.refs,
        )
    except BaseException:
        if not spec.resumable:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = final.parent / f".{vid}.old-{os.getpid()}"
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    fsync_dir(final.parent)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)
    return manifest


def _one_ray(decls: Sequence[StageDecl]) -> contextlib.AbstractContextManager[None]:
    """One Ray for the whole run when a stage uses the ray executor (a local Ray of as many
    CPUs as the largest ``workers`` such a stage asks for), instead of one start per stage."""
    from edopipe.runtime.executors import default_workers

    asked = [d.params.get("workers") for d in decls if d.params.get("executor") == "ray"]
    if not asked:
        return contextlib.nullcontext()
    from edopipe.runtime.raytasks import ray_session

    return ray_session(max(int(w) if w else default_workers() for w in asked))


def validate(pipe: Pipeline, *, sources: bool = True) -> dict[str, StageSpec]:
    """Check a whole pipeline before any stage runs; the specs of its stages by id.

    Every stage must be registered, its parameters must pass its stage's check (every key,
    every ``runs`` entry of a train stage), its inputs must resolve to earlier stages, and its
    sources and the files its parameters name must exist (and parse). Raises ConfigError
    (UsageError for an unknown stage name) naming the file and the stage. ``sources=False``
    leaves out the checks of the sources and files.
    """
    from edopipe.pipeline.stages import register_builtin

    register_builtin()

    decls = list(pipe.stages)
    specs = {d.id: _spec(d, pipe) for d in decls}
    for i, d in enumerate(decls):
        where = f"{pipe.path}, stage {i + 1} ({d.id!r})"
        spec = specs[d.id]
        if spec.check is not None:
            spec.check(d.params, where)
        upstream_ids(d, spec, decls[:i], specs, where)
        for src in d.sources if sources else ():
            if not pipe.data_path(src).exists():
                raise ConfigError(
                    f"{where}: the source {src!r} does not exist (paths are relative to the "
                    "pipeline file); fix the path or create it."
                )
        if sources:
            param_files(pipe, d, spec)
    return specs


def _write_ref(pipe: Pipeline, runs: Sequence[StageRun], *, complete: bool) -> None:
    """Record the versions of the pipeline's latest run in ``<store>/refs/<name>.json``."""
    data = {
        "pipeline": pipe.name,
        "complete": complete,
        "stages": [
            {
                "id": r.id,
                "stage": r.stage,
                "version_id": r.version_id,
                "path": f"{r.stage}/{r.version_id}",
            }
            for r in runs
        ],
    }
    write_bytes_atomic(pipe.store / REFS_DIR / f"{pipe.name}.json", dump_json(data), overwrite=True)


# --------------------------------------------------------------------------------------------
# Helpers for stage parameter checks
