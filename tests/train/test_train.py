"""Tests of edopipe.train on tiny real exports (episodes -> split -> export -> train)."""

from __future__ import annotations

import json
import pickle
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as hst

from edopipe.core.records import EpisodeMeta
from edopipe.core.series import ActionSeries, GraphSeries, WrenchSeries
from edopipe.datasets import export, read_card, split
from edopipe.datasets.torchdata import dataset_version, load_split
from edopipe.errors import CorruptFileError, InputError, OutputExistsError, UsageError
from edopipe.io import episodes
from edopipe.model import ModelConfig, Variant
from edopipe.train.config import TrainConfig
from edopipe.train.device import param_statistics, prepare_data
from edopipe.train.lineage import run_lineage
from edopipe.train.loop import train
from edopipe.train.params import ObservationRule, TSampling, exploration_indices
from edopipe.train.runs import (
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    METRICS_NAME,
    RUN_CARD_NAME,
    load_checkpoint,
    load_run,
    read_run_card,
)
from edopipe.train.trainer import Trainer, batch_T
from tests.datasets.fixtures import KIND, MAX_ACTION, STEP_NS, T0, grid, lineage

ROWS = COLS = 4
LEVELS = 8
PARAMS = [(10.0, 0.01), (46.0, 5.01), (22.0, 2.51), (34.0, 1.01), (16.0, 4.01), (40.0, 3.51)]


def write_clean_episode(
    directory: Path,
    sample_id: str,
    env: str,
    stiffness: float,
    bending: float,
    graph_noise: float = 0.0,
) -> Path:
    """A noise-free processed episode whose response depends on stiffness and bending; with
    ``graph_noise`` [m] its /graph is the truth plus seeded Gaussian noise, measured as a
    sensor would, and the truth is on /graph_mesh."""
    n, v = LEVELS, ROWS * COLS
    t = T0 + np.arange(n, dtype=np.int64) * STEP_NS
    a = np.linspace(0.0, MAX_ACTION[env], n)
    g0 = grid(ROWS, COLS)
    u = g0[:, 0] / g0[:, 0].max()
    w = (g0[:, 1] - g0[:, 1].min()) / np.ptp(g0[:, 1])
    bump = np.sin(np.pi * u)
    frac = (a / MAX_ACTION[env])[:, None]
    soft, bend = 10.0 / stiffness, bending / 5.0
    disp = np.zeros((n, v, 3))
    if env == "lift":
        disp[:, :, 2] = frac * bump * 0.05 * (0.5 + bend)
        disp[:, :, 0] = frac * (u - 0.5) * 0.02 * soft
    elif env == "bandage":
        disp[:, :, 2] = -frac * bump * 0.05 * soft
        disp[:, :, 1] = frac * (w - 0.5) * 0.02 * bend
    else:
        disp[:, :, 0] = frac * (u - 0.5) * 0.05 * soft
        disp[:, :, 2] = -frac * bump * 0.01 * bend
    pos = (g0[None] + disp).astype(np.float32)
    actions = ActionSeries(KIND[env], t, a, np.arange(n), n, MAX_ACTION[env])  # type: ignore[arg-type]
    wrenches = []
    for k, s in enumerate(("a", "b")):
        f = np.zeros((n, 3))
        f[:, 2] = (1.0 if k == 0 else -1.0) * stiffness * a
        f[:, 0] = bending * a
        wrenches.append(WrenchSeries(s, f"ft_{s}", t, f, np.zeros((n, 3))))
    meta = EpisodeMeta(
        sample_id=sample_id,
        source="sim",  # type: ignore[arg-type]
        environment=env,  # type: ignore[arg-type]
        physical={"elastic_stiffness": stiffness, "bending_stiffness": bending},
        seed=0,
        lineage=tuple(lineage(sample_id, env)),
    )
    path = Path(directory) / f"{sample_id}.{env}.mcap"
    with episodes.EpisodeWriter(path, meta, overwrite=True, compression="none") as wr:
        if graph_noise > 0:
            rng = np.random.default_rng(zlib.crc32(f"{sample_id}.{env}".encode()))
            noisy = (pos + rng.normal(0.0, graph_noise, pos.shape)).astype(np.float32)
            wr.add_graphs(GraphSeries(t, noisy, ROWS, COLS))
            wr.add_graphs(GraphSeries(t, pos, ROWS, COLS), episodes.TOPIC_GRAPH_MESH)
        else:
            wr.add_graphs(GraphSeries(t, pos, ROWS, COLS))
        wr.add_actions(actions)
        for series in wrenches:
            wr.add_wrench(series, topic=f"/wrench_paired/{series.sensor_id}")
    return path


