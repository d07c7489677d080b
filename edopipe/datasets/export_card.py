"""Export, step 4 (card): the dataset card, ``dataset.json``, written last.

The card says what every shard holds (shapes, dtypes, force layout), how to normalise
(statistics of the train split), where the data came from (split, episodes and their content
hashes, the stages that made them), what the sensor model did to them (``sensors``: the
graph error of camera graphs and the sensor figures, from the episodes' lineage notes; absent
when every graph and force is exact) and every shard's size and SHA-256. Its ``version_id`` is
the dataset's content id (:func:`edopipe.datasets.card.dataset_id`); a pipeline's cache key is
recorded next to it as ``store_key``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from json import dumps, loads
from pathlib import Path
from typing import Any

from edopipe import __version__
from edopipe.datasets.card import (
    CARD_NAME,
    CARD_SCHEMA,
    CARD_SCHEMA_VERSION,
    ENVIRONMENTS,
    SHARD_KINDS,
    SHARD_SCHEMA_VERSION,
    VERSION_ID_ABOUT,
    WRENCH_AXES,
    dataset_id,
)
from edopipe.datasets.export_validate import EpisodeData, ExportOptions, has_mesh
from edopipe.datasets.splitfile import SplitFile
from edopipe.io.atomic import write_bytes_atomic
from edopipe.io.jsonio import STORE_KEY_ABOUT, digest, dump_json, episode_stages
from edopipe.store.files import file_entry


def shapes(opts: ExportOptions, keys: Sequence[str], mesh: bool = False) -> dict[str, Any]:
    """Per shard kind and column: the shape of one row's value and its dtype (``delta_mesh``,
    the simulation mesh's δG beside the measured one, when the episodes carry it)."""
    v, f, length = opts.nodes, opts.force_dim, opts.explore_length
    index = {
        "sample_index": {"shape": [], "dtype": "int32"},
        "sample_id": {"shape": [], "dtype": "string"},
    }
    return {
        "interactions": {
            "environment": {"shape": [], "dtype": "dictionary<int8, string>"},
            "sample_id": {"shape": [], "dtype": "string"},
            "sample_index": {"shape": [], "dtype": "int32"},
            "level": {"shape": [], "dtype": "int32"},
            "g0": {"shape": [v, 3], "dtype": "float32"},
            "action": {"shape": [], "dtype": "float32"},
            "gt": {"shape": [v, 3], "dtype": "float32"},
            "delta": {"shape": [v, 3], "dtype": "float32"},
            "force": {"shape": [f], "dtype": "float32"},
            **({"delta_mesh": {"shape": [v, 3], "dtype": "float32"}} if mesh else {}),
        },
        "exploration": {
            **index,
            "graphs": {"shape": [length, v, 3], "dtype": "float32"},
            "forces": {"shape": [length, f], "dtype": "float32"},
            "actions": {"shape": [length], "dtype": "float32"},
        },
        "params": {**index, **{k: {"shape": [], "dtype": "float64"} for k in keys}},
    }


def _notes(r: EpisodeData, stage: str) -> Mapping[str, Any]:
    """The notes of the last ``stage`` entry of an episode's lineage (empty if none)."""
    entries = [e for e in r.lineage if e.get("stage") == stage]
    notes = entries[-1].get("notes") if entries else None
    return notes if isinstance(notes, Mapping) else {}


def _graph_error(r: EpisodeData) -> dict[str, Any] | None:
    error = _notes(r, "extract-graphs").get("graph_error_mm")
    return dict(error) if isinstance(error, Mapping) else None


