"""Stage code versions: any edit to the code or the compiled sources behind a stage shows."""

from __future__ import annotations

import ast
import importlib.util
import json
import re
import sys
from collections.abc import Collection
from pathlib import Path
from typing import Any

import pytest

from edopipe.errors import ConfigError
from edopipe.pipeline import STAGES
from edopipe.stages import _SHARED, code_version  # registers the built-in stages


def test_a_resource_edit_changes_the_code_version(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pkg = tmp_path / "edopipe_fake_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "kernel.cpp").write_text("int f() { return 1; }\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    res = (("edopipe_fake_pkg", "kernel.cpp"),)
    before = code_version("edopipe_fake_pkg", resources=res)
    assert before == code_version("edopipe_fake_pkg", resources=res)
    assert before != code_version("edopipe_fake_pkg")
    (pkg / "kernel.cpp").write_text("int f() { return 2; }\n")
    assert code_version("edopipe_fake_pkg", resources=res) != before
    with pytest.raises(ConfigError, match=r"Cannot find missing\.cpp of edopipe_fake_pkg"):
        code_version("edopipe_fake_pkg", resources=(("edopipe_fake_pkg", "missing.cpp"),))
    sys.modules.pop("edopipe_fake_pkg", None)


@pytest.mark.parametrize("stage", ["train", "evaluate"])
def test_model_stages_are_versioned_by_the_model_code_and_the_kernels(stage: str) -> None:
    kernels = (("edopipe.model", "edge_kernels.cpp"),)
    modules = [
        "edopipe.model",
        "edopipe.model.config",
        "edopipe.model.edonet",
        "edopipe.model.grid",
        "edopipe.model.kernels",
        "edopipe.train",
        "edopipe.groundtruth",
        "edopipe.data",
        "edopipe.schedule",
        "edopipe.curves",
    ]
    if stage == "evaluate":
        modules += ["edopipe.evaluate", "edopipe.report", "edopipe.floors"]
    assert STAGES[stage].code_version == code_version(*modules, resources=kernels)


def test_every_module_the_episode_store_imports_is_versioned() -> None:
    # The package root (its version is left out of content hashes), error messages and atomic
    # file handling do not change what an episode holds.
    neutral = {"edopipe", "edopipe.errors", "edopipe.io.atomic"}
    for name in _SHARED:
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin is not None
        tree = ast.parse(Path(spec.origin).read_text())
        imported = {
            node.module
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("edopipe")
        }
        missing = (
            {m for m in imported if not m.startswith("edopipe._proto")} - neutral - set(_SHARED)
        )
        assert not missing, f"{name} imports {missing}, which no stage code version covers"


# --------------------------------------------------------------------------------------------
# The train and evaluate stages on exports without (all) physical properties


def _files(*dirs: Path) -> list[Path]:
    return sorted(p for d in dirs for p in d.rglob("*") if p.is_file())


NOTE = (
    "train: skipped run of-bandage: OF needs physical properties, and the export records none; "
    "add `physical = {...}` to the recordings' manifest entries and re-ingest to train it."
)


@pytest.mark.usefixtures("one_torch_thread")
def test_the_train_stage_skips_models_that_need_properties_and_evaluate_lists_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.groundtruth import NOT_TRAINED, NOT_TRAINED_NAME, read_not_trained
    from edopipe.stages import evaluate_stage, train_stage
    from tests.test_ground_truth import build

    export = build(tmp_path / "none", {f"s{i:03d}": None for i in range(20)})
    runs = tmp_path / "train"
    runs.mkdir()
    declared = [
        {"variant": "NC", "env": "bandage"},
        {"variant": "EDO", "env": "bandage"},
        {"variant": "OF", "env": "bandage"},
        {"variant": "OS", "env": "bandage", "name": "os"},
        # an inverse OS reads no properties, but this one starts from the skipped OS run
        {"variant": "OS", "env": "bandage", "name": "os-inv", "inverse": True, "init_from": "os"},
    ]
    train_stage(_files(export), runs, {"runs": declared, "epochs": 1, "T": 4})
    err = " ".join(capsys.readouterr().err.split())
    assert NOTE in err
    assert "train: skipped run os-inv: it starts from run os, which was not trained;" in err
    assert sorted(p.name for p in runs.iterdir()) == ["edo-bandage", "nc-bandage", NOT_TRAINED_NAME]
    skipped = read_not_trained(runs / NOT_TRAINED_NAME)
    assert [(r["name"], r["label"], r["reason"]) for r in skipped] == [
        ("of-bandage", "OF", NOT_TRAINED),
        ("os", "OS", NOT_TRAINED),
        ("os-inv", "OS (inverse)", NOT_TRAINED),
    ]
    report = tmp_path / "report"
    report.mkdir()
    evaluate_stage(_files(runs, export), report, {"probe_epochs": 5, "probe_T": [1]})
    text = (report / "report.md").read_text()
    assert "- run of-bandage (OF): not trained: the export has no physical properties" in text
    assert "- run os-inv (OS (inverse)): not trained: the export has no physical properties" in text
    assert "- probe: the export records no physical properties" in text
    table = (report / "generalisation.md").read_text()
    assert "| NC " in table and "| EDO-Net " in table and "| OF " not in table
    # With every run skipped there is nothing to evaluate, and the stage says why.
    (tmp_path / "only").mkdir()
    train_stage(_files(export), tmp_path / "only", {"variants": ["OF"], "epochs": 1})
    with pytest.raises(ConfigError, match="the train stage skipped every one \\(of-bandage: OF"):
        evaluate_stage(_files(tmp_path / "only", export), report, {})


@pytest.mark.usefixtures("one_torch_thread")
def test_the_train_stage_says_how_many_samples_a_partial_export_gives(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.stages import train_stage
    from tests.test_ground_truth import build

    export = build(tmp_path / "part", {"s000": None, "s001": ["bending_stiffness"]})
    runs = tmp_path / "train"
    runs.mkdir()
    train_stage(_files(export), runs, {"variants": ["OF", "NC"], "envs": ["bandage"], "epochs": 1})
    err = " ".join(capsys.readouterr().err.split())
    assert re.search(
        r"train: run of-bandage: OF uses the \d+ of \d+ training samples \(.*\) that have all "
        r"physical properties \(bending_stiffness, elastic_stiffness\); .* lacks? them\.",
        err,
    ), err
    assert "train: run nc-bandage:" not in err  # NC uses every sample and has nothing to say
    assert sorted(p.name for p in runs.iterdir()) == ["nc-bandage", "of-bandage"]


def _episodes_without_properties(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    from tests.datasets.fixtures import write_samples

    n = int(params["samples"])
    drop: dict[str, Collection[str] | None] = {f"s{i:03d}": None for i in range(n)}
    write_samples(
        out_dir, n, envs=("pull", "bandage"), rows=4, cols=4, levels=8, drop_physical=drop
    )


@pytest.mark.usefixtures("one_torch_thread")
def test_a_pipeline_on_recordings_without_properties_trains_and_evaluates_nc_and_edo(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from edopipe.pipeline import registered, run

    stages = [
        ("episodes", {"samples": 10}),
        ("split", {"seed": 0}),
        ("export", {"rows": 4, "cols": 4, "explore_length": 8, "interaction_envs": ["bandage"]}),
        ("train", {"variants": ["NC", "EDO", "OF"], "envs": ["bandage"], "epochs": 1, "T": 4}),
        ("evaluate", {"probe_epochs": 5, "probe_T": [1]}),
    ]
    lines = ["[pipeline]", 'name = "no-properties"', 'store = "store"', ""]
    for stage, params in stages:
        lines += ["[[stages]]", f'stage = "{stage}"', "[stages.params]"]
        lines += [f"{k} = {json.dumps(v)}" for k, v in params.items()]
    (tmp_path / "p.toml").write_text("\n".join(lines) + "\n")
    with registered(
        "episodes", _episodes_without_properties, "1", consumes=(), produces="episodes"
    ):
        first = run(tmp_path / "p.toml")
        assert first.ran == ["episodes", "split", "export", "train", "evaluate"]
        assert "train: skipped run of-bandage: OF needs physical properties" in " ".join(
            capsys.readouterr().err.split()
        )
        assert {p.name for p in first.output("train").iterdir()} >= {"nc-bandage", "edo-bandage"}
        text = (first.output("evaluate") / "report.md").read_text()
        assert "- run of-bandage (OF): not trained: the export has no physical properties" in text
        again = run(tmp_path / "p.toml")  # cached: nothing reruns, the report still says so
        assert again.ran == [] and again.output("evaluate") == first.output("evaluate")
