"""Ground truth is optional: training and evaluation on exports that lack physical properties.

Every export here holds the same 20 tiny cloths (4 x 4 graphs, 8 levels, pull + bandage), split
16/2/2 by sample id; they differ only in which samples' episodes record physical properties.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest
import torch

from edopipe.cli.app import main
from edopipe.datasets import read_card
from edopipe.errors import InputError, UsageError
from edopipe.evaluate.run import evaluate
from edopipe.train.loop import train as train_run
from edopipe.train.runs import (
    LAST_CHECKPOINT,
    LOG_NAME,
    METRICS_NAME,
    load_checkpoint,
    read_run_card,
)
from tests.datasets.fixtures import SMALL_EXPORT, make_small_export

PROPS = "bending_stiffness, elastic_stiffness"
EXPORT_KW = SMALL_EXPORT

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def build(root: Path, drop: dict[str, list[str] | None]) -> Path:
    """The 20 cloths with the physical properties of ``drop`` left out, split and exported."""
    return make_small_export(root, drop)


@pytest.fixture(scope="module")
def exports(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """full (every property), none (no sample has any), partial (4 train and 1 test sample
    lack some), no_train (no train sample has them) and holes (no val or test sample has them)."""
    base = tmp_path_factory.mktemp("gt")
    full = build(base / "full", {})
    splits = {k: list(v["samples"]) for k, v in read_card(full).splits.items()}
    assert [len(splits[k]) for k in ("train", "val", "test")] == [16, 2, 2]
    tr, val, test = splits["train"], splits["val"], splits["test"]
    partial: dict[str, list[str] | None] = {s: None for s in tr[:3]}
    partial[tr[3]] = ["bending_stiffness"]  # one property missing is as good as none
    partial[test[0]] = None
    return {
        "full": full,
        "none": build(base / "none", {s: None for ids in splits.values() for s in ids}),
        "partial": build(base / "partial", partial),
        "no_train": build(base / "no_train", {s: None for s in tr}),
        "holes": build(base / "holes", {s: None for s in [*val, *test]}),
    }


def fit(export: Path, out: Path, variant: str, **kw: object) -> Path:
    """A two-epoch run of ``variant`` on bandage."""
    kw.setdefault("epochs", 2)
    train_run(export, out, variant=variant, env="bandage", T=4, progress=False, **kw)  # type: ignore[arg-type]
    return out


def test_exports_record_what_their_samples_have(exports: dict[str, Path]) -> None:
    assert read_card(exports["none"]).data["param_names"] == []
    assert read_card(exports["partial"]).data["param_names"] == PROPS.split(", ")


# --------------------------------------------------------------------------------------------
# NC, EDO-Net and EDO1 read no physical properties


@pytest.mark.parametrize("variant", ["nc", "edo", "edo1"])
def test_models_without_ground_truth_train_alike_on_every_export(
    exports: dict[str, Path], tmp_path: Path, variant: str
) -> None:
    # The three exports hold the same tensors and differ only in the physical properties: a
    # model that reads none of them ends with exactly the same weights on each.
    states = []
    for name in ("full", "none", "partial"):
        out = fit(exports[name], tmp_path / name, variant, device="cpu")  # deterministic there
        card = read_run_card(out)
        assert card["ground_truth"]["needed"] is False
        assert "reads no physical properties" in card["ground_truth"]["note"]
        assert "train=128 datapoints" in (out / LOG_NAME).read_text()  # every train sample
        states.append(dict(load_checkpoint(out / LAST_CHECKPOINT).model))
    for other in states[1:]:
        assert states[0].keys() == other.keys()
        assert all(torch.equal(states[0][k], other[k]) for k in other)


def test_evaluation_without_ground_truth_scores_nc_and_edo_and_skips_the_probe(
    exports: dict[str, Path], tmp_path: Path
) -> None:
    runs = [fit(exports["none"], tmp_path / v, v) for v in ("nc", "edo")]
    rep = evaluate(runs, tmp_path / "report", probe_epochs=5, probe_T=(1,))
    rows = {r.run: r for r in rep.rows}
    assert set(rows) == {"nc", "edo"}
    assert all(r.samples == 2 and r.samples_of is None for r in rows.values())
    assert all(torch.isfinite(torch.tensor([r.mean, r.std])).all() for r in rows.values())
    assert "probe" not in rep.tables and rep.probe == ()
    assert rep.skipped["probe"] == "the export records no physical properties"
    assert "(n =" not in rep.generalisation
    assert "qualitative_bandage" in rep.figures


# --------------------------------------------------------------------------------------------
# Models that need physical properties, on an export that records none


NONE_MSG = (
    r"The export \S+ records no physical properties, which the {} model needs: add "
    r"`physical = \{{\.\.\.\}}` to the recordings' manifest entries and re-ingest them, or "
    r"train NC, EDO or EDO1 on this export instead\."
)


@pytest.mark.parametrize(("variant", "inverse"), [("of", False), ("os", False), ("oi", True)])
def test_models_that_need_properties_are_refused_without_any(
    exports: dict[str, Path], tmp_path: Path, variant: str, inverse: bool
) -> None:
    msg = NONE_MSG.format(variant.upper())
    with pytest.raises(UsageError, match=msg) as err:
        fit(exports["none"], tmp_path / "run", variant, inverse=inverse)
    assert str(exports["none"]) in str(err.value)
    assert not (tmp_path / "run").exists()


def test_an_inverse_os_reads_no_properties_and_trains_without_any(
    exports: dict[str, Path], tmp_path: Path
) -> None:
    out = fit(exports["none"], tmp_path / "inv", "os", inverse=True)
    assert read_run_card(out)["ground_truth"]["needed"] is False


def test_the_cli_refuses_with_the_usage_exit_code(
    exports: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", str(exports["none"]), "--out", str(tmp_path / "r"), "--variant", "OF"]
    assert main([*args, "--epochs", "1"]) == 2
    shown = " ".join(capsys.readouterr().err.split())  # rich wraps long lines
    assert "records no physical properties, which the OF model needs" in shown
    assert "train NC, EDO or EDO1 on this export instead." in shown


# --------------------------------------------------------------------------------------------
# Some samples lack them: only those that have them all are used


PARTIAL_LINE = (
    "OF uses the 12 of 16 training samples (2 of 2 val, 1 of 2 test) that have all physical "
    f"properties ({PROPS}); 4 training samples and 1 test sample lack them."
)


def test_a_partial_export_trains_on_the_samples_with_every_property(
    exports: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    res = train_run(
        exports["partial"], tmp_path / "of", variant="of", env="bandage", epochs=1, progress=True
    )
    assert res.ground_truth is not None
    assert dict(res.ground_truth.counts) == {"train": (12, 16), "val": (2, 2), "test": (1, 2)}
    assert res.ground_truth.line() == PARTIAL_LINE
    assert PARTIAL_LINE in " ".join(capsys.readouterr().err.split())  # shown with the progress
    log = (tmp_path / "of" / LOG_NAME).read_text()
    assert PARTIAL_LINE in log
    assert "train=96 datapoints" in log  # 12 cloths x 8 datapoints, not 16 x 8
    gt = read_run_card(tmp_path / "of")["ground_truth"]
    assert gt["needed"] is True and gt["param_names"] == PROPS.split(", ")
    assert gt["samples"] == {
        "train": {"used": 12, "of": 16},
        "val": {"used": 2, "of": 2},
        "test": {"used": 1, "of": 2},
    }
    assert gt["note"] == PARTIAL_LINE


@pytest.mark.parametrize(("variant", "inverse"), [("os", False), ("oi", True)])
def test_no_nan_property_reaches_a_loss(
    exports: dict[str, Path], tmp_path: Path, variant: str, inverse: bool
) -> None:
    # A NaN parameter in a batch would make the loss NaN, and the run stop as diverged.
    out = fit(exports["partial"], tmp_path / "r", variant, inverse=inverse, epochs=3)
    rows = [json.loads(x) for x in (out / METRICS_NAME).read_text().splitlines()]
    values = [v for r in rows for k, v in r.items() if k.endswith(("loss", "aux")) and v]
    assert len(rows) == 3 and values and all(torch.isfinite(torch.tensor(values)))
    if variant == "os":
        assert all(r["train_aux"] > 0 for r in rows)  # the supervised term did run
    assert read_run_card(out)["ground_truth"]["samples"]["train"] == {"used": 12, "of": 16}


def test_evaluation_of_a_partial_export_says_how_many_cloths_count(
    exports: dict[str, Path], tmp_path: Path
) -> None:
    runs = [fit(exports["partial"], tmp_path / v, v) for v in ("nc", "edo", "os", "of")]
    rep = evaluate(runs, tmp_path / "report", probe_epochs=5, probe_T=(1, 4))
    rows = {r.run: r for r in rep.rows}
    assert (rows["nc"].samples, rows["nc"].samples_of) == (2, None)
    assert (rows["edo"].samples, rows["edo"].samples_of) == (2, None)
    for v in ("of", "os"):
        assert (rows[v].samples, rows[v].samples_of) == (1, 2)
        assert rows[v].std == 0.0  # one cloth
    md = rep.generalisation
    assert re.search(r"\| OF +\| +[0-9.]+ ± [0-9.]+ \(n = 1 of 2\) \|", md), md
    nc_line = next(ln for ln in md.splitlines() if ln.startswith("| NC "))
    assert "(n =" not in nc_line
    assert (
        "(n = k of N): a model that needs physical properties, scored on the k of the N test" in md
    )
    with open(rep.csv["results"], newline="") as f:
        got = {r["run"]: r["samples_of"] for r in csv.DictReader(f) if r["kind"] == "model"}
    assert got == {"nc": "", "edo": "", "os": "2", "of": "2"}
    # The probe is fitted and scored on the cloths with every property only, and says so.
    assert {p.run for p in rep.probe} == {"edo", "os"}
    assert all(p.seen_n == (12, 16) and p.unseen_n == (1, 2) for p in rep.probe)
    assert all(torch.isfinite(torch.tensor([p.seen, p.unseen])).all() for p in rep.probe)
    probe_md = rep.tables["probe"].read_text()
    assert "only the cloths with every physical property" in probe_md
    assert "12 of 16" in probe_md and "1 of 2" in probe_md
    assert rep.figures["probe"].is_file()
    text = rep.report.read_text()
    assert "train 12 of 16, val 2, test 1 of 2" in text  # the runs table, from the run cards


# --------------------------------------------------------------------------------------------
# A split that the need for every property leaves empty


def test_a_train_split_without_any_complete_sample_is_refused(
    exports: dict[str, Path], tmp_path: Path
) -> None:
    with pytest.raises(
        InputError,
        match=rf"None of the 16 'train' samples of \S+ has all the physical properties "
        rf"\({PROPS}\), so OF cannot be trained on that split; add them to those samples' "
        r"manifest entries and re-ingest\.",
    ):
        fit(exports["no_train"], tmp_path / "r", "of")
    assert not (tmp_path / "r").exists()


def test_empty_val_and_test_splits_are_refused_by_name(
    exports: dict[str, Path], tmp_path: Path
) -> None:
    with pytest.raises(
        InputError,
        match=r"None of the 2 'val' samples of \S+ has all the physical properties .*, so OS "
        r"cannot be validated on that split; .* or pass val_split='train' to select on the train "
        r"loss\.",
    ):
        fit(exports["holes"], tmp_path / "r", "os")
    # Selecting on the train loss, it trains; but it cannot be scored on the test split.
    out = fit(exports["holes"], tmp_path / "os", "os", val_split="train")
    assert read_run_card(out)["ground_truth"]["samples"]["test"] == {"used": 0, "of": 2}
    with pytest.raises(
        InputError,
        match=r"None of the 2 'test' samples of \S+ has all the physical properties "
        rf"\({PROPS}\), so run os \(OS\) cannot be scored on it; .* or leave the run out\.",
    ):
        evaluate([out], tmp_path / "report", probe_epochs=5)
    # EDO-Net reads none and is evaluated; its probe has no test cloth to score and says so.
    edo = fit(exports["holes"], tmp_path / "edo", "edo")
    rep = evaluate([edo], tmp_path / "report", probe_epochs=5, probe_T=(1,))
    assert [r.samples for r in rep.rows] == [2]
    assert rep.skipped["probe"] == "none of the 2 test cloths has every physical property"
