"""`edopipe train`: train EDO-Net, its baselines or an inverse model from exported shards.

The trainer reads only an export (``dataset.json`` plus Arrow shards, through
:mod:`edopipe.data`), keeps every datapoint of the train and val splits resident on the device,
and runs the paper's recipe (Section V-B): Adam, lr 1e-3, weight decay 1e-5, batch 8, data
normalised with the train statistics of the card, MSE on the normalised displacement δG
(plus, for OS, ``os_weight`` times the MSE of the predicted against the normalised ground-truth
parameters; for inverse models the MSE of the normalised action).

Ground truth is optional (:mod:`edopipe.groundtruth`): NC, EDO-Net and EDO1 read no physical
properties. OF, OI and a forward OS train, validate and are tested on the samples that have every
property of the card's ``param_names``; the run says how many (train.log, the progress bar's
console and ``ground_truth`` in run.json), and is refused on an export that records none.

Exploratory observations: each datapoint uses the pull sequence of its own sample. Of the L
recorded observations, T are taken **evenly spaced and ending at the last one** (indices
``ceil((k + 1) L / T) - 1``, k = 0..T-1, see :func:`exploration_indices`): T = L is the whole
sequence, T = 1 the fully pulled state. (Taking the *first* T would give EDO1 only the cloth at
rest before the pull, which carries no information about its elasticity.) EDO1 always uses T = 1.

A run folder holds::

    best.pt         the checkpoint with the lowest validation loss (train loss without a val split)
    last.pt         the latest epoch, with the optimizer state, for ``resume=True``
    metrics.jsonl   one JSON line per epoch: epoch, train_loss, val_loss, best (no timings)
    train.log       human-readable progress with wall-clock timings (the only place they go)
    loss_curve.png  train and val loss against epoch and wall time (:mod:`edopipe.curves`)
    run.json        the run card, written last: config, dataset version and lineage, metrics

The learning rate follows ``schedule`` (constant, cosine or onecycle with a linear warm-up,
:mod:`edopipe.schedule`), stepped after every optimiser step; the last checkpoint carries the
scheduler's state, so a resumed run continues it.

Checkpoints are ``torch.save`` files of plain data and tensors only, read back with
``torch.load(weights_only=True)``, so a checkpoint from elsewhere cannot run code. Each embeds
the dataset version id and the full config as JSON. On the CPU a run is deterministic: seeded
initialisation, one seeded permutation per epoch (a function of seed and epoch only) and
``torch.use_deterministic_algorithms(True)``, so a resumed run ends with exactly the weights of
an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from edopipe import __version__
from edopipe.curves import LOSS_CURVE_NAME, write_loss_curve
from edopipe.data import SplitTensors, load_split, model_param_names
from edopipe.datasets.export import DatasetCard, read_card
from edopipe.datasets.versioning import (
    CARD_NAME,
    Lineage,
    LineageStep,
    Origin,
    dump_json,
    jsonable,
    lineage,
    read_json,
    version_id,
)
from edopipe.errors import (
    ConfigError,
    CorruptFileError,
    EdopipeError,
    InputError,
    OutputExistsError,
    SchemaVersionError,
    UsageError,
)
from edopipe.groundtruth import Coverage, needs_ground_truth, require, restrict
from edopipe.io.atomic import atomic_output, write_bytes_atomic
from edopipe.model import EdoNet, InverseModel, ModelConfig, Variant, count_parameters
from edopipe.runtime import tune_allocator
from edopipe.schedule import (
    DEFAULT_SCHEDULE,
    check_schedule,
    check_warmup,
    default_warmup,
    describe,
    has_horizon,
    make_scheduler,
    steps_per_epoch,
)

__all__ = [
    "BEST_CHECKPOINT",
    "LAST_CHECKPOINT",
    "METRICS_NAME",
    "RUN_CARD_NAME",
    "Checkpoint",
    "DeviceData",
    "LoadedRun",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "build_model",
    "display_name",
    "exploration_indices",
    "load_checkpoint",
    "load_run",
    "param_statistics",
    "prepare_data",
    "read_run_card",
    "resolve_device",
    "run_lineage",
    "save_checkpoint",
    "train",
]

TRAIN_CODE_VERSION = "1"
RUN_SCHEMA = "edopipe.run"
RUN_SCHEMA_VERSION = "1.2"  # 1.1: ground_truth; 1.2: schedule, loss_curve
CHECKPOINT_FORMAT = "edopipe.checkpoint"
CHECKPOINT_VERSION = "1.1"  # 1.1: scheduler (last.pt of a scheduled run)
RUN_CARD_NAME = "run.json"
METRICS_NAME = "metrics.jsonl"
LOG_NAME = "train.log"
BEST_CHECKPOINT = "best.pt"
LAST_CHECKPOINT = "last.pt"
DEFAULT_T = 5  # the paper's tables use T = 5
EXPLORE_SAMPLING = "even-end"
EVAL_CHUNK = 2048
_DISPLAY = {Variant.EDO: "EDO-Net"}


def display_name(variant: Variant | str) -> str:
    """The paper's name of a variant: EDO -> EDO-Net, the others as they are."""
    v = variant if isinstance(variant, Variant) else Variant(str(variant))
    return _DISPLAY.get(v, v.value)