def sensors(read: Sequence[EpisodeData]) -> dict[str, Any] | None:
    """What the sensor model did to the episodes, from their lineage notes: the graph error of
    camera graphs against the mesh (over every node of every episode) and the figures of the
    camera and the force noise; None when every graph and force is exact."""
    errors = [e for e in map(_graph_error, read) if e is not None and e.get("nodes")]
    cameras = {
        dumps(c, sort_keys=True) for r in read if (c := _notes(r, "extract-graphs").get("camera"))
    }
    forces = {
        dumps(f, sort_keys=True)
        for r in read
        if (f := _notes(r, "smooth-forces").get("force_noise"))
    }
    if not (errors or cameras or forces):
        return None
    out: dict[str, Any] = {}
    if errors:
        nodes = sum(int(e["nodes"]) for e in errors)
        out["graph_error_mm"] = {
            "episodes": len(errors),
            "mean": round(sum(float(e["mean"]) * int(e["nodes"]) for e in errors) / nodes, 4),
            "max": max(float(e["max"]) for e in errors),
            "nodes": nodes,
            "invalid_nodes": sum(int(e.get("invalid_nodes", 0)) for e in errors),
            "against": "the mesh's surface at the graph's nodes (/graph_mesh)",
        }
        placed = [e for e in errors if e.get("invalid_mean") is not None and e["invalid_nodes"]]
        if placed:  # the invalid nodes, placed from the valid ones beside them
            n = sum(int(e["invalid_nodes"]) for e in placed)
            total = sum(float(e["invalid_mean"]) * int(e["invalid_nodes"]) for e in placed)
            out["graph_error_mm"]["invalid_mean"] = round(total / n, 4)
    if cameras:
        out["camera"] = [loads(c) for c in sorted(cameras)]
    if forces:
        out["force_noise"] = [loads(f) for f in sorted(forces)]
    return out


def _lineage(sf: SplitFile, split_file: Path, read: Sequence[EpisodeData]) -> dict[str, Any]:
    eps = sorted(read, key=lambda r: r.file)
    return {
        "split": {
            "id": sf.id,
            "file": split_file.name,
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
                **({"graph_error_mm": e} if (e := _graph_error(r)) is not None else {}),
            }
            for r in eps
        ],
        "stages": episode_stages(r.lineage for r in eps),
        "edopipe_version": __version__,
    }


def write_card(
    out_dir: Path,
    *,
    opts: ExportOptions,
    keys: Sequence[str],
    sf: SplitFile,
    split_file: Path,
    read: Sequence[EpisodeData],
    splits: Mapping[str, Any],
    stats: Mapping[str, Any],
    files: Sequence[str],
    store_key: str | None,
) -> dict[str, Any]:
    """Assemble the card of the shards ``files`` under ``out_dir``, give it its content id and
    write it atomically; return its data."""
    card: dict[str, Any] = {
        "schema": CARD_SCHEMA,
        "schema_version": CARD_SCHEMA_VERSION,
        "shard_schema_versions": {k: SHARD_SCHEMA_VERSION for k in SHARD_KINDS},
        "edopipe_version": __version__,
        "params": opts.to_json(keys),
        "graph": {
            "rows": opts.rows,
            "cols": opts.cols,
            "nodes": opts.nodes,
            "node_order": "row-major A to B",
        },
        "environments": list(ENVIRONMENTS),
        "force_layout": [f"{s}.{ax}" for s in opts.sensors for ax in WRENCH_AXES],
        "param_names": list(keys),
        # the properties that vary over the train split: what OF reads, OS predicts and the
        # probe decodes; a constant one tells no cloth from another (in statistics.params)
        "model_param_names": [
            k for k, c in zip(keys, stats["params"]["constant"], strict=True) if not c
        ],
        "split_names": list(sf.names),
        "splits": dict(splits),
        "shapes": shapes(opts, keys, mesh=has_mesh(read)),
        "statistics": dict(stats),
        "files": {rel: file_entry(out_dir / rel).to_json() for rel in sorted(files)},
        "lineage": _lineage(sf, split_file, read),
    }
    if (measured := sensors(read)) is not None:
        card["sensors"] = measured
    card["version_id"] = dataset_id(card)
    card["id_descriptions"] = {"version_id": VERSION_ID_ABOUT}
    if store_key is not None:
        card["store_key"] = str(store_key)
        card["id_descriptions"]["store_key"] = STORE_KEY_ABOUT
    card["digest"] = digest(card)
    write_bytes_atomic(out_dir / CARD_NAME, dump_json(card), overwrite=True)
    return card
