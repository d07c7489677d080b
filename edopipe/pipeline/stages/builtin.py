"""The built-in pipeline stages: adapters from `edopipe run` to each stage's library function.

Each adapter has the stage protocol of :mod:`edopipe.pipeline.spec` (``fn(inputs, out_dir,
params)``), checks its parameters and calls one library function. Each stage's module
registers it (its ``register()``), and :func:`register_builtin` registers them all; the
runner calls it before it validates a pipeline. Importing a module registers nothing.

**Code versions.** Every stage's code version hashes the source of the library modules it
calls and of every module they import (:func:`edopipe.pipeline.codeversion.code_version`), so
editing any of them, or adding a module one of them imports, reruns that stage and, since a
stage's version id covers the version ids of the stages it reads, everything downstream.
``STAGE_CODE_VERSION`` (:mod:`edopipe.pipeline.stages.common`) is bumped by hand for a change
of the adapters.

**Files named by parameters.** simulate's ``grid`` and ingest's ``manifest`` name files whose
content the output depends on; each is registered as a :class:`edopipe.pipeline.spec.FileParam`,
whose resolver in the stage's module finds the file and digests it, so that an edit of the file
reruns the stage (``status`` names it as the input ``grid:<name>`` or ``manifest:<name>``). A
grid is digested as parsed and validated (its samples and simulator config), so a comment, its
name or its description reruns nothing; a manifest lies in the recordings folder, whose bytes
are hashed as a source anyway, so its bytes are.
"""

from __future__ import annotations

from edopipe.pipeline.spec import STAGES
from edopipe.pipeline.stages import datasets, episodes, evaluate, ingest, simulate, train

MODULES = (simulate, ingest, episodes, datasets, train, evaluate)
"""The modules of the built-in stages, in the usual order of a pipeline."""


def register_builtin() -> None:
    """Register every built-in stage whose name is not registered yet.

    A stage registered before under a built-in's name (a test's stand-in, a lab's own
    simulate) keeps its place; calling this again changes nothing.
    """
    before = dict(STAGES)
    for module in MODULES:
        module.register()
    STAGES.update(before)