def make_clean_export(
    root: Path,
    params: list[tuple[float, float]] = PARAMS,
    *,
    ratios: tuple[float, ...] = (0.7, 0.15, 0.15),
    explore_length: int = LEVELS,
    name: str = "export",
    graph_noise: float = 0.0,
) -> Path:
    """Clean episodes of ``params`` (pull, lift, bandage), split and exported under ``root``."""
    eps = root / "episodes"
    if not eps.exists():
        eps.mkdir(parents=True)
        for i, (k, b) in enumerate(params):
            for env in ("pull", "lift", "bandage"):
                write_clean_episode(eps, f"c{i:02d}", env, k, b, graph_noise)
    split([eps], root / "split.json", ratios=ratios, seed=0, overwrite=True)
    out = root / name
    export(
        [eps],
        root / "split.json",
        out,
        rows=ROWS,
        cols=COLS,
        explore_length=explore_length,
        overwrite=True,
    )
    return out


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny noise-free export: 6 cloths on a 4 x 4 grid, 8 levels, split 4/1/1 (read-only)."""
    return make_clean_export(tmp_path_factory.mktemp("clean"))


@pytest.fixture(scope="module")
def short_run(clean: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-epoch EDO-Net run on bandage (read-only)."""
    out = tmp_path_factory.mktemp("runs") / "edo"
    train(clean, out, variant="edo", env="bandage", T=4, epochs=4, progress=False)
    return out


def _state(path: Path) -> dict[str, torch.Tensor]:
    return dict(load_checkpoint(path).model)


# --------------------------------------------------------------------------------------------


def test_exploration_indices_even_end_are_evenly_spaced_and_end_at_the_last() -> None:
    assert exploration_indices(30, 30, "even-end") == list(range(30))
    assert exploration_indices(30, 5, "even-end") == [5, 11, 17, 23, 29]
    assert exploration_indices(30, 1, "even-end") == [29]
    assert exploration_indices(8, 3, "even-end") == [2, 5, 7]
    with pytest.raises(UsageError, match="between 1 and the recorded 8"):
        exploration_indices(8, 9, "even-end")


def test_exploration_indices_first_are_the_start_of_the_pull() -> None:
    # The paper's O_t, t = 1..T: EDO1 (T = 1) sees the cloth at rest.
    assert exploration_indices(30, 5, ObservationRule.FIRST) == [0, 1, 2, 3, 4]
    assert exploration_indices(30, 1, "first") == [0]
    assert exploration_indices(30, 30, "first") == list(range(30))


def test_exploration_indices_even_span_the_whole_pull() -> None:
    assert exploration_indices(30, 1, "even") == [0]
    assert exploration_indices(30, 2, "even") == [0, 29]
    assert exploration_indices(30, 5, "even") == [0, 7, 15, 22, 29]
    assert exploration_indices(30, 30, "even") == list(range(30))
    with pytest.raises(UsageError, match="explore_sampling 'evn' is not one of first, even-end"):
        exploration_indices(30, 5, "evn")


@given(length=hst.integers(1, 60), data=hst.data())
def test_every_rule_gives_t_distinct_ascending_recorded_indices(length: int, data: Any) -> None:
    T = data.draw(hst.integers(1, length))
    for rule in ObservationRule:
        idx = exploration_indices(length, T, rule)
        assert len(idx) == T and idx == sorted(set(idx))
        assert idx[0] >= 0 and idx[-1] < length
    assert exploration_indices(length, T, "first")[-1] == T - 1
    assert exploration_indices(length, T, "even-end")[-1] == length - 1
    assert exploration_indices(length, T, "even")[0] == 0


