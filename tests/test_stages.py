"""Stage code versions: any edit to the code or the compiled sources behind a stage shows."""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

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
        "edopipe.data",
    ]
    if stage == "evaluate":
        modules += ["edopipe.evaluate", "edopipe.report"]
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
