"""A pipeline on Ray workers and an S3 store, against a local pool and a store folder.

What a lab waits for when it moves to a cluster: ``sim-quick`` up to its export (simulate,
extract-graphs, smooth-forces, split, export), once as ``make demo`` runs it (a process pool of
2 workers, a store folder) and once with every stage that has workers on Ray (a local Ray of 2
CPUs, started once for the run, whose workers get their inputs as bytes) and its store on S3
(moto's server on
127.0.0.1: every version pushed, manifest last, under the store's leased lock). Both from an
empty store, one after the other, on the same machine; the target is that the cluster costs at
most 1.3x on one machine, where Ray and the object store add only overhead.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO, Row

STAGES_WITH_WORKERS = ("simulate", "extract-graphs", "smooth-forces")


def _pipeline(root: Path, store: str, executor: str, endpoint: str | None) -> Path:
    text = (REPO / "pipelines" / "sim-quick.toml").read_text()
    text = text.replace('store = "../data/store"', f'store = "{store}"', 1)
    if endpoint is not None:
        text = text.replace(f'store = "{store}"', f'store = "{store}"\nendpoint_url = "{endpoint}"')
    lines = []
    stage = None
    for line in text.splitlines():
        if line.startswith("stage = "):
            stage = line.split('"')[1]
        lines.append(line)
        if line == "[stages.params]" and stage in STAGES_WITH_WORKERS:
            lines.append(f'executor = "{executor}"')
    text = "\n".join(lines).replace('grid = "quick"', f'grid = "{REPO}/pipelines/grids/quick.toml"')
    path = root / f"{executor}.toml"
    path.write_text(text + "\n")
    return path


def run() -> list[Row]:
    """Measure and return the rows."""
    import fsspec
    from moto.server import ThreadedMotoServer

    from edopipe.pipeline.runner import run as run_pipeline

    with tempfile.TemporaryDirectory(prefix="edopipe-bench-cluster-") as tmp:
        root = Path(tmp)
        os.environ["EDOPIPE_CACHE_DIR"] = str(root / "cache")
        local = _pipeline(root, str(root / "store"), "process", None)
        t0 = time.perf_counter()
        run_pipeline(local, until="export")
        t_local = time.perf_counter() - t0
        server = ThreadedMotoServer(port=0, verbose=False)
        server.start()
        try:
            host, port = server.get_host_and_port()
            endpoint = f"http://{host}:{port}"
            for k, v in (("AWS_ACCESS_KEY_ID", "bench"), ("AWS_SECRET_ACCESS_KEY", "bench"),
                         ("AWS_DEFAULT_REGION", "us-east-1")):  # fmt: skip
                os.environ.setdefault(k, v)
            fs, _ = fsspec.core.url_to_fs("s3://bench", endpoint_url=endpoint)
            fs.mkdir("bench")
            cluster = _pipeline(root, "s3://bench/store", "ray", endpoint)
            t0 = time.perf_counter()
            run_pipeline(cluster, until="export")
            t_cluster = time.perf_counter() - t0
        finally:
            server.stop()
    return [
        Row(
            "sim-quick to export: Ray workers and an S3 store vs a local pool and a folder",
            t_cluster,
            t_local,
            "s",
            "<= 1.3x",
            lower_is_better=True,
            note="one machine, 2 CPUs each; one Ray for the run, S3 on moto's server",
        )
    ]
