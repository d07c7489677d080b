"""The model package loads its names on first use: its configuration reads without torch."""

from __future__ import annotations

import subprocess
import sys

import edopipe.model as model


def test_every_name_of_the_package_resolves() -> None:
    for name in model.__all__:
        assert getattr(model, name) is not None, name
    assert set(model.__all__) <= set(dir(model))
    lazy = {name for names in model._WHERE.values() for name in names}
    assert lazy == set(model.__all__), "edopipe.model: __all__ and _WHERE name other names"


def test_the_training_parameters_and_the_train_stage_check_load_no_torch() -> None:
    code = (
        "import sys\n"
        "import edopipe.train.params, edopipe.pipeline.stages.train\n"
        "from edopipe.model import ObservationScale, Variant\n"
        "assert 'torch' not in sys.modules, 'torch was loaded'\n"
        "from edopipe.model import EdoNet\n"
        "assert 'torch' in sys.modules\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