def exploration_indices(length: int, T: int) -> list[int]:
    """Indices of T of ``length`` observations, evenly spaced and ending at the last one."""
    if not 1 <= T <= length:
        raise UsageError(f"T must be between 1 and the recorded {length} observations, not {T}.")
    return [((k + 1) * length + T - 1) // T - 1 for k in range(T)]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` -> CUDA when present, else the CPU; otherwise the named device, checked."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise UsageError(f"Unknown device {device!r}; use auto, cpu or cuda[:N].") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"Device {device!r} was asked for, but CUDA is not available here.")
    return dev


def _parse_variant(variant: Variant | str) -> Variant:
    if isinstance(variant, Variant):
        return variant
    try:
        return Variant(str(variant).upper())
    except ValueError:
        names = ", ".join(v.value.lower() for v in Variant)
        raise UsageError(f"Unknown model variant {variant!r}; use one of {names}.") from None


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (stored as JSON in checkpoints and run.json)."""

    variant: Variant
    env: str | None
    T: int
    epochs: int
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-5
    schedule: str = DEFAULT_SCHEDULE  # constant | cosine | onecycle (edopipe.schedule)
    warmup_epochs: int = 0
    seed: int = 0
    inverse: bool = False
    freeze_adaptation: bool = False
    os_weight: float = 1.0
    normalised: bool = True
    explore_sampling: str = EXPLORE_SAMPLING
    init_from: Mapping[str, Any] | None = None  # run_id, name, variant, env, dataset_version
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        checks = (
            ("epochs", self.epochs, 1),
            ("batch_size", self.batch_size, 1),
            ("T", self.T, 1),
        )
        for name, value, low in checks:
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise UsageError(f"{name} must be an integer of at least {low}, not {value!r}.")
        if not math.isfinite(self.lr) or self.lr <= 0:
            raise UsageError(f"lr must be a finite positive number, not {self.lr!r}.")
        if not math.isfinite(self.weight_decay) or self.weight_decay < 0:
            raise UsageError(
                f"weight_decay must be finite and non-negative, not {self.weight_decay!r}."
            )
        if not math.isfinite(self.os_weight) or self.os_weight < 0:
            raise UsageError(f"os_weight must be finite and non-negative, not {self.os_weight!r}.")
        check_warmup(check_schedule(self.schedule), self.warmup_epochs, self.epochs)
        if self.model.variant is not self.variant:
            raise UsageError(
                f"The model config is switched to {self.model.variant.value}, but the run to "
                f"{self.variant.value}; they must agree."
            )

    @property
    def uses_observations(self) -> bool:
        """Whether the model reads the exploratory observations."""
        return self.variant.uses_observations

    @property
    def uses_params(self) -> bool:
        """Whether the model or its loss reads the ground-truth parameters."""
        return needs_ground_truth(self.variant, self.inverse)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        out["variant"] = self.variant.value
        out["model"] = self.model.to_dict()
        out["init_from"] = None if self.init_from is None else dict(self.init_from)
        return jsonable(out)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; raise ConfigError on unknown or malformed keys."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"Unknown training config keys: {', '.join(unknown)}.")
        kw = dict(data)
        try:
            kw["variant"] = Variant(kw["variant"])
            kw["model"] = ModelConfig.from_dict(kw.get("model", {}))
            return cls(**kw)
        except (KeyError, ValueError, TypeError, UsageError) as err:
            raise ConfigError(f"Malformed training config ({err}).") from err


# --------------------------------------------------------------------------------------------
# Device-resident data


class DeviceData(NamedTuple):
    """One split as the trainer holds it on the device (normalised)."""

    g0: Tensor  # (N, V, 3)
    gt: Tensor  # (N, V, 3)
    delta: Tensor  # (N, V, 3)
    action: Tensor  # (N, 1)
    sample: Tensor  # (N,) into the per-sample rows below
    obs_graphs: Tensor | None  # (S, T, V, 3)
    obs_forces: Tensor | None  # (S, T, F)
    params: Tensor | None  # (S, P) normalised ground truth
    n: int


def prepare_data(
    split: SplitTensors,
    *,
    indices: list[int] | None,
    params_norm: tuple[Tensor, Tensor] | None,
    device: torch.device,
) -> DeviceData:
    """Move a (normalised) split to ``device``, keeping only the chosen observations."""
    obs_g = obs_f = params = None
    if indices is not None:
        idx = torch.tensor(indices, dtype=torch.long)
        obs_g = split.explore_graphs.index_select(1, idx).to(device).contiguous()
        obs_f = split.explore_forces.index_select(1, idx).to(device).contiguous()
    if params_norm is not None:
        mean, std = params_norm
        params = ((split.params.to(torch.float32) - mean) / std).to(device)
    return DeviceData(
        g0=split.g0.to(device).contiguous(),
        gt=split.gt.to(device).contiguous(),
        delta=split.delta.to(device).contiguous(),
        action=split.action.to(device).reshape(-1, 1).contiguous(),
        sample=split.sample.to(device),
        obs_graphs=obs_g,
        obs_forces=obs_f,
        params=params,
        n=int(split.g0.shape[0]),
    )


def param_statistics(card: DatasetCard) -> tuple[Tensor, Tensor]:
    """Train-split (mean, std) of the physical parameters the models use (those that vary over
    the train split, :func:`edopipe.data.model_param_names`), from the card."""
    st = card.statistics.get("params", {})
    names = [str(k) for k in card.data.get("param_names", [])]
    keep = [names.index(k) for k in model_param_names(card)]
    mean = [0.0 if st["mean"][j] is None else float(st["mean"][j]) for j in keep]
    std = [1.0 if not st["std"][j] else float(st["std"][j]) for j in keep]
    return torch.tensor(mean, dtype=torch.float32), torch.tensor(std, dtype=torch.float32)


# --------------------------------------------------------------------------------------------
# The model and the training step


def build_model(config: TrainConfig) -> EdoNet | InverseModel:
    """A freshly initialised model of the config's variant (forward or inverse)."""
    return InverseModel(config.model) if config.inverse else EdoNet(config.model)


def _forward(
    model: nn.Module, inverse: bool, d: DeviceData, idx: Tensor
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """(prediction, target, params prediction, params target) of the rows ``idx``."""
    s = d.sample.index_select(0, idx)
    og = d.obs_graphs.index_select(0, s) if d.obs_graphs is not None else None
    of = d.obs_forces.index_select(0, s) if d.obs_forces is not None else None
    pt = d.params.index_select(0, s) if d.params is not None else None
    g0 = d.g0.index_select(0, idx)
    action = d.action.index_select(0, idx)
    if inverse:
        gt = d.gt.index_select(0, idx)
        inv = model(g0, gt, obs_graphs=og, obs_forces=of, params=pt)
        return inv.action, action, None, None
    out = model(g0, action, obs_graphs=og, obs_forces=of, params=pt)
    return out.delta, d.delta.index_select(0, idx), out.params_pred, pt


@contextlib.contextmanager
def _deterministic(device: torch.device) -> Iterator[bool]:
    """Deterministic algorithms on the CPU (and on CUDA when cuBLAS is configured for it)."""
    before = torch.are_deterministic_algorithms_enabled()
    warn = torch.is_deterministic_algorithms_warn_only_enabled()
    want = device.type == "cpu" or bool(os.environ.get("CUBLAS_WORKSPACE_CONFIG"))
    if want:
        torch.use_deterministic_algorithms(True)
    try:
        yield want
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn)


def _epoch_seed(seed: int, epoch: int) -> int:
    return (int(seed) * 1_000_003 + int(epoch)) % (2**63 - 1)


def adam(params: list[nn.Parameter], *, lr: float, weight_decay: float) -> torch.optim.Adam:
    """The paper's Adam, fused into one kernel where torch has it (CPU and CUDA), else foreach."""
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):  # a device or build without fused Adam
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, foreach=True)


