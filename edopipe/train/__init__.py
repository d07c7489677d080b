"""`edopipe train`: train EDO-Net, its baselines or an inverse model from exported shards.

The package by concern: :mod:`~edopipe.train.config` (the run's config and variant names),
:mod:`~edopipe.train.device` (splits held on the device), :mod:`~edopipe.train.trainer` (the
model and the training step), :mod:`~edopipe.train.runs` (checkpoints, run cards, loading a
finished run), :mod:`~edopipe.train.lineage` (a run's lineage, from the dataset card),
:mod:`~edopipe.train.plan` (checks before anything loads, resume) and
:mod:`~edopipe.train.loop` (:func:`train` itself). Every public name is importable from
``edopipe.train``, loaded on first use: importing the package loads no torch, so that the
command line and the stage checks can read :mod:`~edopipe.train.params`.

The trainer reads only an export (``dataset.json`` plus Arrow shards, through
:mod:`edopipe.datasets.torchdata`), keeps every datapoint of the train and val splits resident on
the device,
and runs the paper's recipe (Section V-B): Adam, lr 1e-3, weight decay 1e-5, batch 8, data
normalised with the train statistics of the card, MSE on the normalised displacement δG
(plus, for OS, ``os_weight`` times the MSE of the predicted against the normalised ground-truth
parameters; for inverse models the MSE of the normalised action).

Ground truth is optional (:mod:`edopipe.train.groundtruth`): NC, EDO-Net and EDO1 read no physical
properties. OF, OI and a forward OS train, validate and are tested on the samples that have every
property of the card's ``param_names``; the run says how many (train.log, the progress bar's
console and ``ground_truth`` in run.json), and is refused on an export that records none.

Exploratory observations: each datapoint uses the pull sequence of its own sample. Of the L
recorded observations (evenly spaced over the pull), a run reads T by its ``explore_sampling``
rule (:class:`ObservationRule`, :func:`exploration_indices`): the first T (the paper's
O_t, t = 1..T), T evenly spaced and ending at the last one, or T evenly spaced over the whole
pull. EDO1 is the same rule at T = 1. With ``T_sampling = "uniform"`` every training batch draws
its own T on 1 .. ``T_max`` (seeded, :func:`batch_T`), so that f_φ learns to pool any number of
observations; validation, the checkpoint choice and the evaluation read T.

A run folder holds::

    best.pt         the checkpoint with the lowest validation loss (train loss without a val split)
    last.pt         the latest epoch, with the optimizer state, for ``resume=True``
    metrics.jsonl   one JSON line per epoch: epoch, train_loss, val_loss, best (no timings)
    train.log       human-readable progress with wall-clock timings (the only place they go)
    loss_curve.png  train and val loss against epoch and wall time (:mod:`edopipe.train.curves`)
    run.json        the run card, written last: config, dataset version and lineage, metrics

The learning rate follows ``schedule`` (constant, cosine or onecycle with a linear warm-up,
:mod:`edopipe.train.schedule`), stepped after every optimiser step; the last checkpoint carries the
scheduler's state, so a resumed run continues it.

Checkpoints are ``torch.save`` files of plain data and tensors only, read back with
``torch.load(weights_only=True)``, so a checkpoint from elsewhere cannot run code. Each embeds
the dataset version id and the full config as JSON. On the CPU a run is deterministic: seeded
initialisation, one seeded permutation per epoch (a function of seed and epoch only) and
``torch.use_deterministic_algorithms(True)``, so a resumed run ends with exactly the weights of
an uninterrupted one.
"""

from __future__ import annotations

from typing import Any

_MODULE = {
    "BEST_CHECKPOINT": "runs",
    "CHECKPOINT_FORMAT": "runs",
    "CHECKPOINT_VERSION": "runs",
    "Checkpoint": "runs",
    "DEFAULT_T": "params",
    "DEFAULT_T_SAMPLING": "params",
    "DeviceData": "device",
    "EVAL_CHUNK": "config",
    "EXPLORE_SAMPLING": "params",
    "LAST_CHECKPOINT": "runs",
    "LOG_NAME": "runs",
    "LoadedRun": "runs",
    "METRICS_NAME": "runs",
    "ObservationRule": "params",
    "RUN_CARD_NAME": "runs",
    "RUN_SCHEMA": "runs",
    "RUN_SCHEMA_VERSION": "runs",
    "TRAIN_CODE_VERSION": "config",
    "TRAIN_PARAMS": "params",
    "TSampling": "params",
    "TrainConfig": "config",
    "TrainParams": "params",
    "TrainResult": "loop",
    "Trainer": "trainer",
    "VERIFIED_DIR": "plan",
    "adam": "trainer",
    "batch_T": "trainer",
    "build_model": "trainer",
    "cache_dir": "plan",
    "dataset_lineage": "lineage",
    "deterministic": "trainer",
    "display_name": "config",
    "exploration_indices": "params",
    "forward": "trainer",
    "load_checkpoint": "runs",
    "load_run": "runs",
    "loss_curve_title": "loop",
    "param_statistics": "device",
    "parse_rule": "params",
    "parse_t_sampling": "params",
    "parse_variant": "config",
    "prepare_data": "device",
    "read_run_card": "runs",
    "resolve_device": "config",
    "run_lineage": "lineage",
    "save_checkpoint": "runs",
    "train": "loop",
    "train_default": "params",
    "train_help": "params",
}


def __getattr__(name: str) -> Any:
    """A public name, from the module that defines it, imported on first use."""
    module = _MODULE.get(name)
    if module == "config":
        from edopipe.train import config

        return getattr(config, name)
    if module == "device":
        from edopipe.train import device

        return getattr(device, name)
    if module == "lineage":
        from edopipe.train import lineage

        return getattr(lineage, name)
    if module == "loop":
        from edopipe.train import loop

        return getattr(loop, name)
    if module == "params":
        from edopipe.train import params

        return getattr(params, name)
    if module == "plan":
        from edopipe.train import plan

        return getattr(plan, name)
    if module == "runs":
        from edopipe.train import runs

        return getattr(runs, name)
    if module == "trainer":
        from edopipe.train import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = sorted(_MODULE)
