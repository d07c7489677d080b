"""`edopipe export`: processed episodes + a split file -> Arrow IPC shards and a dataset card.

Layout of an export directory (see docs/datasets.md)::

    dataset.json                      the dataset card, written last
    <split>/interactions-00000.arrow  one datapoint per row (lift and bandage levels)
    <split>/exploration.arrow         one sample per row: its pull sequence of graphs and forces
    <split>/params.arrow              one sample per row: ground-truth physical parameters

Every shard is an uncompressed Arrow IPC file holding exactly one record batch, so a reader maps
it and takes rows without decoding anything. Rows are sorted (sample, environment, level) and
nothing depends on the clock, so the same inputs and parameters give byte-identical files.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from edopipe import __version__
from edopipe import episodes as ep_mod
from edopipe.datasets.split import SplitFile, expand_inputs, read_split
from edopipe.datasets.versioning import (
    CARD_NAME,
    SPLIT_NAME,
    FileEntry,
    check_major,
    digest,
    dump_json,
    episode_stages,
    file_entry,
    read_json,
    sha256_file,
    version_id,
)
from edopipe.errors import (
    CorruptFileError,
    DuplicateSampleError,
    InputError,
    OutputExistsError,
    UsageError,
)
from edopipe.io.atomic import atomic_output, write_bytes_atomic
from edopipe.records import Environment, NodeOrder
from edopipe.rig import DEFAULT_ACTION_TOLERANCE_MS, DEFAULT_DATAPOINTS

EXPORT_CODE_VERSION = "2"  # 2: graphs paired with the action in force, datapoints over levels
CARD_SCHEMA = "edopipe.dataset"
CARD_SCHEMA_VERSION = "1.0"
SHARD_SCHEMA_VERSIONS = {"interactions": "1.0", "exploration": "1.0", "params": "1.0"}
PAIRED_PREFIX = "/wrench_paired/"
ENVIRONMENTS: tuple[str, ...] = tuple(e.value for e in Environment)
"""Codes of the ``environment`` column: index into this tuple."""
INTERACTION_ENVS = ("lift", "bandage")
EXPLORATION_ENV = "pull"
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
DEFAULT_SHARD_ROWS = 1 << 18


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export` wrote."""

    out_dir: Path
    version_id: str
    samples: Mapping[str, int]
    datapoints: Mapping[str, Mapping[str, int]]
    files: tuple[str, ...]


@dataclass(frozen=True)
class DatasetCard:
    """A dataset card (``dataset.json``) as read back and checked."""

    path: Path
    data: Mapping[str, Any]

    @property
    def version_id(self) -> str:
        """The dataset's version id."""
        return str(self.data["version_id"])

    @property
    def splits(self) -> Mapping[str, Mapping[str, Any]]:
        """Per split: samples, counts and shard file names."""
        return self.data["splits"]  # type: ignore[no-any-return]

    @property
    def files(self) -> dict[str, FileEntry]:
        """Every shard's size and SHA-256."""
        where = str(self.path / CARD_NAME)
        return {k: FileEntry.from_json(v, where=where) for k, v in self.data["files"].items()}

    @property
    def statistics(self) -> Mapping[str, Any]:
        """Normalisation statistics (train split only)."""
        return self.data["statistics"]  # type: ignore[no-any-return]

    @property
    def graph(self) -> Mapping[str, int]:
        """rows, cols and nodes of the graphs."""
        return self.data["graph"]  # type: ignore[no-any-return]

    def split(self, name: str) -> Mapping[str, Any]:
        """The entry of one split; raise UsageError naming the splits there are."""
        if name not in self.splits:
            raise UsageError(f"{self.path} has no split {name!r}; it has {', '.join(self.splits)}.")
        return self.splits[name]


# --------------------------------------------------------------------------------------------
# Reading the processed episodes


@dataclass(frozen=True)
class _Read:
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