class Trainer:
    """Model, optimizer and device-resident splits; one call per epoch, no per-step host sync."""

    def __init__(
        self,
        model: nn.Module,
        config: TrainConfig,
        train: DeviceData,
        val: DeviceData | None,
        device: torch.device,
    ) -> None:
        self.model = model.to(device)
        self.config = config
        self.train_data = train
        self.val_data = val
        self.device = device
        self.aux = config.variant is Variant.OS and not config.inverse and config.os_weight > 0
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = adam(trainable, lr=config.lr, weight_decay=config.weight_decay)
        self.steps = steps_per_epoch(train.n, config.batch_size)
        self.scheduler = make_scheduler(  # None for a constant lr without warm-up
            self.optimizer,
            config.schedule,
            warmup_epochs=config.warmup_epochs,
            epochs=config.epochs,
            steps=self.steps,
        )
        if device.type == "cpu":
            tune_allocator()

    def _losses(self, d: DeviceData, idx: Tensor) -> tuple[Tensor, Tensor]:
        pred, target, pp, pt = _forward(self.model, self.config.inverse, d, idx)
        main = F.mse_loss(pred, target)
        if self.aux and pp is not None and pt is not None:
            return main, F.mse_loss(pp, pt)
        return main, torch.zeros((), device=main.device)

    def train_epoch(self, epoch: int) -> Tensor:
        """One pass over the train split in a seeded order; device tensor [main, aux] means."""
        d = self.train_data
        self.model.train()
        gen = torch.Generator().manual_seed(_epoch_seed(self.config.seed, epoch))
        order = torch.randperm(d.n, generator=gen).to(self.device, non_blocking=True)
        sums = torch.zeros(2, device=self.device)
        weight = self.config.os_weight
        for idx in order.split(self.config.batch_size):
            self.optimizer.zero_grad(set_to_none=True)
            main, aux = self._losses(d, idx)
            loss = main + weight * aux if self.aux else main
            loss.backward()
            self.optimizer.step()
            if self.scheduler is not None:
                self.scheduler.step()
            sums += torch.stack([main.detach(), aux.detach()]) * idx.shape[0]
        return sums / max(d.n, 1)

    @torch.no_grad()
    def evaluate(self, d: DeviceData) -> Tensor:
        """Device tensor [main, aux] MSE over a whole split (every element weighted alike)."""
        self.model.eval()
        sums = torch.zeros(2, device=self.device)
        for idx in torch.arange(d.n, device=self.device).split(EVAL_CHUNK):
            main, aux = self._losses(d, idx)
            sums += torch.stack([main, aux]) * idx.shape[0]
        return sums / max(d.n, 1)

    def model_state(self) -> dict[str, Tensor]:
        """A CPU copy of the model's state, for a checkpoint."""
        return {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}

    def opt_state(self) -> dict[str, Any]:
        """A CPU copy of the optimizer's state, for the last checkpoint."""
        return _to_cpu(self.optimizer.state_dict())  # type: ignore[no-any-return]

    def sched_state(self) -> dict[str, Any] | None:
        """A copy of the lr scheduler's state (plain data), None without a scheduler."""
        return None if self.scheduler is None else _to_cpu(self.scheduler.state_dict())


