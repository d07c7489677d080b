"""Planning a run: everything checked before a single tensor is loaded, and resume.

:func:`plan_run` opens the export (its shards verified against the card once per machine,
:func:`verify_once`), checks the environment, splits, T, the variant and an init run, and
builds the :class:`Plan` (config, selection split, observations, device). :func:`resume_point`
refuses to overwrite a run, or checks that the last checkpoint fits the call that resumes it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from edopipe.datasets.card import CARD_NAME, DatasetCard, read_card
from edopipe.datasets.shards import model_param_names
from edopipe.errors import InputError, OutputExistsError, UsageError, choice
from edopipe.io.atomic import write_bytes_atomic
from edopipe.model import ModelConfig, ObservationScale, Variant
from edopipe.runtime.cachedir import cache_dir
from edopipe.train.config import TrainConfig, display_name, parse_variant, resolve_device
from edopipe.train.groundtruth import Coverage, require
from edopipe.train.params import (
    DEFAULT_EXPLORE_FORCES,
    DEFAULT_EXPLORE_SCALE,
    DEFAULT_T,
    DEFAULT_T_SAMPLING,
    EXPLORE_SAMPLING,
    ObservationRule,
    TSampling,
    exploration_indices,
    parse_rule,
    parse_t_sampling,
)
from edopipe.train.runs import (
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    RUN_CARD_NAME,
    Checkpoint,
    load_checkpoint,
    read_run_card,
)
from edopipe.train.schedule import check_schedule, default_warmup, has_horizon

__all__ = [
    "VERIFIED_DIR",
    "Plan",
    "apply_init",
    "cache_dir",
    "open_export",
    "plan_run",
    "resume_point",
    "verify_once",
]


def open_export(dataset_dir: Path) -> DatasetCard:
    """The card of an export folder, its shards verified (:func:`verify_once`); InputError
    when the folder is not an export."""
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir() or not (dataset_dir / CARD_NAME).is_file():
        raise InputError(
            f"{dataset_dir} is not an export folder: it has no {CARD_NAME}. `edopipe train` "
            "reads only the shards written by `edopipe export`; pass that folder (e.g. "
            "<store>/export/<version-id>)."
        )
    card = read_card(dataset_dir, check=True)
    verify_once(card)
    return card


VERIFIED_DIR = "verified"
"""Folder of the cache (:func:`cache_dir`) holding one marker per verified export."""


def verify_once(card: DatasetCard) -> None:
    """Rehash the shards of an export against its card, once per machine.

    The marker is keyed by the card's digest and by each shard's size and modification time,
    so a shard that is rewritten (or a card that changes) is verified again; a flipped byte is
    found before anything trains on it. Without a writable cache every training verifies.
    """
    state = [
        [rel, entry.size, (card.path / rel).stat().st_mtime_ns]
        for rel, entry in sorted(card.files.items())
    ]
    key = hashlib.sha256(json.dumps([str(card.data.get("digest")), state]).encode()).hexdigest()[
        :32
    ]
    marker = cache_dir() / VERIFIED_DIR / key
    if marker.is_file():
        return
    read_card(card.path, check=True, sha256=True)  # CorruptFileError naming every changed shard
    with contextlib.suppress(OSError):
        marker.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(marker, f"{card.path.resolve()}\n".encode(), overwrite=True)


def _split_rows(card: DatasetCard, split: str, env: str | None) -> int:
    counts = card.splits[split].get("counts", {})
    if env is None:
        return int(counts.get("datapoints", 0))
    return int(counts.get("by_environment", {}).get(env, 0))


def _check_env(card: DatasetCard, env: str | None) -> None:
    envs = list(card.data.get("params", {}).get("interaction_envs", []))
    if env is not None and env not in envs:
        from edopipe.errors import did_you_mean

        hint = did_you_mean(env, envs)
        raise UsageError(
            f"{card.path} has no {env!r} datapoints: its interaction environments are "
            f"{', '.join(envs) or 'none'}.{hint} Choose one of them"
            + ("." if hint else f", or re-export with {env!r} among interaction_envs.")
        )


def _resolve_T(card: DatasetCard, variant: Variant, T: int | None) -> int:
    length = int(card.data["shapes"]["exploration"]["graphs"]["shape"][0])
    if T is None:
        return 1 if variant is Variant.EDO1 else min(DEFAULT_T, length)
    if not isinstance(T, int) or isinstance(T, bool) or T < 1:
        raise UsageError(f"T must be a positive integer, not {T!r}.")
    if length < T:
        raise UsageError(
            f"T = {T} is longer than the {length} exploratory observations recorded in "
            f"{card.path} (its explore_length); use T <= {length}, or re-export with a longer "
            "explore_length."
        )
    return 1 if variant is Variant.EDO1 else T


def _resolve_T_draw(
    card: DatasetCard, variant: Variant, T: int, sampling: TSampling | str, T_max: int | None
) -> tuple[TSampling, int | None]:
    """(T_sampling, T_max) of a run: EDO1 and models without observations keep a fixed T; a
    uniform draw goes up to T_max, by default every recorded observation."""
    mode = parse_t_sampling(sampling)
    if mode is TSampling.FIXED:
        return mode, T_max  # a T_max given with a fixed T is refused by TrainConfig
    if variant is Variant.EDO1 or not variant.uses_observations:
        return TSampling.FIXED, None
    length = int(card.data["shapes"]["exploration"]["graphs"]["shape"][0])
    if T_max is None:
        return mode, length
    if not isinstance(T_max, int) or isinstance(T_max, bool) or not T <= T_max <= length:
        raise UsageError(
            f"T_max must be an integer from T = {T} to the {length} exploratory observations "
            f"recorded in {card.path}, not {T_max!r}."
        )
    return mode, T_max


def _init_ref(init_from: Path, run_dir: Path) -> tuple[dict[str, Any], Checkpoint, str]:
    init_from = Path(init_from)
    card = read_run_card(init_from)
    ck = load_checkpoint(init_from / BEST_CHECKPOINT)
    ref = {
        "run_id": card["run_id"],
        "name": init_from.name,
        "variant": ck.config.variant.value,
        "env": ck.config.env,
        "inverse": ck.config.inverse,
        "dataset_version": ck.dataset_version,
    }
    rel = os.path.relpath(init_from.resolve(), run_dir.resolve())
    return ref, ck, rel


def apply_init(model: nn.Module, config: TrainConfig, ck: Checkpoint, init_from: Path) -> str:
    """Load the init run's weights: the whole forward model, or f_φ only for inverse models."""
    src = ck.config
    if not config.inverse and not src.inverse:
        if src.variant is not config.variant:
            raise UsageError(
                f"{init_from} is a {src.variant.value} run; a {config.variant.value} model "
                f"cannot start from it. Train a {src.variant.value} model, or start from a "
                f"{config.variant.value} run."
            )
        if src.model != config.model:
            raise UsageError(
                f"{init_from} was trained with model sizes {src.model.to_dict()}, which do not "
                f"fit this dataset ({config.model.to_dict()}); use a run on a matching export."
            )
        model.load_state_dict(dict(ck.model), strict=True)
        return "all"
    if not config.variant.uses_observations:
        raise UsageError(
            f"A {config.variant.value} model has no adaptation module f_φ to load from "
            f"{init_from}; drop init_from, or use edo, edo1 or os."
        )
    if not src.variant.uses_observations:
        raise UsageError(
            f"{init_from} is a {src.variant.value} run and has no adaptation module f_φ to "
            "load; start from an edo, edo1 or os run."
        )
    if src.variant is not config.variant:
        raise UsageError(
            f"{init_from} is a {src.variant.value} run; its f_φ belongs to that variant. Train "
            f"the {config.variant.value} model from a {config.variant.value} run."
        )
    prefix = "adaptation."
    state = {k[len(prefix) :]: v for k, v in ck.model.items() if k.startswith(prefix)}
    adaptation = getattr(model, "adaptation", None)
    if adaptation is None:
        raise UsageError(f"The {config.variant.value} model has no adaptation module to load.")
    try:
        adaptation.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise UsageError(
            f"The f_φ of {init_from} does not fit this dataset's model sizes "
            f"({str(err).splitlines()[0]}); use a run on a matching export."
        ) from err
    return "adaptation"


