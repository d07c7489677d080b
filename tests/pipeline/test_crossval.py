"""`edopipe crossval`: a pipeline run once per fold of a K-fold split by sample, its folds' scores
pooled over every sample; and the pooling's checks of what it reads."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

from edopipe.cli.app import main
from edopipe.errors import ConfigError, CorruptFileError, InputError, OutputExistsError, UsageError
from edopipe.evaluate.crossval import ClothScore, parse_per_cloth, pool, read_fold
from edopipe.evaluate.tables import PER_CLOTH_HEADER
from edopipe.pipeline.crossval import cross_validate, fold_pipeline, read_crossval
from edopipe.pipeline.file import load_pipeline
from edopipe.pipeline.spec import registered


def _episodes(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    from tests.datasets.fixtures import write_samples

    write_samples(out_dir, int(params["samples"]), envs=("pull", "bandage"), rows=4, cols=4)


def _toml(tmp_path: Path, split: dict[str, Any]) -> Path:
    stages = [
        ("episodes", {"samples": 8}),
        ("split", split),
        ("export", {"rows": 4, "cols": 4, "explore_length": 8, "interaction_envs": ["bandage"]}),
        ("train", {"variants": ["NC", "EDO"], "envs": ["bandage"], "epochs": 1, "T": 4}),
        ("evaluate", {"probe_epochs": 5, "probe_T": [1]}),
    ]
    lines = ["[pipeline]", 'name = "cv"', 'store = "store"', ""]
    for stage, params in stages:
        lines += ["[[stages]]", f'stage = "{stage}"', "[stages.params]"]
        lines += [f"{k} = {json.dumps(v)}" for k, v in params.items()]
    path = tmp_path / "cv.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.usefixtures("one_torch_thread")
def test_every_sample_is_tested_once_and_the_folds_pool(tmp_path: Path) -> None:
    toml = _toml(tmp_path, {"ratios": [0.375, 0.125, 0.5], "seed": 0})
    out = tmp_path / "cv-out"
    with registered("episodes", _episodes, "1", consumes=(), produces="episodes"):
        assert main(["crossval", str(toml), "--folds", "2", "--out", str(out)]) == 0
        refs = sorted(p.stem for p in (tmp_path / "store" / "refs").glob("*.json"))
        assert refs == [f"cv-fold{k}of2" for k in range(2)]
        # the episodes were written once, for both folds
        assert len(list((tmp_path / "store" / "episodes").iterdir())) == 1
        with pytest.raises(OutputExistsError, match="already holds a cross-validation"):
            cross_validate(toml, out, folds=2)
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        again = cross_validate(toml, out, folds=2, overwrite=True)
    assert all(r.ran == [] for r in again.runs)  # every fold's stages cached
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    nc = again.pooled.get("generalisation", "NC", "bandage")
    edo = again.pooled.get("generalisation", "EDO-Net", "bandage")
    assert nc is not None and edo is not None
    assert [s for s, _ in nc.per_cloth] == [f"s{i:03d}" for i in range(8)] and nc.of == 8
    assert all(m is not None for m in nc.fold_means)
    assert nc.mean == pytest.approx(sum(m for _, m in nc.per_cloth) / 8)
    ratio = again.pooled.ratio_to_best(nc)
    assert ratio is not None and ratio >= 1.0
    record = json.loads((out / "crossval.json").read_text())
    assert [f["pipeline"] for f in record["fold_runs"]] == [f"cv-fold{k}of2" for k in range(2)]
    for name, sha in record["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == sha
    with (out / "crossval.csv").open(newline="") as f:
        rows = {
            (r["label"], r["env"]): r for r in csv.DictReader(f) if r["table"] == "generalisation"
        }
    assert rows[("NC", "bandage")]["samples"] == "8" and rows[("NC", "bandage")]["of"] == "8"
    text = (out / "crossval.md").read_text()
    assert "2-fold cross-validation by sample" in text and "| NC | 8 of 8 |" in text
    assert read_crossval(out) == again.pooled
    (out / "per_cloth.csv").write_bytes((out / "per_cloth.csv").read_bytes() + b"\n")
    with pytest.raises(CorruptFileError, match="per_cloth.csv does not match its record"):
        read_crossval(out)
    # a fold's per-cloth table that no longer matches its manifest is refused
    ev = again.runs[0].output("evaluate")
    (ev / "per_cloth.csv").write_bytes((ev / "per_cloth.csv").read_bytes().replace(b"0.", b"9."))
    with pytest.raises(CorruptFileError, match="per_cloth.csv does not match its manifest"):
        read_fold(0, ev)


def test_fold_pipeline_sets_the_split_and_checks_it(tmp_path: Path) -> None:
    pipe = load_pipeline(_toml(tmp_path, {"ratios": [0.7, 0.1, 0.2]}))
    fold = fold_pipeline(pipe, 5, 3)
    assert fold.name == "cv-fold3of5"
    split = next(d for d in fold.stages if d.stage == "split")
    assert dict(split.params) == {"ratios": [0.7, 0.1, 0.2], "folds": 5, "fold": 3}
    with pytest.raises(UsageError, match="test ratio must be 1/4 = 0.25, not 0.2"):
        fold_pipeline(pipe, 4, 0)
    own = load_pipeline(_toml(tmp_path, {"ratios": [0.7, 0.1, 0.2], "folds": 5}))
    with pytest.raises(ConfigError, match="sets folds or fold itself"):
        fold_pipeline(own, 5, 0)
    with pytest.raises(UsageError, match="--folds must be a whole number, 2 or more, not 1"):
        cross_validate(tmp_path / "cv.toml", tmp_path / "o", folds=1)


def test_the_command_names_a_bad_fold_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    toml = _toml(tmp_path, {"ratios": [0.7, 0.1, 0.2]})
    assert main(["crossval", str(toml), "--folds", "4", "--out", str(tmp_path / "o")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "error: With folds = 4 each sample is tested in one fold of 4" in err, err
    assert "Traceback" not in err


def _score(fold: int, sample: str, mse: float, seed: int | None = None) -> ClothScore:
    return ClothScore(fold, "generalisation", "NC", "bandage", "model", seed, sample, mse)


def test_pool_refuses_a_sample_tested_twice_and_pools_seeds() -> None:
    with pytest.raises(InputError, match="Sample 'a' is tested in folds 0 and 1"):
        pool(2, [_score(0, "a", 1.0), _score(1, "a", 2.0)])
    scores = [
        _score(0, "a", 2.0),
        _score(0, "a", 1.0, 0),
        _score(0, "a", 3.0, 1),
        _score(1, "b", 4.0),
        _score(1, "b", 3.0, 0),
        _score(1, "b", 5.0, 1),
    ]
    row = pool(2, scores).rows[0]
    assert row.per_cloth == (("a", 2.0), ("b", 4.0)) and row.fold_means == (2.0, 4.0)
    assert row.seed_means == (2.0, 4.0) and row.seed_std == pytest.approx(1.0)


def test_a_damaged_per_cloth_table_is_named() -> None:
    head = ",".join(PER_CLOTH_HEADER).encode()
    with pytest.raises(CorruptFileError, match="x.csv has the header"):
        parse_per_cloth(0, b"a,b\n", "x.csv")
    line = b"generalisation,NC,NC,bandage,v,nc-bandage,test,model,,1,s000,"
    with pytest.raises(CorruptFileError, match="x.csv, line 2: the MSE nan is not"):
        parse_per_cloth(0, head + b"\n" + line + b"nan\n", "x.csv")
    with pytest.raises(CorruptFileError, match="x.csv, line 2: 3 fields"):
        parse_per_cloth(0, head + b"\na,b,c\n", "x.csv")
    assert parse_per_cloth(0, head + b"\n" + line + b"0.5\n", "x.csv")[0].mse == 0.5