class _NoActions(InputError):
    """An episode without an /action topic; export names all of them in one message."""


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
    pick = _explore_indices(len(present), n) if len(present) > n else np.arange(len(present))
    return np.sort(last[np.unique(pick)])


def _read_episode(
    path: Path,
    rows: int,
    cols: int,
    sensors: Sequence[str],
    datapoints: int,
    tolerance_ms: float,
) -> _Read:
    with ep_mod.open(path) as ep:
        meta = ep.meta
        where = f"{path.name} (sample {meta.sample_id}, {meta.environment.value})"
        g = ep.graphs()
        if g.edges is not None or g.node_order is not NodeOrder.ROW_MAJOR_A_TO_B:
            raise InputError(
                f"{where}: the graphs are not a row-major grid; run extract-graphs on it."
            )
        if (g.rows, g.cols) != (rows, cols):
            raise InputError(
                f"{where}: the graphs are {g.rows}x{g.cols}, but the export asks for "
                f"{rows}x{cols}; re-run extract-graphs with --rows {rows} --cols {cols} or export "
                f"with rows={g.rows}, cols={g.cols}."
            )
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
            if not np.array_equal(w.t_ns, g.t_ns):
                raise InputError(
                    f"{where}: the paired force of sensor {s!r} is not stamped exactly at the "
                    "graph timestamps; re-run smooth-forces."
                )
            parts.extend([w.force, w.torque])
        force = np.concatenate(parts, axis=1)[ok].astype(np.float32)
        positions, action, level = g.positions[ok], a.value[idx[ok]], a.index[idx[ok]]
        g0 = positions[int(np.flatnonzero(level == level.min())[0])]
        if meta.environment.value != EXPLORATION_ENV:
            keep = _datapoints(level, datapoints)
            positions, action, level, force = (
                positions[keep],
                action[keep],
                level[keep],
                force[keep],
            )
        src = meta.config.get("action") if isinstance(meta.config, Mapping) else None
        if isinstance(src, Mapping) and isinstance(src.get("describe"), str):
            source = str(src["describe"])
        else:
            source = "simulation" if meta.source.value == "sim" else "unknown"
        return _Read(
            file=path.name,
            sample_id=meta.sample_id,
            environment=meta.environment.value,
            content_hash=ep.content_hash(),
            lineage=tuple(meta.lineage),
            positions=positions,
            action=action.astype(np.float32),
            level=level.astype(np.int32),
            force=force,
            g0=g0,
            action_source=source,
            unpaired=int((~ok).sum()),
        )


# --------------------------------------------------------------------------------------------
# Arrow helpers


def _graph_array(x: NDArray[np.float32]) -> pa.Array:
    v = x.shape[1]
    flat = pa.array(np.ascontiguousarray(x, np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(flat, 3), v)


def _vec_array(x: NDArray[Any]) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(x).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(x.shape[1:])))


def _seq_array(x: NDArray[np.float32]) -> pa.Array:
    """(S, L, V, 3) -> fixed_size_list<fixed_size_list<fixed_size_list<float32, 3>, V>, L>."""
    length, v = x.shape[1], x.shape[2]
    flat = pa.array(np.ascontiguousarray(x, np.float32).reshape(-1))
    inner = pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(flat, 3), v)
    return pa.FixedSizeListArray.from_arrays(inner, length)