def _config_diff(a: TrainConfig, b: TrainConfig) -> list[str]:
    da, db = a.to_dict(), b.to_dict()
    return [f"{k}: {da[k]!r} -> {db[k]!r}" for k in sorted(da) if k != "epochs" and da[k] != db[k]]


@dataclass(frozen=True)
class Plan:
    """Everything checked before a single tensor is loaded."""

    dataset_dir: Path
    out_dir: Path
    card: DatasetCard
    config: TrainConfig
    selection: str  # the split the best checkpoint is chosen on ("train" without a val split)
    length: int  # recorded exploratory observations
    indices: list[int] | None  # the T observations used, None when the model reads none
    train_indices: list[int] | None  # those the train split holds: all L when T is drawn
    param_names: list[str]
    device: torch.device
    T_requested: int | None
    init_dir: Path | None
    init_ck: Checkpoint | None
    init_rel: str | None
    checkpoint_every: int = 1
    ground_truth: Coverage | None = None  # the samples used, for models that need properties

    @property
    def has_val(self) -> bool:
        return self.selection != "train"


_FREEZE_NEEDS_INIT = (
    "freeze_adaptation keeps a pretrained f_φ fixed; give the run to take it from with init_from."
)


def _choose_selection(card: DatasetCard, env: str | None, val_split: str | None) -> str:
    where = card.path
    if val_split is None:
        has = "val" in card.splits and _split_rows(card, "val", env) > 0
        return "val" if has else "train"
    if val_split not in card.splits:
        raise InputError(
            f"{where} has no {val_split!r} split to select the best checkpoint on (it has "
            f"{', '.join(card.splits)}); pass one of those, or leave val_split out to use "
            "'val' when there is one and the train loss otherwise."
        )
    if _split_rows(card, val_split, env) == 0:
        raise InputError(
            f"The {val_split!r} split of {where} has no {env or 'interaction'} datapoints to "
            "validate on; pick another split."
        )
    return val_split