def test_batch_T_is_uniform_seeded_and_a_function_of_seed_and_epoch() -> None:
    a = batch_T(0, 1, 6000, range(1, 31))
    assert a == batch_T(0, 1, 6000, range(1, 31))
    assert a != batch_T(0, 2, 6000, range(1, 31)) and a != batch_T(1, 1, 6000, range(1, 31))
    counts = np.bincount(a, minlength=31)[1:]
    assert counts.min() > 0 and set(a) == set(range(1, 31))
    # 200 expected per value: a chi-square over 29 degrees of freedom far below its 0.1 % tail
    chi2 = float(((counts - 200.0) ** 2 / 200.0).sum())
    assert chi2 < 58.3, chi2


def test_T_draw_config_is_checked() -> None:
    cfg = ModelConfig()
    with pytest.raises(UsageError, match="T_max must be an integer of at least T = 5"):
        TrainConfig(Variant.EDO, "lift", 5, 1, T_sampling=TSampling.UNIFORM, T_max=3, model=cfg)
    with pytest.raises(UsageError, match="T_max = 9 is only read when T is drawn per batch"):
        TrainConfig(Variant.EDO, "lift", 5, 1, T_max=9, model=cfg)
    with pytest.raises(UsageError, match="T_sampling 'uniformly' is not one of fixed, uniform"):
        TrainConfig(Variant.EDO, "lift", 5, 1, T_sampling="uniformly", model=cfg)  # type: ignore[arg-type]


