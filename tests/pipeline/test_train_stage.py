"""The train stage's executors: runs side by side on a pool or Ray, the same bytes as serially.

Tiny real exports (4 x 4 graphs, 8 levels) and 2-epoch runs; each pool or Ray run pays a worker
start (a few seconds), so the runs here are few.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from edopipe.datasets.versions import verify
from edopipe.errors import ConfigError, PartialFailure
from edopipe.pipeline.runner import run
from edopipe.pipeline.spec import STAGES, registered
from edopipe.pipeline.stages.builtin import register_builtin
from edopipe.pipeline.stages.train import train_stage
from edopipe.pipeline.stages.trainwork import EPOCH_TIME
from edopipe.store.files import MANIFEST_NAME, tree_files
from edopipe.store.manifest import Manifest
from edopipe.train.runs import LOG_NAME, read_run_card
from tests.datasets.fixtures import make_export, write_samples
from tests.loglines import log_lines_fixture  # noqa: F401 (the fixture log_lines)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHAPE = {"rows": 4, "cols": 4}
EXPORT_KW = {**SHAPE, "explore_length": 8, "interaction_envs": ["lift", "bandage"]}
# Bandage2Lifting and an inverse model, both from the bandage run, and one independent run.
RUNS: list[dict[str, Any]] = [
    {"variant": "EDO", "env": "bandage"},
    {"variant": "NC", "env": "lift"},
    {"name": "b2l", "variant": "EDO", "env": "lift", "init_from": "edo-bandage"},
    {
        "name": "inv",
        "variant": "EDO",
        "env": "bandage",
        "inverse": True,
        "init_from": "edo-bandage",
        "freeze_adaptation": True,
    },
]
WALL_CLOCK = {f".{LOG_NAME}", ".loss_curve.png"}  # hidden: what train wrote, with its timings


def _samples(out_dir: Path, n: int) -> None:
    write_samples(out_dir, n, envs=("pull", "lift", "bandage"), levels=8, **SHAPE)


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 cloths in three environments, exported for lift and bandage (read-only)."""
    root = tmp_path_factory.mktemp("train-stage")
    _samples(root / "episodes", 12)
    return make_export(root, **EXPORT_KW)


def _inputs(export: Path) -> list[Path]:
    return sorted(p for p in export.rglob("*") if p.is_file())


def _train(export: Path, out: Path, **params: Any) -> Path:
    out.mkdir(parents=True)
    # on the CPU, whatever the machine has: these tests compare bytes across executors
    train_stage(_inputs(export), out, {"epochs": 2, "T": 4, "device": "cpu", **params})
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _same_bytes(a: Path, b: Path) -> None:
    """Every file of two train stage outputs is the same, but the hidden timed originals."""
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys()
    hidden = {k for k in fa if Path(k).name.startswith(".")}
    assert {Path(k).name for k in hidden} <= WALL_CLOCK
    differ = sorted(k for k in fa if fa[k] != fb[k])
    assert set(differ) <= hidden, differ
    for k in fa.keys() - hidden:
        assert fa[k] == fb[k], k


