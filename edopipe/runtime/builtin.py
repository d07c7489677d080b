"""Files shipped inside the package: the built-in pipelines and parameter grids.

The repository keeps them in its top-level ``pipelines/`` folder (``pipelines/*.toml`` and
``pipelines/grids/*.toml``); ``edopipe/pipelines`` is a link to that folder, so a wheel carries
the files as package data and an editable install reads them in place. They are found through
:mod:`importlib.resources`, never through a path relative to the repository, so the built-in
names work from any directory and from any installation.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from edopipe.errors import ConfigError, InputError, choice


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


def pipeline_file(spec: str | Path, option: str = "--pipeline") -> Path:
    """A pipeline file: ``spec`` itself when it is an existing file, else a built-in by name.

    ``sim-quick``, ``sim-quick.toml`` and ``pipelines/sim-quick.toml`` (when no such file is
    here) all name the built-in demo pipeline; an unknown name is an error that lists the
    built-ins, and a missing file in any other folder an :class:`InputError`.
    """
    path = Path(spec)
    if path.is_file():
        return path
    if path.parent not in (Path("."), Path("pipelines")):
        raise InputError(f"{option}: the pipeline file {path} does not exist; check the path.")
    name = choice(path.name.removesuffix(".toml"), pipeline_names(), "built-in pipeline", option)
    return pipelines_dir() / f"{name}.toml"
