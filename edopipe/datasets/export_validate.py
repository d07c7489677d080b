"""Export, step 1 (validate): check the options, read the processed episodes, check them
against the split file.

Each episode gives its graphs paired with the action in force (the last action at or before
each graph, within a tolerance) and the paired forces of every sensor; an interaction episode
keeps ``datapoints`` of them, evenly over its levels. Every refusal names the episode and what
to run; what several episodes lack (an action topic, a pull episode) is named for all of them
at once.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.choices import DELTA_SCALES, DeltaScale
from edopipe.core.records import EpisodeMeta
from edopipe.core.series import GraphSeries, NodeOrder
from edopipe.datasets.card import ENVIRONMENTS, EXPLORATION_ENV, INTERACTION_ENVS
from edopipe.datasets.splitfile import SplitFile
from edopipe.errors import DuplicateSampleError, InputError, UsageError, choice
from edopipe.io import episodes as ep_mod
from edopipe.io.inputs import episode_inputs

PAIRED_PREFIX = "/wrench_paired/"


@dataclass(frozen=True)
class ExportOptions:
    """The options of an export, checked once: what the card records as its ``params``."""

    rows: int
    cols: int
    sensors: tuple[str, ...]
    explore_length: int
    interaction_envs: tuple[str, ...]
    param_names: tuple[str, ...] | None  # None: every property of the split's samples
    datapoints: int
    action_tolerance_ms: float
    shard_rows: int
    check_hashes: bool
    delta_scale: DeltaScale

    @property
    def nodes(self) -> int:
        """Nodes of a graph."""
        return self.rows * self.cols

    @property
    def force_dim(self) -> int:
        """Force channels: force and torque of every sensor."""
        return 6 * len(self.sensors)

    def to_json(self, keys: Sequence[str]) -> dict[str, Any]:
        """The card's ``params``, with ``keys`` the physical properties exported."""
        return {
            "rows": self.rows,
            "cols": self.cols,
            "sensors": list(self.sensors),
            "explore_length": self.explore_length,
            "explore_sampling": "even",
            "datapoints": self.datapoints,
            "action_tolerance_ms": self.action_tolerance_ms,
            "interaction_envs": list(self.interaction_envs),
            "param_names": list(keys),
            "shard_rows": self.shard_rows,
            "check_hashes": self.check_hashes,
            "delta_scale": self.delta_scale.value,
        }


def check_options(
    *,
    rows: int,
    cols: int,
    sensors: Sequence[str],
    explore_length: int,
    interaction_envs: Sequence[str],
    param_names: Sequence[str] | None,
    datapoints: int,
    action_tolerance_ms: float,
    shard_rows: int,
    check_hashes: bool,
    delta_scale: DeltaScale | str,
) -> ExportOptions:
    """The export's options, checked; raise UsageError naming a bad one."""
    envs = tuple(str(e) for e in interaction_envs)
    for e in envs:
        if e not in ENVIRONMENTS or e == EXPLORATION_ENV:
            raise UsageError(
                f"{e!r} is not an interaction environment; use {', '.join(INTERACTION_ENVS)}."
            )
    if int(shard_rows) < 1:
        raise UsageError(f"shard_rows must be at least 1, not {shard_rows}.")
    if explore_length < 1:
        raise UsageError(f"explore_length must be at least 1, not {explore_length}.")
    if datapoints < 1:
        raise UsageError(f"datapoints must be at least 1, not {datapoints}.")
    if not action_tolerance_ms >= 0:
        raise UsageError(f"action_tolerance_ms must be 0 or more, not {action_tolerance_ms}.")
    scale = choice(delta_scale, DELTA_SCALES, "delta_scale", error=UsageError)
    return ExportOptions(
        rows=int(rows),
        cols=int(cols),
        sensors=tuple(str(s) for s in sensors),
        explore_length=int(explore_length),
        interaction_envs=envs,
        param_names=None if param_names is None else tuple(str(k) for k in param_names),
        datapoints=int(datapoints),
        action_tolerance_ms=float(action_tolerance_ms),
        shard_rows=int(shard_rows),
        check_hashes=bool(check_hashes),
        delta_scale=DeltaScale(scale),
    )


