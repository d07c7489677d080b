"""Graph extraction from a 300k-point cloud on one core, and force smoothing throughput.

The measurements run in a child process pinned to one CPU with ``OMP_NUM_THREADS=1``, so
open3d's OpenMP loops cannot spread over other cores.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import Row, interleaved

CLOUD_POINTS = 300_000
TARGET_MS = 50.0
WRENCH_SAMPLES = 100_000


def _cloud() -> tuple[Any, Any, Any, Any, Any]:
    """A sagging 0.2 m cloth (catenary, grippers 0.15 m apart): 2 mm noise, 5 % outliers, a hole."""
    import numpy as np
    from scipy.optimize import brentq

    rng = np.random.default_rng(0)
    length, span = 0.2, 0.15
    a = brentq(lambda a: 2 * a * math.sinh(span / (2 * a)) - length, 0.005, 10.0)
    c = math.sinh(span / (2 * a))

    def surface(u: Any, v: Any) -> Any:
        x = a * np.arcsinh(u / a - c)
        z = a * (np.cosh(x / a) - math.cosh(span / (2 * a)))
        return np.stack([x + 0.5, v, z + 0.3], axis=-1)

    n_cloth = round(CLOUD_POINTS * 0.95)
    u = rng.uniform(0, length, 2 * n_cloth)
    v = rng.uniform(-length / 2, length / 2, 2 * n_cloth)
    keep = (u - 0.12) ** 2 + (v - 0.03) ** 2 > 0.02**2
    u, v = u[keep][:n_cloth], v[keep][:n_cloth]
    cloth = surface(u, v) + rng.normal(0, 0.002, (n_cloth, 3))
    lo, hi = cloth.min(axis=0) - 0.03, cloth.max(axis=0) + 0.03
    cloud = np.concatenate([cloth, rng.uniform(lo, hi, (CLOUD_POINTS - n_cloth, 3))])
    rng.shuffle(cloud)
    gu, gv = np.meshgrid(np.linspace(0, length, 8), np.linspace(-length / 2, length / 2, 8))
    truth = surface(gu.T.ravel(), gv.T.ravel())
    ends = surface(np.array([0.0, length]), np.zeros(2))
    box = np.stack([lo - 0.01, hi + 0.01])
    return cloud.astype(np.float32), ends[0], ends[1], truth, box


def _measure() -> dict[str, float]:
    """Run in the pinned child: time extraction, naive preprocessing and smoothing."""
    import numpy as np
    import open3d as o3d
    from scipy.signal import savgol_filter

    from edopipe.core.series import WrenchSeries
    from edopipe.preprocess.forces import smooth
    from edopipe.preprocess.graphs import GripperPose, graph_from_cloud

    cloud, a, b, truth, box = _cloud()
    pa, pb = GripperPose(a), GripperPose(b)

    def ours() -> Any:
        return graph_from_cloud(
            cloud, pa, pb, jaw_width=0.2, jaw_axis=[0, 1, 0], workspace=box, where="bench"
        )

    def naive() -> Any:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
        return pcd.voxel_down_sample(0.003).remove_statistical_outlier(16, 2.0)

    graph = ours()
    err = np.linalg.norm(graph.positions - truth, axis=1)
    naive()
    t_ours, t_naive = interleaved(ours, naive, repeat=15)
    samples = []
    for _ in range(15):
        t0 = time.perf_counter()
        ours()
        samples.append(time.perf_counter() - t0)

    rng = np.random.default_rng(1)
    n = WRENCH_SAMPLES
    data = np.cumsum(rng.normal(size=(n, 6)), axis=0)
    t_reg = np.arange(n, dtype=np.int64) * 1_000_000
    t_irr = np.cumsum(rng.choice([800_000, 1_000_000, 1_200_000], n)).astype(np.int64)
    reg = WrenchSeries("a", "a", t_reg, data[:, :3], data[:, 3:])
    irr = WrenchSeries("a", "a", t_irr, data[:, :3], data[:, 3:])
    s_reg, s_bare = interleaved(lambda: smooth(reg), lambda: savgol_filter(data, 21, 3, axis=0))
    s_irr, s_bare2 = interleaved(lambda: smooth(irr), lambda: savgol_filter(data, 21, 3, axis=0))
    return {
        "graph_ms": t_ours * 1e3,
        "graph_median_ms": float(np.median(samples)) * 1e3,
        "naive_ms": t_naive * 1e3,
        "mean_mm": float(err.mean()) * 1e3,
        "max_mm": float(err.max()) * 1e3,
        "points_used": graph.stats.points_used,
        "smooth_regular": n / s_reg / 1e6,
        "bare_regular": n / s_bare / 1e6,
        "smooth_irregular": n / s_irr / 1e6,
        "bare_irregular": n / s_bare2 / 1e6,
    }


def _child() -> None:
    print(json.dumps(_measure()))


def run() -> list[Row]:
    """Measure in a child process pinned to one core; return the comparison rows."""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(root))
    cpu = min(os.sched_getaffinity(0))
    code = (
        f"import os; os.sched_setaffinity(0, {{{cpu}}}); "
        "import benchmarks.bench_graphs as b; b._child()"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, check=True
    )
    m = json.loads(out.stdout.strip().splitlines()[-1])
    return [
        Row(
            name="graph_from_cloud 300k pts, 1 core",
            ours=m["graph_ms"],
            reference=m["naive_ms"],
            unit="ms",
            target=f"<= {TARGET_MS:.0f} ms",
            lower_is_better=True,
            note=(
                f"ref: open3d voxel 3 mm + outlier removal alone; median {m['graph_median_ms']:.1f}"
                f" ms; {m['points_used']} pts fitted; node error mean {m['mean_mm']:.2f} mm, "
                f"max {m['max_mm']:.2f} mm"
                + ("" if m["graph_ms"] <= TARGET_MS else " -- TARGET MISSED")
            ),
        ),
        Row(
            name="smooth 6 axes, 100k regular samples",
            ours=m["smooth_regular"],
            reference=m["bare_regular"],
            unit="Msample/s",
            target=">= 0.5x bare savgol_filter",
            note="ref: bare scipy savgol_filter on the same (N, 6) array",
        ),
        Row(
            name="smooth 6 axes, 100k irregular samples",
            ours=m["smooth_irregular"],
            reference=m["bare_irregular"],
            unit="Msample/s",
            target="reported (includes resampling)",
            note="ref: bare scipy savgol_filter, no resampling",
        ),
    ]