def test_a_drawn_T_trains_on_every_T_and_validates_at_T(
    clean: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[int] = []
    real = Trainer._losses

    def spy(self: Trainer, d: Any, idx: torch.Tensor, obs: torch.Tensor | None = None) -> Any:
        assert d.obs_graphs is not None
        seen.append(int(d.obs_graphs.shape[1] if obs is None else obs.numel()))
        return real(self, d, idx, obs)

    monkeypatch.setattr(Trainer, "_losses", spy)
    res = train(
        clean,
        tmp_path / "run",
        variant="edo",
        env="lift",
        T=2,
        epochs=3,
        T_sampling="uniform",
        explore_sampling="first",
        progress=False,
    )
    card = read_run_card(tmp_path / "run")
    assert card["exploration"]["T_sampling"] == "uniform" and card["exploration"]["T_max"] == 8
    assert card["exploration"]["indices"] == [0, 1] and card["exploration"]["sampling"] == "first"
    assert res.config.drawn_T == range(1, 9)
    train_T = [t for t in seen if t != 2]
    assert len(set(seen)) > 3 and all(1 <= t <= 8 for t in seen) and train_T
    # EDO1 keeps its one observation, however T is asked to be drawn
    one = train(
        clean,
        tmp_path / "edo1",
        variant="edo1",
        env="lift",
        epochs=1,
        T_sampling="uniform",
        progress=False,
    )
    assert one.config.T == 1 and one.config.T_sampling is TSampling.FIXED


def test_per_node_statistics_come_from_the_train_split_and_travel_with_f_phi(
    clean: Path, tmp_path: Path
) -> None:
    res = train(
        clean,
        tmp_path / "pn",
        variant="edo",
        env="lift",
        T=2,
        epochs=1,
        explore_sampling="first",
        T_sampling="fixed",
        explore_scale="per-node",
        explore_forces=False,
        progress=False,
    )
    assert res.config.model.explore_forces is False
    model = load_run(tmp_path / "pn").model
    assert model.adaptation is not None and model.adaptation.node_mean is not None
    # over the observations the run reads: the first two of every train cloth
    graphs = load_split(clean, "train", "lift").explore_graphs[:, :2].reshape(-1, 16, 3).double()
    torch.testing.assert_close(model.adaptation.node_mean, graphs.mean(0).float())
    # an inverse run that starts from it keeps those statistics with the frozen f_φ
    inv = train(
        clean,
        tmp_path / "inv",
        variant="edo",
        env="bandage",
        T=2,
        epochs=1,
        inverse=True,
        init_from=tmp_path / "pn",
        freeze_adaptation=True,
        explore_scale="per-node",
        explore_forces=False,
        progress=False,
    )
    moved = load_run(inv.run_dir).model.adaptation
    assert moved is not None
    torch.testing.assert_close(moved.node_mean, model.adaptation.node_mean)
    with pytest.raises(UsageError, match="explore_scale 'per-cloth' is not one of global, per-n"):
        train(clean, tmp_path / "bad", epochs=1, explore_scale="per-cloth", progress=False)


def test_trainer_overfits_a_tiny_dataset(clean: Path, tmp_path: Path) -> None:
    # One environment of four cloths (32 datapoints), two batches of 16 per epoch: the train
    # MSE (of unit-variance targets) must go to about zero. These clean cloths are all alike at
    # rest and differ by their pull: f_φ reads observations over the whole pull, wrenches too.
    res = train(
        clean,
        tmp_path / "run",
        variant="edo",
        env="lift",
        T=4,
        T_sampling="fixed",
        explore_sampling="even",
        explore_forces=True,
        epochs=150,
        batch_size=16,
        lr=2e-3,
        checkpoint_every=50,
        progress=False,
    )
    rows = [json.loads(x) for x in (tmp_path / "run" / METRICS_NAME).read_text().splitlines()]
    assert len(rows) == 150
    assert rows[0]["train_loss"] > 0.3
    assert res.final_train_loss < 1e-2, res.final_train_loss
    assert res.final_train_loss < rows[0]["train_loss"] / 100


def test_best_checkpoint_is_the_lowest_validation_loss(short_run: Path) -> None:
    rows = [json.loads(x) for x in (short_run / METRICS_NAME).read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    val = [r["val_loss"] for r in rows]
    best = int(np.argmin(val)) + 1
    card = read_run_card(short_run)
    assert card["selection"]["split"] == "val"
    assert card["metrics"]["best_epoch"] == best
    assert card["metrics"]["best_loss"] == pytest.approx(min(val))
    assert rows[0]["best"] is True
    ck = load_checkpoint(short_run / BEST_CHECKPOINT)
    assert (ck.kind, ck.epoch, ck.best_epoch) == ("best", best, best)
    last = load_checkpoint(short_run / LAST_CHECKPOINT)
    assert last.epoch == 4 and last.optimizer is not None
    # the best checkpoint's weights give exactly the recorded val loss
    run = load_run(short_run)
    st = load_split(clean_dir(short_run), "val", "bandage", normalised=True)
    d = prepare_data(
        st, indices=exploration_indices(8, 4), params_norm=None, device=torch.device("cpu")
    )
    t = Trainer(run.model, run.config, d, d, torch.device("cpu"))
    assert float(t.evaluate(d)[0]) == pytest.approx(min(val), rel=1e-5)


def clean_dir(run_dir: Path) -> Path:
    """The export a run was trained on, from its run card."""
    return run_dir / read_run_card(run_dir)["dataset"]["path"]


def test_resume_gives_the_weights_of_an_uninterrupted_run(clean: Path, tmp_path: Path) -> None:
    kw = {"variant": "os", "env": "bandage", "T": 3, "progress": False}
    full = train(clean, tmp_path / "full", epochs=5, **kw)  # type: ignore[arg-type]
    train(clean, tmp_path / "part", epochs=2, **kw)  # type: ignore[arg-type]
    res = train(clean, tmp_path / "part", epochs=5, resume=True, **kw)  # type: ignore[arg-type]
    assert res.resumed_from == 2 and res.epochs_run == 3
    for name in (LAST_CHECKPOINT, BEST_CHECKPOINT):
        a, b = _state(tmp_path / "full" / name), _state(tmp_path / "part" / name)
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    assert (tmp_path / "full" / METRICS_NAME).read_bytes() == (
        tmp_path / "part" / METRICS_NAME
    ).read_bytes()
    assert res.best_epoch == full.best_epoch and res.run_id == full.run_id
    rows = [json.loads(x) for x in (tmp_path / "full" / METRICS_NAME).read_text().splitlines()]
    assert "train_aux" in rows[0] and "val_aux" in rows[0]  # OS: the auxiliary loss is logged


def test_resume_drops_metrics_after_the_last_checkpoint(clean: Path, tmp_path: Path) -> None:
    kw = {"variant": "nc", "env": "lift", "progress": False}
    train(clean, tmp_path / "a", epochs=3, **kw)  # type: ignore[arg-type]
    train(clean, tmp_path / "b", epochs=2, **kw)  # type: ignore[arg-type]
    # as if killed after epoch 3's metrics line and in the middle of epoch 4's
    m = tmp_path / "b" / METRICS_NAME
    m.write_text(m.read_text() + '{"epoch": 3, "train_loss": 9.0}\n{"epoch": 4, "tra')
    (tmp_path / "b" / RUN_CARD_NAME).unlink()
    train(clean, tmp_path / "b", epochs=3, resume=True, **kw)  # type: ignore[arg-type]
    assert m.read_bytes() == (tmp_path / "a" / METRICS_NAME).read_bytes()
    assert read_run_card(tmp_path / "b")["metrics"] == read_run_card(tmp_path / "a")["metrics"]


def test_checkpoint_embeds_dataset_version_and_config(short_run: Path, clean: Path) -> None:
    raw = torch.load(short_run / BEST_CHECKPOINT, weights_only=True)
    assert raw["format"] == "edopipe.checkpoint"
    assert raw["dataset_version"] == dataset_version(clean)
    cfg = json.loads(raw["config"])
    assert cfg["variant"] == "EDO" and cfg["T"] == 4 and cfg["env"] == "bandage"
    assert cfg["lr"] == 1e-3 and cfg["weight_decay"] == 1e-5 and cfg["batch_size"] == 8
    assert cfg["model"]["hidden"] == 32 and cfg["model"]["p"] == 32 and cfg["model"]["M"] == 4
    assert all(isinstance(v, torch.Tensor) for v in raw["model"].values())
    last = torch.load(short_run / LAST_CHECKPOINT, weights_only=True)
    assert "optimizer" in last and last["epoch"] == 4
    card = read_run_card(short_run)
    assert card["dataset"]["version_id"] == dataset_version(clean)
    assert card["config"] == cfg
    assert card["exploration"]["indices"] == [0, 1, 2, 3]  # the default rule: the paper's first
    assert not Path(card["dataset"]["path"]).is_absolute()
    assert "/" + str(short_run.parent.parent).strip("/") not in json.dumps(card)


class _Evil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("this ran code",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_checkpoint_that_would_run_code_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    torch.save({"format": "edopipe.checkpoint", "x": _Evil()}, path)
    with pytest.raises(CorruptFileError, match="holds more than tensors and plain data"):
        load_checkpoint(path)
    path.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CorruptFileError, match="evil.pt"):
        load_checkpoint(path)


def test_lineage_shows_dataset_then_model(short_run: Path, clean: Path) -> None:
    lin = run_lineage(short_run)
    stages = lin.stages()
    assert stages[-3:] == ["split", "export", "train"]
    # the dataset's chain comes from its card (and the episode metadata it carries), no store walk
    assert {s.origin.value for s in lin.steps} <= {"dataset card", "episode metadata"}
    assert lin.steps[-1].inputs == (dataset_version(clean),)
    assert lin.steps[-2].version_id == dataset_version(clean)


def test_edo1_uses_one_observation_and_no_val_split_falls_back_to_train_loss(
    tmp_path: Path,
) -> None:
    export_dir = make_clean_export(tmp_path, PARAMS[:4], ratios=(0.75, 0.25))
    res = train(export_dir, tmp_path / "run", variant="edo1", T=5, epochs=2, progress=False)
    assert res.config.T == 1 and res.selection_split == "train" and res.final_val_loss is None
    card = read_run_card(tmp_path / "run")
    assert card["exploration"]["indices"] == [0]  # the default rule at T = 1: the first
    assert "no (non-empty) val split" in card["selection"]["note"]
    assert (
        json.loads((tmp_path / "run" / METRICS_NAME).read_text().splitlines()[0])["val_loss"]
        is None
    )


def test_bandage2lifting_and_inverse_freeze_the_pretrained_adaptation(
    short_run: Path, clean: Path, tmp_path: Path
) -> None:
    b2l = train(
        clean,
        tmp_path / "b2l",
        variant="edo",
        env="lift",
        T=4,
        epochs=2,
        init_from=short_run,
        freeze_adaptation=True,
        progress=False,
    )
    inv = train(
        clean,
        tmp_path / "inv",
        variant="edo",
        env="bandage",
        T=4,
        epochs=2,
        inverse=True,
        init_from=short_run,
        freeze_adaptation=True,
        progress=False,
    )
    src = _state(short_run / BEST_CHECKPOINT)
    for run in (b2l, inv):
        got = _state(run.best_checkpoint)
        adapt = [k for k in got if k.startswith("adaptation.")]
        assert adapt and all(torch.equal(got[k], src[k]) for k in adapt)
    got = _state(b2l.best_checkpoint)
    assert not torch.equal(got["dynamics.decoder.fc2.weight"], src["dynamics.decoder.fc2.weight"])
    card = read_run_card(tmp_path / "b2l")
    assert card["init_from"]["env"] == "bandage" and card["init_loaded"] == "all"
    assert read_run_card(tmp_path / "inv")["init_loaded"] == "adaptation"
    assert [s.stage for s in run_lineage(tmp_path / "b2l").steps].count("train") == 2
    # resuming without repeating init_from keeps the recorded init run
    more = train(
        clean,
        tmp_path / "b2l",
        variant="edo",
        env="lift",
        T=4,
        epochs=3,
        freeze_adaptation=True,
        resume=True,
        progress=False,
    )
    assert more.config.init_from == b2l.config.init_from


# --------------------------------------------------------------------------------------------
# Bad input: clear errors, never a stack trace from deep inside


def test_a_folder_that_is_not_an_export_is_refused(tmp_path: Path) -> None:
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes" / "x.mcap").write_bytes(b"not an export")
    with pytest.raises(InputError, match=r"is not an export folder: it has no dataset\.json"):
        train(tmp_path / "episodes", tmp_path / "run", epochs=1, progress=False)
    with pytest.raises(InputError, match="is not an export folder"):
        train(tmp_path / "missing", tmp_path / "run", epochs=1, progress=False)


def test_a_missing_split_is_refused(clean: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="has no 'holdout' split to select the best checkpoint"):
        train(clean, tmp_path / "run", val_split="holdout", epochs=1, progress=False)


def test_a_T_longer_than_recorded_is_refused(clean: Path, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="T = 9 is longer than the 8 exploratory observations"):
        train(clean, tmp_path / "run", T=9, epochs=1, progress=False)


def test_resuming_on_another_dataset_version_is_refused(
    clean: Path, short_run: Path, tmp_path: Path
) -> None:
    other = make_clean_export(tmp_path, PARAMS, explore_length=6, name="other")
    assert dataset_version(other) != dataset_version(clean)
    with pytest.raises(UsageError, match="started on dataset version .* but .* is version"):
        train(other, short_run, T=4, epochs=8, resume=True, progress=False)


def test_other_bad_inputs(clean: Path, short_run: Path, tmp_path: Path) -> None:
    with pytest.raises(OutputExistsError, match=r"already holds a training run; resume it \("):
        train(clean, short_run, T=4, epochs=4, progress=False)
    with pytest.raises(UsageError, match="Did you mean 'bandage'"):
        train(clean, tmp_path / "r", env="bandge", epochs=1, progress=False)
    with pytest.raises(UsageError, match="another config .*lr"):
        train(clean, short_run, T=4, lr=1e-2, epochs=5, resume=True, progress=False)
    with pytest.raises(UsageError, match="no last.pt to resume from"):
        train(clean, tmp_path / "new", epochs=1, resume=True, progress=False)
    with pytest.raises(UsageError, match="the model variant 'xyz' is not one of EDO, EDO-Net, NC"):
        train(clean, tmp_path / "r", variant="xyz", epochs=1, progress=False)
    with pytest.raises(UsageError, match="freeze_adaptation keeps a pretrained"):
        train(clean, tmp_path / "r", freeze_adaptation=True, epochs=1, progress=False)
    with pytest.raises(UsageError, match="has no 'pull' datapoints|not an interaction"):
        train(clean, tmp_path / "r", env="pull", epochs=1, progress=False)
    with pytest.raises(UsageError, match="OI is the oracle inverse model"):
        train(clean, tmp_path / "r", variant="oi", epochs=1, progress=False)
    with pytest.raises(UsageError, match="epochs must be an integer of at least 1"):
        train(clean, tmp_path / "r", epochs=0, progress=False)
    with pytest.raises(UsageError, match="has no adaptation module f_φ to load"):
        train(clean, tmp_path / "r", variant="nc", inverse=True, init_from=short_run, epochs=1)
    with pytest.raises(InputError, match="is not a finished training run"):
        train(clean, tmp_path / "r", init_from=tmp_path / "nothing", epochs=1, progress=False)
    assert not (tmp_path / "r").exists()
    assert torch.are_deterministic_algorithms_enabled() is False


_SYNCS = ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__")


@pytest.mark.parametrize("variant", ["EDO", "OS"])
def test_an_epoch_asks_the_device_for_nothing_until_it_ends(
    clean: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, variant: str
) -> None:
    # On a GPU each of these waits for the device to finish its queue; a training or an
    # evaluation epoch calls none of them, so it runs without a per-step host sync.
    out = tmp_path / "r"
    train(
        clean,
        out,
        variant=variant,
        env="bandage",
        T=4,
        epochs=1,
        T_sampling="uniform",
        explore_sampling="even",
        progress=False,
    )
    run = load_run(out)
    st = load_split(clean, "train", "bandage", normalised=True)
    pnorm = param_statistics(read_card(clean)) if variant == "OS" else None
    cpu = torch.device("cpu")
    # the train split holds every observation (T is drawn per batch), val those of T = 4
    d = prepare_data(st, indices=exploration_indices(8, 4), params_norm=pnorm, device=cpu)
    every = prepare_data(st, indices=list(range(8)), params_norm=pnorm, device=cpu)
    assert run.config.drawn_T == range(1, 9)
    t = Trainer(run.model, run.config, every, d, cpu)
    calls: list[str] = []

    def refuse(name: str) -> object:
        def call(*_: object, **__: object) -> object:
            calls.append(name)
            raise AssertionError(f"Tensor.{name} called inside an epoch")

        return call

    with monkeypatch.context() as m:
        for name in _SYNCS:
            m.setattr(torch.Tensor, name, refuse(name))
        sums = torch.cat([t.train_epoch(1), t.evaluate(d)])
    assert calls == []
    assert torch.isfinite(sums).all()
    assert (sums[1] > 0) == (variant == "OS")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cuda_epoch_makes_no_host_sync(clean: Path, tmp_path: Path) -> None:
    dev = torch.device("cuda")
    out = tmp_path / "r"
    train(clean, out, variant="EDO", env="bandage", T=4, epochs=1, device=dev, progress=False)
    run = load_run(out, device=dev)
    st = load_split(clean, "train", "bandage", normalised=True)
    d = prepare_data(st, indices=exploration_indices(8, 4), params_norm=None, device=dev)
    every = prepare_data(st, indices=list(range(8)), params_norm=None, device=dev)
    t = Trainer(run.model, run.config, every, d, dev)  # T drawn per batch from every one
    t.train_epoch(1)  # lazy CUDA initialisation happens outside the checked epoch
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        sums = torch.cat([t.train_epoch(2), t.evaluate(d)])
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert torch.isfinite(sums.cpu()).all()


def test_a_T_max_with_a_fixed_T_is_refused_before_training(clean: Path, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="T_max = 4 is only read when T is drawn per batch"):
        train(clean, tmp_path / "r", variant="edo", env="lift", epochs=1, T_sampling="fixed",
              T_max=4, progress=False)  # fmt: skip
    assert not (tmp_path / "r").exists()
