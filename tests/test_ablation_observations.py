"""The ablation script's studies (benchmarks/ablation_observations.py): which runs each trains,
in which environments, and how a table cell gives the seeds' mean and spread."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.ablation_observations import _cell, _config_key, _jobs, _real_jobs, export_envs


def _export(tmp_path: Path, envs: list[str]) -> Path:
    export = tmp_path / "export"
    export.mkdir()
    card = {"statistics": {"by_environment": {e: {} for e in envs}}}
    (export / "dataset.json").write_text(json.dumps(card))
    return export


def test_the_real_study_trains_in_the_exports_own_environments(tmp_path: Path) -> None:
    export = _export(tmp_path, ["bandage"])
    assert export_envs(export) == ("bandage",)
    jobs = _real_jobs("real", export, tmp_path / "out", 200, [0, 1])
    assert {j.env for j in jobs} == {"bandage"}
    keys = sorted({_config_key(j) for j in jobs})
    assert keys == [
        "EDO-Net, even, T fixed 5",
        "EDO-Net, even-end, T fixed 5",
        "EDO-Net, first, T fixed 5",
        "EDO1, first observation",
        "EDO1, last observation",
        "NC",
    ]
    assert len(jobs) == 2 * len(keys) and {j.seed for j in jobs} == {0, 1}
    # a pipeline's warm-up (the trainer's default), not the simulated studies' 1 epoch
    assert {j.warmup_epochs for j in jobs} == {None} and {j.epochs for j in jobs} == {200}
    assert len({j.out_dir for j in jobs}) == len(jobs)


def test_the_simulated_study_keeps_its_one_epoch_warm_up(tmp_path: Path) -> None:
    jobs = _jobs("rig", _export(tmp_path, ["bandage", "lift"]), tmp_path / "out", 25, [0])
    assert {j.warmup_epochs for j in jobs} == {1}
    assert {j.env for j in jobs} == {"bandage", "lift"}


def test_a_cell_gives_the_seeds_mean_and_std() -> None:
    assert _cell([0.01]) == "10.000"
    assert _cell([0.01, 0.03]) == "20.000 ± 14.142"
    assert _cell(None) == "" and _cell([]) == ""