def _to_cpu(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.detach().cpu().clone()
    if isinstance(value, Mapping):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_to_cpu(v) for v in value)
    return value


# --------------------------------------------------------------------------------------------
# Checkpoints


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


# --------------------------------------------------------------------------------------------
# Run cards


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


def _lineage_steps(dataset_dir: Path, card: DatasetCard) -> list[dict[str, Any]]:
    try:
        lin = lineage(dataset_dir)
        steps = list(lin.steps)
    except EdopipeError:
        steps = [
            LineageStep("export", card.version_id, card.data.get("params", {}), (), Origin.CARD)
        ]
    return [
        {
            "stage": s.stage,
            "version_id": s.version_id,
            "params": jsonable(s.params),
            "inputs": len(s.inputs),
            "origin": s.origin.value,
            "note": s.note,
        }
        for s in steps
    ]


def run_lineage(run_dir: Path) -> Lineage:
    """Dataset -> model: the dataset's chain (and an init run's), then this training step."""
    run_dir = Path(run_dir)
    steps: list[LineageStep] = []
    seen: set[tuple[str, str | None]] = set()
    _run_steps(run_dir, steps, seen, depth=0)
    return Lineage(run_dir.name, tuple(steps))


def _run_steps(
    run_dir: Path, steps: list[LineageStep], seen: set[tuple[str, str | None]], depth: int
) -> None:
    card = read_run_card(run_dir)
    init = card["config"].get("init_from")
    if init and depth < 8:
        rel = card.get("init_from_path")
        up = (run_dir / rel) if rel else None
        if up is not None and (up / RUN_CARD_NAME).is_file():
            _run_steps(up, steps, seen, depth + 1)
        elif ("train", init.get("run_id")) not in seen:
            seen.add(("train", init.get("run_id")))
            steps.append(
                LineageStep("train", init.get("run_id"), {}, note="init run not found any more")
            )
    for s in card["dataset"].get("lineage", []):
        key = (str(s["stage"]), s.get("version_id") or json.dumps(s.get("params"), sort_keys=True))
        if key in seen:
            continue
        seen.add(key)
        origin = Origin(s.get("origin", Origin.CARD.value))
        steps.append(
            LineageStep(s["stage"], s.get("version_id"), s["params"], (), origin, s["note"])
        )
    cfg = card["config"]
    params = {
        k: cfg[k]
        for k in ("variant", "env", "T", "epochs", "batch_size", "lr", "weight_decay", "seed")
    }
    params["schedule"] = cfg.get("schedule", DEFAULT_SCHEDULE)  # run cards before 1.2: none
    params["warmup_epochs"] = cfg.get("warmup_epochs", 0)
    params["inverse"] = cfg["inverse"]
    if init:
        params["init_from"] = init.get("run_id")
        params["freeze_adaptation"] = cfg["freeze_adaptation"]
    seen.add(("train", card["run_id"]))
    note = f"best epoch {card['metrics']['best_epoch']} on {card['selection']['split']} loss"
    steps.append(
        LineageStep(
            "train", card["run_id"], params, (card["dataset"]["version_id"],), Origin.CARD, note
        )
    )