@pytest.fixture(scope="module")
def serial(export: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The runs of RUNS for seeds 0 and 1, trained one after another (read-only)."""
    return _train(
        export,
        tmp_path_factory.mktemp("serial") / "train",
        runs=RUNS,
        seeds=[0, 1],
        executor="serial",
    )


def test_the_pool_writes_the_bytes_of_a_serial_run(
    export: Path, serial: Path, tmp_path: Path, log_lines: list[str]
) -> None:
    pool = _train(export, tmp_path / "train", runs=RUNS, seeds=[0, 1], workers=2)
    _same_bytes(serial, pool)
    err = "\n".join(log_lines)
    assert "train: 8 run(s) on 2 process worker(s), 1 torch thread(s) each" in err
    done = re.findall(r"^train: \[(\d)/8\] run (\S+) done in [\d.]+ s: best epoch \d", err, re.M)
    assert [int(k) for k, _ in done] == list(range(1, 9))
    order = [name for _, name in done]
    # A run that starts from another starts once that one has finished: it read its run card
    # (written last) and best checkpoint, and trained on from them exactly as serially.
    for child, parent in [("b2l", "edo-bandage"), ("inv-s1", "edo-bandage-s1")]:
        assert order.index(parent) < order.index(child)
        card = read_run_card(pool / child)
        assert card["init_from"]["run_id"] == read_run_card(pool / parent)["run_id"]
        assert card["init_from_path"] == f"../{parent}"


def test_wall_clock_times_stay_out_of_every_hashed_file(serial: Path) -> None:
    run_dir = serial / "edo-bandage"
    timed, kept = (run_dir / f".{LOG_NAME}").read_text(), (run_dir / LOG_NAME).read_text()
    assert re.search(r"^epoch 2 .* \(\d+\.\d+ s\)$", timed, re.M)  # train's own log
    assert kept == EPOCH_TIME.sub("", timed) and " s)" not in kept
    assert "epoch 2 loss " in kept
    listed = tree_files(serial)  # what a manifest hashes and verify checks
    assert not any(Path(p).name in WALL_CLOCK for p in listed)
    assert {f"edo-bandage/{n}" for n in ("train.log", "run.json", "best.pt")} <= set(listed)


def test_a_seed_list_trains_every_run_once_per_seed_with_predictable_names(serial: Path) -> None:
    names = {"edo-bandage", "nc-lift", "b2l", "inv"}
    assert {p.name for p in serial.iterdir()} == names | {f"{n}-s1" for n in names}
    for name in names:
        assert read_run_card(serial / name)["config"]["seed"] == 0
        assert read_run_card(serial / f"{name}-s1")["config"]["seed"] == 1
    # init_from pairs the seeds: the seed-1 fine-tune starts from the seed-1 bandage run.
    for name in ("b2l", "inv"):
        assert read_run_card(serial / name)["init_from"]["name"] == "edo-bandage"
        assert read_run_card(serial / f"{name}-s1")["init_from"]["name"] == "edo-bandage-s1"
    a = (serial / "edo-bandage" / "best.pt").read_bytes()
    assert a != (serial / "edo-bandage-s1" / "best.pt").read_bytes()


def test_the_suffix_is_the_seed_and_bad_seed_lists_are_refused(
    export: Path, tmp_path: Path
) -> None:
    out = _train(
        export,
        tmp_path / "a",
        variants=["NC"],
        envs=["lift"],
        seeds=[7, 3],
        executor="serial",
        epochs=1,
    )
    assert sorted(p.name for p in out.iterdir()) == ["nc-lift", "nc-lift-s3"]
    assert read_run_card(out / "nc-lift")["config"]["seed"] == 7
    bad = [
        ({"seeds": [1, 1]}, r"lists a seed twice"),
        ({"seeds": []}, r"`seeds` must be a list of integers"),
        ({"seeds": [0, 1], "seed": 0}, r"both `seed` and `seeds`"),
        ({"seeds": [0], "runs": [{"variant": "NC", "env": "lift", "seed": 2}]}, r"its own seed"),
        (
            {"seeds": [0, 1], "runs": [RUNS[1], {**RUNS[1], "name": "nc-lift-s1"}]},
            r"Two train runs are named nc-lift-s1",
        ),
        ({"runs": [RUNS[2], RUNS[0]]}, r"Run b2l starts from 'edo-bandage', which is not an ear"),
        ({"workers": 0}, r"`workers` must be a positive integer"),
        ({"explore_scale": "per-cloth"}, r"explore_scale 'per-cloth' is not one of global, per-n"),
        ({"explore_forces": "no"}, r"explore_forces must be true or false, not 'no'"),
    ]
    for i, (params, match) in enumerate(bad):
        with pytest.raises(ConfigError, match=match):
            _train(export, tmp_path / f"bad{i}", **params)
        assert list((tmp_path / f"bad{i}").iterdir()) == []  # refused before any training


def test_a_run_can_list_its_own_seeds_and_the_runs_from_it_follow_them(
    export: Path, tmp_path: Path
) -> None:
    # The headline rows of a table over three seeds, the others once: what sim-paper does.
    runs = [
        {"variant": "NC", "env": "lift", "seeds": [0, 2]},
        {"name": "b2l", "variant": "NC", "env": "lift", "init_from": "nc-lift"},
        {"variant": "NC", "env": "bandage"},
    ]
    out = _train(export, tmp_path / "a", runs=runs, executor="serial", epochs=1)
    assert sorted(p.name for p in out.iterdir()) == ["b2l", "nc-bandage", "nc-lift", "nc-lift-s2"]
    assert read_run_card(out / "nc-lift-s2")["config"]["seed"] == 2
    assert read_run_card(out / "b2l")["init_from"]["name"] == "nc-lift"
    bad = [
        (
            {"seeds": [0], "runs": [{**RUNS[1], "seeds": [1]}]},
            r"Run nc-lift gives its own seed\(s\), but the train stage lists `seeds`",
        ),
        ({"runs": [{**RUNS[1], "seeds": [1, 1]}]}, r"Run nc-lift's `seeds` lists a seed twice"),
        ({"runs": [{**RUNS[1], "seeds": [1], "seed": 1}]}, r"Run nc-lift gives both `seed` an"),
        (
            {"runs": [RUNS[0], {**RUNS[2], "seeds": [0, 1]}]},
            r"Run b2l trains seed\(s\) \[0, 1\] but starts from run edo-bandage, which "
            r"trains \[0\]",
        ),
    ]
    for i, (params, match) in enumerate(bad):
        with pytest.raises(ConfigError, match=match):
            _train(export, tmp_path / f"bad{i}", **params)


def test_a_failed_run_skips_the_runs_started_from_it_and_the_others_finish(
    export: Path, tmp_path: Path, log_lines: list[str]
) -> None:
    runs = [
        {"name": "bad", "variant": "EDO", "env": "bandage", "T": 99},  # longer than recorded
        {"name": "child", "variant": "EDO", "env": "lift", "init_from": "bad"},
        {"name": "grandchild", "variant": "EDO", "env": "lift", "init_from": "child"},
        RUNS[1],
    ]
    with pytest.raises(PartialFailure) as info:
        _train(export, tmp_path / "train", runs=runs, workers=2)
    msg = str(info.value)
    assert msg.startswith("1 of 4 training run(s) failed and 2 that start from them were not ")
    assert "bad: T = 99 is longer than the 8 exploratory observations" in msg
    assert "child: it starts from run bad, which failed" in msg
    assert "grandchild: it starts from run child, which was not trained" in msg
    assert [n for n, _ in info.value.failures] == ["bad", "child", "grandchild"]
    err = " ".join(" ".join(log_lines).split())
    assert "train: [2/4] skipped run child: it starts from run bad, which failed" in err
    assert "run nc-lift done in" in err
    assert sorted(p.name for p in (tmp_path / "train").iterdir()) == ["nc-lift"]


def test_execution_params_are_left_out_of_the_version_id() -> None:
    register_builtin()  # as the runner does: the test does not rely on an earlier test's run
    assert {"executor", "workers", "threads"} <= STAGES["train"].execution_params
    assert "seeds" not in STAGES["train"].execution_params


def _episodes(inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None:
    _samples(out_dir, int(params["samples"]))


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(value)  # strings, numbers and booleans are written alike


def _pipeline(path: Path, store: str, train: dict[str, Any]) -> Path:
    stages = [
        ("episodes", {"samples": 8}),
        ("split", {"seed": 0}),
        ("export", EXPORT_KW),
        ("train", {"epochs": 2, "T": 4, "device": "cpu", **train}),  # bytes compared: the CPU
    ]
    lines = ["[pipeline]", 'name = "train-executors"', f'store = "{store}"', ""]
    for stage, params in stages:
        lines += ["[[stages]]", f'stage = "{stage}"', "[stages.params]"]
        lines += [f"{k} = {_toml(v)}" for k, v in params.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def episodes_stage() -> Iterator[None]:
    with registered("episodes", _episodes, "1", consumes=(), produces="episodes"):
        yield


@pytest.mark.usefixtures("episodes_stage")
def test_a_pipeline_gets_one_version_and_manifest_from_every_executor(tmp_path: Path) -> None:
    runs = {"runs": [RUNS[0], RUNS[2]]}
    a = run(_pipeline(tmp_path / "a.toml", "a", {**runs, "executor": "serial"}))
    b = run(_pipeline(tmp_path / "b.toml", "b", {**runs, "workers": 2, "threads": 1}))
    ta, tb = a.output("train"), b.output("train")
    assert ta.name == tb.name  # the same version id
    # The manifest hashes every file but the hidden timed originals: the same bytes everywhere.
    assert (ta / MANIFEST_NAME).read_bytes() == (tb / MANIFEST_NAME).read_bytes()
    assert verify(ta) == [] and verify(tb) == []
    files = Manifest.read(ta / MANIFEST_NAME).files
    assert "edo-bandage/train.log" in files and "edo-bandage/.train.log" not in files
    assert (ta / "edo-bandage" / f".{LOG_NAME}").is_file()
    _same_bytes(ta, tb)
    # Changing only how it runs reuses the output.
    again = run(_pipeline(tmp_path / "a.toml", "a", {**runs, "executor": "process"}))
    assert "train" in again.skipped


@pytest.mark.slow
def test_ray_writes_the_bytes_of_a_serial_run(
    export: Path, serial: Path, tmp_path: Path, ray_session: None
) -> None:
    out = _train(export, tmp_path / "train", runs=RUNS, seeds=[0, 1], executor="ray", workers=2)
    _same_bytes(serial, out)


def test_a_run_on_a_gpu_has_a_version_id_of_its_own_and_books_a_gpu(tmp_path: Path) -> None:
    """The device is part of a train run's identity: a GPU computes other floats than the CPU,
    so a run on CUDA may never share a version id with the same run on the CPU, while runs on
    the CPU keep the ids they had before the device counted."""
    import torch

    from edopipe.pipeline.stages.builtin import register_builtin
    from edopipe.pipeline.stages.traindevice import run_device, train_identity
    from edopipe.pipeline.stages.trainwork import TrainRun

    register_builtin()
    spec = STAGES["train"]
    base = {"variants": ["EDO"], "envs": ["bandage"], "epochs": 2}
    cpu = spec.keyed_params({**base, "device": "cpu", "threads": 2, "workers": 1})
    assert cpu == base  # execution only: neither threads nor workers nor the CPU count
    assert spec.keyed_params({**base, "device": "cuda"}) == {**base, "devices": ["cuda"]}
    if not torch.cuda.is_available():
        assert run_device("auto") == "cpu" and spec.keyed_params({**base, "device": "auto"}) == base
    runs = [
        {"variant": "EDO", "env": "bandage", "device": "cuda:1"},
        {"variant": "NC", "env": "lift"},
    ]
    assert train_identity({"runs": runs, "device": "cpu"}) == {"devices": ["cuda:1", "cpu"]}
    run_on = {
        "name": "r",
        "dataset": tmp_path,
        "out_dir": tmp_path,
        "variant": "EDO",
        "env": "bandage",
        "init_from": None,
        "freeze_adaptation": False,
        "epochs": 1,
        "threads": 3,
        "options": (),
    }
    on_gpu = TrainRun(**run_on, device="cuda:1").resources()  # type: ignore[arg-type]
    on_cpu = TrainRun(**run_on, device="cpu").resources()  # type: ignore[arg-type]
    assert (on_gpu.cpus, on_gpu.gpus) == (3, 1) and (on_cpu.cpus, on_cpu.gpus) == (3, 0)


def test_an_interrupted_stage_keeps_its_finished_runs_and_resumes_the_others(
    export: Path, serial: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    log_lines: list[str],
) -> None:  # fmt: skip
    """The driver writes every run's checkpoints as they come; an attempt cut short keeps what
    finished and resumes each run that has a checkpoint, to the bytes of an uninterrupted run."""
    from edopipe.pipeline.stages import trainwork as stage

    write = stage.write_run_files
    cut = {"b2l": 1}  # after the driver has written b2l's files of epoch 1

    def interrupted(run_dir: Path, files: Any) -> None:
        write(run_dir, files)
        names = [n for n, _ in files]
        if cut.get(run_dir.name) and "last.pt" in names and "run.json" not in names:
            cut[run_dir.name] -= 1
            if not cut[run_dir.name]:
                raise OSError("the driver went away")

    monkeypatch.setattr(stage, "write_run_files", interrupted)
    out = tmp_path / "train"
    with pytest.raises(PartialFailure, match="b2l: OSError"):
        _train(export, out, runs=RUNS, executor="serial")
    b2l = out / "b2l"
    assert (b2l / "last.pt").is_file() and not (b2l / "run.json").exists()
    assert len((b2l / "metrics.jsonl").read_text().splitlines()) == 1
    monkeypatch.setattr(stage, "write_run_files", write)
    log_lines.clear()
    train_stage(_inputs(export), out, {"epochs": 2, "T": 4, "device": "cpu", "runs": RUNS,
                                       "executor": "serial"})  # fmt: skip
    err = "\n".join(log_lines)
    assert "train: 3 run(s) kept from an interrupted attempt of the stage" in err
    assert re.search(r"run b2l done in [\d.]+ s \(resumed from epoch 1\)", err), err
    for name in ("edo-bandage", "nc-lift", "b2l", "inv"):
        _same_bytes(serial / name, out / name)


@pytest.mark.usefixtures("episodes_stage")
def test_a_driver_killed_mid_train_resumes_with_only_the_missing_epochs(tmp_path: Path) -> None:
    """The runner keeps the train stage's unfinished output for its next attempt."""
    import os
    import subprocess
    import sys

    from tests.pipeline.test_runner import ROOT

    runs = {"runs": [RUNS[0], RUNS[1]], "executor": "process", "workers": 2, "epochs": 3}
    clean = run(_pipeline(tmp_path / "clean.toml", "clean", runs))
    script = tmp_path / "driver.py"
    script.write_text(KILLED_TRAIN_DRIVER)
    pipe = _pipeline(tmp_path / "p.toml", "store", runs)
    done = subprocess.run(
        [sys.executable, str(script), str(pipe)],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True,
        text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == -9, done.stderr[-3000:]
    (left,) = (tmp_path / "store" / "train").glob(".*.partial-*")
    metrics = {p.parent.name: p.read_text().count("\n") for p in left.glob("*/metrics.jsonl")}
    assert metrics.get("nc-lift") == 2, metrics  # killed after its second epoch reached the driver
    again = run(pipe)
    assert again.skipped == ["episodes", "split", "export"]
    assert again.output("train").name == clean.output("train").name
    assert not list((tmp_path / "store" / "train").glob(".*.partial-*"))
    _same_bytes(clean.output("train"), again.output("train"))
    log = (again.output("train") / "nc-lift" / ".train.log").read_text()
    assert "resume at epoch 3" in log and log.count("epoch 1 ") == 1


KILLED_TRAIN_DRIVER = """
import os, signal, sys
from pathlib import Path

from edopipe.pipeline.runner import run
from edopipe.pipeline.spec import registered
from edopipe.pipeline.stages import trainwork as stage
from tests.pipeline import test_train_stage as t

write = stage.write_run_files

def killing(run_dir, files):
    write(run_dir, files)
    lines = (run_dir / "metrics.jsonl").read_text().count("\\n") if run_dir.name == "nc-lift" else 0
    if lines == 2 and "run.json" not in dict(files):
        os.kill(os.getpid(), signal.SIGKILL)  # the driver dies mid-stage

if __name__ == "__main__":  # the pool's workers import this script again
    stage.write_run_files = killing
    with registered("episodes", t._episodes, "1", consumes=(), produces="episodes"):
        run(Path(sys.argv[1]))
"""
