"""Stage code versions: any edit to the code or the compiled sources behind a stage shows."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Collection
from pathlib import Path
from typing import Any

import pytest

from edopipe.errors import ConfigError
from edopipe.pipeline.codeversion import code_version, modules_of
from edopipe.pipeline.spec import STAGES
from edopipe.pipeline.stages import register_builtin
from edopipe.pipeline.stages.common import STAGE_CODE_VERSION
from tests.loglines import log_lines_fixture  # noqa: F401 (the fixture log_lines)

register_builtin()


def _fake_package(root: Path) -> Path:
    pkg = root / "edopipe_fake_pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("import edopipe_fake_pkg.unrelated\n")
    (pkg / "unrelated.py").write_text("X = 1\n")
    (pkg / "stage.py").write_text(
        "from .helper import f\n\ndef run():\n    from edopipe_fake_pkg.sub import leaf\n"
    )
    (pkg / "helper.py").write_text("import json\n\ndef f():\n    return 1\n")
    (pkg / "sub" / "leaf.py").write_text("Y = 2\n")
    (pkg / "kernel.cpp").write_text("int f() { return 1; }\n")
    return pkg


def test_the_code_version_follows_every_import_and_the_files_beside_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pkg = _fake_package(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    # relative, lazy (inside a function) and package imports; the parent package's __init__
    # is hashed but what it imports is not followed; modules of other packages are left out
    assert modules_of("edopipe_fake_pkg.stage") == [
        "edopipe_fake_pkg",
        "edopipe_fake_pkg.helper",
        "edopipe_fake_pkg.stage",
        "edopipe_fake_pkg.sub",
        "edopipe_fake_pkg.sub.leaf",
    ]
    before = code_version("edopipe_fake_pkg.stage")
    assert before == code_version("edopipe_fake_pkg.stage") and before.startswith("1+")
    assert code_version("edopipe_fake_pkg.stage", manual="2") != before
    (pkg / "unrelated.py").write_text("X = 2\n")
    assert code_version("edopipe_fake_pkg.stage") == before
    for edit in (pkg / "sub" / "leaf.py", pkg / "helper.py", pkg / "kernel.cpp"):
        edit.write_text(
            edit.read_text() + ("// edited\n" if edit.suffix == ".cpp" else "# edited\n")
        )
        now = code_version("edopipe_fake_pkg.stage")
        assert now != before, edit
        before = now
    # a module added later counts as soon as a hashed module imports it
    (pkg / "added.py").write_text("Z = 3\n")
    assert code_version("edopipe_fake_pkg.stage") == before
    (pkg / "helper.py").write_text("import json\nfrom edopipe_fake_pkg import added\n")
    assert "edopipe_fake_pkg.added" in modules_of("edopipe_fake_pkg.stage")
    with pytest.raises(ConfigError, match=r"Cannot find the module edopipe_fake_pkg\.nope"):
        code_version("edopipe_fake_pkg.nope")
    for name in [m for m in sys.modules if m.startswith("edopipe_fake_pkg")]:
        sys.modules.pop(name, None)


def test_every_stage_is_versioned_by_its_library_code_and_what_that_imports() -> None:
    from edopipe import datasets

    assert STAGES["split"].code_version == code_version(
        datasets.split.__module__, manual=STAGE_CODE_VERSION
    )
    assert STAGES["export"].code_version == code_version(
        datasets.export.__module__, manual=STAGE_CODE_VERSION
    )
    assert STAGES["split"].keyed and STAGES["export"].keyed
    store = {"edopipe.core.records", "edopipe.io.episodes", "edopipe.io.mcapfile"}
    assert store <= set(modules_of("edopipe.sim.run"))
    assert {"edopipe.preprocess.graphs", *store} <= set(
        modules_of("edopipe.preprocess.run", "edopipe.preprocess.graphs")
    )
    learning = set(modules_of("edopipe.train"))
    assert "edopipe.model" in learning and "edopipe.train.schedule" in learning
    assert any(m.startswith("edopipe.model.") for m in learning)
    versions = {name: spec.code_version for name, spec in STAGES.items()}
    assert len(set(versions.values())) >= 5, versions


def test_a_pipeline_file_cannot_set_the_store_key(tmp_path: Path) -> None:
    from edopipe.pipeline.file import load_pipeline
    from edopipe.pipeline.runner import validate

    (tmp_path / "p.toml").write_text(
        '[[stages]]\nstage = "simulate"\n[[stages]]\nstage = "split"\n'
        '[stages.params]\nstore_key = "0123456789abcdef"\n'
    )
    with pytest.raises(ConfigError, match="`store_key` is set by the pipeline .* remove it from"):
        validate(load_pipeline(tmp_path / "p.toml"))


def test_split_and_export_read_a_folder_of_episodes_named_as_sources(tmp_path: Path) -> None:
    """A pipeline may start from episodes made elsewhere (another pipeline's smooth-forces
    output, say, to split them by another seed): split and export read the folder."""
    from edopipe.pipeline.runner import run
    from tests.datasets.fixtures import write_samples

    write_samples(tmp_path / "episodes", 6)
    (tmp_path / "p.toml").write_text(
        '[pipeline]\nname = "from-folder"\nstore = "store"\n'
        '[[stages]]\nstage = "split"\nsources = ["episodes"]\n[stages.params]\nseed = 1\n'
        '[[stages]]\nstage = "export"\nsources = ["episodes"]\n'
    )
    report = run(tmp_path / "p.toml")
    card = json.loads((report.output("export") / "dataset.json").read_text())
    assert sum(len(s["samples"]) for s in card["splits"].values()) == 6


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
    tmp_path: Path, log_lines: list[str]
) -> None:
    from edopipe.pipeline.stages.evaluate import evaluate_stage
    from edopipe.pipeline.stages.train import train_stage
    from edopipe.train.groundtruth import NOT_TRAINED, NOT_TRAINED_NAME, read_not_trained
    from tests.train.test_groundtruth import build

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
    err = " ".join(" ".join(log_lines).split())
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
    tmp_path: Path, log_lines: list[str]
) -> None:
    from edopipe.pipeline.stages.train import train_stage
    from tests.train.test_groundtruth import build

    export = build(tmp_path / "part", {"s000": None, "s001": ["bending_stiffness"]})
    runs = tmp_path / "train"
    runs.mkdir()
    train_stage(_files(export), runs, {"variants": ["OF", "NC"], "envs": ["bandage"], "epochs": 1})
    err = " ".join(" ".join(log_lines).split())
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
    tmp_path: Path, log_lines: list[str]
) -> None:
    from edopipe.pipeline.runner import run
    from edopipe.pipeline.spec import registered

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
            " ".join(log_lines).split()
        )
        assert {p.name for p in first.output("train").iterdir()} >= {"nc-bandage", "edo-bandage"}
        text = (first.output("evaluate") / "report.md").read_text()
        assert "- run of-bandage (OF): not trained: the export has no physical properties" in text
        again = run(tmp_path / "p.toml")  # cached: nothing reruns, the report still says so
        assert again.ran == [] and again.output("evaluate") == first.output("evaluate")


# --------------------------------------------------------------------------------------------
# Files that stage parameters name: their content is part of the stage's version id

ONE_CLOTH = """# one cloth on a 5 x 5 mesh, a short pull
name = "one"
description = "one cloth, for the grid-edit test"
[grid]
elastic_stiffness = [20.0]
bending_stiffness = [1.0]
[sim]
rows = 5
cols = 5
settle_steps = 24
pull_steps = 30
pull_observations = 31
"""

SIM_PIPELINE = """[pipeline]
name = "grid-edit"
store = "store"

