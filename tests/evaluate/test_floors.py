"""Tests of the reference floors (edopipe.evaluate.floors) and how evaluate reports them and
seeds."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from edopipe.datasets import read_card
from edopipe.datasets.torchdata import SplitTensors, load_split
from edopipe.evaluate.floors import FloorData, forward_floors, inverse_floors
from edopipe.evaluate.run import EvaluateReport, evaluate
from edopipe.train.device import param_statistics
from edopipe.train.loop import train
from tests.datasets.fixtures import SMALL_EXPORT, make_export, make_small_export, write_samples
from tests.train.test_train import make_clean_export

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PNG = b"\x89PNG\r\n\x1a\n"
V = 2  # nodes of the constructed graphs


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------------------------
# Constructed cases: which cloth, which level


def _data(rows: list[tuple[int, int, float, float, int]], params: list[list[float]]) -> FloorData:
    """Datapoints (sample, level, G0 value, δG value, env): G0 and δG filled with one value."""
    n = len(rows)
    g0 = torch.tensor([[r[2]] for r in rows]).expand(n, V * 3).reshape(n, V, 3).contiguous()
    delta = torch.tensor([[r[3]] for r in rows]).expand(n, V * 3).reshape(n, V, 3).contiguous()
    return FloorData(
        g0=g0,
        delta=delta,
        target=delta,
        sample=torch.tensor([r[0] for r in rows]),
        env=torch.tensor([r[4] for r in rows]),
        level=torch.tensor([r[1] for r in rows]),
        params=torch.tensor(params, dtype=torch.float32).reshape(len(params), -1),
    )


def _train() -> FloorData:
    """Cloth k (G0 = k, δG = 10 k + level) at levels 0-3; cloth 1 lacks level 2. Cloth 3 is of
    another environment, with the G0 nearest to every test cloth: it must never be chosen."""
    rows = [(k, lv, float(k), 10.0 * k + lv, 0) for k in (0, 1, 2) for lv in range(4)]
    rows = [r for r in rows if (r[0], r[1]) != (1, 2)]
    rows += [(3, lv, 1.1, 1000.0 + lv, 2) for lv in range(4)]
    return _data(rows, [[1.0, 5.0], [2.0, 5.0], [3.0, 5.0], [2.9, 5.0]])


def _values(pred: torch.Tensor) -> list[float]:
    """One value per datapoint (every node and axis holds the same)."""
    assert torch.allclose(pred, pred[:, :1, :1].expand_as(pred))
    return [round(float(v), 6) for v in pred[:, 0, 0]]


def test_nearest_cloth_by_g0_picks_the_nearest_cloth_of_the_same_environment() -> None:
    # test cloth 0 starts nearest training cloth 1; test cloth 1 halfway between cloths 0 and 1
    test = _data(
        [(0, lv, 1.1, 0.0, 0) for lv in range(4)] + [(1, lv, 0.5, 0.0, 0) for lv in range(4)],
        [[2.9, 7.0], [float("nan"), 7.0]],
    )
    stats = (torch.tensor([2.0, 5.0]), torch.tensor([0.5, 1.0]))
    level, g0, params = forward_floors(_train(), test, param_stats=stats)
    assert (level.label, g0.label, params.label) == (
        "floor: per-level mean",
        "floor: nearest cloth by G0",
        "floor: nearest cloth by parameters",
    )
    # per level: the mean over the environment's training datapoints (level 2: cloths 0 and 2)
    assert level.pred is not None and level.scored is None
    assert _values(level.pred)[:4] == [10.0, 11.0, 12.0, 13.0]
    # cloth 1 lacks level 2: the nearest levels 1 and 3 are as near, and the lower one is taken
    assert g0.pred is not None and g0.scored is None
    assert _values(g0.pred)[:4] == [10.0, 11.0, 11.0, 13.0]
    # equally near cloths 0 and 1 are averaged
    assert _values(g0.pred)[4:] == [5.0, 6.0, 6.5, 8.0]
    # parameters: only the first varies (the second, constant, is left out); the cloth without
    # it is not scored
    assert params.pred is not None and params.scored is not None
    assert params.scored.tolist() == [True] * 4 + [False] * 4
    assert _values(params.pred)[:4] == [20.0, 21.0, 22.0, 23.0]


def test_a_level_no_training_cloth_has_falls_back_to_the_nearest_level() -> None:
    test = _data([(0, 9, 1.1, 0.0, 0), (0, 3, 1.1, 0.0, 0)], [[2.0, 5.0]])
    level, g0, _ = forward_floors(_train(), test)
    assert level.pred is not None and _values(level.pred) == [13.0, 13.0]  # level 3
    assert g0.pred is not None and _values(g0.pred) == [13.0, 13.0]


def test_the_parameters_floor_is_skipped_with_a_note_without_varying_parameters() -> None:
    test = _data([(0, 0, 1.1, 0.0, 0)], [[2.0]])
    train_ = _train()
    constant = train_._replace(params=torch.full((4, 1), 5.0))
    stats = (torch.tensor([5.0]), torch.tensor([1.0]))
    *_, floor = forward_floors(constant, test, param_stats=stats, param_names=["mass"])
    assert floor.pred is None
    assert floor.note == "no physical parameter (mass) varies over the training cloths"
    none = train_._replace(params=torch.zeros((4, 0)))
    *_, floor = forward_floors(none, test._replace(params=torch.zeros((1, 0))))
    assert floor.pred is None and floor.note == "the export records no physical parameters"


def test_inverse_floors_give_the_mean_action_and_the_action_at_the_nearest_delta() -> None:
    train_ = _train()
    action = (100.0 * train_.sample + train_.level).to(torch.float32).reshape(-1, 1)
    train_ = train_._replace(target=action)
    # δG 12.9 is nearest cloth 1's level-3 datapoint (δG 13)
    test = _data([(0, 0, 1.1, 12.9, 0)], [[2.1, 5.0]])
    test = test._replace(target=torch.zeros((1, 1)))
    stats = (torch.tensor([2.0, 5.0]), torch.tensor([1.0, 1.0]))
    mean, g0, params = inverse_floors(train_, test, param_stats=stats)
    env0 = action[train_.env == 0]
    assert mean.label == "floor: train mean action"
    assert mean.pred is not None and float(mean.pred) == pytest.approx(float(env0.mean()))
    assert g0.pred is not None and float(g0.pred) == 103.0
    assert params.pred is not None and float(params.pred) == 103.0
    assert params.label == "floor: nearest cloth by parameters (action at the nearest δG)"


def test_on_clean_cloths_the_nearest_cloth_by_parameters_beats_the_per_level_mean(
    tmp_path: Path,
) -> None:
    """Noise-free cloths respond to stiffness and bending (on the noisy synthetic cloths the
    axes without a response are pure noise, normalised to unit variance, where one cloth's
    noise costs twice the level mean's)."""
    params = [(k, b) for k in (10.0, 16.0, 22.0, 28.0, 34.0, 40.0, 46.0) for b in (0.01, 5.01)]
    export = make_clean_export(tmp_path, params)
    card = read_card(export)
    for env in ("lift", "bandage"):
        tr, te = (load_split(export, s, env, normalised=True) for s in ("train", "test"))
        level, g0, by_params = forward_floors(
            _as_floor_data(tr), _as_floor_data(te), param_stats=param_statistics(card)
        )
        mse = {
            f.key: float((f.pred - te.delta).pow(2).mean())
            for f in (level, g0, by_params)
            if f.pred is not None
        }
        assert mse["nearest-params"] < 0.5 * mse["per-level-mean"], (env, mse)
        # every cloth starts from the same flat grid: all are as near by G0, and averaged
        assert mse["nearest-g0"] == pytest.approx(mse["per-level-mean"], rel=1e-5)


def _as_floor_data(st: SplitTensors) -> FloorData:
    return FloorData(st.g0, st.delta, st.delta, st.sample, st.env, st.level, st.params)


# --------------------------------------------------------------------------------------------
# Through evaluate, on the synthetic linear cloths


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory, sim_export: Path) -> dict[str, Path]:
    """The shared export of 20 synthetic cloths; NC on bandage with seeds 0 and 1, and one
    with other epochs."""
    root = tmp_path_factory.mktemp("floors")
    export = sim_export
    out = {"export": export}
    for name, kw in {
        "nc": {"seed": 0},
        "nc-s1": {"seed": 1},
        "nc-e1": {"seed": 0, "epochs": 1},
        "inv": {"seed": 0, "inverse": True},
    }.items():
        kw.setdefault("epochs", 2)
        train(export, root / name, variant="nc", env="bandage", T=2, progress=False, **kw)  # type: ignore[arg-type]
        out[name] = root / name
    return out


