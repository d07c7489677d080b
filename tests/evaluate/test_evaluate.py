"""Tests of edopipe.evaluate: tables, CSVs and figures from a few tiny real runs."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest
import torch

from edopipe.datasets.torchdata import load_split
from edopipe.errors import InputError, UsageError
from edopipe.evaluate.qualitative import pick_samples
from edopipe.evaluate.run import EvaluateReport, evaluate
from edopipe.train.loop import train
from edopipe.train.runs import load_run
from tests.train.test_train import PARAMS, make_clean_export

PNG = b"\x89PNG\r\n\x1a\n"
EIGHT = [*PARAMS, (28.0, 0.51), (13.0, 3.01)]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Eight clean cloths split 4/2/2 and a short run of every kind evaluate sorts (read-only)."""
    root = tmp_path_factory.mktemp("eval")
    export_dir = make_clean_export(root, EIGHT, ratios=(0.5, 0.25, 0.25))
    out: dict[str, Path] = {"export": export_dir}

    def run(name: str, **kw: object) -> None:
        kw.setdefault("epochs", 2)
        train(export_dir, root / name, T=4, progress=False, **kw)  # type: ignore[arg-type]
        out[name] = root / name

    for v in ("edo", "nc", "edo1", "os", "of"):
        run(f"{v}_bandage", variant=v, env="bandage")
    for v in ("edo", "nc"):
        run(f"{v}_lift", variant=v, env="lift")
    run("b2l", variant="edo", env="lift", init_from=out["edo_bandage"], freeze_adaptation=True)
    run(
        "inv_edo",
        variant="edo",
        env="bandage",
        inverse=True,
        init_from=out["edo_bandage"],
        freeze_adaptation=True,
    )
    run("inv_nc", variant="nc", env="bandage", inverse=True)
    run("inv_oi", variant="oi", env="bandage", inverse=True)
    return out