# --------------------------------------------------------------------------------------------
# train()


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


def _open_export(dataset_dir: Path) -> DatasetCard:
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir() or not (dataset_dir / CARD_NAME).is_file():
        raise InputError(
            f"{dataset_dir} is not an export folder: it has no {CARD_NAME}. `edopipe train` "
            "reads only the shards written by `edopipe export`; pass that folder (e.g. "
            "<store>/export/<version-id>)."
        )
    card = read_card(dataset_dir, check=True)
    _verify_once(card)
    return card


VERIFIED_DIR = "verified"
"""Folder of the cache (:func:`cache_dir`) holding one marker per verified export."""


def cache_dir() -> Path:
    """edopipe's cache folder on this machine: ``$EDOPIPE_CACHE_DIR``, else the user's cache."""
    given = os.environ.get("EDOPIPE_CACHE_DIR")
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "edopipe"


def _verify_once(card: DatasetCard) -> None:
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


def _apply_init(model: nn.Module, config: TrainConfig, ck: Checkpoint, init_from: Path) -> str:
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


def _progress(enabled: bool) -> Any:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]train[/bold] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[loss]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )


@dataclass(frozen=True)
class _Plan:
    """Everything checked before a single tensor is loaded."""

    dataset_dir: Path
    out_dir: Path
    card: DatasetCard
    config: TrainConfig
    selection: str  # the split the best checkpoint is chosen on ("train" without a val split)
    length: int  # recorded exploratory observations
    indices: list[int] | None  # the T observations used, None when the model reads none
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


