"""Export of continuous (real) recordings: graphs paired with the action in force, datapoints
evenly over the levels, G0 at the first level, and episodes without actions named at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from edopipe.core.records import ActionKind, EpisodeMeta
from edopipe.core.series import ActionSeries, GraphSeries, WrenchSeries
from edopipe.datasets import export, read_card, split
from edopipe.errors import InputError
from edopipe.io import episodes

from .fixtures import grid

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def _continuous(
    directory: Path,
    sid: str,
    env: str,
    *,
    levels: int = 45,
    hold_ms: int = 300,
    graph_ms: int = 100,
    cmd_ms: int = 50,
    actions: bool = True,
    lead_ms: int = 250,
) -> Path:
    """A real-like episode: graphs at 10 Hz from ``T0``, a staircase command at 20 Hz that
    starts ``lead_ms`` later and holds each level for ``hold_ms``; the cloth's z follows the
    level, so every graph tells which level it was paired with."""
    dur = levels * hold_ms
    tc = T0 + lead_ms * MS + np.arange(0, dur, cmd_ms, dtype=np.int64) * MS
    level = (tc - tc[0]) // (hold_ms * MS)
    value = level * (1.0 / (levels - 1))
    tg = T0 + np.arange(0, lead_ms + dur, graph_ms, dtype=np.int64) * MS
    # graph k shows the level of the last command at or before it (-1 before the first)
    i = np.searchsorted(tc, tg, side="right") - 1
    shown = np.where(i >= 0, level[np.maximum(i, 0)], -1).astype(np.float64)
    pos = np.repeat(grid()[None], len(tg), 0).astype(np.float64)
    pos[:, :, 2] = shown[:, None] * 1e-3 + np.arange(len(tg))[:, None] * 1e-7
    kind = ActionKind.FORCE if env == "bandage" else ActionKind.DISPLACEMENT
    meta = EpisodeMeta(
        sid,
        "real",
        env,
        physical={"elastic_stiffness": 10.0 + len(sid)},
        config={"action": {"from": "topic", "describe": f"topic /{env}_cmd field data"}},
    )
    path = directory / f"{sid}.{env}.mcap"
    with episodes.EpisodeWriter(path, meta) as w:
        w.add_graphs(GraphSeries(tg, pos.astype(np.float32), 8, 8))
        if actions:
            w.add_actions(ActionSeries(kind, tc, value, level, levels, 1.0))
        for s in ("a", "b"):
            f = np.zeros((len(tg), 3))
            f[:, 2] = shown
            w.add_wrench(WrenchSeries(s, f"ft_{s}", tg, f, np.zeros_like(f)), f"/wrench_paired/{s}")
    return path


def _nodes(rows: pa.Table, name: str, n: int) -> np.ndarray:
    col = rows.column(name).combine_chunks()
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        col = col.flatten()
    return np.asarray(col).reshape(-1, 64, 3)[:n]


def _set(tmp_path: Path, ids: list[str], **kw: object) -> Path:
    eps = tmp_path / "eps"
    eps.mkdir(exist_ok=True)
    for sid in ids:
        _continuous(eps, sid, "pull", levels=40, hold_ms=100, lead_ms=0)
        _continuous(eps, sid, "bandage", **kw)  # type: ignore[arg-type]
    return eps


def test_datapoints_are_evenly_spaced_over_levels_and_paired(tmp_path: Path) -> None:
    eps = _set(tmp_path, ["r01", "r02", "r03", "r04", "r05"])
    split([eps], tmp_path / "split.json", ratios=(0.8, 0.2), seed=0)
    export([eps], tmp_path / "split.json", tmp_path / "ds", interaction_envs=["bandage"])
    card = read_card(tmp_path / "ds")
    assert card.data["params"]["datapoints"] == 30
    rows = pa.ipc.open_stream(tmp_path / "ds" / card.splits["train"]["interactions"][0]).read_all()
    level = rows.column("level").to_numpy()
    first = level[:30]
    # 45 levels -> 30 datapoints over them, both ends included, in order.
    want = np.round(np.linspace(0, 44, 30)).astype(int)
    assert list(first) == list(want)
    gt = _nodes(rows, "gt", 30)
    # each datapoint is a graph that shows its own level: the pairing is right
    assert np.allclose(np.round(gt[:, 0, 2] * 1e3), first)
    g0 = _nodes(rows, "g0", 30)
    assert np.allclose(np.round(g0[:, 0, 2] * 1e3), 0)  # G0 at the first level, not before it
    action = rows.column("action").to_numpy()[:30]
    assert np.allclose(action, want / 44.0, atol=1e-6)
    eps_card = {e["file"]: e for e in card.data["lineage"]["episodes"]}
    bandage = eps_card["r01.bandage.mcap"]
    assert bandage["action_source"] == "topic /bandage_cmd field data"
    assert bandage["unpaired_graphs"] == 3  # the graphs at 0, 100, 200 ms: before any command
    # the pull: its exploration pairs every graph (the command starts with the graphs)
    assert eps_card["r01.pull.mcap"]["unpaired_graphs"] == 0


def test_datapoints_parameter_and_last_graph_of_each_level(tmp_path: Path) -> None:
    eps = _set(tmp_path, ["r01", "r02", "r03", "r04", "r05"], levels=12)
    split([eps], tmp_path / "split.json", ratios=(0.8, 0.2), seed=0)
    export(
        [eps], tmp_path / "split.json", tmp_path / "ds", interaction_envs=["bandage"], datapoints=4
    )
    card = read_card(tmp_path / "ds")
    rows = pa.ipc.open_stream(tmp_path / "ds" / card.splits["train"]["interactions"][0]).read_all()
    assert list(rows.column("level").to_numpy()[:4]) == [0, 4, 7, 11]
    gt = _nodes(rows, "gt", 4)
    # the last graph of a level: the largest graph index among those showing it (hold 300 ms,
    # graphs every 100 ms, the command 250 ms after the first graph)
    k = np.round((gt[:, 0, 2] - np.round(gt[:, 0, 2], 3)) * 1e7)
    assert list(k.astype(int)) == [5, 17, 26, 38]


def test_export_names_every_episode_without_actions(tmp_path: Path) -> None:
    eps = _set(tmp_path, ["r01", "r02", "r03"])
    for sid in ("r02", "r03"):
        (eps / f"{sid}.bandage.mcap").unlink()
    _continuous(eps, "r02", "bandage", actions=False)
    _continuous(eps, "r03", "bandage", actions=False)
    split([eps], tmp_path / "split.json", ratios=(0.8, 0.2), seed=0)
    with pytest.raises(
        InputError,
        match=r"^2 episode\(s\) have no /action topic, so they give no datapoints: "
        r"r02\.bandage\.mcap \(sample r02, bandage\), r03\.bandage\.mcap \(sample r03, "
        r"bandage\)\. Name each recording's action and re-ingest: action = \{ topic = "
        r'"/cmd", field = "data" \} in its manifest entry \(or --action-topic TOPIC\[:FIELD\]\)',
    ):
        export([eps], tmp_path / "split.json", tmp_path / "ds", interaction_envs=["bandage"])


def test_no_graph_in_force_is_an_error(tmp_path: Path) -> None:
    eps = _set(tmp_path, ["r01", "r02", "r03"], lead_ms=251)
    split([eps], tmp_path / "split.json", ratios=(0.8, 0.2), seed=0)
    with pytest.raises(
        InputError, match=r"r0\d\.bandage\.mcap \(sample r0\d, bandage\): no graph has an action"
    ):
        export(
            [eps],
            tmp_path / "split.json",
            tmp_path / "ds",
            interaction_envs=["bandage"],
            action_tolerance_ms=0.0,
        )
