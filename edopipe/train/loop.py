"""``train()``: plan, load, run the epochs, write the checkpoints, the loss curve and the run card.

The epoch loop (:func:`run_epochs`) writes ``metrics.jsonl`` (one line per epoch, no timings),
``train.log`` (the wall-clock timings) and, every ``checkpoint_every`` epochs, best.pt then
last.pt; with ``progress`` a rich bar on stderr shows each epoch (with the run's folder name).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from edopipe import __version__
from edopipe.datasets.torchdata import load_split
from edopipe.errors import CorruptFileError, EdopipeError, UsageError
from edopipe.io.atomic import write_bytes_atomic
from edopipe.io.jsonio import dump_json, jsonable
from edopipe.model import Variant, count_parameters
from edopipe.runtime.bars import bar
from edopipe.store.ids import version_id
from edopipe.train.config import TRAIN_CODE_VERSION, TrainConfig, display_name
from edopipe.train.curves import LOSS_CURVE_NAME, write_loss_curve
from edopipe.train.device import DeviceData, param_statistics, prepare_data
from edopipe.train.groundtruth import Coverage, restrict
from edopipe.train.lineage import dataset_lineage
from edopipe.train.params import (
    ObservationRule,
    TSampling,
    hyperparameters,
    train_default,
)
from edopipe.train.plan import Plan, apply_init, plan_run, resume_point
from edopipe.train.runs import (
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    LOG_NAME,
    METRICS_NAME,
    RUN_CARD_NAME,
    RUN_SCHEMA,
    RUN_SCHEMA_VERSION,
    Checkpoint,
    save_checkpoint,
)
from edopipe.train.schedule import describe
from edopipe.train.trainer import Trainer, build_model, deterministic

__all__ = ["TrainResult", "loss_curve_title", "train"]


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` wrote and measured."""

    run_dir: Path
    run_id: str
    config: TrainConfig
    dataset_version: str
    best_epoch: int
    best_loss: float
    selection_split: str  # "val", or "train" when the export has no (non-empty) val split
    final_train_loss: float
    final_val_loss: float | None
    epochs_run: int  # epochs trained by this call (fewer than config.epochs after a resume)
    resumed_from: int | None
    device: str
    best_checkpoint: Path
    last_checkpoint: Path
    metrics: Path
    run_card: Path
    ground_truth: Coverage | None = None  # the samples used, for models that need properties