def _mat_array(x: NDArray[np.float32]) -> pa.Array:
    """(S, L, F) -> fixed_size_list<fixed_size_list<float32, F>, L>."""
    length, f = x.shape[1], x.shape[2]
    flat = pa.array(np.ascontiguousarray(x, np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(flat, f), length)


def _write_batch(path: Path, columns: Mapping[str, pa.Array], kind: str) -> None:
    meta = {b"edopipe.shard": kind.encode(), b"edopipe.schema_version": b"1.0"}
    batch = pa.record_batch(dict(columns))
    schema = batch.schema.with_metadata(meta)
    batch = batch.replace_schema_metadata(meta)
    opts = pa.ipc.IpcWriteOptions(compression=None)
    with atomic_output(path, overwrite=True) as f, pa.ipc.new_file(f, schema, options=opts) as w:
        w.write_batch(batch)


STD_FLOOR_GROUP = 1e-4
"""A channel whose std is at most this fraction of the largest std of its group is floored."""
STD_FLOOR_STAT = 1e-6
"""... or at most this fraction of the largest std of the whole statistic (all its groups)."""


def _scales(std: Sequence[float], group: int) -> tuple[list[float], list[bool]]:
    """What readers divide by: the std, or 1 for a floored channel (centred, not scaled).

    Channels come in groups of ``group`` (x, y, z of a position; the force or the torque of one
    sensor). A channel is floored when its std is 0, or numerical noise next to its group's or
    the statistic's largest std: dividing by it would feed amplified noise to the models.
    """
    sd = np.asarray(std, np.float64)
    if not len(sd):
        return [], []
    top = float(sd.max())
    groups = sd.reshape(-1, group).max(axis=1).repeat(group)
    floored = (sd <= 0) | (sd <= STD_FLOOR_GROUP * groups) | (sd <= STD_FLOOR_STAT * top)
    return [1.0 if f else float(v) for v, f in zip(sd, floored, strict=True)], floored.tolist()


def _stats(x: NDArray[Any], axis_len: int, group: int | None = None) -> dict[str, Any]:
    flat = np.asarray(x).reshape(-1, axis_len)
    if len(flat) == 0:
        zero = [0.0] * axis_len
        return {"mean": zero, "std": zero, "scale": [1.0] * axis_len,
                "floored": [True] * axis_len, "count": 0}  # fmt: skip
    std = [float(v) for v in flat.std(axis=0, dtype=np.float64)]
    scale, floored = _scales(std, group or axis_len)
    return {
        "mean": [float(v) for v in flat.mean(axis=0, dtype=np.float64)],
        "std": std,
        "scale": scale,
        "floored": floored,
        "count": len(flat),
    }


def _nan_stats(x: NDArray[np.float64]) -> dict[str, Any]:
    out: dict[str, Any] = {"mean": [], "std": [], "count": [], "constant": []}
    for j in range(x.shape[1]):
        col = x[:, j][np.isfinite(x[:, j])]
        out["mean"].append(float(col.mean()) if len(col) else None)
        out["std"].append(float(col.std()) if len(col) else None)
        out["count"].append(len(col))
        # the same for every train sample that gives it: it tells no cloth from another
        spread = float(col.max() - col.min()) if len(col) >= 2 else np.inf
        out["constant"].append(spread <= 1e-12 * max(1.0, float(np.abs(col).max(initial=0.0))))
    return out


def _check_shard_rows(n: int) -> int:
    if int(n) < 1:
        raise UsageError(f"shard_rows must be at least 1, not {n}.")
    return int(n)


def _listing(items: Sequence[str], limit: int = 10) -> str:
    """The first ``limit`` items, comma-separated, and how many more there are."""
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _explore_indices(n: int, length: int) -> NDArray[np.int64]:
    return np.round(np.linspace(0, n - 1, length)).astype(np.int64)


# --------------------------------------------------------------------------------------------
# The export


def export(
    inputs: Iterable[Path],
    split_file: Path,
    out_dir: Path,
    *,
    rows: int = 8,
    cols: int = 8,
    sensors: Sequence[str] = ("a", "b"),
    explore_length: int = 30,
    interaction_envs: Sequence[str] = INTERACTION_ENVS,
    param_names: Sequence[str] | None = None,
    datapoints: int = DEFAULT_DATAPOINTS,
    action_tolerance_ms: float = DEFAULT_ACTION_TOLERANCE_MS,
    shard_rows: int = DEFAULT_SHARD_ROWS,
    check_hashes: bool = True,
    overwrite: bool = False,
) -> ExportResult:
    """Write the Arrow shards and ``dataset.json`` of processed ``inputs`` split by ``split_file``.

    ``explore_length`` pull observations (evenly spaced over the recorded pull, both ends
    included) make each sample's exploration sequence; ``interaction_envs`` give datapoints.
    Each graph is paired with the action in force at its time (the last action at or before
    it, at most ``action_tolerance_ms`` older); ``datapoints`` per interaction episode are taken
    evenly over its levels, both ends included, each the last graph of its level; G0 is the
    first graph of the first level.
    """
    out_dir = Path(out_dir)
    split_file = Path(split_file)
    if split_file.is_dir():
        split_file = split_file / SPLIT_NAME
    shard_rows = _check_shard_rows(shard_rows)
    envs = tuple(str(e) for e in interaction_envs)
    for e in envs:
        if e not in ENVIRONMENTS or e == EXPLORATION_ENV:
            raise UsageError(
                f"{e!r} is not an interaction environment; use {', '.join(INTERACTION_ENVS)}."
            )
    if explore_length < 1:
        raise UsageError(f"explore_length must be at least 1, not {explore_length}.")
    if datapoints < 1:
        raise UsageError(f"datapoints must be at least 1, not {datapoints}.")
    if not action_tolerance_ms >= 0:
        raise UsageError(f"action_tolerance_ms must be 0 or more, not {action_tolerance_ms}.")
    if (out_dir / CARD_NAME).exists() and not overwrite:
        raise OutputExistsError(
            f"{out_dir} already holds an export ({CARD_NAME}); remove it or pass --overwrite."
        )
    sf = read_split(split_file)
    membership = sf.split_of()
    seen_records = {(e.sample_id, e.environment): e for e in sf.episodes}

    given = [Path(p) for p in inputs]
    paths = expand_inputs(p for p in given if p.resolve() != split_file.resolve())
    if not paths:
        raise InputError("No episodes were given to export; pass the processed episodes.")
    read: dict[tuple[str, str], _Read] = {}
    no_actions: list[str] = []
    for p in paths:
        try:
            r = _read_episode(p, rows, cols, tuple(sensors), datapoints, action_tolerance_ms)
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
        if check_hashes:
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
        shown = _listing(no_actions)
        raise InputError(
            f"{len(no_actions)} episode(s) have no /action topic, so they give no datapoints: "
            f"{shown}. Name each recording's action and re-ingest: action = {{ topic = "
            '"/cmd", field = "data" } in its manifest entry (or --action-topic TOPIC[:FIELD]), '
            'or action = { from = "tf", measure = "separation" } where no command was recorded.'
        )
    have = {sid for sid, _ in read}
    lacking = sorted(set(membership) - have)
    if lacking:
        shown = _listing(lacking)
        raise InputError(
            f"The split {split_file.name} names samples with no episode among the inputs: "
            f"{shown}. Pass all of the split's episodes."
        )
    if check_hashes:
        unread = sorted(f"{sid}.{env}" for sid, env in set(seen_records) - set(read))
        if unread:
            shown = _listing(unread)
            raise InputError(
                f"The split {split_file.name} saw episodes that are not among the inputs: {shown}. "
                "Pass all of them, or export with check_hashes=False."
            )
    no_pull = sorted(sid for sid in have if (sid, EXPLORATION_ENV) not in read)
    if no_pull:
        raise InputError(
            f"Sample(s) {', '.join(no_pull[:10])} have no pull episode, so they have no "
            "exploration sequence; add their pull episodes or drop them from the split."
        )
    short = sorted(
        f"{sid} ({len(read[(sid, EXPLORATION_ENV)].positions)})"
        for sid in have
        if len(read[(sid, EXPLORATION_ENV)].positions) < explore_length
    )
    if short:
        raise InputError(
            f"The pull episodes of {', '.join(short[:10])} hold fewer observations than "
            f"explore_length = {explore_length}; lower it or re-record."
        )
    if not sf.splits.get(sf.names[0]):
        raise InputError(
            f"The {sf.names[0]!r} split of {split_file.name} is empty; normalisation statistics "
            "come from it, so it needs samples."
        )
    if param_names is None:
        keys = sorted({k for sid in have for k in sf.physical.get(sid, {})})
    else:
        keys = [str(k) for k in param_names]
    v = rows * cols
    sensors = tuple(sensors)
    force_dim = 6 * len(sensors)
    params = {
        "rows": int(rows),
        "cols": int(cols),
        "sensors": list(sensors),
        "explore_length": int(explore_length),
        "explore_sampling": "even",
        "datapoints": int(datapoints),
        "action_tolerance_ms": float(action_tolerance_ms),
        "interaction_envs": list(envs),
        "param_names": list(keys),
        "shard_rows": shard_rows,
        "check_hashes": bool(check_hashes),
    }
    vid = version_id(
        "export",
        {**{r.file: r.content_hash for r in read.values()}, "split": sf.id},
        params,
        EXPORT_CODE_VERSION,
    )

    out_dir.mkdir(parents=True, exist_ok=True)
    if overwrite:
        with contextlib.suppress(FileNotFoundError):
            (out_dir / CARD_NAME).unlink()
    files: list[str] = []
    split_entries: dict[str, Any] = {}
    arrays: dict[str, dict[str, NDArray[Any]]] = {}
    for name in sf.names:
        ids = list(sf.splits[name])
        cols_ = _build_split(read, ids, envs, explore_length)
        arrays[name] = cols_
        n = len(cols_["action"])
        shard_names = []
        for k, start in enumerate(range(0, max(n, 1), shard_rows)):
            stop = min(n, start + shard_rows)
            rel = f"{name}/interactions-{k:05d}.arrow"
            _write_batch(out_dir / rel, _interaction_columns(cols_, start, stop), "interactions")
            shard_names.append(rel)
        rel_x = f"{name}/exploration.arrow"
        _write_batch(
            out_dir / rel_x,
            {
                "sample_index": pa.array(np.arange(len(ids), dtype=np.int32)),
                "sample_id": pa.array(ids, pa.string()),
                "graphs": _seq_array(
                    cols_["explore_graphs"].reshape(len(ids), explore_length, v, 3)
                ),
                "forces": _mat_array(
                    cols_["explore_forces"].reshape(len(ids), explore_length, force_dim)
                ),
                "actions": _vec_array(cols_["explore_actions"].reshape(len(ids), explore_length)),
            },
            "exploration",
        )
        rel_p = f"{name}/params.arrow"
        pcols: dict[str, pa.Array] = {
            "sample_index": pa.array(np.arange(len(ids), dtype=np.int32)),
            "sample_id": pa.array(ids, pa.string()),
        }
        for pname in keys:
            pcols[pname] = pa.array(
                np.array([sf.physical.get(s, {}).get(pname, np.nan) for s in ids], np.float64)
            )
        _write_batch(out_dir / rel_p, pcols, "params")
        files += [*shard_names, rel_x, rel_p]
        env_codes = cols_["env"]
        split_entries[name] = {
            "samples": ids,
            "counts": {
                "samples": len(ids),
                "datapoints": n,
                "by_environment": {
                    e: int((env_codes == ENVIRONMENTS.index(e)).sum()) for e in envs
                },
            },
            "interactions": shard_names,
            "shard_rows": [min(n, s + shard_rows) - s for s in range(0, max(n, 1), shard_rows)],
            "exploration": rel_x,
            "params": rel_p,
        }
    _remove_stale(out_dir, set(files))

    train = arrays[sf.names[0]]
    stats = _statistics(train, envs, force_dim, keys, sf, list(sf.splits[sf.names[0]]))
    eps = sorted(read.values(), key=lambda r: r.file)
    force_layout = [f"{s}.{ax}" for s in sensors for ax in WRENCH_AXES]
    shapes = {
        "interactions": {
            "environment": {"shape": [], "dtype": "dictionary<int8, string>"},
            "sample_id": {"shape": [], "dtype": "string"},
            "sample_index": {"shape": [], "dtype": "int32"},
            "level": {"shape": [], "dtype": "int32"},
            "g0": {"shape": [v, 3], "dtype": "float32"},
            "action": {"shape": [], "dtype": "float32"},
            "gt": {"shape": [v, 3], "dtype": "float32"},
            "delta": {"shape": [v, 3], "dtype": "float32"},
            "force": {"shape": [force_dim], "dtype": "float32"},
        },
        "exploration": {
            "sample_index": {"shape": [], "dtype": "int32"},
            "sample_id": {"shape": [], "dtype": "string"},
            "graphs": {"shape": [explore_length, v, 3], "dtype": "float32"},
            "forces": {"shape": [explore_length, force_dim], "dtype": "float32"},
            "actions": {"shape": [explore_length], "dtype": "float32"},
        },
        "params": {
            "sample_index": {"shape": [], "dtype": "int32"},
            "sample_id": {"shape": [], "dtype": "string"},
            **{k: {"shape": [], "dtype": "float64"} for k in keys},
        },
    }
    card: dict[str, Any] = {
        "schema": CARD_SCHEMA,
        "schema_version": CARD_SCHEMA_VERSION,
        "shard_schema_versions": dict(SHARD_SCHEMA_VERSIONS),
        "version_id": vid,
        "code_version": EXPORT_CODE_VERSION,
        "edopipe_version": __version__,
        "params": params,
        "graph": {"rows": rows, "cols": cols, "nodes": v, "node_order": "row-major A to B"},
        "environments": list(ENVIRONMENTS),
        "force_layout": force_layout,
        "param_names": list(keys),
        # the properties that vary over the train split: what OF reads, OS predicts and the
        # probe decodes; a constant one tells no cloth from another (in statistics.params)
        "model_param_names": [
            k for k, c in zip(keys, stats["params"]["constant"], strict=True) if not c
        ],
        "split_names": list(sf.names),
        "splits": split_entries,
        "shapes": shapes,
        "statistics": stats,
        "files": {rel: file_entry(out_dir / rel).to_json() for rel in sorted(files)},
        "lineage": {
            "split": {
                "id": sf.id,
                "file": split_file.name,
                "sha256": sha256_file(split_file),
                "ratios": list(sf.ratios),
                "seed": sf.seed,
                "options": dict(sf.options),
            },
            "episodes": [
                {
                    "file": r.file,
                    "sample_id": r.sample_id,
                    "environment": r.environment,
                    "content_hash": r.content_hash,
                    "action_source": r.action_source,
                    "unpaired_graphs": r.unpaired,
                }
                for r in eps
            ],
            "stages": episode_stages(r.lineage for r in eps),
            "edopipe_version": __version__,
        },
    }
    card["digest"] = digest(card)
    write_bytes_atomic(out_dir / CARD_NAME, dump_json(card), overwrite=True)
    return ExportResult(
        out_dir=out_dir,
        version_id=vid,
        samples={k: len(v_) for k, v_ in sf.splits.items()},
        datapoints={k: dict(e["counts"]["by_environment"]) for k, e in split_entries.items()},
        files=(*sorted(files), CARD_NAME),
    )


def _build_split(
    read: Mapping[tuple[str, str], _Read],
    ids: Sequence[str],
    envs: Sequence[str],
    explore_length: int,
) -> dict[str, NDArray[Any]]:
    g0s, gts, acts, forces, samples, levels, env_codes = [], [], [], [], [], [], []
    xg, xf, xa = [], [], []
    env_order = sorted(envs, key=ENVIRONMENTS.index)
    for i, sid in enumerate(ids):
        for env in env_order:
            r = read.get((sid, env))
            if r is None:
                continue
            n = len(r.positions)
            g0s.append(np.broadcast_to(r.g0, r.positions.shape))
            gts.append(r.positions)
            acts.append(r.action)
            forces.append(r.force)
            samples.append(np.full(n, i, np.int32))
            levels.append(r.level)
            env_codes.append(np.full(n, ENVIRONMENTS.index(env), np.int8))
        pull = read[(sid, EXPLORATION_ENV)]
        idx = _explore_indices(len(pull.positions), explore_length)
        xg.append(pull.positions[idx])
        xf.append(pull.force[idx])
        xa.append(pull.action[idx])
    some = next(iter(read.values()))
    v, f = some.positions.shape[1], some.force.shape[1]

    def cat(parts: list[NDArray[Any]], shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *shape), dtype)

    g0 = cat(g0s, (v, 3), np.float32)
    gt = cat(gts, (v, 3), np.float32)
    return {
        "g0": g0,
        "gt": gt,
        "delta": gt - g0,
        "action": cat(acts, (), np.float32),
        "force": cat(forces, (f,), np.float32),
        "sample": cat(samples, (), np.int32),
        "level": cat(levels, (), np.int32),
        "env": cat(env_codes, (), np.int8),
        "sample_id": np.array([ids[i] for i in cat(samples, (), np.int32)], dtype=object),
        "explore_graphs": np.stack(xg).astype(np.float32)
        if xg
        else np.zeros((0, explore_length, v, 3), np.float32),
        "explore_forces": np.stack(xf).astype(np.float32)
        if xf
        else np.zeros((0, explore_length, f), np.float32),
        "explore_actions": np.stack(xa).astype(np.float32)
        if xa
        else np.zeros((0, explore_length), np.float32),
    }


