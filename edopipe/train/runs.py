"""A run folder: its checkpoints and its run card, written atomically and read back checked.

Checkpoints are ``torch.save`` files of plain data and tensors only, read back with
``torch.load(weights_only=True)``, so a checkpoint from elsewhere cannot run code. Each embeds
the dataset version id and the full config as JSON. ``run.json`` (:func:`read_run_card`) is
written last; :func:`load_run` rebuilds a finished run's model.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from edopipe import __version__
from edopipe.errors import ConfigError, CorruptFileError, InputError, SchemaVersionError
from edopipe.io.atomic import atomic_output
from edopipe.io.jsonio import jsonable, read_json
from edopipe.model import EdoNet, InverseModel
from edopipe.train.config import TrainConfig
from edopipe.train.layout import (
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    LOG_NAME,
    METRICS_NAME,
    RUN_CARD_NAME,
)
from edopipe.train.trainer import build_model

__all__ = [
    "BEST_CHECKPOINT",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "LAST_CHECKPOINT",
    "LOG_NAME",
    "METRICS_NAME",
    "RUN_CARD_NAME",
    "RUN_SCHEMA",
    "RUN_SCHEMA_VERSION",
    "Checkpoint",
    "LoadedRun",
    "load_checkpoint",
    "load_run",
    "read_run_card",
    "save_checkpoint",
]

RUN_SCHEMA = "edopipe.run"
RUN_SCHEMA_VERSION = "1.2"  # 1.1: ground_truth; 1.2: schedule, loss_curve
CHECKPOINT_FORMAT = "edopipe.checkpoint"
CHECKPOINT_VERSION = "1.1"  # 1.1: scheduler (last.pt of a scheduled run)


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint as read back: plain data and CPU tensors only."""

    path: Path
    kind: str  # "best" or "last"
    dataset_version: str
    config: TrainConfig
    epoch: int  # epochs completed when it was written
    best_epoch: int
    best_loss: float
    model: Mapping[str, Tensor]
    optimizer: Mapping[str, Any] | None
    info: Mapping[str, Any] = field(default_factory=dict)  # plain run notes (JSON)
    scheduler: Mapping[str, Any] | None = None  # the lr scheduler's state (last.pt)


def save_checkpoint(
    path: Path,
    *,
    kind: str,
    dataset_version: str,
    config: TrainConfig,
    epoch: int,
    best_epoch: int,
    best_loss: float,
    model: Mapping[str, Tensor],
    optimizer: Mapping[str, Any] | None = None,
    info: Mapping[str, Any] | None = None,
    scheduler: Mapping[str, Any] | None = None,
) -> None:
    """Write a checkpoint atomically (temporary file, fsync, rename)."""
    obj: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "kind": kind,
        "dataset_version": dataset_version,
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "edopipe_version": __version__,
        "epoch": int(epoch),
        "best_epoch": int(best_epoch),
        "best_loss": float(best_loss),
        "model": dict(model),
        "info": json.dumps(jsonable(dict(info or {})), sort_keys=True),
    }
    if optimizer is not None:
        obj["optimizer"] = dict(optimizer)
    if scheduler is not None:
        obj["scheduler"] = dict(scheduler)
    with atomic_output(Path(path), overwrite=True) as f:
        torch.save(obj, f)


def _refusal(err: Exception) -> str:
    """What torch refused in a checkpoint, without its advice to load it unsafely.

    torch's message suggests ``weights_only=False``, which would run whatever code the file
    holds; only the line naming what was refused (``WeightsUnpickler error: ...``) is kept.
    """
    for line in str(err).splitlines():
        line = line.strip()
        if line.startswith("WeightsUnpickler error:") and "weights_only" not in line:
            return f"{type(err).__name__}: {line}"
    return type(err).__name__