def _read_metrics(path: Path, upto: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            break  # a line cut short by a crash: it and anything after are redone
        if int(row.get("epoch", 0)) <= upto:
            rows.append(row)
    return rows


def _metric_line(row: Mapping[str, Any]) -> str:
    return json.dumps(jsonable(row), sort_keys=True, allow_nan=False) + "\n"


def _progress_bar(enabled: bool) -> Any:
    """The epoch bar of :func:`train` on stderr (a disabled one draws nothing)."""
    return bar("train", "{task.fields[loss]}", enabled=enabled)


def _load_data(plan: Plan) -> dict[str, DeviceData]:
    cfg = plan.config
    pnorm = param_statistics(plan.card) if cfg.uses_params else None
    out: dict[str, DeviceData] = {}
    for name in dict.fromkeys(["train", plan.selection]):
        st = load_split(plan.dataset_dir, name, cfg.env, normalised=True)
        if plan.ground_truth is not None:
            st = restrict(st)  # only the samples with every physical property
        idx = plan.train_indices if name == "train" else plan.indices
        out[name] = prepare_data(st, indices=idx, params_norm=pnorm, device=plan.device)
    return out


def _new_model(
    plan: Plan, start: Checkpoint | None, train: DeviceData
) -> tuple[nn.Module, str | None]:
    cfg = plan.config
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = build_model(cfg)
    adaptation = getattr(model, "adaptation", None)
    if adaptation is not None and train.obs_graphs is not None:
        # per-node statistics from the train split (a loaded checkpoint brings its own)
        adaptation.set_node_statistics(train.obs_graphs.cpu())
    loaded: str | None = None
    if start is not None:
        model.load_state_dict(dict(start.model), strict=True)
        loaded = start.info.get("init_loaded")
    elif plan.init_ck is not None and plan.init_dir is not None:
        loaded = apply_init(model, cfg, plan.init_ck, plan.init_dir)
    if cfg.freeze_adaptation:
        adaptation = getattr(model, "adaptation", None)
        if adaptation is None:
            raise UsageError(f"A {cfg.variant.value} model has no adaptation module to freeze.")
        for p in adaptation.parameters():
            p.requires_grad_(False)
    return model, loaded


@dataclass
class _Outcome:
    best_loss: float = math.inf
    best_epoch: int = 0
    train_loss: float = math.nan
    val_loss: float = math.nan
    first: int = 1
    deterministic: bool = False
    aux: bool = False
    steps: int = 0  # optimiser steps per epoch


def run_epochs(
    plan: Plan,
    model: nn.Module,
    data: Mapping[str, DeviceData],
    start: Checkpoint | None,
    info: Mapping[str, Any],
    progress: bool,
    on_epoch: Callable[[int, tuple[str, ...]], None] | None = None,
) -> _Outcome:
    cfg, out_dir = plan.config, plan.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics_path = out_dir / METRICS_NAME
    res = _Outcome()
    with deterministic(plan.device) as is_deterministic:
        res.deterministic = is_deterministic
        val = data[plan.selection] if plan.has_val else None
        trainer = Trainer(model, cfg, data["train"], val, plan.device)
        res.aux, res.steps = trainer.aux, trainer.steps
        history = [] if start is None else _resume(trainer, start, metrics_path, res, cfg.schedule)
        # Drop lines of epochs after the checkpoint (a crash between the two writes).
        body = "".join(_metric_line(r) for r in history).encode()
        write_bytes_atomic(metrics_path, body, overwrite=True)
        best_state: dict[str, Tensor] | None = None
        prog = _progress_bar(progress)
        from rich.markup import escape

        what = f"{display_name(cfg.variant)}{' inverse' if cfg.inverse else ''} {cfg.env or 'all'}"
        label = escape(f"{out_dir.name}: {what}")  # the run's folder and what it trains
        task = prog.add_task(label, total=cfg.epochs, completed=res.first - 1, loss="")
        with prog, open(out_dir / LOG_NAME, "a") as log, open(metrics_path, "a") as mlog:
            log.write(_start_line(plan, data["train"].n, res.first if start else None))
            if plan.ground_truth is not None:
                log.write(plan.ground_truth.line() + "\n")
                if progress and plan.ground_truth.partial:
                    prog.console.print(plan.ground_truth.line(), markup=False, highlight=False)
            for epoch in range(res.first, cfg.epochs + 1):
                t0 = time.perf_counter()
                parts = [trainer.train_epoch(epoch)]
                if val is not None:
                    parts.append(trainer.evaluate(val))
                values = torch.cat(parts).tolist()  # the one host sync of the epoch
                res.train_loss = values[0]
                res.val_loss = values[2] if val is not None else math.nan
                if not math.isfinite(res.train_loss):
                    raise EdopipeError(
                        f"Training in {out_dir} diverged at epoch {epoch} (train loss "
                        f"{res.train_loss}); lower lr (now {cfg.lr}) and start a new run."
                    )
                score = res.val_loss if val is not None else res.train_loss
                improved = score < res.best_loss
                if improved:
                    res.best_loss, res.best_epoch = score, epoch
                    best_state = trainer.model_state()
                mlog.write(_metric_line(_epoch_row(epoch, values, res, val is not None, trainer)))
                mlog.flush()
                saved: tuple[str, ...] = ()
                if epoch % plan.checkpoint_every == 0 or epoch == cfg.epochs:
                    # best.pt first: last.pt never names a best epoch that is not on disk
                    if best_state is not None:
                        _save(plan, res, info, "best", res.best_epoch, best_state)
                        best_state = None
                        saved = (BEST_CHECKPOINT,)
                    state, opt, sched = (
                        trainer.model_state(),
                        trainer.opt_state(),
                        trainer.sched_state(),
                    )
                    _save(plan, res, info, "last", epoch, state, opt, sched)
                    saved = (*saved, LAST_CHECKPOINT)
                shown = f"loss {res.train_loss:.4g}" + (
                    f" val {res.val_loss:.4g}" if val is not None else ""
                )
                log.write(
                    f"epoch {epoch} {shown} best {res.best_epoch} "
                    f"({time.perf_counter() - t0:.3f} s)\n"
                )
                prog.update(task, advance=1, loss=escape(shown))
                if on_epoch is not None:
                    log.flush()
                    on_epoch(epoch, saved)
    return res


def _resume(
    trainer: Trainer, start: Checkpoint, metrics_path: Path, res: _Outcome, schedule: str
) -> list[dict[str, Any]]:
    """Load the optimiser and lr-schedule state of ``start`` into the trainer and its epoch,
    best loss and last losses into ``res``; the metrics lines up to its epoch."""
    if start.optimizer is not None:
        trainer.optimizer.load_state_dict(dict(start.optimizer))
    if trainer.scheduler is not None:
        if start.scheduler is None:
            raise CorruptFileError(
                f"{start.path} has no state of the {schedule} lr schedule to resume "
                "from; start a new run."
            )
        trainer.scheduler.load_state_dict(dict(start.scheduler))
    res.first, res.best_loss, res.best_epoch = start.epoch + 1, start.best_loss, start.best_epoch
    history = _read_metrics(metrics_path, start.epoch)
    if history:
        res.train_loss = float(history[-1]["train_loss"])
        v = history[-1].get("val_loss")
        res.val_loss = math.nan if v is None else float(v)
    return history


def _start_line(plan: Plan, n_train: int, resumed_at: int | None) -> str:
    """The first line train.log gets from a start or a resume."""
    cfg = plan.config
    return (
        f"{'resume at epoch ' + str(resumed_at) if resumed_at is not None else 'start'}: "
        f"{cfg.variant.value}{' inverse' if cfg.inverse else ''} env={cfg.env} "
        f"T={cfg.T} epochs={cfg.epochs} schedule={cfg.schedule} warmup="
        f"{cfg.warmup_epochs} device={plan.device} train="
        f"{n_train} datapoints, selection on {plan.selection}\n"
    )


def _epoch_row(
    epoch: int, values: list[float], res: _Outcome, has_val: bool, trainer: Trainer
) -> dict[str, Any]:
    """The metrics.jsonl record of one epoch."""
    row: dict[str, Any] = {
        "epoch": epoch,
        "train_loss": res.train_loss,
        "val_loss": res.val_loss if has_val else None,
        "best": res.best_epoch == epoch,
    }
    if trainer.aux:
        row["train_aux"] = values[1]
        if has_val:
            row["val_aux"] = values[3]
    return row


def _save(
    plan: Plan,
    res: _Outcome,
    info: Mapping[str, Any],
    kind: str,
    epoch: int,
    state: Mapping[str, Tensor],
    opt: Mapping[str, Any] | None = None,
    sched: Mapping[str, Any] | None = None,
) -> None:
    """Write best.pt or last.pt of the run."""
    save_checkpoint(
        plan.out_dir / (BEST_CHECKPOINT if kind == "best" else LAST_CHECKPOINT),
        kind=kind,
        dataset_version=plan.card.version_id,
        config=plan.config,
        epoch=epoch,
        best_epoch=res.best_epoch,
        best_loss=res.best_loss,
        model=state,
        optimizer=opt,
        info=info,
        scheduler=sched,
    )


def _write_run_card(
    plan: Plan, model: nn.Module, res: _Outcome, loaded: str | None
) -> tuple[str, Path]:
    cfg, card = plan.config, plan.card
    init = cfg.init_from
    run_id = version_id(
        "train",
        {"dataset": card.version_id, "init_from": init["run_id"] if init else ""},
        cfg.to_dict(),
        TRAIN_CODE_VERSION,
    )
    has_val = plan.has_val
    obj: dict[str, Any] = {
        "schema": RUN_SCHEMA,
        "schema_version": RUN_SCHEMA_VERSION,
        "run_id": run_id,
        "code_version": TRAIN_CODE_VERSION,
        "edopipe_version": __version__,
        "label": display_name(cfg.variant) + (" (inverse)" if cfg.inverse else ""),
        "config": cfg.to_dict(),
        "model": {
            "class": type(model).__name__,
            "parameters": count_parameters(model),
            "trainable": count_parameters(model, trainable_only=True),
        },
        "exploration": _exploration(plan),
        "dataset": _dataset(plan),
        "ground_truth": _ground_truth(plan),
        "init_from": init,
        "init_from_path": plan.init_rel,
        "init_loaded": loaded,
        "selection": _selection(plan),
        "loss": (
            "MSE(action)"
            if cfg.inverse
            else "MSE(δG)" + (f" + {cfg.os_weight} * MSE(params)" if res.aux else "")
        ),
        "metrics": {
            "file": METRICS_NAME,
            "best_epoch": res.best_epoch,
            "best_loss": res.best_loss,
            "epochs": cfg.epochs,
            "final_train_loss": res.train_loss,
            "final_val_loss": res.val_loss if has_val else None,
        },
        "schedule": describe(cfg.schedule, cfg.warmup_epochs, cfg.epochs, res.steps, cfg.lr),
        "checkpoints": {"best": BEST_CHECKPOINT, "last": LAST_CHECKPOINT},
        "loss_curve": LOSS_CURVE_NAME,
        "device": plan.device.type,
        "deterministic": res.deterministic,
        "normalisation": "train-split statistics of the dataset card: positions, δG, forces, "
        "per-environment action, and the physical parameters for OS, OF and OI",
    }
    path = plan.out_dir / RUN_CARD_NAME
    write_bytes_atomic(path, dump_json(obj), overwrite=True)
    return run_id, path


def _exploration(plan: Plan) -> dict[str, Any]:
    """The run card's account of which exploratory observations the run reads."""
    cfg = plan.config
    return {
        "recorded": plan.length,
        "T": cfg.T,
        "T_requested": plan.T_requested,
        "sampling": cfg.explore_sampling.value,
        "indices": plan.indices,
        "T_sampling": cfg.T_sampling.value,
        "T_max": cfg.T_max,
        "note": f"T observations by the {cfg.explore_sampling.value} rule "
        "(edopipe.train.ObservationRule); with T_sampling = uniform each training batch "
        "draws T on 1 .. T_max and validation reads T; EDO1 uses T = 1; NC and OF read none",
    }


def _dataset(plan: Plan) -> dict[str, Any]:
    """The run card's account of the export it trained on."""
    card = plan.card
    return {
        "version_id": card.version_id,
        "name": plan.dataset_dir.name,
        "path": os.path.relpath(plan.dataset_dir.resolve(), plan.out_dir.resolve()),
        "param_names": plan.param_names,
        "splits": {k: dict(v.get("counts", {})) for k, v in card.splits.items()},
        "lineage": dataset_lineage(card),
    }


def _ground_truth(plan: Plan) -> dict[str, Any]:
    """Which physical properties the run read, and on how many samples."""
    if plan.ground_truth is not None:
        return plan.ground_truth.to_dict()
    name = display_name(plan.config.variant)
    return {"needed": False, "note": f"{name} reads no physical properties: it uses every sample"}


def _selection(plan: Plan) -> dict[str, Any]:
    """How the best checkpoint was chosen."""
    inverse = plan.config.inverse
    return {
        "split": plan.selection,
        "metric": "MSE of the normalised action" if inverse else "MSE of normalised δG",
        "note": (
            f"best checkpoint chosen on the {plan.selection!r} split loss"
            if plan.has_val
            else "the export has no (non-empty) val split: the best checkpoint is chosen "
            "on the running train loss of each epoch"
        ),
    }


def loss_curve_title(
    run_name: str,
    variant: Variant | str,
    inverse: bool,
    env: str | None,
    batch_size: int,
    schedule: str,
) -> str:
    """The title of a run's loss curve: train draws it, the train stage redraws it untimed."""
    model = display_name(variant) + (" inverse" if inverse else "")
    return f"{run_name}: {model} {env or 'all'}, batch {batch_size}, {schedule} lr"


def train(
    dataset_dir: Path,
    out_dir: Path,
    *,
    variant: Variant | str = "edo",
    env: str | None = "bandage",
    T: int | None = train_default("T"),
    epochs: int,
    batch_size: int = train_default("batch_size"),
    lr: float = train_default("lr"),
    weight_decay: float = train_default("weight_decay"),
    schedule: str = train_default("schedule"),
    warmup_epochs: int | None = train_default("warmup_epochs"),
    seed: int = train_default("seed"),
    device: str | torch.device = "auto",
    resume: bool = False,
    inverse: bool = train_default("inverse"),
    init_from: Path | None = None,
    freeze_adaptation: bool = False,
    os_weight: float = train_default("os_weight"),
    val_split: str | None = None,
    checkpoint_every: int = 1,
    progress: bool = True,
    explore_sampling: ObservationRule | str = train_default("explore_sampling"),
    T_sampling: TSampling | str = train_default("T_sampling"),
    T_max: int | None = train_default("T_max"),
    explore_scale: str = train_default("explore_scale"),
    explore_forces: bool = train_default("explore_forces"),
    on_epoch: Callable[[int, tuple[str, ...]], None] | None = None,
) -> TrainResult:
    """Train one model on an export's train split into ``out_dir``; return its metrics.

    The hyperparameters and their defaults are those of :class:`edopipe.train.params.
    TrainParams` (``epochs`` has no default here: a script says how long it trains).

    ``env`` picks the interaction environment (None: all of the export's). ``T`` (default 5,
    the paper's tables) is the number of exploratory observations; EDO1 always uses 1.
    ``explore_sampling`` picks which of the recorded observations are read
    (:class:`~edopipe.train.params.ObservationRule`); ``T_sampling = "uniform"`` draws a new T
    on 1 .. ``T_max`` (default: every recorded observation) for each training batch, while
    validation and evaluation stay at ``T``. ``explore_scale`` (global or per-node) and
    ``explore_forces`` are f_φ's inputs (:class:`~edopipe.model.config.ModelConfig`).
    ``init_from`` is a finished run whose weights start this one: the whole forward model for a
    forward run of the same variant (Bandage2Lifting: fine-tune g on another ``env``), only f_φ
    for an inverse model; ``freeze_adaptation`` then keeps f_φ fixed. ``val_split`` (default:
    "val" when the export has a non-empty one, else the train loss) selects the best checkpoint.
    ``checkpoint_every`` epochs (and after the last) best.pt and last.pt are written.
    ``schedule`` (constant, cosine or onecycle) shapes the lr after a linear warm-up of
    ``warmup_epochs`` (None: 0, 5 % or 30 % of the epochs, :mod:`edopipe.train.schedule`).
    ``on_epoch(epoch, saved)`` is called after each epoch's lines are in metrics.jsonl and
    train.log, with the checkpoint files it wrote (best.pt, last.pt; none between
    checkpoints): the train stage sends them to its driver from there.
    """
    hyper = hyperparameters(locals())  # the keywords of TrainParams, as given
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise UsageError(f"checkpoint_every must be a positive integer, not {checkpoint_every!r}.")
    plan = plan_run(
        Path(dataset_dir),
        Path(out_dir),
        variant=variant,
        env=env,
        device=device,
        init_from=init_from,
        freeze_adaptation=freeze_adaptation,
        val_split=val_split,
        resume=resume,
        **hyper,
    )
    plan = replace(plan, checkpoint_every=checkpoint_every)
    plan, start = resume_point(plan, resume)
    data = _load_data(plan)
    model, loaded = _new_model(plan, start, data["train"])
    info = {"init_rel": plan.init_rel, "init_loaded": loaded}
    res = run_epochs(plan, model, data, start, info, progress, on_epoch)
    return _finish(plan, model, res, loaded, start)


def _finish(
    plan: Plan, model: nn.Module, res: _Outcome, loaded: str | None, start: Checkpoint | None
) -> TrainResult:
    """After the last epoch: the loss curve, the run card (written last) and the result."""
    cfg = plan.config
    write_loss_curve(
        plan.out_dir,
        best_epoch=res.best_epoch,
        selection=plan.selection,
        metric="MSE of the normalised action" if cfg.inverse else "MSE of normalised δG",
        title=loss_curve_title(
            plan.out_dir.name, cfg.variant, cfg.inverse, cfg.env, cfg.batch_size, cfg.schedule
        ),
    )
    run_id, card_path = _write_run_card(plan, model, res, loaded)
    out = plan.out_dir
    return TrainResult(
        run_dir=out,
        run_id=run_id,
        config=plan.config,
        dataset_version=plan.card.version_id,
        best_epoch=res.best_epoch,
        best_loss=res.best_loss,
        selection_split=plan.selection,
        final_train_loss=res.train_loss,
        final_val_loss=res.val_loss if plan.has_val else None,
        epochs_run=max(0, plan.config.epochs - res.first + 1),
        resumed_from=start.epoch if start is not None else None,
        device=str(plan.device),
        best_checkpoint=out / BEST_CHECKPOINT,
        last_checkpoint=out / LAST_CHECKPOINT,
        metrics=out / METRICS_NAME,
        run_card=card_path,
        ground_truth=plan.ground_truth,
    )