def _plan(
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
) -> _Plan:
    var = _parse_variant(variant)
    check_schedule(schedule)
    _check_variant(var, inverse, freeze_adaptation, init_from, resume)
    card = _open_export(dataset_dir)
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
    selection = _choose_selection(card, env, val_split)
    t_used = _resolve_T(card, var, T)
    length = int(card.data["shapes"]["exploration"]["graphs"]["shape"][0])
    param_names = list(model_param_names(card))
    model_cfg = ModelConfig(
        variant=var,
        rows=int(card.graph["rows"]),
        cols=int(card.graph["cols"]),
        force_dim=int(card.data["shapes"]["exploration"]["forces"]["shape"][1]),
        param_dim=max(len(param_names), 1),
    )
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
        init_from=init_ref,
        model=model_cfg,
    )
    gt = None
    if config.uses_params:
        gt = require(dataset_dir, card, display_name(var), env, ["train", selection])
    return _Plan(
        dataset_dir=dataset_dir,
        out_dir=out_dir,
        card=card,
        config=config,
        selection=selection,
        length=length,
        indices=exploration_indices(length, t_used) if var.uses_observations else None,
        param_names=param_names,
        device=resolve_device(device),
        T_requested=T,
        init_dir=None if init_from is None else Path(init_from),
        init_ck=init_ck,
        init_rel=init_rel,
        ground_truth=gt,
    )


def _resume_point(plan: _Plan, resume: bool) -> tuple[_Plan, Checkpoint | None]:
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


def _load_data(plan: _Plan) -> dict[str, DeviceData]:
    cfg = plan.config
    pnorm = param_statistics(plan.card) if cfg.uses_params else None
    out: dict[str, DeviceData] = {}
    for name in dict.fromkeys(["train", plan.selection]):
        st = load_split(plan.dataset_dir, name, cfg.env, normalised=True)
        if plan.ground_truth is not None:
            st = restrict(st)  # only the samples with every physical property
        out[name] = prepare_data(st, indices=plan.indices, params_norm=pnorm, device=plan.device)
    return out


def _new_model(plan: _Plan, start: Checkpoint | None) -> tuple[nn.Module, str | None]:
    cfg = plan.config
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = build_model(cfg)
    loaded: str | None = None
    if start is not None:
        model.load_state_dict(dict(start.model), strict=True)
        loaded = start.info.get("init_loaded")
    elif plan.init_ck is not None and plan.init_dir is not None:
        loaded = _apply_init(model, cfg, plan.init_ck, plan.init_dir)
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