@pytest.fixture(scope="module")
def sim_report(sim: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> EvaluateReport:
    runs = [sim[k] for k in ("nc", "nc-s1", "nc-e1", "inv")]
    return evaluate(runs, tmp_path_factory.mktemp("report"), probe_epochs=5, probe_T=(1,))


def _numpy_level_mean_floor(export: Path, env: str) -> tuple[float, float]:
    """The per-level-mean floor with plain numpy, on the splits as evaluate normalises them."""
    tr = load_split(export, "train", env, normalised=True)
    te = load_split(export, "test", env, normalised=True)
    t_delta, t_level = tr.delta.numpy().astype(np.float64), tr.level.numpy()
    delta, level, sample = te.delta.numpy().astype(np.float64), te.level.numpy(), te.sample.numpy()
    means = {lv: t_delta[t_level == lv].mean(axis=0) for lv in np.unique(t_level)}
    err = np.array([((delta[i] - means[lv]) ** 2).mean() for i, lv in enumerate(level)])
    per = np.array([err[sample == s].mean() for s in np.unique(sample)])
    return float(per.mean()), float(per.std())


def test_floor_rows_are_marked_and_the_per_level_mean_matches_numpy(
    sim_report: EvaluateReport, sim: dict[str, Path]
) -> None:
    refs = {r.label: r for r in sim_report.references if r.table == "generalisation"}
    assert set(refs) == {
        "floor: per-level mean",
        "floor: nearest cloth by G0",
        "floor: nearest cloth by parameters",
    }
    cloths = len(set(load_split(sim["export"], "test", "bandage").sample.tolist()))
    assert all(r.kind == "reference" and r.run == "" for r in refs.values())
    assert all((r.samples, r.samples_of, r.T) == (cloths, None, None) for r in refs.values())
    mean, std = _numpy_level_mean_floor(sim["export"], "bandage")
    level = refs["floor: per-level mean"]
    assert level.mean == pytest.approx(mean, rel=1e-5)
    assert level.std == pytest.approx(std, rel=1e-4)
    # in the table, after the models, and in the CSVs with kind = reference
    md = sim_report.generalisation
    labels = [ln.split("|")[1].strip() for ln in md.splitlines() if ln.startswith("| ")][1:]
    assert labels[-3:] == list(refs)
    assert "floor rows (references, no learning, from the train split)" in md
    for path in (sim_report.csv["generalisation"], sim_report.csv["results"]):
        rows = _csv(path)
        gen = [r for r in rows if r["table"] == "generalisation"]
        assert {r["label"] for r in gen if r["kind"] == "reference"} == set(refs)
        assert {r["run"] for r in gen if r["kind"] == "model"} >= {"nc", "nc-s1", "nc-e1"}
        assert all(r["run"] == "" and r["T"] == "" for r in gen if r["kind"] == "reference")
    text = sim_report.report.read_text()
    assert "whether an environment can be solved without the exploratory action" in text
    assert sim_report.figures["generalisation"].read_bytes().startswith(PNG)


def test_inverse_table_has_its_floors(sim_report: EvaluateReport) -> None:
    inv = [r for r in _csv(sim_report.csv["inverse"]) if r["kind"] == "reference"]
    assert [r["label"] for r in inv] == [
        "floor: train mean action",
        "floor: nearest cloth by G0 (action at the nearest δG)",
        "floor: nearest cloth by parameters (action at the nearest δG)",
    ]
    md = sim_report.tables["inverse"].read_text()
    assert "| floor: train mean action " in md
    # the train mean of normalised actions is ~0, its MSE on the test cloths ~1
    assert float(inv[0]["mean"]) == pytest.approx(1.0, abs=0.2)


def test_runs_that_differ_only_by_seed_are_one_row_with_the_std_across_seeds(
    sim_report: EvaluateReport,
) -> None:
    runs = {r.run: r for r in sim_report.rows}
    assert set(runs) == {"nc", "nc-s1", "nc-e1", "inv"}
    assert (runs["nc"].seed, runs["nc-s1"].seed) == (0, 1)
    (group,) = [g for g in sim_report.seed_groups if g.table == "generalisation"]
    assert (group.run, group.seeds, group.seed) == ("nc;nc-s1", 2, None)
    means = np.array([runs["nc"].mean, runs["nc-s1"].mean])
    assert group.mean == pytest.approx(float(means.mean()), rel=1e-9)
    assert group.seed_std == pytest.approx(float(means.std()), rel=1e-9)
    # the table: one NC row with both spreads; the run with other epochs stays on its own
    md = sim_report.generalisation
    nc = next(ln for ln in md.splitlines() if ln.startswith("| NC [nc;nc-s1]"))
    spread = f"(2 seeds: ± {group.seed_std * 1e3:.3f})"
    assert f"{group.mean * 1e3:.3f} ± {group.std * 1e3:.3f} {spread}" in nc
    alone = next(ln for ln in md.splitlines() if ln.startswith("| NC [nc-e1]"))
    assert "seeds" not in alone
    assert "(k seeds: ± s): a row of k runs that differ only by their seed" in md
    # results.csv: both runs, and the group
    rows = [r for r in _csv(sim_report.csv["results"]) if r["table"] == "generalisation"]
    got = {(r["run"], r["kind"], r["seed"], r["seeds"]) for r in rows if r["kind"] == "model"}
    assert got == {
        ("nc", "model", "0", "1"),
        ("nc-s1", "model", "1", "1"),
        ("nc-e1", "model", "0", "1"),
        ("nc;nc-s1", "model", "", "2"),
    }
    assert len(_csv(sim_report.csv["results"])) == len(sim_report.results())


def test_per_cloth_csv_has_every_cloth_of_every_row_and_their_mean_is_the_row(
    sim: dict[str, Path], sim_report: EvaluateReport
) -> None:
    per = _csv(sim_report.csv["per_cloth"])
    assert list(per[0]) == [
        "table",
        "label",
        "variant",
        "env",
        "dataset_version",
        "run",
        "split",
        "kind",
        "seed",
        "seeds",
        "sample_id",
        "mse",
    ]
    test_cloths = list(read_card(sim["export"]).splits["test"]["samples"])
    for row in sim_report.results():
        mine = [
            r
            for r in per
            if (r["table"], r["label"], r["run"], r["env"])
            == (row.table, row.label, row.run, row.env)
        ]
        assert [r["sample_id"] for r in mine] == test_cloths == list(row.cloths)
        assert [float(r["mse"]) for r in mine] == [m for _, m in row.per_cloth]
        assert float(np.mean([float(r["mse"]) for r in mine])) == pytest.approx(row.mean, rel=1e-9)
    # a group's MSE of a cloth is the mean of its seeds' MSEs of that cloth
    (group,) = [g for g in sim_report.seed_groups if g.table == "generalisation"]
    runs = {r.run: dict(r.per_cloth) for r in sim_report.rows if r.table == "generalisation"}
    for cloth, mse in group.per_cloth:
        assert mse == pytest.approx((runs["nc"][cloth] + runs["nc-s1"][cloth]) / 2, rel=1e-9)


def test_one_seed_has_no_seed_columns_in_the_table(
    sim: dict[str, Path], sim_report: EvaluateReport, tmp_path: Path
) -> None:
    rep = evaluate([sim["nc"]], tmp_path / "r", probe_epochs=5, probe_T=(1,))
    md = rep.generalisation
    assert "seeds" not in md and rep.seed_groups == ()
    nc = next(r for r in rep.rows if r.run == "nc")
    assert (nc.mean, nc.std) == next((r.mean, r.std) for r in sim_report.rows if r.run == "nc")
    # the floors are the same numbers, whatever runs are evaluated with them
    want = {r.label: r.mean for r in sim_report.references if r.table == "generalisation"}
    assert {r.label: r.mean for r in rep.references} == want


def test_an_export_without_parameters_skips_that_floor_with_a_note(tmp_path: Path) -> None:
    eps = tmp_path / "episodes"
    write_samples(eps, 8, drop_physical={f"s{i:03d}": None for i in range(8)})
    export = make_export(tmp_path, 8)
    train(export, tmp_path / "nc", variant="nc", env="lift", T=1, epochs=1, progress=False)
    rep = evaluate([tmp_path / "nc"], tmp_path / "report", probe_epochs=5, probe_T=(1,))
    labels = [r.label for r in rep.references]
    assert labels == ["floor: per-level mean", "floor: nearest cloth by G0"]
    assert all(math.isfinite(r.mean) for r in rep.references)
    md = rep.generalisation
    assert "floor: nearest cloth by parameters" not in md.split("\n\n")[0]
    assert (
        "- floor: nearest cloth by parameters: not computed for lift: the export records no "
        "physical parameters." in md
    )
    key = "floor: nearest cloth by parameters (generalisation, lift)"
    assert rep.skipped[key] == "the export records no physical parameters"


def test_cloths_without_parameters_are_left_out_of_that_floor_and_counted(
    tmp_path: Path,
) -> None:
    write_samples(tmp_path / "episodes", 20, envs=("pull", "bandage"), rows=4, cols=4, levels=8)
    full = make_export(tmp_path, **SMALL_EXPORT)
    splits = {k: list(v["samples"]) for k, v in read_card(full).splits.items()}
    # one test cloth and one train cloth lack a property: the first is not scored, the
    # second is no candidate
    drop: dict[str, list[str] | None] = {splits["test"][0]: None}
    drop[splits["train"][0]] = ["bending_stiffness"]
    root = tmp_path / "partial"
    export = make_small_export(root, drop)
    train(export, root / "nc", variant="nc", env="bandage", T=1, epochs=1, progress=False)
    rep = evaluate([root / "nc"], root / "report", probe_epochs=5, probe_T=(1,))
    by = {r.variant: r for r in rep.references}
    assert (by["nearest-params"].samples, by["nearest-params"].samples_of) == (1, 2)
    assert (by["per-level-mean"].samples, by["per-level-mean"].samples_of) == (2, None)
    md = rep.generalisation
    line = next(ln for ln in md.splitlines() if ln.startswith("| floor: nearest cloth by param"))
    assert "(n = 1 of 2)" in line
    assert "(n = 1 of 2)" not in next(ln for ln in md.splitlines() if ln.startswith("| NC "))
    assert "(n = k of N): a floor by parameters, scored on the k of the N test cloths" in md
    # per_cloth.csv names the test cloth that floor could not score, and scores it for NC
    per = _csv(rep.csv["per_cloth"])
    floor_cloths = [r["sample_id"] for r in per if r["variant"] == "nearest-params"]
    nc_cloths = [r["sample_id"] for r in per if r["run"] == "nc"]
    assert nc_cloths == splits["test"] and floor_cloths == splits["test"][1:]


def test_measured_graphs_get_a_sensor_floor_scored_against_the_mesh(tmp_path: Path) -> None:
    # Graphs measured with 2 mm of noise beside the mesh's true ones: the export carries the
    # mesh δG, and every forward table gets a sensor floor, the truth scored against the
    # measured δG exactly as the models are (per cloth, normalised, mean over cloths).
    export = make_clean_export(tmp_path, graph_noise=0.002)
    card = read_card(export)
    assert "delta_mesh" in card.data["shapes"]["interactions"]
    te = load_split(export, "test", "lift", normalised=True)
    assert te.delta_mesh is not None and not torch.equal(te.delta_mesh, te.delta)
    err = (te.delta_mesh - te.delta).double().pow(2).flatten(1).mean(1).numpy()
    sample = te.sample.numpy()
    expected = float(np.mean([err[sample == s].mean() for s in np.unique(sample)]))
    train(export, tmp_path / "nc", variant="nc", env="lift", epochs=1, progress=False)
    train(
        export, tmp_path / "inv", variant="nc", env="lift", epochs=1, inverse=True, progress=False
    )
    report = evaluate([tmp_path / "nc", tmp_path / "inv"], tmp_path / "report", probe_epochs=2)
    refs = {(r.table, r.label): r for r in report.references}
    sensor = refs["generalisation", "floor: sensor: the mesh's true δG"]
    assert sensor.mean == pytest.approx(expected, rel=1e-5) and sensor.mean > 0
    assert not any(t == "inverse" and "sensor" in label for t, label in refs)
    assert "floor: sensor = the simulation mesh's true δG" in report.generalisation
    # an export of exact graphs has no mesh column and no sensor floor
    exact = load_split(make_clean_export(tmp_path / "exact"), "test", "lift")
    assert exact.delta_mesh is None