@dataclass(frozen=True)
class EpisodeData:
    """What export takes from one processed episode."""

    file: str
    sample_id: str
    environment: str
    content_hash: str
    lineage: tuple[Mapping[str, Any], ...]
    positions: NDArray[np.float32]  # (N, V, 3)
    action: NDArray[np.float32]  # (N,)
    level: NDArray[np.int32]  # (N,)
    force: NDArray[np.float32]  # (N, F)
    g0: NDArray[np.float32]  # (V, 3): the first graph of the first level
    action_source: str
    unpaired: int  # graphs left out: no action in force within the tolerance
    # The simulation mesh's graph at the same times (TOPIC_GRAPH_MESH), when /graph was
    # measured by a simulated sensor: the truth the sensor floor scores the measured δG against.
    mesh_positions: NDArray[np.float32] | None = None  # (N, V, 3)
    mesh_g0: NDArray[np.float32] | None = None  # (V, 3)


class _NoActions(InputError):
    """An episode without an /action topic; export names all of them in one message."""


def even_indices(n: int, length: int) -> NDArray[np.int64]:
    """``length`` indices evenly spaced over ``range(n)``, both ends included."""
    return np.round(np.linspace(0, n - 1, length)).astype(np.int64)


def listing(items: Sequence[str], limit: int = 10) -> str:
    """The first ``limit`` items, comma-separated, and how many more there are."""
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _pair_actions(
    a_t: NDArray[np.int64], g_t: NDArray[np.int64], tolerance_ns: float
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """For each graph time, the last action at or before it, and whether it is in force."""
    i = np.searchsorted(a_t, g_t, side="right") - 1
    ok = i >= 0
    ok[ok] = (g_t[ok] - a_t[i[ok]]) <= tolerance_ns
    return np.maximum(i, 0), ok


def _datapoints(level: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """Indices of ``n`` datapoints evenly spaced over the levels (both ends), the last graph
    of each chosen level (the settled state); every level when there are at most ``n``."""
    present, last = np.unique(level[::-1], return_index=True)
    last = len(level) - 1 - last
    pick = even_indices(len(present), n) if len(present) > n else np.arange(len(present))
    return np.sort(last[np.unique(pick)])


def read_episode(path: Path, opts: ExportOptions) -> EpisodeData:
    """The graphs, actions and paired forces of one processed episode, checked and paired."""
    rows, cols, sensors = opts.rows, opts.cols, opts.sensors
    tolerance_ms = opts.action_tolerance_ms
    with ep_mod.open(path) as ep:
        meta = ep.meta
        where = f"{path.name} (sample {meta.sample_id}, {meta.environment.value})"
        g = _checked_graphs(ep, rows, cols, where)
        a = ep.actions()
        if a is None:
            raise _NoActions(where)
        idx, ok = _pair_actions(a.t_ns, g.t_ns, tolerance_ms * 1e6)
        if not ok.any():
            raise InputError(
                f"{where}: no graph has an action in force within {tolerance_ms:g} ms (actions "
                f"from t = {int(a.t_ns[0])} to {int(a.t_ns[-1])} ns, graphs from "
                f"t = {int(g.t_ns[0])} to {int(g.t_ns[-1])} ns); check the action source, or "
                "raise action_tolerance_ms."
            )
        force = _paired_forces(ep, sensors, g.t_ns, where)[ok].astype(np.float32)
        positions, action, level = g.positions[ok], a.value[idx[ok]], a.index[idx[ok]]
        first = int(np.flatnonzero(level == level.min())[0])
        g0 = positions[first]
        mesh = _mesh_graphs(ep, g.t_ns, where)
        mesh = None if mesh is None else mesh[ok]
        mesh_g0 = None if mesh is None else mesh[first]
        if meta.environment.value != EXPLORATION_ENV:
            keep = _datapoints(level, opts.datapoints)
            positions, action, level, force = (
                positions[keep],
                action[keep],
                level[keep],
                force[keep],
            )
            mesh = None if mesh is None else mesh[keep]
        source = _action_source(meta)
        return EpisodeData(
            file=path.name,
            sample_id=meta.sample_id,
            environment=meta.environment.value,
            content_hash=ep_mod.recorded_content_hash(path) or ep.content_hash(),
            lineage=tuple(meta.lineage),
            positions=positions,
            action=action.astype(np.float32),
            level=level.astype(np.int32),
            force=force,
            g0=g0,
            action_source=source,
            unpaired=int((~ok).sum()),
            mesh_positions=mesh,
            mesh_g0=mesh_g0,
        )


def _checked_graphs(ep: ep_mod.Episode, rows: int, cols: int, where: str) -> GraphSeries:
    """The episode's graphs, once they are the row-major grid of the export's size."""
    g = ep.graphs()
    if g.edges is not None or g.node_order is not NodeOrder.ROW_MAJOR_A_TO_B:
        raise InputError(f"{where}: the graphs are not a row-major grid; run extract-graphs on it.")
    if (g.rows, g.cols) != (rows, cols):
        raise InputError(
            f"{where}: the graphs are {g.rows}x{g.cols}, but the export asks for "
            f"{rows}x{cols}; re-run extract-graphs with --rows {rows} --cols {cols} or export "
            f"with rows={g.rows}, cols={g.cols}."
        )
    return g


def _paired_forces(
    ep: ep_mod.Episode, sensors: Sequence[str], t_ns: NDArray[np.int64], where: str
) -> NDArray[np.float64]:
    """The paired force and torque of every sensor at the graphs' times, side by side."""
    wrenches = ep.wrenches(PAIRED_PREFIX)
    missing = [s for s in sensors if s not in wrenches]
    if missing:
        raise InputError(
            f"{where} has no paired force of sensor(s) {missing} (topics "
            f"{PAIRED_PREFIX}<sensor>); run smooth-forces on it first."
        )
    parts = []
    for s in sensors:
        w = wrenches[s]
        if not np.array_equal(w.t_ns, t_ns):
            raise InputError(
                f"{where}: the paired force of sensor {s!r} is not stamped exactly at the "
                "graph timestamps; re-run smooth-forces."
            )
        parts.extend([w.force, w.torque])
    return np.concatenate(parts, axis=1)


def _action_source(meta: EpisodeMeta) -> str:
    """How the episode's actions were obtained, as its metadata describes it."""
    src = meta.config.get("action") if isinstance(meta.config, Mapping) else None
    if isinstance(src, Mapping) and isinstance(src.get("describe"), str):
        return str(src["describe"])
    return "simulation" if meta.source.value == "sim" else "unknown"


def has_mesh(read: Iterable[EpisodeData]) -> bool:
    """Whether every episode carries the mesh graph beside its measured one: only then does
    the export write ``delta_mesh``, the truth the sensor floor is scored with."""
    eps = list(read)
    return bool(eps) and all(r.mesh_positions is not None for r in eps)


def _mesh_graphs(
    ep: ep_mod.Episode, t_ns: NDArray[np.int64], where: str
) -> NDArray[np.float32] | None:
    """The mesh graph stamped at the measured graphs' times, or None when there is none."""
    if ep_mod.TOPIC_GRAPH_MESH not in ep.topics:
        return None
    m = ep.graphs(ep_mod.TOPIC_GRAPH_MESH)
    if not np.array_equal(m.t_ns, t_ns):
        raise InputError(
            f"{where}: the mesh graph ({ep_mod.TOPIC_GRAPH_MESH}) is not stamped at the times of "
            "the measured graphs; re-run extract-graphs on it."
        )
    return m.positions.astype(np.float32)


def read_inputs(
    inputs: Iterable[Path], split_file: Path, sf: SplitFile, opts: ExportOptions
) -> tuple[dict[tuple[str, str], EpisodeData], tuple[str, ...]]:
    """Every episode of ``inputs`` by (sample, environment), checked against the split, and
    the physical properties to export; raise InputError naming what is wrong and what to run.
    """
    membership = sf.split_of()
    seen_records = {(e.sample_id, e.environment): e for e in sf.episodes}
    given = [Path(p) for p in inputs]
    paths = episode_inputs(p for p in given if p.resolve() != split_file.resolve())
    read: dict[tuple[str, str], EpisodeData] = {}
    no_actions: list[str] = []
    for p in paths:
        try:
            r = read_episode(p, opts)
        except _NoActions as err:
            no_actions.append(str(err))
            continue
        key = (r.sample_id, r.environment)
        if key in read:
            raise DuplicateSampleError(
                f"Sample {r.sample_id!r} has two {r.environment} episodes: {read[key].file} and "
                f"{r.file}; export needs exactly one per sample and environment."
            )
        if r.sample_id not in membership:
            raise InputError(
                f"{r.file}: sample {r.sample_id!r} is not in the split file {split_file.name}; "
                "re-run `edopipe split` over these episodes."
            )
        if opts.check_hashes:
            rec = seen_records.get(key)
            if rec is None or rec.content_hash != r.content_hash:
                why = "was not seen by" if rec is None else "differs from the version seen by"
                raise InputError(
                    f"{r.file} {why} the split {split_file.name} (content hash "
                    f"{r.content_hash[:12]}); re-run `edopipe split` over these episodes, or "
                    "export with check_hashes=False."
                )
        read[key] = r
    if no_actions:
        raise InputError(
            f"{len(no_actions)} episode(s) have no /action topic, so they give no datapoints: "
            f"{listing(no_actions)}. Name each recording's action and re-ingest: action = "
            '{ topic = "/cmd", field = "data" } in its manifest entry (or --action-topic '
            'TOPIC[:FIELD]), or action = { from = "tf", measure = "separation" } where no '
            "command was recorded."
        )
    _check_coverage(read, split_file, sf, opts)
    have = {sid for sid, _ in read}
    if opts.param_names is None:
        keys = tuple(sorted({k for sid in have for k in sf.physical.get(sid, {})}))
    else:
        keys = opts.param_names
    return read, keys


def _check_coverage(
    read: Mapping[tuple[str, str], EpisodeData],
    split_file: Path,
    sf: SplitFile,
    opts: ExportOptions,
) -> None:
    """Every sample of the split has its episodes, a long enough pull, and train has samples."""
    have = {sid for sid, _ in read}
    lacking = sorted(set(sf.split_of()) - have)
    if lacking:
        raise InputError(
            f"The split {split_file.name} names samples with no episode among the inputs: "
            f"{listing(lacking)}. Pass all of the split's episodes."
        )
    if opts.check_hashes:
        seen = {(e.sample_id, e.environment) for e in sf.episodes}
        unread = sorted(f"{sid}.{env}" for sid, env in seen - set(read))
        if unread:
            raise InputError(
                f"The split {split_file.name} saw episodes that are not among the inputs: "
                f"{listing(unread)}. Pass all of them, or export with check_hashes=False."
            )
    no_pull = sorted(sid for sid in have if (sid, EXPLORATION_ENV) not in read)
    if no_pull:
        raise InputError(
            f"Sample(s) {', '.join(no_pull[:10])} have no pull episode, so they have no "
            "exploration sequence; add their pull episodes or drop them from the split."
        )
    length = opts.explore_length
    short = sorted(
        f"{sid} ({len(read[(sid, EXPLORATION_ENV)].positions)})"
        for sid in have
        if len(read[(sid, EXPLORATION_ENV)].positions) < length
    )
    if short:
        raise InputError(
            f"The pull episodes of {', '.join(short[:10])} hold fewer observations than "
            f"explore_length = {length}; lower it or re-record."
        )
    if not sf.splits.get(sf.names[0]):
        raise InputError(
            f"The {sf.names[0]!r} split of {split_file.name} is empty; normalisation statistics "
            "come from it, so it needs samples."
        )
