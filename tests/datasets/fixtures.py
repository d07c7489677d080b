"""Synthetic processed episodes, shaped like the output of extract-graphs and smooth-forces.

Each episode has ``/graph`` (rows x cols, row-major), ``/action`` at the same stamps and
``/wrench_paired/a`` and ``/wrench_paired/b`` stamped exactly at the graph stamps. The cloth
responds linearly: its displacement is proportional to action / stiffness.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.records import ActionKind, EpisodeMeta
from edopipe.core.series import ActionSeries, GraphSeries, WrenchSeries
from edopipe.io import episodes

T0 = 1_000_000_000
STEP_NS = 100_000_000
MAX_ACTION = {"lift": 0.1, "bandage": 15.0, "pull": 0.05}
KIND = {"lift": "displacement", "bandage": "force", "pull": "displacement"}
ENVS = ("pull", "lift", "bandage")


def grid(rows: int = 8, cols: int = 8, size: float = 0.2) -> NDArray[np.float32]:
    """A flat rows x cols cloth at z = 0.5, row-major, (V, 3)."""
    x, y = np.meshgrid(np.linspace(0, size, rows), np.linspace(-size / 2, size / 2, cols))
    pts = np.stack([x.T.reshape(-1), y.T.reshape(-1), np.full(rows * cols, 0.5)], axis=1)
    return pts.astype(np.float32)


def lineage(sample_id: str, environment: str) -> list[dict[str, Any]]:
    """A plausible upstream chain: simulate, extract-graphs, smooth-forces."""
    return [
        {"stage": "simulate", "params": {"grid": "test"}, "input_hash": ""},
        {
            "stage": "extract-graphs",
            "params": {"rows": 8, "cols": 8},
            "input_hash": f"raw-{sample_id}-{environment}",
        },
        {
            "stage": "smooth-forces",
            "params": {"window": 21, "order": 3},
            "input_hash": f"graphs-{sample_id}-{environment}",
        },
    ]


def write_processed(
    directory: Path,
    sample_id: str,
    environment: str,
    *,
    stiffness: float = 20.0,
    bending: float = 1.0,
    physical: Mapping[str, float] | None = None,
    source: str = "sim",
    rows: int = 8,
    cols: int = 8,
    levels: int = 30,
    seed: int = 0,
    sensors: Sequence[str] = ("a", "b"),
    chain: Sequence[Mapping[str, Any]] | None = None,
    name: str | None = None,
    chunk_size: int = 1 << 20,
) -> Path:
    """Write one processed episode ``<sample_id>.<environment>.mcap`` into ``directory``."""
    rng = np.random.default_rng([seed, sum(map(ord, sample_id)), ENVS.index(environment)])
    n = levels
    t = T0 + np.arange(n, dtype=np.int64) * STEP_NS
    a = np.linspace(0.0, MAX_ACTION[environment], n)
    g0 = grid(rows, cols)
    u = g0[:, 0] / g0[:, 0].max()
    bump = np.sin(np.pi * u)
    disp = np.zeros((n, rows * cols, 3), np.float64)
    scale = a[:, None] / stiffness
    if environment == "lift":
        disp[:, :, 2] = scale * bump * (1.0 + 0.1 * bending)
    elif environment == "bandage":
        disp[:, :, 2] = -scale * bump * 0.01
        disp[:, :, 0] = scale * (u - 0.5) * 0.001
    else:
        disp[:, :, 0] = scale * (u - 0.5) * 10.0
    pos = g0[None] + disp + rng.normal(scale=1e-4, size=disp.shape)
    pos[0] = g0
    graphs = GraphSeries(t, pos.astype(np.float32), rows, cols)
    kind = ActionKind(KIND[environment])
    actions = ActionSeries(kind, t, a, np.arange(n), levels, MAX_ACTION[environment])
    wrenches = []
    for k, s in enumerate(sensors):
        sign = 1.0 if k % 2 == 0 else -1.0
        f = np.zeros((n, 3))
        f[:, 2] = sign * stiffness * a + rng.normal(scale=0.01, size=n)
        f[:, 0] = bending * a
        q = rng.normal(scale=0.001, size=(n, 3))
        wrenches.append(WrenchSeries(s, f"ft_{s}", t, f, q))
    if physical is None:
        physical = {"elastic_stiffness": stiffness, "bending_stiffness": bending}
    meta = EpisodeMeta(
        sample_id=sample_id,
        source=source,  # type: ignore[arg-type]
        environment=environment,  # type: ignore[arg-type]
        physical=dict(physical),
        seed=seed,
        lineage=tuple(chain if chain is not None else lineage(sample_id, environment)),
    )
    path = Path(directory) / (name or f"{sample_id}.{environment}.mcap")
    w = episodes.EpisodeWriter(
        path, meta, overwrite=True, compression="none", chunk_size=chunk_size
    )
    with w:
        w.add_graphs(graphs)
        w.add_actions(actions)
        for series in wrenches:
            w.add_wrench(series, topic=f"/wrench_paired/{series.sensor_id}")
    return path


def param_grid(n: int) -> list[tuple[float, float]]:
    """The first ``n`` points of a 13 x 11 stiffness x bending grid (143 = the paper's count)."""
    pts = [(10.0 + 3.0 * i, 0.01 + 0.5 * j) for i in range(13) for j in range(11)]
    if n > len(pts):
        pts += [(100.0 + i, 1.0) for i in range(n - len(pts))]
    return pts[:n]


def write_samples(
    directory: Path,
    n: int,
    *,
    envs: Sequence[str] = ENVS,
    source: str = "sim",
    levels: int = 30,
    prefix: str = "s",
    rows: int = 8,
    cols: int = 8,
    chunk_size: int = 1 << 20,
    drop_physical: Mapping[str, Collection[str] | None] | None = None,
) -> list[Path]:
    """Write ``n`` samples (one episode per environment each) over the parameter grid.

    ``drop_physical`` maps sample ids to the physical properties their episodes leave out
    (None: all of them), as real recordings whose manifest entries lack them.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    grid_pts = param_grid(n)
    pts = [grid_pts[(i * 37) % n] for i in range(n)] if n > 1 else grid_pts
    out = []
    for i, (k, b) in enumerate(pts):
        sid = f"{prefix}{i:03d}"
        physical = {"elastic_stiffness": k, "bending_stiffness": b}
        if drop_physical is not None and sid in drop_physical:
            drop = drop_physical[sid]
            physical = {} if drop is None else {p: v for p, v in physical.items() if p not in drop}
        for env in envs:
            out.append(
                write_processed(
                    directory,
                    sid,
                    env,
                    stiffness=k,
                    bending=b,
                    physical=physical,
                    source=source,
                    levels=levels,
                    rows=rows,
                    cols=cols,
                    seed=i,
                    chunk_size=chunk_size,
                )
            )
    return out


def make_export(root: Path, n: int = 20, *, seed: int = 0, **export_kw: Any) -> Path:
    """Episodes, a split and an export under ``root``; returns the export directory."""
    from edopipe.datasets import export, split

    root = Path(root)
    eps = root / "episodes"
    if not eps.exists():
        write_samples(eps, n)
    split([eps], root / "split.json", seed=seed, overwrite=True)
    export([eps], root / "split.json", root / "export", overwrite=True, **export_kw)
    return root / "export"


SMALL_EXPORT = {"rows": 4, "cols": 4, "explore_length": 8, "interaction_envs": ["bandage"]}
"""A 4 x 4, 8-level bandage export: what the ground-truth and floor tests train on."""


def make_small_export(root: Path, drop: Mapping[str, Collection[str] | None]) -> Path:
    """20 small pull + bandage cloths, with the physical properties of ``drop`` left out
    (see :func:`write_samples`), split and exported under ``root``."""
    write_samples(
        Path(root) / "episodes",
        20,
        envs=("pull", "bandage"),
        rows=4,
        cols=4,
        levels=8,
        drop_physical=drop,
    )
    return make_export(root, **SMALL_EXPORT)