def _interaction_columns(
    c: Mapping[str, NDArray[Any]], start: int, stop: int
) -> dict[str, pa.Array]:
    env = pa.DictionaryArray.from_arrays(
        pa.array(c["env"][start:stop], pa.int8()), pa.array(list(ENVIRONMENTS), pa.string())
    )
    return {
        "environment": env,
        "sample_id": pa.array(list(c["sample_id"][start:stop]), pa.string()),
        "sample_index": pa.array(c["sample"][start:stop], pa.int32()),
        "level": pa.array(c["level"][start:stop], pa.int32()),
        "g0": _graph_array(c["g0"][start:stop]),
        "action": pa.array(c["action"][start:stop], pa.float32()),
        "gt": _graph_array(c["gt"][start:stop]),
        "delta": _graph_array(c["delta"][start:stop]),
        "force": _vec_array(c["force"][start:stop]),
    }


def _statistics(
    train: Mapping[str, NDArray[Any]],
    envs: Sequence[str],
    force_dim: int,
    keys: Sequence[str],
    sf: SplitFile,
    ids: Sequence[str],
) -> dict[str, Any]:
    env = train["env"]
    positions = np.concatenate([train["g0"].reshape(-1, 3), train["gt"].reshape(-1, 3)])
    by_env: dict[str, Any] = {}
    action: dict[str, Any] = {}
    for e in envs:
        m = env == ENVIRONMENTS.index(e)
        action[e] = _stats(train["action"][m], 1)
        by_env[e] = {
            "positions": _stats(
                np.concatenate([train["g0"][m].reshape(-1, 3), train["gt"][m].reshape(-1, 3)]), 3
            ),
            "delta": _stats(train["delta"][m], 3),
            "force": _stats(train["force"][m], force_dim, 3),
        }
    params = np.array(
        [[sf.physical.get(s, {}).get(k, np.nan) for k in keys] for s in ids], np.float64
    )
    return {
        "split": sf.names[0],
        "definition": "population mean and std over every value of the train split, per "
        "environment in by_environment (what the readers use) and pooled; readers divide by "
        "scale: the std, or 1 where the channel is floored (std 0, or at most "
        f"{STD_FLOOR_GROUP:g} of its group's largest std or {STD_FLOOR_STAT:g} of the "
        "statistic's)",
        "positions": _stats(positions, 3),
        "delta": _stats(train["delta"], 3),
        "force": _stats(train["force"], force_dim, 3),
        "action": action,
        "explore_positions": _stats(train["explore_graphs"], 3),
        "explore_forces": _stats(train["explore_forces"], force_dim, 3),
        "explore_actions": _stats(train["explore_actions"], 1),
        "params": _nan_stats(params.reshape(len(ids), len(keys))),
        "by_environment": by_env,
    }


