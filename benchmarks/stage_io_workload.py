"""One tree's side of ``bench_stage_io``: run in a subprocess whose ``sys.path`` starts at a tree.

Usage: ``python stage_io_workload.py TREE SIM_DIR REAL_DIR WORK_DIR OUT.json``. Runs
extract-graphs then smooth-forces on the episodes of ``SIM_DIR`` (simulated) and of
``REAL_DIR`` (ingested real-style recordings with their clouds), each in a local process pool
of 2 workers, and writes the wall times as JSON.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path


def main(tree: str, sim_dir: str, real_dir: str, work: str, out: str) -> None:
    sys.path.insert(0, tree)
    # the pool's workers are fresh interpreters: they must import the same tree
    os.environ["PYTHONPATH"] = os.pathsep.join([tree, os.environ.get("PYTHONPATH", "")])
    import edopipe
    from edopipe.preprocess.params import ExtractParams, SmoothParams
    from edopipe.preprocess.run import run_stage
    from edopipe.runtime.allocator import tune_allocator

    assert Path(edopipe.__file__).resolve().is_relative_to(Path(tree).resolve()), edopipe.__file__
    tune_allocator()
    root = Path(work)
    times = {}
    for name, src in (("sim", Path(sim_dir)), ("real", Path(real_dir))):
        t0 = time.perf_counter()
        g = run_stage("extract-graphs", [src], root / name / "g", ExtractParams(), workers=2)
        s = run_stage("smooth-forces", [root / name / "g"], root / name / "s", SmoothParams(),
                      workers=2)  # fmt: skip
        times[name] = time.perf_counter() - t0
        assert not g.failed and not s.failed, (g.failed, s.failed)
        times[f"{name}_episodes"] = len(g.written)
    Path(out).write_text(json.dumps(times))


if __name__ == "__main__":
    main(*sys.argv[1:6])