def _loop(
    plan: _Plan,
    model: nn.Module,
    data: Mapping[str, DeviceData],
    start: Checkpoint | None,
    info: Mapping[str, Any],
    progress: bool,
) -> _Outcome:
    cfg, out_dir, version = plan.config, plan.out_dir, plan.card.version_id
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics_path, best_path, last_path = (
        out_dir / METRICS_NAME,
        out_dir / BEST_CHECKPOINT,
        out_dir / LAST_CHECKPOINT,
    )
    res = _Outcome()
    history: list[dict[str, Any]] = []
    with _deterministic(plan.device) as deterministic:
        res.deterministic = deterministic
        val = data[plan.selection] if plan.has_val else None
        trainer = Trainer(model, cfg, data["train"], val, plan.device)
        res.aux, res.steps = trainer.aux, trainer.steps
        if start is not None:
            if start.optimizer is not None:
                trainer.optimizer.load_state_dict(dict(start.optimizer))
            if trainer.scheduler is not None:
                if start.scheduler is None:
                    raise CorruptFileError(
                        f"{start.path} has no state of the {cfg.schedule} lr schedule to resume "
                        "from; start a new run."
                    )
                trainer.scheduler.load_state_dict(dict(start.scheduler))
            res.first, res.best_loss, res.best_epoch = (
                start.epoch + 1,
                start.best_loss,
                start.best_epoch,
            )
            history = _read_metrics(metrics_path, start.epoch)
            if history:
                res.train_loss = float(history[-1]["train_loss"])
                v = history[-1].get("val_loss")
                res.val_loss = math.nan if v is None else float(v)
        # Drop lines of epochs after the checkpoint (a crash between the two writes).
        body = "".join(_metric_line(r) for r in history).encode()
        write_bytes_atomic(metrics_path, body, overwrite=True)

        def checkpoint(
            path: Path,
            kind: str,
            epoch: int,
            state: Mapping[str, Tensor],
            opt: Mapping[str, Any] | None,
            sched: Mapping[str, Any] | None = None,
        ) -> None:
            save_checkpoint(
                path,
                kind=kind,
                dataset_version=version,
                config=cfg,
                epoch=epoch,
                best_epoch=res.best_epoch,
                best_loss=res.best_loss,
                model=state,
                optimizer=opt,
                info=info,
                scheduler=sched,
            )

        every = plan.checkpoint_every
        best_state: dict[str, Tensor] | None = None
        prog = _progress(progress)
        label = f"{display_name(cfg.variant)}{' inverse' if cfg.inverse else ''} {cfg.env or 'all'}"
        task = prog.add_task(label, total=cfg.epochs, completed=res.first - 1, loss="")
        with prog, open(out_dir / LOG_NAME, "a") as log, open(metrics_path, "a") as mlog:
            log.write(
                f"{'resume at epoch ' + str(res.first) if start else 'start'}: "
                f"{cfg.variant.value}{' inverse' if cfg.inverse else ''} env={cfg.env} "
                f"T={cfg.T} epochs={cfg.epochs} schedule={cfg.schedule} warmup="
                f"{cfg.warmup_epochs} device={plan.device} train="
                f"{data['train'].n} datapoints, selection on {plan.selection}\n"
            )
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
                row: dict[str, Any] = {
                    "epoch": epoch,
                    "train_loss": res.train_loss,
                    "val_loss": res.val_loss if val is not None else None,
                    "best": improved,
                }
                if trainer.aux:
                    row["train_aux"] = values[1]
                    if val is not None:
                        row["val_aux"] = values[3]
                mlog.write(_metric_line(row))
                mlog.flush()
                if epoch % every == 0 or epoch == cfg.epochs:
                    # best.pt first: last.pt never names a best epoch that is not on disk
                    if best_state is not None:
                        checkpoint(best_path, "best", res.best_epoch, best_state, None)
                        best_state = None
                    state, opt = trainer.model_state(), trainer.opt_state()
                    checkpoint(last_path, "last", epoch, state, opt, trainer.sched_state())
                shown = f"loss {res.train_loss:.4g}" + (
                    f" val {res.val_loss:.4g}" if val is not None else ""
                )
                log.write(
                    f"epoch {epoch} {shown} best {res.best_epoch} "
                    f"({time.perf_counter() - t0:.3f} s)\n"
                )
                prog.update(task, advance=1, loss=shown)
    return res


