"""The package installs anywhere: a built wheel carries the built-in grids and pipelines.

The wheel is built from a copy of the source tree and installed into a fresh virtual
environment that sees the dependencies of the running one through a ``.pth`` file (installing
torch and open3d again would take minutes), but not its editable edopipe: a plain path line in
a ``.pth`` file adds a folder to ``sys.path`` without running the ``.pth`` files in it, so the
editable install's finder is never installed. The commands run from an empty folder.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import edopipe
from edopipe.errors import ConfigError, UnknownChoiceError
from edopipe.runtime.builtin import grids_dir, pipeline_file, pipeline_names, pipelines_dir

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{cmd}: {proc.stdout}\n{proc.stderr}"
    return proc


def build_wheel(tmp: Path) -> Path:
    """Build the wheel from a copy of the tree (the build writes build/ into its source)."""
    src = tmp / "src"
    src.mkdir()
    skip = shutil.ignore_patterns("__pycache__", "*.so", "*.egg-info")
    # symlinks=True: edopipe/pipelines stays the link to ../pipelines that the repository holds
    shutil.copytree(ROOT / "edopipe", src / "edopipe", symlinks=True, ignore=skip)
    shutil.copytree(ROOT / "pipelines", src / "pipelines", ignore=skip)
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    run([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", ".",
         "-w", str(tmp / "dist")], src)  # fmt: skip
    return next((tmp / "dist").glob("edopipe-*.whl"))


def test_the_wheel_installs_and_runs_outside_the_repository(tmp_path: Path) -> None:
    wheel = build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"edopipe/pipelines/{p.relative_to(ROOT / 'pipelines')}" for p in
               (ROOT / "pipelines").rglob("*.toml")}  # fmt: skip
    assert {"edopipe/pipelines/grids/quick.toml", "edopipe/pipelines/sim-quick.toml"} <= shipped
    assert shipped <= names
    assert {"edopipe/py.typed", "edopipe/__main__.py", "edopipe/model/edge_kernels.cpp"} <= names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)

    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    py = venv / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", str(py), "--disable-pip-version-check",
         "install", "-q", "--no-deps", "--no-index", "--ignore-installed", str(wheel)],
        tmp_path)  # fmt: skip
    site = Path(run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                    tmp_path).stdout.strip())  # fmt: skip
    (site / "zz_parent_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = run([str(py), "-c", "import edopipe.runtime.builtin as b; print(b.__file__); "
                 "print(b.grids_dir())"], work).stdout.split()  # fmt: skip
    assert all(Path(w).is_relative_to(venv) for w in where), where
    exe = str(venv / "bin" / "edopipe")
    text = run([exe, "simulate", "--grid", "quick", "--dry-run"], work).stdout
    assert "grid quick: 12 samples" in text and "k46.0-b5.01" in text
    assert "Example: edopipe demo" in run([exe, "demo", "--help"], work).stdout
    assert run([str(py), "-m", "edopipe", "--version"], work).stdout.strip() == (
        f"edopipe {edopipe.__version__}"
    )
    assert not any(work.iterdir())  # a dry run and help write nothing


def test_the_built_ins_are_package_data() -> None:
    assert pipelines_dir().is_relative_to(Path(edopipe.__file__).parent)
    assert {"sim-quick", "sim-paper", "real-bandage"} <= set(pipeline_names())
    assert {p.name for p in grids_dir().glob("*.toml")} >= {"quick.toml", "paper.toml"}
    assert (Path(edopipe.__file__).parent / "py.typed").is_file()
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


def test_a_pipeline_is_a_file_or_a_built_in_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    quick = pipelines_dir() / "sim-quick.toml"
    assert pipeline_file("sim-quick") == pipeline_file("sim-quick.toml") == quick
    assert pipeline_file("pipelines/sim-quick.toml") == quick  # the README's path, anywhere
    own = tmp_path / "pipelines" / "sim-quick.toml"
    own.parent.mkdir()
    own.write_text("[pipeline]\n")
    assert pipeline_file("pipelines/sim-quick.toml") == Path("pipelines/sim-quick.toml")
    with pytest.raises(UnknownChoiceError, match="'sim-quik' is not one of .*sim-quick"):
        pipeline_file("sim-quik")
    with pytest.raises(ConfigError, match=r"The pipeline file a/b.toml does not exist"):
        pipeline_file("a/b.toml")


def test_every_name_a_package_exports_resolves() -> None:
    """Each package's __all__ (some loaded on first use) names what it can give."""
    import importlib
    import pkgutil

    import edopipe

    for info in pkgutil.walk_packages(edopipe.__path__, "edopipe."):
        if not info.ispkg or "._proto" in info.name:
            continue
        module = importlib.import_module(info.name)
        for name in getattr(module, "__all__", ()):
            assert getattr(module, name) is not None, f"{info.name}.{name}"
