"""End to end: simulate, extract-graphs, smooth-forces, split, export, train, evaluate."""

from __future__ import annotations

from pathlib import Path

import pytest

from edopipe.cli.app import main

GRID = """
name = "tiny"
description = "2 x 2 cloths on a 7 x 7 mesh, for the end-to-end test"
[grid]
elastic_stiffness = [10.0, 46.0]
bending_stiffness = [0.01, 5.01]
[sim]
rows = 7
cols = 7
settle_steps = 60
pull_steps = 60
pull_observations = 31
lift_move_steps = 2
lift_settle_steps = 6
bandage_move_steps = 2
bandage_settle_steps = 6
"""

PIPELINE = """
[pipeline]
name = "tiny"
store = "store"

[[stages]]
stage = "simulate"
sources = ["tiny.toml"]
[stages.params]
grid = "tiny.toml"
envs = ["pull", "lift", "bandage"]
workers = 2

[[stages]]
stage = "extract-graphs"
[stages.params]
rows = 6
cols = 6

[[stages]]
stage = "smooth-forces"
[stages.params]
window = 21
order = 3

[[stages]]
stage = "split"
[stages.params]
ratios = [0.5, 0.25, 0.25]
seed = 0

[[stages]]
stage = "export"
[stages.params]
rows = 6
cols = 6

[[stages]]
stage = "train"
[stages.params]
variants = ["EDO", "NC"]
envs = ["bandage"]
epochs = 3
T = 3

[[stages]]
stage = "evaluate"
[stages.params]
probe_epochs = 20
"""


@pytest.mark.slow
def test_pipeline_from_simulate_to_evaluate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "tiny.toml").write_text(GRID)
    pipe = tmp_path / "tiny-pipeline.toml"
    pipe.write_text(PIPELINE)
    assert main(["run", str(pipe)]) == 0
    text = capsys.readouterr().out
    assert "EDO-Net" in text and "NC" in text and "figure:" in text
    report = next((tmp_path / "store" / "evaluate").glob("*/report.md"))
    assert (report.parent / "generalisation.csv").is_file()
    assert list(report.parent.glob("qualitative_*.png"))
    # A rerun skips every stage; the lineage of the training runs goes back to simulate.
    assert main(["run", str(pipe)]) == 0
    assert "0 stage(s) ran, 7 skipped" in capsys.readouterr().out
    train_dir = next((tmp_path / "store" / "train").glob("*/edo-bandage"))
    assert main(["lineage", str(train_dir)]) == 0
    chain = capsys.readouterr().out
    assert "simulate" in chain and "export" in chain
