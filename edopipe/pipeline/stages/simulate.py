"""The simulate stage: a parameter grid (a built-in's name or a grid file) to episodes."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edopipe.core.choices import ENVIRONMENTS
from edopipe.errors import ConfigError, choice
from edopipe.pipeline.spec import (
    FileParam,
    Param,
    ParamFile,
    check_params,
    keyword_params,
    register_stage,
)
from edopipe.pipeline.stages.common import (
    EXECUTION,
    checked,
    stage_version,
)
from edopipe.pipeline.stages.train import check_executor

_DECIDED_HERE = {"dry_run", "overwrite", "progress"}  # the stage's, never a pipeline's


DEFAULT_GRID = "quick"


def simulate_params() -> tuple[Param, ...]:
    """The simulate stage's parameters: the grid and the environments, and every keyword of
    :func:`edopipe.sim.run.simulate` but those the stage decides and how it runs; declared
    once, there."""
    from edopipe.sim.run import simulate

    return (
        Param("grid", DEFAULT_GRID, "A built-in grid (quick, paper) or a grid file."),
        Param("envs", list(ENVIRONMENTS), "The environments to simulate each cloth in."),
        *keyword_params(simulate, skip=_DECIDED_HERE | set(EXECUTION)),
    )


def _simulate_keys() -> set[str]:
    return {p.name for p in simulate_params()} | set(EXECUTION)


def _check_simulate(params: Mapping[str, Any], where: str) -> None:
    p = check_params(params, _simulate_keys(), "simulate", where)
    check_executor(p, where)
    envs = p.get("envs", list(ENVIRONMENTS))
    if isinstance(envs, str):
        envs = [e.strip() for e in envs.split(",")]
    if not isinstance(envs, list) or not envs:
        raise ConfigError(f"{where}: `envs` must be a list of environments, not {envs!r}.")
    for env in envs:
        choice(env, ENVIRONMENTS, "environment", where, ConfigError)
    if not isinstance(p.get("grid", DEFAULT_GRID), str):
        raise ConfigError(
            f"{where}: `grid` must be quick, paper or the path of a grid file, not {p['grid']!r}."
        )


def grid_file(value: Any, base: Path, sources: Sequence[Path]) -> ParamFile:
    """The grid file simulate's ``grid`` names, and the digest of its parsed parameters.

    A built-in name (``quick``, ``paper``) is the package's grid (:mod:`edopipe.runtime.builtin`);
    any other value is a source of the stage with that file name (``sources =
    ["grids/x.toml"]`` with ``grid = "x.toml"``), else a path relative to the pipeline file
    (``base``). The digest covers what the episodes depend on, every sample and the simulator
    config, as parsed and validated: an edit of a comment, the name or the description of the
    grid changes nothing.
    """
    from edopipe.core.records import canonical_json
    from edopipe.runtime.builtin import grids_dir
    from edopipe.sim.grid import BUILTIN_GRIDS, load_grid

    spec = str(value)
    if spec in BUILTIN_GRIDS:
        path, grid = grids_dir() / f"{spec}.toml", load_grid(spec)
    else:
        named = [q for q in sources if q.is_file() and q.name == Path(spec).name]
        path = named[0] if named else base / spec
        if not path.is_file():
            raise ConfigError(
                f"the grid {spec!r} is neither a built-in grid ({', '.join(BUILTIN_GRIDS)}) nor "
                f"a grid file: {path} does not exist (a path is relative to the pipeline file); "
                "fix `grid` or create the file."
            )
        grid = load_grid(path)
    content = {"samples": grid.rows(), "config": grid.config.to_dict()}
    digest = hashlib.sha256(canonical_json(content).encode()).hexdigest()
    return ParamFile(path, spec, digest)


def simulate_stage(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    """Pipeline stage `simulate`: a parameter grid (see :func:`grid_file`) -> episodes."""
    from edopipe.sim.run import simulate

    p = check_params(params, _simulate_keys(), "simulate")
    grid = grid_file(p.pop("grid", DEFAULT_GRID), Path.cwd(), inputs)
    envs = p.pop("envs", list(ENVIRONMENTS))
    for key, kind in (("seed", int), ("cloud", bool)):  # as TOML gives them: 1.0, 0
        if key in p:
            p[key] = kind(p[key])
    report = simulate(envs, grid.path, out_dir, **p)
    report.raise_for_failures()


def register() -> None:
    """Register the simulate stage with the runner."""
    register_stage(
        "simulate",
        simulate_stage,
        stage_version("edopipe.sim.run"),
        consumes=(),
        produces="episodes",
        execution_params=EXECUTION,
        params=simulate_params,
        description="pybullet cloth episodes over a parameter grid",
        check=checked(_check_simulate),
        file_params=(FileParam("grid", grid_file, DEFAULT_GRID),),
    )
