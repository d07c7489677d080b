"""Pipeline files: a pipeline's declaration (TOML, or a built-in by name) parsed and checked
into a :class:`Pipeline` of :class:`StageDecl` s, and the store it runs into (a folder, or a
URL run through a local copy, :mod:`edopipe.pipeline.mirror`)."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from edopipe.errors import ConfigError
from edopipe.pipeline.spec import unknown_keys
from edopipe.runtime.builtin import pipeline_source
from edopipe.store.layout import safe_name
from edopipe.store.urls import is_url

DEFAULT_STORE = Path("data/store")


@dataclass(frozen=True)
class StageDecl:
    """One stage as declared in a pipeline file."""

    id: str
    stage: str
    params: Mapping[str, Any]
    inputs: tuple[str, ...] | None = None
    sources: tuple[str, ...] = ()


@dataclass(frozen=True)
class Pipeline:
    """A parsed pipeline file."""

    name: str
    path: Path
    store: Path
    stages: tuple[StageDecl, ...]
    description: str = ""
    data_base: Path | None = None  # a built-in named by name: where its data paths start
    store_url: str | None = None  # a store addressed by URL: ``store`` is its local copy
    endpoint_url: str | None = None  # the object store's endpoint ([pipeline] endpoint_url)

    def data_path(self, rel: str) -> Path:
        """A data path of the file (a source, the store) as the runner opens it: relative to
        the file's folder, or for a built-in named by name to :data:`BUILTIN_DATA`."""
        if self.data_base is None:
            return self.path.parent / rel
        return Path(os.path.normpath(self.data_base / rel))


_STAGE_KEYS = {"stage", "id", "params", "inputs", "sources"}
_PIPELINE_KEYS = {"name", "description", "store", "endpoint_url"}


def _strings(value: Any, what: str, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: {what} must be a list of strings, not {value!r}.")
    return tuple(value)


def load_pipeline(spec: str | Path, *, store: str | Path | None = None) -> Pipeline:
    """Parse and check a pipeline file, or a built-in pipeline by name (``sim-quick``); raise
    ConfigError naming the file and the stage. ``store`` (a folder or a URL) replaces the
    file's own; a URL (``s3://bucket/store``) is run through a local copy
    (:mod:`edopipe.pipeline.mirror`)."""
    path, data_base = pipeline_source(spec)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as err:
        raise ConfigError(f"The pipeline file {path} does not exist.") from err
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"{path} is not a valid TOML pipeline file ({err}).") from err
    head = data.get("pipeline", {})
    if not isinstance(head, dict):
        raise ConfigError(f"{path}: 'pipeline' must be a table, [pipeline]; fix the file.")
    unknown_keys(head, _PIPELINE_KEYS, "[pipeline]", str(path))
    unknown_keys(
        data, {"pipeline", "stages"}, "top-level", str(path), " Put stages in [[stages]] tables."
    )
    raw = data.get("stages")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{path} declares no stages; add [[stages]] tables.")
    decls: list[StageDecl] = []
    ids: set[str] = set()
    for i, s in enumerate(raw, 1):
        where = f"{path}, stage {i}"
        if not isinstance(s, dict) or "stage" not in s:
            raise ConfigError(f"{where}: every [[stages]] table needs a 'stage' name.")
        unknown_keys(s, _STAGE_KEYS, "stage", where, " Put stage options under [stages.params].")
        if not isinstance(s["stage"], str):
            raise ConfigError(f"{where}: 'stage' must be a stage name, not {s['stage']!r}.")
        sid = safe_name(s.get("id", s["stage"]), "stage id", where)
        if sid in ids:
            raise ConfigError(f"{where}: the stage id {sid!r} is used twice; give one an 'id'.")
        params = s.get("params", {})
        if not isinstance(params, dict):
            raise ConfigError(f"{where}: 'params' must be a table.")
        inputs = _strings(s["inputs"], "inputs", where) if "inputs" in s else None
        for up in inputs or ():
            if up not in ids:
                raise ConfigError(
                    f"{where}: input {up!r} is not the id of an earlier stage "
                    f"({', '.join(sorted(ids)) or 'there is none'})."
                )
        sources = _strings(s.get("sources", []), "sources", where)
        decls.append(StageDecl(sid, str(s["stage"]), params, inputs, sources))
        ids.add(sid)
    for key in ("store", "endpoint_url"):
        if key in head and not isinstance(head[key], str):
            raise ConfigError(f"{path}: [pipeline] {key} must be a string.")
    name = safe_name(head.get("name", path.stem), "pipeline name", f"{path}, [pipeline]")
    pipe = Pipeline(
        name=name,
        path=path,
        store=DEFAULT_STORE,
        stages=tuple(decls),
        description=str(head.get("description", "")),
        data_base=data_base,
        endpoint_url=head.get("endpoint_url"),
    )
    given = store if store is not None else head.get("store")
    if given is not None and is_url(given):
        from edopipe.pipeline.mirror import local_copy

        return replace(pipe, store=local_copy(str(given)), store_url=str(given))
    if store is not None:
        return replace(pipe, store=Path(store))
    if "store" in head:
        pipe = replace(pipe, store=pipe.data_path(head["store"]))
    return pipe


def store_of(target: str | Path) -> Path:
    """The store folder ``target`` names: itself when it is a folder, else the store of the
    pipeline it names (a file, or a built-in by name)."""
    if Path(target).is_dir():
        return Path(target)
    return load_pipeline(target).store
