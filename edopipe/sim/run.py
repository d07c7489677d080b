"""The ``simulate`` stage: one canonical episode per sample per environment.

For each sample of a grid and each requested environment (pull, lift, bandage) a task runs
the simulation in a worker (see :mod:`edopipe.runtime.executors`), encodes the episode there and
returns its bytes and content hash; the calling process writes the file atomically, then a
record ``<file>.sha256`` holding the content hash. Episodes hold:

=====================  ==============================================================
``/graph/mesh``        the full simulation mesh (rows x cols, mesh vertex order) at each
                       observation
``/wrench/a``, ``/b``  force/torque the cloth exerts on gripper A / B, every step of the
                       recorded phase (frame ``gripper_a`` / ``gripper_b``, world axes)
``/tf``                world -> gripper_a, gripper_b (and sphere in lift), every step
``/action``            the action at each observation (displacement in m, force in N)
``/cloud``             optional: a synthetic cloud of the cloth surface per observation
=====================  ==============================================================

Wrenches and transforms are recorded at the simulation rate (every step, ``rate_hz``) but
only over the recorded phase, from the first observation to the last; the settling before it
is left out to keep files small (see :mod:`edopipe.sim.envs`).

Resuming: an episode already in ``out_dir`` is skipped when it opens, its metadata equals
the one this run would write, and its content hash equals the record next to it; otherwise
it is simulated again. The record is written after the episode, so a run killed between the
two leaves an episode without a record, which is redone. Files are byte-identical for the
same grid, parameters and seed, whatever the executor or number of workers.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from edopipe.core.records import Environment, EpisodeMeta, Source
from edopipe.core.series import (
    ActionSeries,
    GraphSeries,
    LineListSeries,
    NodeOrder,
    PointCloud,
    TransformSeries,
    WrenchSeries,
)
from edopipe.errors import (
    ConfigError,
    EdopipeError,
    PartialFailure,
    SimulationError,
    UsageError,
)
from edopipe.io import episodes
from edopipe.io.atomic import Sync, store_lock, write_bytes_atomic
from edopipe.io.episodes import (
    CONTENT_HASH,
    TOPIC_MESH,
    TOPIC_MESH_POINTS,
    EpisodeWriter,
    clear_episode_temps,
    episode_filename,
    hash_record_bytes,
    hash_record_path,
)
from edopipe.runtime.executors import ExecutorKind, executor_kind, run_tasks
from edopipe.sim.cloth import grid_mesh, surface_cloud
from edopipe.sim.envs import GRIPPERS, EnvResult, run_env
from edopipe.sim.grid import Grid, Sample, SimConfig, load_grid

"""Suffix of the content-hash record written next to each episode."""

_IDENTITY = (0.0, 0.0, 0.0, 1.0)
_COST = {Environment.BANDAGE: 0, Environment.LIFT: 1, Environment.PULL: 2}  # slowest first


class Status(StrEnum):
    """What happened to one episode."""

    WRITTEN = "written"
    SKIPPED = "skipped"
    FAILED = "failed"
    PLANNED = "planned"


@dataclass(frozen=True)
class EpisodeTask:
    """Everything a worker needs to simulate and encode one episode."""

    sample: Sample
    environment: Environment
    config: SimConfig
    seed: int
    cloud: bool
    meta: EpisodeMeta

    @property
    def filename(self) -> str:
        """Canonical file name of the episode."""
        return episode_filename(self.meta)


@dataclass(frozen=True)
class EncodedEpisode:
    """A worker's result: the episode file's bytes and its content hash."""

    data: bytes
    content_hash: str


@dataclass(frozen=True)
class EpisodeOutcome:
    """The fate of one (sample, environment) episode in a run."""

    sample_id: str
    environment: Environment
    filename: str
    status: Status
    reason: str = ""
    physical: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class SimulateReport:
    """Summary of a simulate run: one outcome per episode, in grid order."""

    grid: Grid
    environments: tuple[Environment, ...]
    out_dir: Path
    outcomes: tuple[EpisodeOutcome, ...]
    dry_run: bool = False

    def _with(self, status: Status) -> tuple[EpisodeOutcome, ...]:
        return tuple(o for o in self.outcomes if o.status is status)

    @property
    def written(self) -> tuple[EpisodeOutcome, ...]:
        """Episodes simulated and written in this run."""
        return self._with(Status.WRITTEN)

    @property
    def skipped(self) -> tuple[EpisodeOutcome, ...]:
        """Episodes already complete and verified."""
        return self._with(Status.SKIPPED)

    @property
    def failed(self) -> tuple[EpisodeOutcome, ...]:
        """Episodes that could not be simulated, with the reason."""
        return self._with(Status.FAILED)

    @property
    def planned(self) -> tuple[EpisodeOutcome, ...]:
        """Episodes a dry run would simulate or check."""
        return self._with(Status.PLANNED)

    @property
    def ok(self) -> bool:
        """True when no episode failed."""
        return not self.failed

    def summary(self) -> str:
        """A few lines for the terminal: counts, then one line per failure."""
        if self.dry_run:
            return (
                f"Dry run: grid {self.grid.name} has {len(self.grid)} samples x "
                f"{len(self.environments)} environments = {len(self.outcomes)} episodes."
            )
        lines = [
            f"{len(self.written)} episodes written, {len(self.skipped)} skipped "
            f"(complete and verified), {len(self.failed)} failed, in {self.out_dir.name}/."
        ]
        lines += [f"  FAILED {o.filename}: {o.reason}" for o in self.failed]
        return "\n".join(lines)

    def raise_for_failures(self) -> None:
        """Raise PartialFailure listing the failed episodes, if any."""
        if self.failed:
            raise PartialFailure(
                f"{len(self.failed)} of {len(self.outcomes)} episodes failed; the others "
                "were written. Rerun the same command to retry only the missing ones.\n"
                + "\n".join(f"  {o.filename}: {o.reason}" for o in self.failed),
                [(o.filename, o.reason) for o in self.failed],
            )


def parse_envs(envs: str | Iterable[Environment | str]) -> tuple[Environment, ...]:
    """Environments from a comma-separated string or a list; unique, in the given order."""
    items = envs.split(",") if isinstance(envs, str) else list(envs)
    out: list[Environment] = []
    for item in items:
        name = item.value if isinstance(item, Environment) else str(item).strip()
        if not name:
            continue
        try:
            env = Environment(name)
        except ValueError:
            known = ", ".join(e.value for e in Environment)
            raise UsageError(
                f"Unknown environment {name!r}; use one or more of: {known}."
            ) from None
        if env not in out:
            out.append(env)
    if not out:
        raise UsageError("No environment given; use one or more of: pull, lift, bandage.")
    return tuple(out)


def _simulator_version() -> str:
    try:
        return importlib.metadata.version("pybullet")
    except importlib.metadata.PackageNotFoundError as err:
        raise SimulationError(
            "pybullet is not installed; install edopipe with its dependencies "
            "(`pip install edopipe`) to simulate."
        ) from err


def episode_meta(
    sample: Sample, env: Environment, config: SimConfig, seed: int, cloud: bool, simulator: str
) -> EpisodeMeta:
    """The metadata of one simulated episode."""
    return EpisodeMeta(
        sample_id=sample.sample_id,
        source=Source.SIM,
        environment=env,
        physical=sample.physical(config),
        seed=seed,
        config={
            "sim": config.to_dict(),
            "cloud": cloud,
            "simulator": "pybullet",
            "simulator_version": simulator,
            "units": "SI, unscaled (the pybullet world is built `scale` times larger)",
            "grippers": {
                "a": "holds row 0 (at -y)",
                "b": "holds the last row (at +y)",
            },
        },
        lineage=({"stage": "simulate", "environment": env.value, "seed": seed},),
    )


def episode_seed(seed: int, sample_id: str, env: Environment) -> np.random.SeedSequence:
    """Seed sequence for the random parts (point clouds) of one episode."""
    digest = hashlib.sha256(f"{sample_id}\0{env.value}".encode()).digest()
    return np.random.SeedSequence([int(seed), int.from_bytes(digest[:8], "little")])


def encode_episode(task: EpisodeTask, result: EnvResult, path: Path, sync: Sync = Sync.FULL) -> str:
    """Write an environment result as a canonical episode at ``path``; return its content hash."""
    c = result.config
    obs_t = result.t_ns(result.obs_steps)
    steps_t = result.t_ns(result.steps)
    mesh = grid_mesh(c.rows, c.cols, c.width, c.length)
    with EpisodeWriter(path, task.meta, overwrite=True, compute_hash=True, sync=sync) as w:
        # The mesh as Foxglove's 3D panel draws it: its vertices and its edges, in the world.
        for t, nodes in zip(obs_t.tolist(), result.nodes, strict=True):
            w.add_cloud(PointCloud(t_ns=t, frame_id="world", points=nodes), TOPIC_MESH_POINTS)
        w.add_lines(LineListSeries(obs_t, result.nodes, mesh.edges, frame_id="world"))
        if task.cloud:
            rng = np.random.default_rng(
                episode_seed(task.seed, task.sample.sample_id, task.environment)
            )
            faces = mesh.faces
            for t, nodes in zip(obs_t.tolist(), result.nodes, strict=True):
                pts = surface_cloud(
                    nodes,
                    faces,
                    rng,
                    points=c.cloud_points,
                    noise=c.cloud_noise,
                    holes=c.cloud_holes,
                    hole_radius=c.cloud_hole_radius,
                )
                w.add_cloud(PointCloud(t_ns=t, frame_id="world", points=pts))
        w.add_graphs(
            GraphSeries(
                t_ns=obs_t,
                positions=result.nodes,
                rows=c.rows,
                cols=c.cols,
                frame_id="world",
                node_order=NodeOrder.MESH_VERTEX_ORDER,
            ),
            TOPIC_MESH,
        )
        rot = np.tile(np.array(_IDENTITY), (len(steps_t), 1))
        transforms = []
        for i, gid in enumerate(GRIPPERS):
            frame = f"gripper_{gid}"
            w.add_wrench(WrenchSeries(gid, frame, steps_t, result.force[i], result.torque[i]))
            transforms.append(
                TransformSeries("world", frame, steps_t, result.gripper_position[i], rot)
            )
        for name, pos in sorted(result.bodies.items()):
            transforms.append(TransformSeries("world", name, steps_t, pos, rot))
        w.add_transforms(transforms)
        w.add_actions(
            ActionSeries(
                kind=result.action_kind,
                t_ns=obs_t,
                value=result.action_value,
                index=result.action_index,
                levels=result.action_levels,
                max_value=result.action_max,
            )
        )
    assert w.content_hash is not None
    return w.content_hash


def simulate_episode(task: EpisodeTask) -> EncodedEpisode:
    """Simulate and encode one episode (runs in a worker); returns its bytes and hash."""
    result = run_env(task.environment, task.config, task.sample)
    with tempfile.TemporaryDirectory(prefix="edopipe-sim-") as tmp:
        path = Path(tmp) / task.filename
        digest = encode_episode(task, result, path, Sync.NONE)  # scratch: read back, deleted
        return EncodedEpisode(path.read_bytes(), digest)


def _comparable(meta: EpisodeMeta) -> dict[str, str]:
    d = meta.to_mcap()
    d.pop("edopipe_version")
    return d


def verify_episode(path: Path, meta: EpisodeMeta) -> str | None:
    """None if the episode at ``path`` is complete, verified and for ``meta``; else why not."""
    if not path.exists():
        return "missing"
    record = hash_record_path(path)
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
        stored, definition = data["content_sha256"], data.get("definition")
    except FileNotFoundError:
        return f"no {record.name} record (the run that wrote it was interrupted)"
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        return f"unreadable {record.name} record ({err})"
    if definition != CONTENT_HASH:
        return (
            f"its {record.name} record was made by an older edopipe, under another definition "
            f"of the content hash than {CONTENT_HASH}"
        )
    try:
        with episodes.open(path) as ep:
            if _comparable(ep.meta) != _comparable(meta):
                return "written with other parameters, seed or simulator"
            digest = ep.content_hash()
    except EdopipeError as err:
        return f"does not open ({err})"
    except Exception as err:  # the mcap reader raises many kinds on damaged files
        return f"does not open ({type(err).__name__}: {err})"
    if digest != stored:
        return "content hash does not match its record (the file changed or is damaged)"
    return None


def _reason(err: BaseException) -> str:
    if isinstance(err, EdopipeError):
        return str(err)
    return f"{type(err).__name__}: {err}"


def simulate(
    envs: str | Iterable[Environment | str],
    grid: Grid | str | Path,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    executor: ExecutorKind | str = ExecutorKind.PROCESS,
    seed: int = 0,
    cloud: bool = False,
    dry_run: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> SimulateReport:
    """Simulate every sample of ``grid`` in every environment into ``out_dir``."""
    environments = parse_envs(envs)
    the_grid = grid if isinstance(grid, Grid) else load_grid(grid)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UsageError(f"The seed must be a non-negative integer, not {seed!r}.")
    kind = executor_kind(executor)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise UsageError(f"The number of workers must be at least 1, not {workers}.")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"The output {out} exists and is not a folder; choose another --out.")
    simulator = _simulator_version()
    tasks = [
        EpisodeTask(
            sample=s,
            environment=env,
            config=the_grid.config,
            seed=seed,
            cloud=cloud,
            meta=episode_meta(s, env, the_grid.config, seed, cloud, simulator),
        )
        for s in the_grid
        for env in environments
    ]
    names = [t.filename for t in tasks]
    if len(set(names)) != len(names):
        raise ConfigError(f"Grid {the_grid.name} gives two episodes the same file name.")
    if dry_run:
        planned = tuple(_outcome(t, Status.PLANNED) for t in tasks)
        return SimulateReport(the_grid, environments, out, planned, dry_run=True)

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(
            f"Cannot create the output folder {out} ({err.strerror}); choose another --out."
        ) from err
    outcomes: dict[str, EpisodeOutcome] = {}
    with store_lock(out):
        todo: list[EpisodeTask] = []
        redo: dict[str, str] = {}
        clear_episode_temps(out, [t.filename for t in tasks])
        for t in tasks:
            path = out / t.filename
            why = "overwrite requested" if overwrite else verify_episode(path, t.meta)
            if why is None:
                outcomes[t.filename] = _outcome(
                    t, Status.SKIPPED, "complete, content hash verified"
                )
            else:
                todo.append(t)
                redo[t.filename] = why
        # Longest first, so the workers finish together; the files do not depend on order.
        todo.sort(key=lambda t: _COST[t.environment])
        description = f"simulate {the_grid.name}" if progress else None
        for t, res in run_tasks(
            simulate_episode, todo, executor=kind, workers=workers, progress=description
        ):
            outcomes[t.filename] = _commit(t, res, out, redo[t.filename])
    ordered = tuple(outcomes[n] for n in names)
    return SimulateReport(the_grid, environments, out, ordered)


def _commit(
    t: EpisodeTask, res: EncodedEpisode | BaseException, out: Path, why: str
) -> EpisodeOutcome:
    """Write a worker's encoded episode, then its hash record, atomically, into ``out``; the
    outcome (FAILED with the reason when the worker or the write failed)."""
    if isinstance(res, BaseException):
        return _outcome(t, Status.FAILED, _reason(res))
    path = out / t.filename
    record = hash_record_path(path)
    try:
        with contextlib.suppress(FileNotFoundError):
            record.unlink()  # never leave an old record next to a new episode
        # the record's rename syncs the directory for both
        write_bytes_atomic(path, res.data, overwrite=True, sync=Sync.FILE)
        digest = hashlib.sha256(res.data).hexdigest()
        write_bytes_atomic(
            record, hash_record_bytes(path, res.content_hash, digest), overwrite=True
        )
    except OSError as err:
        return _outcome(t, Status.FAILED, f"could not be written to {out.name}/ ({err})")
    return _outcome(t, Status.WRITTEN, "new" if why == "missing" else f"replaced: {why}")


def _outcome(task: EpisodeTask, status: Status, reason: str = "") -> EpisodeOutcome:
    return EpisodeOutcome(
        sample_id=task.sample.sample_id,
        environment=task.environment,
        filename=task.filename,
        status=status,
        reason=reason,
        physical=dict(task.meta.physical),
    )


def episode_paths(report: SimulateReport) -> Sequence[Path]:
    """Paths of the episodes a report wrote or verified, in grid order."""
    return [
        report.out_dir / o.filename
        for o in report.outcomes
        if o.status in (Status.WRITTEN, Status.SKIPPED)
    ]
