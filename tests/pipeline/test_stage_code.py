"""Editing a stage's module reruns that stage and every later one, in a copy of the package.

``edopipe/`` is copied into a temporary folder; each run is a fresh interpreter with
``PYTHONPATH`` pointing at the copy, so the code versions are those of the edited files. The
pipelines are tiny: four cloths on a 7 x 7 mesh (as in the end-to-end test) through all seven
stages after simulate, and one small rosbag2 recording for ingest.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_e2e import GRID

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]

SIM_PIPELINE = """
[pipeline]
name = "edits"
store = "store"

[[stages]]
stage = "simulate"
sources = ["tiny.toml"]
[stages.params]
grid = "tiny.toml"
envs = ["pull", "bandage"]
executor = "serial"

[[stages]]
stage = "extract-graphs"
[stages.params]
rows = 6
cols = 6
executor = "serial"

[[stages]]
stage = "smooth-forces"
[stages.params]
window = 21
order = 3
executor = "serial"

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
interaction_envs = ["bandage"]

[[stages]]
stage = "train"
[stages.params]
variants = ["NC"]
envs = ["bandage"]
epochs = 1
T = 3
executor = "serial"

[[stages]]
stage = "evaluate"
[stages.params]
probe_epochs = 2
probe_T = [1]
"""

INGEST_PIPELINE = """
[pipeline]
name = "ingest-edits"
store = "store"

[[stages]]
stage = "ingest"
sources = ["rec"]
[stages.params]
wrench_topics = { "/ft_a/wrench" = "a", "/ft_b/wrench" = "b" }

[[stages]]
stage = "extract-graphs"
[stages.params]
rows = 4
cols = 4
executor = "serial"
"""

# Runs a pipeline with the package copy and prints the ids of the stages that ran.
DRIVER = """
import json, sys
import torch
torch.set_num_threads(1)
from edopipe.pipeline.runner import run
from edopipe.pipeline.spec import STAGES
report = run(sys.argv[1])
versions = {name: spec.code_version for name, spec in STAGES.items()}
where = __import__("edopipe").__file__
print(json.dumps({"ran": report.ran, "versions": versions, "edopipe": where}))
"""


def _copy_package(tmp: Path) -> Path:
    dest = tmp / "pkg"
    shutil.copytree(
        ROOT / "edopipe", dest / "edopipe", ignore=shutil.ignore_patterns("__pycache__", "*.so")
    )
    (tmp / "driver.py").write_text(DRIVER)
    return dest


def _run(tmp: Path, pkg: Path, pipeline: str) -> list[str]:
    return _run_versions(tmp, pkg, pipeline)[0]


def _run_versions(tmp: Path, pkg: Path, pipeline: str) -> tuple[list[str], dict[str, str]]:
    """The ids of the stages that ran, and every stage's code version, in the package copy."""
    env = {**os.environ, "PYTHONPATH": str(pkg), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(tmp / "driver.py"), pipeline],
        cwd=tmp,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["edopipe"].startswith(str(pkg)), result  # the copy, not the checkout
    return list(result["ran"]), dict(result["versions"])


def _module_file(pkg: Path, module: str) -> Path:
    base = pkg.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


def _edit(path: Path) -> None:
    path.write_text(path.read_text() + "\n# edited: a change the stage's code version must show\n")


def test_editing_a_stage_module_reruns_it_and_every_later_stage(tmp_path: Path) -> None:
    from edopipe import datasets

    pkg = _copy_package(tmp_path)
    (tmp_path / "tiny.toml").write_text(GRID)
    (tmp_path / "p.toml").write_text(SIM_PIPELINE)
    order = ["simulate", "extract-graphs", "smooth-forces", "split", "export", "train", "evaluate"]
    ran, versions = _run_versions(tmp_path, pkg, "p.toml")
    assert ran == order
    modules = {
        "simulate": "edopipe.sim.run",
        "extract-graphs": "edopipe.preprocess.graphs",
        "smooth-forces": "edopipe.preprocess.forces",
        "split": datasets.split.__module__,
        "export": datasets.export.__module__,
        "train": "edopipe.train",
        "evaluate": "edopipe.evaluate",
    }
    # From the last stage back: each edit changes the code version of its stage (and of any
    # earlier stage whose code imports the module); the first stage it changes reruns with
    # every stage after it, and every stage before that one stays cached.
    for i in reversed(range(len(order))):
        stage = order[i]
        _edit(_module_file(pkg, modules[stage]))
        ran, now = _run_versions(tmp_path, pkg, "p.toml")
        changed = [s for s in order if now[s] != versions[s]]
        assert stage in changed, (stage, changed)
        first = order.index(changed[0])
        assert ran == order[first:], (stage, changed, ran)
        if stage in ("simulate", "split", "train", "evaluate"):  # imported by no earlier stage
            assert first == i, (stage, changed)
        versions = now
    assert _run(tmp_path, pkg, "p.toml") == []


def test_editing_the_ingest_module_reruns_ingest_and_what_reads_it(
    tmp_path: Path, one_textile: Path
) -> None:
    pkg = _copy_package(tmp_path)
    shutil.copytree(one_textile, tmp_path / "rec")
    (tmp_path / "p.toml").write_text(INGEST_PIPELINE)
    assert _run(tmp_path, pkg, "p.toml") == ["ingest", "extract-graphs"]
    _edit(_module_file(pkg, "edopipe.ingest"))
    assert _run(tmp_path, pkg, "p.toml") == ["ingest", "extract-graphs"]
    assert _run(tmp_path, pkg, "p.toml") == []
