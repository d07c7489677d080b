"""Learning-rate schedules (edopipe.train.schedule) in training runs, and each run's loss curve."""

from __future__ import annotations

import itertools
import json
import struct
from pathlib import Path

import pytest
import torch

from edopipe.cli.app import main
from edopipe.datasets.torchdata import load_split
from edopipe.errors import UsageError
from edopipe.model import Variant
from edopipe.train.config import TrainConfig
from edopipe.train.curves import LOSS_CURVE_NAME, epoch_seconds, plot_loss_curve
from edopipe.train.device import prepare_data
from edopipe.train.lineage import run_lineage
from edopipe.train.loop import train
from edopipe.train.runs import (
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    METRICS_NAME,
    load_checkpoint,
    load_run,
    read_run_card,
)
from edopipe.train.schedule import (
    COSINE_FLOOR,
    ONECYCLE_DIV,
    ONECYCLE_FINAL_DIV,
    default_warmup,
    make_scheduler,
)
from edopipe.train.trainer import Trainer, adam
from tests.datasets.fixtures import make_export, write_samples

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LR = 1e-3
KW = {"variant": "edo", "env": "bandage", "T": 4, "progress": False}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 cloths on a 4 x 4 grid, 8 levels, bandage: 64 train datapoints (read-only)."""
    root = tmp_path_factory.mktemp("sched")
    write_samples(root / "episodes", 10, envs=("pull", "bandage"), rows=4, cols=4, levels=8)
    out = make_export(root, 10, rows=4, cols=4, explore_length=8, interaction_envs=["bandage"])
    return out


def _lrs(name: str, warmup: int, epochs: int, steps: int) -> tuple[list[float], list[float]]:
    """(lr, Adam beta1) of every optimiser step, and the lr after the last one at the end."""
    opt = adam([torch.nn.Parameter(torch.zeros(2))], lr=LR, weight_decay=0.0)
    sched = make_scheduler(opt, name, warmup_epochs=warmup, epochs=epochs, steps=steps)
    assert sched is not None
    lrs, betas = [], []
    for _ in range(epochs * steps):
        lrs.append(opt.param_groups[0]["lr"])
        betas.append(opt.param_groups[0]["betas"][0])
        opt.step()
        sched.step()
    lrs.append(opt.param_groups[0]["lr"])
    return lrs, betas


def _state(path: Path) -> dict[str, torch.Tensor]:
    return dict(load_checkpoint(path).model)


def _same_weights(a: Path, b: Path) -> bool:
    x, y = _state(a), _state(b)
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


# --------------------------------------------------------------------------------------------
# lr trajectories


def test_constant_warmup_rises_linearly_then_holds() -> None:
    lrs, _ = _lrs("constant", warmup=2, epochs=5, steps=3)  # W = 6 warm-up steps of 15
    assert lrs[:7] == pytest.approx([LR * (s + 1) / 7 for s in range(7)], rel=1e-9)
    assert lrs[6:] == pytest.approx([LR] * 10, rel=1e-12)
    opt = adam([torch.nn.Parameter(torch.zeros(2))], lr=LR, weight_decay=0.0)
    assert make_scheduler(opt, "constant", warmup_epochs=0, epochs=5, steps=3) is None


def test_cosine_warms_up_then_decays_to_its_floor() -> None:
    lrs, _ = _lrs("cosine", warmup=2, epochs=10, steps=4)  # W = 8, S = 40
    rise = lrs[:9]
    assert rise == pytest.approx([LR * (s + 1) / 9 for s in range(9)], rel=1e-9)
    decay = lrs[8:]
    assert max(lrs) == pytest.approx(LR) and lrs.index(max(lrs)) == 8
    assert all(a > b for a, b in itertools.pairwise(decay))  # strictly decreasing
    assert decay[-1] == pytest.approx(COSINE_FLOOR * LR, rel=1e-6)  # the floor after step S
    half = decay[len(decay) // 2]  # the middle of the cosine: halfway between lr and floor
    assert half == pytest.approx((LR + COSINE_FLOOR * LR) / 2, rel=1e-6)
    no_warm, _ = _lrs("cosine", warmup=0, epochs=10, steps=4)
    assert no_warm[0] == LR and no_warm[-1] == pytest.approx(COSINE_FLOOR * LR, rel=1e-6)


def test_onecycle_rises_linearly_to_a_peak_at_lr_then_anneals() -> None:
    # W = 12 warm-up steps: OneCycleLR reaches lr at the last of them, step W - 1
    lrs, betas = _lrs("onecycle", warmup=3, epochs=10, steps=4)
    start = LR / ONECYCLE_DIV
    peak = lrs.index(max(lrs))
    assert peak == 11 and lrs[peak] == pytest.approx(LR)
    assert lrs[0] == pytest.approx(start)
    assert lrs[:12] == pytest.approx([start + (LR - start) * s / 11 for s in range(12)])
    assert all(a > b for a, b in itertools.pairwise(lrs[11:-1]))
    assert lrs[-2] == pytest.approx(start / ONECYCLE_FINAL_DIV, rel=1e-6)  # the last step's lr
    # Adam's beta1 cycles against the lr: high, low at the peak, high again
    assert betas[0] == pytest.approx(0.95) and betas[11] == pytest.approx(0.85)
    assert betas[-1] == pytest.approx(0.95, abs=1e-3)


def test_default_warmup_is_none_for_constant_and_a_share_of_the_epochs() -> None:
    assert default_warmup("constant", 5000) == 0
    assert default_warmup("cosine", 5000) == 250
    assert default_warmup("onecycle", 100) == 30
    assert default_warmup("cosine", 4) == 0


def test_bad_schedule_names_and_warmups_are_usage_errors(tiny: Path, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"Unknown lr schedule 'warm'; use one of constant, co"):
        train(tiny, tmp_path / "r", epochs=2, schedule="warm", **KW)  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="Unknown lr schedule 'Cosine'"):
        TrainConfig(variant=Variant.EDO, env=None, T=1, epochs=2, schedule="Cosine")
    with pytest.raises(UsageError, match="leaves no epoch for the cosine schedule"):
        train(tiny, tmp_path / "r", epochs=2, schedule="cosine", warmup_epochs=2, **KW)  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="warmup_epochs must be a non-negative integer"):
        train(tiny, tmp_path / "r", epochs=2, warmup_epochs=-1, **KW)  # type: ignore[arg-type]
    assert not (tmp_path / "r").exists()


def test_the_cli_takes_a_schedule_and_refuses_an_unknown_one(
    tiny: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["train", str(tiny), "--observations", "4", "--epochs", "2"]
    assert main([*base, "--out", str(tmp_path / "bad"), "--schedule", "linear"]) == 2
    err = capsys.readouterr().err
    assert "the lr schedule 'linear' is not one of constant, cosine, onecycle" in err
    assert main([*base, "--out", str(tmp_path / "bad2"), "--schedule", "cosin"]) == 2
    assert "did you mean 'cosine'" in capsys.readouterr().err.lower()
    out = tmp_path / "ok"
    assert main([*base, "--out", str(out), "--schedule", "onecycle", "--warmup-epochs", "1"]) == 0
    card = read_run_card(out)
    assert (card["config"]["schedule"], card["config"]["warmup_epochs"]) == ("onecycle", 1)


def test_a_pipeline_train_stage_takes_a_schedule(tiny: Path, tmp_path: Path) -> None:
    from edopipe.pipeline.stages.train import train_stage

    inputs = sorted(q for q in tiny.rglob("*") if q.is_file())
    params = {"variants": ["EDO"], "envs": ["bandage"], "epochs": 3, "T": 4}
    train_stage(inputs, tmp_path, {**params, "schedule": "cosine", "warmup_epochs": 1})
    card = read_run_card(tmp_path / "edo-bandage")
    assert (card["schedule"]["name"], card["schedule"]["warmup_epochs"]) == ("cosine", 1)
    assert (tmp_path / "edo-bandage" / LOSS_CURVE_NAME).is_file()


# --------------------------------------------------------------------------------------------
# Training runs


def test_the_constant_schedule_is_the_training_without_one(tiny: Path, tmp_path: Path) -> None:
    plain = train(tiny, tmp_path / "plain", epochs=3, **KW)  # type: ignore[arg-type]
    named = train(
        tiny,
        tmp_path / "named",
        epochs=3,
        schedule="constant",
        warmup_epochs=0,
        **KW,  # type: ignore[arg-type]
    )
    assert plain.config.schedule == "constant" and plain.config.warmup_epochs == 0
    for name in (BEST_CHECKPOINT, LAST_CHECKPOINT):
        assert _same_weights(tmp_path / "plain" / name, tmp_path / "named" / name), name
    assert (tmp_path / "plain" / METRICS_NAME).read_bytes() == (
        tmp_path / "named" / METRICS_NAME
    ).read_bytes()
    assert plain.run_id == named.run_id
    # no scheduler at all: the optimiser's lr is never touched, as before schedules existed
    ck = load_checkpoint(tmp_path / "plain" / LAST_CHECKPOINT)
    assert ck.scheduler is None and ck.optimizer is not None
    assert ck.optimizer["param_groups"][0]["lr"] == LR
    # a warm-up changes the run (and its id)
    warm = train(tiny, tmp_path / "warm", epochs=3, warmup_epochs=1, **KW)  # type: ignore[arg-type]
    assert warm.run_id != plain.run_id
    assert not _same_weights(tmp_path / "plain" / LAST_CHECKPOINT, warm.last_checkpoint)


def test_the_schedule_is_recorded_in_card_checkpoint_and_lineage(
    tiny: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cos"
    res = train(tiny, out, epochs=4, schedule="cosine", warmup_epochs=1, **KW)  # type: ignore[arg-type]
    card = read_run_card(out)
    assert card["config"]["schedule"] == "cosine" and card["config"]["warmup_epochs"] == 1
    s = card["schedule"]
    assert (s["name"], s["warmup_epochs"], s["steps_per_epoch"]) == ("cosine", 1, 8)
    assert (s["warmup_steps"], s["total_steps"]) == (8, 32)
    assert s["final_lr"] == pytest.approx(COSINE_FLOOR * LR)
    assert card["loss_curve"] == LOSS_CURVE_NAME
    assert load_checkpoint(out / BEST_CHECKPOINT).config.schedule == "cosine"
    last = load_checkpoint(out / LAST_CHECKPOINT)
    assert last.scheduler is not None and last.optimizer is not None
    # the run ended on the cosine's floor
    assert last.optimizer["param_groups"][0]["lr"] == pytest.approx(COSINE_FLOOR * LR, rel=1e-6)
    step = run_lineage(out).steps[-1]
    assert step.stage == "train" and step.version_id == res.run_id
    assert step.params["schedule"] == "cosine" and step.params["warmup_epochs"] == 1
    # the default warm-up of a schedule is resolved and recorded as a number
    auto = train(tiny, tmp_path / "auto", epochs=10, schedule="onecycle", **KW)  # type: ignore[arg-type]
    assert auto.config.warmup_epochs == 3
    assert read_run_card(tmp_path / "auto")["schedule"]["warmup_epochs"] == 3
    assert "schedule=onecycle warmup=3" in (tmp_path / "auto" / "train.log").read_text()


class _Killed(Exception):
    pass


@pytest.mark.parametrize(("schedule", "warmup"), [("cosine", 1), ("onecycle", 2), ("constant", 2)])
def test_an_interrupted_scheduled_run_resumes_to_the_uninterrupted_weights(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, schedule: str, warmup: int
) -> None:
    kw = {**KW, "schedule": schedule, "warmup_epochs": warmup, "epochs": 5}
    full = train(tiny, tmp_path / "full", **kw)  # type: ignore[arg-type]
    epoch = Trainer.train_epoch

    def killed_in_epoch_4(self: Trainer, e: int) -> torch.Tensor:
        if e == 4:
            raise _Killed  # as a crash or Ctrl-C after the checkpoint of epoch 3
        return epoch(self, e)

    with monkeypatch.context() as m:
        m.setattr(Trainer, "train_epoch", killed_in_epoch_4)
        with pytest.raises(_Killed):
            train(tiny, tmp_path / "part", **kw)  # type: ignore[arg-type]
    part = tmp_path / "part"
    assert load_checkpoint(part / LAST_CHECKPOINT).epoch == 3
    res = train(tiny, part, resume=True, **kw)  # type: ignore[arg-type]
    assert res.resumed_from == 3 and res.epochs_run == 2
    for name in (LAST_CHECKPOINT, BEST_CHECKPOINT):
        assert _same_weights(tmp_path / "full" / name, part / name), name
    assert (tmp_path / "full" / METRICS_NAME).read_bytes() == (part / METRICS_NAME).read_bytes()
    a = load_checkpoint(tmp_path / "full" / LAST_CHECKPOINT)
    b = load_checkpoint(part / LAST_CHECKPOINT)
    assert a.scheduler == b.scheduler and a.scheduler is not None
    assert a.optimizer is not None and b.optimizer is not None
    assert a.optimizer["param_groups"] == b.optimizer["param_groups"]
    assert res.run_id == full.run_id and res.best_epoch == full.best_epoch
    if schedule != "constant":  # its lr spans the run: the run cannot grow on resume
        with pytest.raises(UsageError, match=f"follows the {schedule} lr schedule over 5 epochs"):
            train(tiny, part, resume=True, **{**kw, "epochs": 7})  # type: ignore[arg-type]


@pytest.mark.parametrize("schedule", ["cosine", "onecycle"])
def test_a_scheduled_epoch_asks_the_device_for_nothing(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, schedule: str
) -> None:
    from tests.train.test_train import _SYNCS

    out = tmp_path / "r"
    train(tiny, out, epochs=3, schedule=schedule, warmup_epochs=1, **KW)  # type: ignore[arg-type]
    run = load_run(out)
    st = load_split(tiny, "train", "bandage", normalised=True)
    every = list(range(run.card["exploration"]["recorded"]))  # T is drawn per batch from all
    d = prepare_data(st, indices=every, params_norm=None, device=torch.device("cpu"))
    t = Trainer(run.model, run.config, d, d, torch.device("cpu"))
    assert t.scheduler is not None
    before = t.optimizer.param_groups[0]["lr"]

    def refuse(*_: object, **__: object) -> object:
        raise AssertionError("a host sync inside a scheduled epoch")

    with monkeypatch.context() as m:
        for name in _SYNCS:
            m.setattr(torch.Tensor, name, refuse)
        t.train_epoch(1)
    assert t.optimizer.param_groups[0]["lr"] != before  # the schedule moved the lr


# --------------------------------------------------------------------------------------------
# Loss curves


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def test_every_run_writes_its_loss_curve(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    train(tiny, out, epochs=6, schedule="cosine", warmup_epochs=1, **KW)  # type: ignore[arg-type]
    png = out / LOSS_CURVE_NAME
    assert png.is_file() and png.stat().st_size > 20_000  # two panels of lines, text, legend
    w, h = _png_size(png)
    assert w > 2 * h > 600
    rows = [json.loads(x) for x in (out / METRICS_NAME).read_text().splitlines()]
    assert all("time" not in k and "wall" not in k for r in rows for k in r)  # metrics: no time
    seconds = epoch_seconds(out / "train.log")
    assert sorted(seconds) == [1, 2, 3, 4, 5, 6] and all(s >= 0 for s in seconds.values())
    # without a val split (best on the train loss) or timings the curve still draws
    rows = [{"epoch": r["epoch"], "train_loss": r["train_loss"], "val_loss": None} for r in rows]
    png_bytes = plot_loss_curve(rows, {}, best_epoch=2, selection="train")
    assert png_bytes[:4] == b"\x89PNG" and len(png_bytes) > 20_000


def test_epoch_seconds_keep_the_last_timing_of_a_redone_epoch(tmp_path: Path) -> None:
    log = tmp_path / "train.log"
    log.write_text(
        "start: EDO env=bandage\n"
        "epoch 1 loss 1 val 1 best 1 (0.500 s)\n"
        "epoch 2 loss 1 val 1 best 1 (0.250 s)\n"
        "resume at epoch 2: EDO env=bandage\n"
        "epoch 2 loss 1 val 1 best 2 (0.125 s)\n"
    )
    assert epoch_seconds(log) == {1: 0.5, 2: 0.125}
    assert epoch_seconds(tmp_path / "missing.log") == {}