def _remove_stale(out_dir: Path, keep: set[str]) -> None:
    """Delete shards of an earlier export into ``out_dir`` that this one did not write."""
    for p in sorted(out_dir.glob("*/*.arrow")):
        rel = p.relative_to(out_dir).as_posix()
        if rel not in keep and (
            p.name.startswith("interactions-") or p.name in ("exploration.arrow", "params.arrow")
        ):
            p.unlink()


# --------------------------------------------------------------------------------------------
# Reading the card back


def read_card(directory: Path, *, check: bool = True, sha256: bool = False) -> DatasetCard:
    """Read ``dataset.json`` of an export and refuse anything that is not a complete export.

    With ``check`` every shard must exist with its recorded size; with ``sha256`` its bytes are
    rehashed too. Raises InputError subclasses with a message saying what to do.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory} does not exist or is not a folder; give an export folder.")
    path = directory / CARD_NAME
    if not path.is_file():
        raise InputError(
            f"{directory} is not a complete export: it has no {CARD_NAME} (written last, so the "
            "export was interrupted, or this is not an export folder). Re-run `edopipe export`."
        )
    data = read_json(path, "dataset card")
    if data.get("schema") != CARD_SCHEMA:
        raise CorruptFileError(
            f"{path} is not an edopipe dataset card (its 'schema' is {data.get('schema')!r})."
        )
    check_major(str(data.get("schema_version", "")), CARD_SCHEMA_VERSION, path)
    splits = data.get("splits")
    if not isinstance(splits, dict):
        raise CorruptFileError(f"{path} has no 'splits' table; re-run `edopipe export`.")
    home: dict[str, str] = {}
    names = [n for n in data.get("split_names", []) if n in splits]
    for name, entry in [(n, splits[n]) for n in names + [n for n in splits if n not in names]]:
        for sid in entry.get("samples", []) if isinstance(entry, dict) else []:
            if sid in home:
                raise DuplicateSampleError(
                    f"{path}: sample {sid!r} is in both the {home[sid]!r} and the {name!r} split; "
                    "training on it would leak test data. Re-export from a clean split file."
                )
            home[sid] = name
    if data.get("digest") != digest(data):
        raise CorruptFileError(
            f"{path} was altered after export (its digest does not match); re-run "
            "`edopipe export`, or restore the file."
        )
    card = DatasetCard(directory, data)
    if check:
        problems = []
        for rel, entry in sorted(card.files.items()):
            p = directory / rel
            if not p.is_file():
                problems.append(f"{rel} is missing")
            elif p.stat().st_size != entry.size:
                problems.append(f"{rel} has {p.stat().st_size} bytes, not {entry.size}")
            elif sha256 and sha256_file(p) != entry.sha256:
                problems.append(f"{rel} changed (its SHA-256 differs)")
        if problems:
            raise CorruptFileError(
                f"{directory} is not a complete, unchanged export: {'; '.join(problems)}. "
                "Run `edopipe verify` for details and re-run `edopipe export`."
            )
    return card
