"""Files shipped inside the package: the built-in pipelines and parameter grids.

The repository keeps them in its top-level ``pipelines/`` folder (``pipelines/*.toml`` and
``pipelines/grids/*.toml``); ``edopipe/pipelines`` is a link to that folder, so a wheel carries
the files as package data and an editable install reads them in place. They are found through
:mod:`importlib.resources`, never through a path relative to the repository, so the built-in
names work from any directory and from any installation.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from edopipe.errors import ConfigError, OutputExistsError, choice, did_you_mean
from edopipe.io.atomic import write_bytes_atomic


def pipelines_dir() -> Path:
    """The folder of the built-in pipelines (``edopipe/pipelines`` in the installed package).

    A real folder is needed, not only a readable resource: a pipeline names its grids and
    sources by paths relative to its own file.
    """
    folder = Path(str(files("edopipe").joinpath("pipelines")))
    if not folder.is_dir():
        raise ConfigError(
            f"edopipe's built-in pipelines are missing: {folder} is not a folder. Reinstall "
            "edopipe from a wheel or its source tree (pip install edopipe, or pip install -e .)."
        )
    return folder


def grids_dir() -> Path:
    """The folder of the built-in grids (``grids/`` inside :func:`pipelines_dir`)."""
    return pipelines_dir() / "grids"


def pipeline_names() -> tuple[str, ...]:
    """Names of the built-in pipelines (their file names without ``.toml``), sorted."""
    return tuple(sorted(p.stem for p in pipelines_dir().glob("*.toml")))


BUILTIN_DATA = Path("pipelines")
"""Where a built-in pipeline named by name acts as if it lay, for the paths to its data (its
store and sources): a ``pipelines/`` folder in the current folder, as in a checkout, so that
``../data/store`` is ``./data/store`` and ``../data/recordings/...`` is ``./data/recordings/...``.
The files it ships with (its grids) are read beside the package's copy."""


def pipeline_source(spec: str | Path) -> tuple[Path, Path | None]:
    """The pipeline file ``spec`` names, and for a built-in named by name the folder its data
    paths start from (:data:`BUILTIN_DATA`; None for a file given by its path, whose data
    paths start from its own folder)."""
    path = Path(spec)
    if path.is_file():
        return path, None
    names = pipeline_names()
    if path.parent == Path(".") and path.name.removesuffix(".toml") not in names:
        raise ConfigError(
            f"{str(spec)!r} is neither a pipeline file nor a built-in pipeline "
            f"({', '.join(names)}); give the path of a pipeline file, or see the built-ins with "
            f"`edopipe pipelines`.{did_you_mean(path.name.removesuffix('.toml'), names)}"
        )
    return pipeline_file(spec, "the pipeline"), BUILTIN_DATA


def pipeline_file(spec: str | Path, option: str = "--pipeline") -> Path:
    """A pipeline file: ``spec`` itself when it is an existing file, else a built-in by name.

    ``sim-quick``, ``sim-quick.toml`` and ``pipelines/sim-quick.toml`` (when no such file is
    here) all name the built-in demo pipeline; an unknown name is an error that lists the
    built-ins, and a missing file in any other folder a ConfigError (a usage mistake).
    """
    path = Path(spec)
    if path.is_file():
        return path
    if path.parent not in (Path("."), Path("pipelines")):
        raise ConfigError(
            f"The pipeline file {path} does not exist; check the path, or name a built-in "
            f"pipeline ({', '.join(pipeline_names())})."
        )
    name = choice(path.name.removesuffix(".toml"), pipeline_names(), "built-in pipeline", option)
    return pipelines_dir() / f"{name}.toml"


@dataclass(frozen=True)
class BuiltinPipeline:
    """A built-in pipeline: its name, its one-line description and the stages it declares."""

    name: str
    description: str
    stages: tuple[str, ...]


def builtin_pipelines() -> tuple[BuiltinPipeline, ...]:
    """Every built-in pipeline, by name, with what its file says of itself."""
    out = []
    for name in pipeline_names():
        path = pipelines_dir() / f"{name}.toml"
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"The built-in pipeline {path} cannot be read ({err}).") from err
        head = data.get("pipeline", {})
        stages = tuple(str(s.get("stage", "?")) for s in data.get("stages", []))
        out.append(BuiltinPipeline(name, str(head.get("description", "")), stages))
    return tuple(out)


def copy_builtins(dest: Path, *, overwrite: bool = False) -> tuple[Path, ...]:
    """Copy every built-in pipeline and its grids (``grids/``) into the folder ``dest``, to
    edit: each file written atomically; an existing file is refused unless ``overwrite``, and
    then nothing is written. The copies' data paths (``../data/store``) then start from
    ``dest``, as every pipeline file's do."""
    sources = sorted(pipelines_dir().glob("*.toml")) + sorted(grids_dir().glob("*.toml"))
    targets = [dest / p.relative_to(pipelines_dir()) for p in sources]
    existing = [t for t in targets if t.exists()]
    if existing and not overwrite:
        raise OutputExistsError(
            f"{existing[0]} already exists ({len(existing)} of the {len(targets)} files); "
            "choose another folder or pass --overwrite."
        )
    for src, dst in zip(sources, targets, strict=True):
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(dst, src.read_bytes(), overwrite=overwrite)
    return tuple(targets)
