"""`edopipe export`: processed episodes + a split file -> Arrow IPC shards and a dataset card.

The export runs in four steps, one module each: validate (:mod:`.export_validate`: options,
episodes, their pairing and their agreement with the split), build (:mod:`.export_build`: the
columns of every split and the statistics), write (:mod:`.export_write`: the shards) and card
(:mod:`.export_card`: ``dataset.json``, written last). The same inputs and parameters give
byte-identical files. The layout and the ids are described in :mod:`edopipe.datasets.card`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from numpy.typing import NDArray

from edopipe.core.choices import DeltaScale
from edopipe.core.rig import DEFAULT_ACTION_TOLERANCE_MS, DEFAULT_DATAPOINTS
from edopipe.datasets.card import CARD_NAME, INTERACTION_ENVS
from edopipe.datasets.export_build import build_split, statistics
from edopipe.datasets.export_card import write_card
from edopipe.datasets.export_validate import EpisodeData, ExportOptions, check_options, read_inputs
from edopipe.datasets.export_write import remove_stale, write_split
from edopipe.datasets.splitfile import SPLIT_NAME, SplitFile, read_split
from edopipe.errors import OutputExistsError

DEFAULT_SHARD_ROWS = 1 << 18


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export` wrote."""

    out_dir: Path
    version_id: str
    samples: Mapping[str, int]
    datapoints: Mapping[str, Mapping[str, int]]
    files: tuple[str, ...]
    store_key: str | None = None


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
    delta_scale: DeltaScale | str = DeltaScale.ISOTROPIC.value,
    overwrite: bool = False,
    store_key: str | None = None,
) -> ExportResult:
    """Write the Arrow shards and ``dataset.json`` of processed ``inputs`` split by ``split_file``.

    ``explore_length`` pull observations (evenly spaced over the recorded pull, both ends
    included) make each sample's exploration sequence; ``interaction_envs`` give datapoints.
    Each graph is paired with the action in force at its time (the last action at or before
    it, at most ``action_tolerance_ms`` older); ``datapoints`` per interaction episode are taken
    evenly over its levels, both ends included, each the last graph of its level; G0 is the
    first graph of the first level. ``delta_scale`` (:class:`~edopipe.core.choices.DeltaScale`)
    is how the statistics scale the state change δG that models train on and are scored by.
    The card's ``version_id`` is the dataset's content id; ``store_key`` (a pipeline's cache
    key, the store folder name) is recorded next to it.
    """
    out_dir = Path(out_dir)
    split_file = Path(split_file)
    if split_file.is_dir():
        split_file = split_file / SPLIT_NAME
    opts = check_options(
        rows=rows,
        cols=cols,
        sensors=sensors,
        explore_length=explore_length,
        interaction_envs=interaction_envs,
        param_names=param_names,
        datapoints=datapoints,
        action_tolerance_ms=action_tolerance_ms,
        shard_rows=shard_rows,
        check_hashes=check_hashes,
        delta_scale=delta_scale,
    )
    if (out_dir / CARD_NAME).exists() and not overwrite:
        raise OutputExistsError(
            f"{out_dir} already holds an export ({CARD_NAME}); remove it or pass --overwrite."
        )
    sf = read_split(split_file)
    read, keys = read_inputs(inputs, split_file, sf, opts)

    out_dir.mkdir(parents=True, exist_ok=True)
    if overwrite:
        with contextlib.suppress(FileNotFoundError):
            (out_dir / CARD_NAME).unlink()
    files, entries, train = _write_shards(out_dir, read, sf, opts, keys)
    stats = statistics(
        train,
        opts.interaction_envs,
        opts.force_dim,
        keys,
        sf,
        sf.splits[sf.names[0]],
        delta_scale=opts.delta_scale,
    )
    card = write_card(
        out_dir,
        opts=opts,
        keys=keys,
        sf=sf,
        split_file=split_file,
        read=list(read.values()),
        splits=entries,
        stats=stats,
        files=files,
        store_key=store_key,
    )
    return ExportResult(
        out_dir=out_dir,
        version_id=str(card["version_id"]),
        samples={k: len(v) for k, v in sf.splits.items()},
        datapoints={k: dict(e["counts"]["by_environment"]) for k, e in entries.items()},
        files=(*sorted(files), CARD_NAME),
        store_key=store_key,
    )


def _write_shards(
    out_dir: Path,
    read: Mapping[tuple[str, str], EpisodeData],
    sf: SplitFile,
    opts: ExportOptions,
    keys: tuple[str, ...],
) -> tuple[list[str], dict[str, Any], dict[str, NDArray[Any]]]:
    """Every split's shards, written before the card; the files, each split's card entry and
    the train split's columns (for the statistics). Shards of an earlier export that this one
    does not write are removed."""
    files: list[str] = []
    entries: dict[str, Any] = {}
    train: dict[str, NDArray[Any]] = {}
    for name in sf.names:
        cols_ = build_split(read, sf.splits[name], opts.interaction_envs, opts.explore_length)
        if name == sf.names[0]:
            train = cols_
        written, entries[name] = write_split(out_dir, name, cols_, sf, opts, keys)
        files += written
    remove_stale(out_dir, set(files))
    return files, entries, train