@pytest.fixture(scope="module")
def report(runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> EvaluateReport:
    """The evaluation of every run (read-only)."""
    given = [p for k, p in runs.items() if k != "export"]
    return evaluate(given, tmp_path_factory.mktemp("report"), probe_epochs=30, probe_T=(1, 2, 8))


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_every_table_and_figure_is_written(report: EvaluateReport) -> None:
    assert set(report.tables) == {"generalisation", "probe", "bandage2lifting", "inverse"}
    assert {
        "generalisation",
        "per_cloth",
        "probe",
        "qualitative_bandage",
        "qualitative_lift",
    } <= set(report.figures)
    for p in report.paths():
        assert p.is_file() and p.parent == report.out_dir, p
    for p in report.figures.values():
        assert p.read_bytes().startswith(PNG)
    text = report.report.read_text()
    for p in [*report.tables.values(), *report.figures.values()]:
        assert p.name in text or p.read_text() in text
    assert report.skipped == {}


def test_generalisation_table_has_every_model_per_environment(report: EvaluateReport) -> None:
    md = report.generalisation
    lines = md.splitlines()
    assert "bandage MSE (×10⁻³)" in lines[0] and "lift MSE (×10⁻³)" in lines[0]
    models = [ln.split("|")[1].strip() for ln in lines[2:] if ln.startswith("| ")]
    assert models == [  # the paper's order, then the reference floors
        "NC",
        "EDO1",
        "EDO-Net",
        "OS",
        "OF",
        "floor: per-level mean",
        "floor: nearest cloth by G0",
        "floor: nearest cloth by parameters",
    ]
    assert md in report.tables["generalisation"].read_text()
    rows = [r for r in _csv(report.csv["generalisation"])]
    assert {(r["label"], r["env"]) for r in rows} >= {("EDO-Net", "lift"), ("OF", "bandage")}
    assert all(int(r["samples"]) == 2 and r["split"] == "test" for r in rows)
    assert {r["kind"] for r in rows if r["label"].startswith("floor: ")} == {"reference"}
    assert {r["kind"] for r in rows if not r["label"].startswith("floor: ")} == {"model"}
    assert len([r for r in rows if r["kind"] == "reference"]) == 6  # 3 floors x 2 envs
    of = next(r for r in rows if r["label"] == "OF")
    assert float(of["std"]) >= 0 and float(of["mean"]) > 0


def test_test_mse_is_the_mean_over_samples_of_per_sample_mse(
    report: EvaluateReport, runs: dict[str, Path]
) -> None:
    run = load_run(runs["nc_bandage"])
    st = load_split(runs["export"], "test", "bandage", normalised=True)
    with torch.no_grad():
        pred = run.model(st.g0, st.action).delta
    err = (pred - st.delta).pow(2).mean(dim=(1, 2))
    per = torch.stack([err[st.sample == s].mean() for s in st.sample.unique()])
    row = next(r for r in report.rows if r.run == "nc_bandage")
    assert row.samples == 2
    assert row.mean == pytest.approx(float(per.mean()), rel=1e-5)
    assert row.std == pytest.approx(float(per.std(unbiased=False)), rel=1e-4, abs=1e-9)


def test_probe_reports_mse_against_T_for_seen_and_unseen(report: EvaluateReport) -> None:
    rows = _csv(report.csv["probe"])
    edo = [r for r in rows if r["run"] == "edo_bandage"]
    assert [int(r["T"]) for r in edo] == [1, 2, 4, 8]  # the asked T and the run's own
    assert {r["label"] for r in rows} == {"EDO-Net", "EDO1", "OS"}
    assert [int(r["T"]) for r in rows if r["label"] == "EDO1"] == [1]
    assert all(float(r["seen"]) >= 0 and float(r["unseen"]) >= 0 for r in rows)
    assert report.figures["probe"].name == "probe_mse_vs_T.png"
    assert len(report.probe) == len(rows)
    # each parameter's MSE as well: the overall MSE is their mean
    for p in report.probe:
        assert p.params == ("bending_stiffness", "elastic_stiffness")
        assert p.unseen == pytest.approx(sum(p.unseen_each) / 2, rel=1e-5)
        assert p.seen == pytest.approx(sum(p.seen_each) / 2, rel=1e-5)
    first = next(p for p in report.probe if p.run == "edo_bandage")
    assert float(edo[0]["unseen_elastic_stiffness"]) == pytest.approx(first.unseen_each[1])
    md = report.tables["probe"].read_text()
    assert "| unseen: bending_stiffness | unseen: elastic_stiffness |" in md


def test_bandage2lifting_and_inverse_tables_are_labelled_from_the_run_cards(
    report: EvaluateReport,
) -> None:
    b2l = _csv(report.csv["bandage2lifting"])
    assert [r["label"] for r in b2l if r["kind"] == "model"] == ["NC", "EDO-Net", "EDO(L)-Net"]
    floors = ["floor: per-level mean", "floor: nearest cloth by G0"]
    floors.append("floor: nearest cloth by parameters")
    assert [(r["label"], r["env"]) for r in b2l if r["kind"] == "reference"] == [
        (f, "lift") for f in floors
    ]
    assert "EDO(L)-Net" in report.tables["bandage2lifting"].read_text()
    inv = _csv(report.csv["inverse"])
    assert [r["label"] for r in inv if r["kind"] == "model"] == ["NC", "EDO-Net", "OI"]
    assert [r["label"] for r in inv if r["kind"] == "reference"] == [
        "floor: train mean action",
        "floor: nearest cloth by G0 (action at the nearest δG)",
        "floor: nearest cloth by parameters (action at the nearest δG)",
    ]
    inverse_rows = [r for r in report.rows if r.table == "inverse"]
    assert {r.run for r in inverse_rows} == {"inv_edo", "inv_nc", "inv_oi"}
    results = _csv(report.csv["results"])
    assert len(results) == len(report.results())
    assert len([r for r in results if r["kind"] == "model"]) == len(report.rows)  # one seed each
    assert report.seed_groups == ()


def test_a_subset_gives_the_same_numbers_and_says_what_is_missing(
    report: EvaluateReport,
    runs: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    sub = evaluate(
        [runs["edo_bandage"], runs["nc_bandage"]],
        tmp_path / "r",
        probe_epochs=30,
        probe_T=(1,),
        progress=True,
    )
    bar = capsys.readouterr().err  # one step per run scored, per table and figure, and report
    assert "evaluate" in bar and "8/8" in bar
    full = {r.run: (r.mean, r.std) for r in report.rows if r.table == "generalisation"}
    assert {r.run: (r.mean, r.std) for r in sub.rows} == {
        k: full[k] for k in ("edo_bandage", "nc_bandage")
    }
    assert set(sub.skipped) == {"bandage2lifting", "inverse"}
    assert "Not evaluated" in sub.report.read_text()
    assert set(sub.figures) == {"generalisation", "per_cloth", "probe", "qualitative_bandage"}


def test_the_two_most_different_cloths_are_drawn() -> None:
    params = torch.tensor([[10.0, 1.0], [11.0, 1.1], [46.0, 5.0], [20.0, 2.0]])
    assert pick_samples(params, [0, 1, 2, 3]) == [0, 2]
    assert pick_samples(torch.full((3, 2), float("nan")), [0, 1, 2]) == [0, 2]
    assert pick_samples(params, [3]) == [3]
    # a cloth without (all) properties is not compared; the others still are
    partial = torch.tensor([[float("nan"), 1.0], [10.0, 1.0], [46.0, 5.0], [11.0, 1.1]])
    assert pick_samples(partial, [0, 1, 2, 3]) == [1, 2]
    assert pick_samples(torch.zeros((4, 0)), [0, 1, 2, 3]) == [0, 3]  # no properties at all


def test_bad_inputs_are_refused(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="at least one training run"):
        evaluate([], tmp_path / "r")
    with pytest.raises(InputError, match="has no 'holdout' split to evaluate on"):
        evaluate([runs["nc_bandage"]], tmp_path / "r", split="holdout")
    with pytest.raises(InputError, match="is not a finished training run"):
        evaluate([runs["export"]], tmp_path / "r")
    moved = tmp_path / "moved"
    shutil.copytree(runs["nc_bandage"], moved / "deeper" / "nc")
    with pytest.raises(
        InputError, match="export was not found .*missing.*pass its folder with dataset_dirs"
    ):
        evaluate([moved / "deeper" / "nc"], tmp_path / "r")
    rep = evaluate([moved / "deeper" / "nc"], tmp_path / "r", dataset_dirs=[runs["export"]])
    assert rep.rows[0].run == "nc"