def _check_variant(
    var: Variant, inverse: bool, freeze: bool, init_from: Path | None, resume: bool
) -> None:
    if inverse and var is Variant.OF:
        raise UsageError("OF is the oracle forward model; for an inverse model use oi.")
    if not inverse and var is Variant.OI:
        raise UsageError("OI is the oracle inverse model; pass inverse=True, or use of.")
    if freeze and init_from is None and not resume:  # a resumed run may name it in last.pt
        raise UsageError(_FREEZE_NEEDS_INIT)
    if freeze and not var.uses_observations:
        raise UsageError(f"A {var.value} model has no adaptation module f_φ to freeze.")


def plan_run(
    dataset_dir: Path,
    out_dir: Path,
    *,
    variant: Variant | str,
    env: str | None,
    T: int | None,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    schedule: str,
    warmup_epochs: int | None,
    seed: int,
    device: str | torch.device,
    inverse: bool,
    init_from: Path | None,
    freeze_adaptation: bool,
    os_weight: float,
    val_split: str | None,
    resume: bool,
    explore_sampling: ObservationRule | str = EXPLORE_SAMPLING,
    T_sampling: TSampling | str = DEFAULT_T_SAMPLING,
    T_max: int | None = None,
    explore_scale: str = DEFAULT_EXPLORE_SCALE,
    explore_forces: bool = DEFAULT_EXPLORE_FORCES,
) -> Plan:
    """Check every argument of :func:`edopipe.train.train` against the export; the Plan."""
    var = parse_variant(variant)
    check_schedule(schedule)
    _check_variant(var, inverse, freeze_adaptation, init_from, resume)
    card = _checked_export(dataset_dir, env)
    selection = _choose_selection(card, env, val_split)
    t_used = _resolve_T(card, var, T)
    length = int(card.data["shapes"]["exploration"]["graphs"]["shape"][0])
    t_sampling, t_max = _resolve_T_draw(card, var, t_used, T_sampling, T_max)
    param_names = list(model_param_names(card))
    model_cfg = _model_config(card, var, param_names, explore_scale, explore_forces)
    init_ref = init_ck = init_rel = None
    if init_from is not None:
        init_ref, init_ck, init_rel = _init_ref(Path(init_from), out_dir)
    config = TrainConfig(
        variant=var,
        env=env,
        T=t_used,
        epochs=epochs,
        batch_size=batch_size,
        lr=float(lr),
        weight_decay=float(weight_decay),
        schedule=schedule,
        warmup_epochs=default_warmup(schedule, epochs) if warmup_epochs is None else warmup_epochs,
        seed=int(seed),
        inverse=bool(inverse),
        freeze_adaptation=bool(freeze_adaptation),
        os_weight=float(os_weight),
        explore_sampling=parse_rule(explore_sampling),
        T_sampling=t_sampling,
        T_max=t_max,
        init_from=init_ref,
        model=model_cfg,
    )
    gt = None
    if config.uses_params:
        gt = require(dataset_dir, card, display_name(var), env, ["train", selection])
    return Plan(
        dataset_dir=dataset_dir,
        out_dir=out_dir,
        card=card,
        config=config,
        selection=selection,
        length=length,
        indices=_indices(config, length, drawn=False),
        train_indices=_indices(config, length, drawn=config.drawn_T is not None),
        param_names=param_names,
        device=resolve_device(device),
        T_requested=T,
        init_dir=None if init_from is None else Path(init_from),
        init_ck=init_ck,
        init_rel=init_rel,
        ground_truth=gt,
    )