def load_checkpoint(path: Path, device: torch.device | str | None = None) -> Checkpoint:
    """Read a checkpoint with ``torch.load(weights_only=True)``: no code can run from it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist; expected an edopipe checkpoint ({path.name}).")
    try:
        obj = torch.load(path, map_location=device or "cpu", weights_only=True)
    except Exception as err:  # unpickling refuses anything but tensors and plain data
        raise CorruptFileError(
            f"{path} is not a readable edopipe checkpoint, or holds more than tensors and plain "
            f"data ({_refusal(err)}); do not load it any other way: re-train, or fetch it "
            "again from a source you trust."
        ) from None
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        raise CorruptFileError(f"{path} is not an edopipe checkpoint (no 'format' marker).")
    version = str(obj.get("format_version", ""))
    if version.split(".")[0] != CHECKPOINT_VERSION.split(".")[0]:
        raise SchemaVersionError(
            f"{path} has checkpoint format {version!r}; this edopipe reads "
            f"{CHECKPOINT_VERSION}. Use a matching edopipe."
        )
    try:
        config = TrainConfig.from_dict(json.loads(obj["config"]))
        return Checkpoint(
            path=path,
            kind=str(obj["kind"]),
            dataset_version=str(obj["dataset_version"]),
            config=config,
            epoch=int(obj["epoch"]),
            best_epoch=int(obj["best_epoch"]),
            best_loss=float(obj["best_loss"]),
            model=obj["model"],
            optimizer=obj.get("optimizer"),
            info=json.loads(obj.get("info", "{}")),
            scheduler=obj.get("scheduler"),
        )
    except (KeyError, TypeError, ValueError, ConfigError) as err:
        raise CorruptFileError(f"{path} is an incomplete edopipe checkpoint ({err}).") from err


def read_run_card(run_dir: Path) -> dict[str, Any]:
    """The ``run.json`` of a finished run; raise InputError when ``run_dir`` is not one."""
    run_dir = Path(run_dir)
    path = run_dir / RUN_CARD_NAME
    if not path.is_file():
        extra = (
            " (it has a last checkpoint: resume it to finish)"
            if (run_dir / LAST_CHECKPOINT).is_file()
            else ""
        )
        raise InputError(
            f"{run_dir} is not a finished training run: it has no {RUN_CARD_NAME}{extra}. "
            "Give a folder written by `edopipe train`."
        )
    card = read_json(path, "run card")
    if card.get("schema") != RUN_SCHEMA:
        raise CorruptFileError(
            f"{path} is not an edopipe run card (schema {card.get('schema')!r})."
        )
    if str(card.get("schema_version", "")).split(".")[0] != RUN_SCHEMA_VERSION.split(".")[0]:
        raise SchemaVersionError(
            f"{path} has run card version {card.get('schema_version')!r}; this edopipe reads "
            f"{RUN_SCHEMA_VERSION}."
        )
    return card


@dataclass(frozen=True)
class LoadedRun:
    """A finished run: its card, config and model (best checkpoint unless asked otherwise)."""

    run_dir: Path
    card: Mapping[str, Any]
    config: TrainConfig
    model: EdoNet | InverseModel
    dataset_version: str

    @property
    def name(self) -> str:
        """The run folder's name."""
        return self.run_dir.name


def load_run(
    run_dir: Path, *, which: str = "best", device: torch.device | str | None = None
) -> LoadedRun:
    """Read a run's card and rebuild its model from its best (or last) checkpoint."""
    run_dir = Path(run_dir)
    card = read_run_card(run_dir)
    name = BEST_CHECKPOINT if which == "best" else LAST_CHECKPOINT
    ck = load_checkpoint(run_dir / name)
    if ck.dataset_version != card["dataset"]["version_id"]:
        raise CorruptFileError(
            f"{run_dir}: {name} was trained on dataset {ck.dataset_version}, but the run card "
            f"names {card['dataset']['version_id']}; the run folder is mixed up, re-train it."
        )
    model = build_model(ck.config)
    try:
        model.load_state_dict(dict(ck.model), strict=True)
    except RuntimeError as err:
        raise CorruptFileError(
            f"{run_dir / name} does not fit its own config ({str(err).splitlines()[0]})."
        ) from err
    model.eval()
    if device is not None:
        model.to(device)
    return LoadedRun(run_dir, card, ck.config, model, ck.dataset_version)