def _write_run_card(
    plan: _Plan, model: nn.Module, res: _Outcome, loaded: str | None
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
        "exploration": {
            "recorded": plan.length,
            "T": cfg.T,
            "T_requested": plan.T_requested,
            "sampling": EXPLORE_SAMPLING,
            "indices": plan.indices,
            "note": "T observations evenly spaced over the recorded pull, ending at its last "
            "one; EDO1 uses T = 1; NC and OF read none",
        },
        "dataset": {
            "version_id": card.version_id,
            "name": plan.dataset_dir.name,
            "path": os.path.relpath(plan.dataset_dir.resolve(), plan.out_dir.resolve()),
            "param_names": plan.param_names,
            "splits": {k: dict(v.get("counts", {})) for k, v in card.splits.items()},
            "lineage": _lineage_steps(plan.dataset_dir, card),
        },
        "ground_truth": (
            plan.ground_truth.to_dict()
            if plan.ground_truth is not None
            else {
                "needed": False,
                "note": f"{display_name(cfg.variant)} reads no physical "
                "properties: it uses every sample",
            }
        ),
        "init_from": init,
        "init_from_path": plan.init_rel,
        "init_loaded": loaded,
        "selection": {
            "split": plan.selection,
            "metric": "MSE of the normalised action" if cfg.inverse else "MSE of normalised δG",
            "note": (
                f"best checkpoint chosen on the {plan.selection!r} split loss"
                if has_val
                else "the export has no (non-empty) val split: the best checkpoint is chosen "
                "on the running train loss of each epoch"
            ),
        },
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
    T: int | None = None,
    epochs: int,
    batch_size: int = 8,
    lr: float = 1e-3,
    weight_decay: float = 1e-5,
    schedule: str = DEFAULT_SCHEDULE,
    warmup_epochs: int | None = None,
    seed: int = 0,
    device: str | torch.device = "auto",
    resume: bool = False,
    inverse: bool = False,
    init_from: Path | None = None,
    freeze_adaptation: bool = False,
    os_weight: float = 1.0,
    val_split: str | None = None,
    checkpoint_every: int = 1,
    progress: bool = True,
) -> TrainResult:
    """Train one model on an export's train split into ``out_dir``; return its metrics.

    ``env`` picks the interaction environment (None: all of the export's). ``T`` (default 5,
    the paper's tables) is the number of exploratory observations; EDO1 always uses 1.
    ``init_from`` is a finished run whose weights start this one: the whole forward model for a
    forward run of the same variant (Bandage2Lifting: fine-tune g on another ``env``), only f_φ
    for an inverse model; ``freeze_adaptation`` then keeps f_φ fixed. ``val_split`` (default:
    "val" when the export has a non-empty one, else the train loss) selects the best checkpoint.
    ``checkpoint_every`` epochs (and after the last) best.pt and last.pt are written.
    ``schedule`` (constant, cosine or onecycle) shapes the lr after a linear warm-up of
    ``warmup_epochs`` (None: 0, 5 % or 30 % of the epochs, :mod:`edopipe.schedule`).
    """
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise UsageError(f"checkpoint_every must be a positive integer, not {checkpoint_every!r}.")
    plan = _plan(
        Path(dataset_dir),
        Path(out_dir),
        variant=variant,
        env=env,
        T=T,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        schedule=schedule,
        warmup_epochs=warmup_epochs,
        seed=seed,
        device=device,
        inverse=inverse,
        init_from=init_from,
        freeze_adaptation=freeze_adaptation,
        os_weight=os_weight,
        val_split=val_split,
        resume=resume,
    )
    plan = replace(plan, checkpoint_every=checkpoint_every)
    plan, start = _resume_point(plan, resume)
    data = _load_data(plan)
    model, loaded = _new_model(plan, start)
    info = {"init_rel": plan.init_rel, "init_loaded": loaded}
    res = _loop(plan, model, data, start, info, progress)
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