def _checked_export(dataset_dir: Path, env: str | None) -> DatasetCard:
    """The export's card, once it has the environment and a train split with datapoints."""
    card = open_export(dataset_dir)
    _check_env(card, env)
    if "train" not in card.splits:
        raise InputError(
            f"{dataset_dir} has no 'train' split (it has {', '.join(card.splits) or 'none'}); "
            "re-export from a split file with a train split."
        )
    if _split_rows(card, "train", env) == 0:
        raise InputError(
            f"The train split of {dataset_dir} has no {env or 'interaction'} datapoints; "
            "choose another env or re-export with it."
        )
    return card


def _model_config(
    card: DatasetCard,
    var: Variant,
    param_names: list[str],
    explore_scale: str,
    explore_forces: bool,
) -> ModelConfig:
    """The model's sizes, from the export's grid, wrench and parameters, and f_φ's inputs."""
    scale = choice(
        explore_scale, [s.value for s in ObservationScale], "explore_scale", error=UsageError
    )
    if not isinstance(explore_forces, bool):
        raise UsageError(f"explore_forces must be true or false, not {explore_forces!r}.")
    return ModelConfig(
        explore_scale=ObservationScale(scale),
        explore_forces=explore_forces,
        variant=var,
        rows=int(card.graph["rows"]),
        cols=int(card.graph["cols"]),
        force_dim=int(card.data["shapes"]["exploration"]["forces"]["shape"][1]),
        param_dim=max(len(param_names), 1),
    )


def _indices(config: TrainConfig, length: int, *, drawn: bool) -> list[int] | None:
    """The exploratory observations a run reads: None when its model reads none, all of them
    when each training batch draws its own T, else T of them by the run's rule."""
    if not config.variant.uses_observations:
        return None
    if drawn:
        return list(range(length))
    return exploration_indices(length, config.T, config.explore_sampling)


def resume_point(plan: Plan, resume: bool) -> tuple[Plan, Checkpoint | None]:
    """Refuse to overwrite a run; on resume, check the last checkpoint fits this call."""
    out_dir = plan.out_dir
    last = out_dir / LAST_CHECKPOINT
    if not resume:
        if any((out_dir / n).exists() for n in (RUN_CARD_NAME, LAST_CHECKPOINT)):
            raise OutputExistsError(
                f"{out_dir} already holds a training run; resume it (`edopipe train --resume`, "
                "or resume=True from Python), or choose another output folder."
            )
        return plan, None
    if not last.is_file():
        raise UsageError(
            f"{out_dir} has no {LAST_CHECKPOINT} to resume from; train without resume."
        )
    start = load_checkpoint(last)
    version = plan.card.version_id
    if start.dataset_version != version:
        raise UsageError(
            f"The run in {out_dir} started on dataset version {start.dataset_version}, but "
            f"{plan.dataset_dir} is version {version}; resume it on its own export, or start a "
            "new run in another folder."
        )
    config = plan.config
    if config.init_from is None and start.config.init_from is not None:
        # The weights come from last.pt; the init run is only recorded, so it need not be given.
        config = replace(config, init_from=start.config.init_from)
        plan = replace(plan, config=config, init_rel=start.info.get("init_rel"))
    if config.freeze_adaptation and config.init_from is None:
        raise UsageError(_FREEZE_NEEDS_INIT)
    if has_horizon(start.config.schedule) and config.epochs != start.config.epochs:
        raise UsageError(
            f"The run in {out_dir} follows the {start.config.schedule} lr schedule over "
            f"{start.config.epochs} epochs; resume it with epochs={start.config.epochs}, or "
            "start a new run for another length."
        )
    diff = _config_diff(start.config, config)
    if diff:
        raise UsageError(
            f"The run in {out_dir} was started with another config ({'; '.join(diff)}); resume "
            "it with the same settings (only epochs may change), or start a new run."
        )
    if config.epochs < start.epoch:
        raise UsageError(
            f"The run in {out_dir} has already trained {start.epoch} epochs; ask for at least "
            f"that many to resume it (epochs={config.epochs})."
        )
    return plan, start