[[stages]]
stage = "simulate"
[stages.params]
grid = "grids/one.toml"           # relative to this file
envs = ["pull"]
executor = "serial"
"""


def _status_of(pipeline: Path, stage_id: str) -> str:
    from edopipe.pipeline.status import status

    return next(s.line() for s in status(pipeline).stages if s.id == stage_id)


def test_an_edited_grid_reruns_simulate_and_an_edited_comment_does_not(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from edopipe.pipeline.runner import StageStatus, run
    from edopipe.store.files import MANIFEST_NAME
    from edopipe.store.manifest import Manifest

    (tmp_path / "grids").mkdir()
    grid = tmp_path / "grids" / "one.toml"
    grid.write_text(ONE_CLOTH)
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(SIM_PIPELINE)
    monkeypatch.chdir(tmp_path / "grids")  # the grid is found next to the pipeline, not here
    first = run(pipeline)
    assert first.stages[0].status is StageStatus.RAN
    assert [p.name for p in first.output("simulate").glob("*.mcap")] == ["k20.0-b1.0.pull.mcap"]
    # Comments, the name and the description are not what the episodes are made of.
    grid.write_text(
        "# edited: a comment only\n"
        + ONE_CLOTH.replace('"one cloth, for', '"the one cloth of').replace('"one"', '"uno"')
    )
    assert " cached " in _status_of(pipeline, "simulate")
    again = run(pipeline)
    assert again.stages[0].status is StageStatus.SKIPPED
    assert again.stages[0].version_id == first.stages[0].version_id
    # A changed value is: status says which input changed, and simulate runs again.
    grid.write_text(ONE_CLOTH.replace("[20.0]", "[30.0]"))
    line = _status_of(pipeline, "simulate")
    assert (
        line.startswith("simulate (simulate) stale ") and "its grid grids/one.toml changed" in line
    )
    edited = run(pipeline)
    assert edited.stages[0].status is StageStatus.RAN
    assert edited.stages[0].version_id != first.stages[0].version_id
    assert [p.name for p in edited.output("simulate").glob("*.mcap")] == ["k30.0-b1.0.pull.mcap"]
    manifest = Manifest.read(edited.output("simulate") / MANIFEST_NAME)
    assert [r.name for r in manifest.inputs] == ["grid:grids/one.toml"]  # the lineage names it


def _first_key(pipeline: Path) -> str:
    from edopipe.pipeline.file import load_pipeline
    from edopipe.pipeline.runner import stage_key, validate

    pipe = load_pipeline(pipeline)
    specs = validate(pipe)
    return stage_key(pipe, pipe.stages[0], specs[pipe.stages[0].id], []).version_id


def test_a_built_in_grid_is_part_of_the_simulate_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import edopipe.runtime.builtin
    import edopipe.sim.grid

    shipped = edopipe.runtime.builtin.grids_dir() / "quick.toml"
    grids = tmp_path / "package-grids"
    grids.mkdir()
    (grids / "quick.toml").write_text(shipped.read_text())
    for module in (edopipe.runtime.builtin, edopipe.sim.grid):
        monkeypatch.setattr(module, "grids_dir", lambda: grids)
    pipeline = tmp_path / "p.toml"
    pipeline.write_text('[[stages]]\nstage = "simulate"\n')  # the default grid, quick
    before = _first_key(pipeline)
    (grids / "quick.toml").write_text("# a new comment\n" + shipped.read_text())
    assert _first_key(pipeline) == before
    (grids / "quick.toml").write_text(shipped.read_text().replace("rows = ", "rows = 1", 1))
    assert _first_key(pipeline) != before


def test_a_grid_that_is_not_there_is_refused_before_anything_runs(tmp_path: Path) -> None:
    from edopipe.pipeline.runner import run

    pipeline = tmp_path / "p.toml"
    pipeline.write_text(SIM_PIPELINE)
    with pytest.raises(
        ConfigError,
        match=r"p\.toml, stage 'simulate': the grid 'grids/one\.toml' is neither a built-in grid "
        r"\(paper, quick\) nor a grid file: .*one\.toml does not exist .* fix `grid`",
    ):
        run(pipeline)
    assert not (tmp_path / "store").exists()


def test_an_edited_manifest_changes_the_ingest_key_wherever_it_lies(tmp_path: Path) -> None:
    (tmp_path / "recordings").mkdir()
    (tmp_path / "recordings" / "bag.txt").write_text("not read here\n")
    (tmp_path / "manifests").mkdir()
    manifest = tmp_path / "manifests" / "m.toml"
    manifest.write_text("# entries\n")
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(
        '[[stages]]\nstage = "ingest"\nsources = ["recordings"]\n[stages.params]\n'
        'manifest = "../manifests/m.toml"\n'  # outside the recordings folder: not a source
    )
    before = _first_key(pipeline)
    manifest.write_text("# other entries\n")
    assert _first_key(pipeline) != before
    pipeline.write_text(pipeline.read_text().replace("m.toml", "gone.toml"))
    with pytest.raises(ConfigError, match=r"the manifest '\.\./manifests/gone\.toml' is not in"):
        _first_key(pipeline)


def test_importing_a_stage_registers_nothing_until_register_builtin() -> None:
    code = (
        "import edopipe.pipeline.stages.train, edopipe.pipeline.stages.simulate\n"
        "from edopipe.pipeline.spec import STAGES\n"
        "before = sorted(STAGES)\n"
        "from edopipe.pipeline.stages import register_builtin\n"
        "register_builtin(); register_builtin()\n"
        "import json; print(json.dumps([before, sorted(STAGES)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    before, after = json.loads(out.stdout)
    assert before == []
    builtin = "simulate ingest extract-graphs smooth-forces split export train evaluate"
    assert after == sorted(builtin.split())


def test_a_stage_registered_before_keeps_its_place() -> None:
    from edopipe.pipeline.spec import STAGES, registered

    def fake(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
        return None

    with registered("simulate", fake, "test"):
        register_builtin()
        assert STAGES["simulate"].fn is fake
    assert STAGES["simulate"].fn is not fake
