"""Workers that share no disk with the driver, against the commit before them, on the job.

Since issue 27, extract-graphs and smooth-forces hand each worker its input episode's bytes
and write the bytes it returns (``edopipe.preprocess.run``), so that Ray nodes need not see the
driver's store; before, a worker opened the input and wrote its output in the store folder
itself. One path serves every executor, so the local process pool pays the copies too. This
measures what a user waits for: extract-graphs then smooth-forces in a pool of 2 workers, on
simulated episodes (a small grid: small episodes, where the copies weigh most against the work)
and on ingested real-style recordings (the sample set, clouds of some 5000 points: large
episodes). The same job runs in a ``git worktree`` of :data:`BASE_COMMIT` and in the working
tree at the same time, one process each, so that load hits both alike.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from benchmarks.common import REPO, Row, run_in_trees, tree_at

BASE_COMMIT = "1b820ea"  # workers open their inputs and write their outputs in the store


def _inputs(root: Path) -> tuple[Path, Path]:
    from edopipe.ingest import IngestOptions, ingest
    from edopipe.ingest.manifest import load_manifest, lookup
    from edopipe.ingest.synthetic import write_real_samples
    from edopipe.sim.grid import grid_from_values
    from edopipe.sim.run import simulate

    sim = root / "sim"
    grid = grid_from_values("stage-io", [10.0, 25.0, 40.0], [0.01, 2.51, 5.01])
    simulate(["pull", "lift", "bandage"], grid, sim, workers=2, progress=False)
    sample = write_real_samples(root / "set", textiles=4, small=True)
    table = load_manifest(sample.manifest)
    real = root / "real"
    report = ingest(
        list(sample.recordings),
        real,
        infos=lambda s: lookup(table, s),
        options=IngestOptions(wrench_topics={"/ft_a/wrench": "a", "/ft_b/wrench": "b"}),
    )
    assert not report.failed, report.failed
    return sim, real


def run() -> list[Row]:
    """Measure and return the rows."""
    with tempfile.TemporaryDirectory(prefix="edopipe-bench-stage-io-") as tmp:
        root = Path(tmp)
        sim, real = _inputs(root)
        with tree_at(BASE_COMMIT, root) as base:
            got = run_in_trees(
                "stage_io_workload.py", {"old": base, "new": REPO}, root, str(sim), str(real)
            )
    old, new = got["old"], got["new"]
    rows = []
    for name, what in (("sim", "simulated"), ("real", "ingested real-style")):
        rows.append(
            Row(
                f"extract-graphs + smooth-forces, {new[name + '_episodes']} {what} episodes, "
                "2 workers: bytes to and from the workers vs workers on the store",
                new[name],
                old[name],
                "s",
                "<= 1.5x",
                lower_is_better=True,
                note=f"vs {BASE_COMMIT}, the same job at the same time",
            )
        )
    return rows
