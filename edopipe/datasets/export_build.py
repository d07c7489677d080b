"""Export, step 2 (build): the columns of every split and the train split's statistics.

Rows are sorted (sample, environment, level); each sample's exploration sequence is
``explore_length`` pull observations evenly spaced over its recorded pull. Statistics are the
population mean and std over the train split, per environment and pooled, with the channels
whose std is noise floored (readers centre them and do not scale them). The state change δG
is scaled per axis or, by default, with one scale for its three axes
(:class:`~edopipe.core.choices.DeltaScale`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.choices import DeltaScale
from edopipe.datasets.card import ENVIRONMENTS, EXPLORATION_ENV
from edopipe.datasets.export_validate import EpisodeData, even_indices, has_mesh
from edopipe.datasets.splitfile import SplitFile

STD_FLOOR_GROUP = 1e-4
"""A channel whose std is at most this fraction of the largest std of its group is floored."""
STD_FLOOR_STAT = 1e-6
"""... or at most this fraction of the largest std of the whole statistic (all its groups)."""


def _scales(std: Sequence[float], group: int) -> tuple[list[float], list[bool]]:
    """What readers divide by: the std, or 1 for a floored channel (centred, not scaled).

    Channels come in groups of ``group`` (x, y, z of a position; the force or the torque of one
    sensor). A channel is floored when its std is 0, or numerical noise next to its group's or
    the statistic's largest std: dividing by it would feed amplified noise to the models.
    """
    sd = np.asarray(std, np.float64)
    if not len(sd):
        return [], []
    top = float(sd.max())
    groups = sd.reshape(-1, group).max(axis=1).repeat(group)
    floored = (sd <= 0) | (sd <= STD_FLOOR_GROUP * groups) | (sd <= STD_FLOOR_STAT * top)
    return [1.0 if f else float(v) for v, f in zip(sd, floored, strict=True)], floored.tolist()


def _stats(x: NDArray[Any], axis_len: int, group: int | None = None) -> dict[str, Any]:
    flat = np.asarray(x).reshape(-1, axis_len)
    if len(flat) == 0:
        zero = [0.0] * axis_len
        return {"mean": zero, "std": zero, "scale": [1.0] * axis_len,
                "floored": [True] * axis_len, "count": 0}  # fmt: skip
    std = [float(v) for v in flat.std(axis=0, dtype=np.float64)]
    scale, floored = _scales(std, group or axis_len)
    return {
        "mean": [float(v) for v in flat.mean(axis=0, dtype=np.float64)],
        "std": std,
        "scale": scale,
        "floored": floored,
        "count": len(flat),
    }


def _isotropic(stats: dict[str, Any]) -> dict[str, Any]:
    """``stats`` of a displacement (x, y, z) with one scale for its three axes: the root mean of
    their variances, so that the normalised δG weighs an error by its size, not its direction.
    Only a displacement that never moves is floored (centred, not scaled)."""
    var = float(np.mean(np.square(stats["std"]))) if stats["count"] else 0.0
    still = not var > 0
    n = len(stats["std"])
    return {**stats, "scale": [1.0 if still else math.sqrt(var)] * n, "floored": [still] * n}


def _nan_stats(x: NDArray[np.float64]) -> dict[str, Any]:
    out: dict[str, Any] = {"mean": [], "std": [], "count": [], "constant": []}
    for j in range(x.shape[1]):
        col = x[:, j][np.isfinite(x[:, j])]
        out["mean"].append(float(col.mean()) if len(col) else None)
        out["std"].append(float(col.std()) if len(col) else None)
        out["count"].append(len(col))
        # the same for every train sample that gives it: it tells no cloth from another
        spread = float(col.max() - col.min()) if len(col) >= 2 else np.inf
        out["constant"].append(spread <= 1e-12 * max(1.0, float(np.abs(col).max(initial=0.0))))
    return out


def build_split(
    read: Mapping[tuple[str, str], EpisodeData],
    ids: Sequence[str],
    envs: Sequence[str],
    explore_length: int,
) -> dict[str, NDArray[Any]]:
    """The columns of one split (samples ``ids``), as arrays: datapoints and exploration."""
    g0s, gts, acts, forces, samples, levels, env_codes = [], [], [], [], [], [], []
    mesh_deltas: list[NDArray[np.float32]] = []
    with_mesh = has_mesh(read.values())
    xg, xf, xa = [], [], []
    env_order = sorted(envs, key=ENVIRONMENTS.index)
    for i, sid in enumerate(ids):
        for env in env_order:
            r = read.get((sid, env))
            if r is None:
                continue
            n = len(r.positions)
            g0s.append(np.broadcast_to(r.g0, r.positions.shape))
            gts.append(r.positions)
            acts.append(r.action)
            forces.append(r.force)
            samples.append(np.full(n, i, np.int32))
            levels.append(r.level)
            env_codes.append(np.full(n, ENVIRONMENTS.index(env), np.int8))
            if with_mesh:
                assert r.mesh_positions is not None and r.mesh_g0 is not None
                mesh_deltas.append(r.mesh_positions - r.mesh_g0)
        pull = read[(sid, EXPLORATION_ENV)]
        idx = even_indices(len(pull.positions), explore_length)
        xg.append(pull.positions[idx])
        xf.append(pull.force[idx])
        xa.append(pull.action[idx])
    some = next(iter(read.values()))
    v, f = some.positions.shape[1], some.force.shape[1]

    def cat(parts: list[NDArray[Any]], shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *shape), dtype)

    g0 = cat(g0s, (v, 3), np.float32)
    gt = cat(gts, (v, 3), np.float32)
    mesh = {"delta_mesh": cat(mesh_deltas, (v, 3), np.float32)} if with_mesh else {}
    return {
        "g0": g0,
        "gt": gt,
        "delta": gt - g0,
        "action": cat(acts, (), np.float32),
        "force": cat(forces, (f,), np.float32),
        "sample": cat(samples, (), np.int32),
        "level": cat(levels, (), np.int32),
        "env": cat(env_codes, (), np.int8),
        "sample_id": np.array([ids[i] for i in cat(samples, (), np.int32)], dtype=object),
        "explore_graphs": np.stack(xg).astype(np.float32)
        if xg
        else np.zeros((0, explore_length, v, 3), np.float32),
        "explore_forces": np.stack(xf).astype(np.float32)
        if xf
        else np.zeros((0, explore_length, f), np.float32),
        "explore_actions": np.stack(xa).astype(np.float32)
        if xa
        else np.zeros((0, explore_length), np.float32),
        **mesh,
    }


def statistics(
    train: Mapping[str, NDArray[Any]],
    envs: Sequence[str],
    force_dim: int,
    keys: Sequence[str],
    sf: SplitFile,
    ids: Sequence[str],
    *,
    delta_scale: DeltaScale = DeltaScale.ISOTROPIC,
) -> dict[str, Any]:
    """The card's ``statistics`` of the train split's columns ``train`` (samples ``ids``);
    ``delta_scale`` says how the state change δG is scaled."""
    env = train["env"]

    def delta(x: NDArray[Any]) -> dict[str, Any]:
        stats = _stats(x, 3)
        return _isotropic(stats) if delta_scale is DeltaScale.ISOTROPIC else stats

    positions = np.concatenate([train["g0"].reshape(-1, 3), train["gt"].reshape(-1, 3)])
    by_env: dict[str, Any] = {}
    action: dict[str, Any] = {}
    for e in envs:
        m = env == ENVIRONMENTS.index(e)
        action[e] = _stats(train["action"][m], 1)
        by_env[e] = {
            "positions": _stats(
                np.concatenate([train["g0"][m].reshape(-1, 3), train["gt"][m].reshape(-1, 3)]), 3
            ),
            "delta": delta(train["delta"][m]),
            "force": _stats(train["force"][m], force_dim, 3),
        }
    params = np.array(
        [[sf.physical.get(s, {}).get(k, np.nan) for k in keys] for s in ids], np.float64
    )
    return {
        "split": sf.names[0],
        "definition": "population mean and std over every value of the train split, per "
        "environment in by_environment (what the readers use) and pooled; readers divide by "
        "scale: the std, or 1 where the channel is floored (std 0, or at most "
        f"{STD_FLOOR_GROUP:g} of its group's largest std or {STD_FLOOR_STAT:g} of the "
        "statistic's)"
        + (
            "; delta has one scale for its three axes, the root mean of their variances"
            if delta_scale is DeltaScale.ISOTROPIC
            else ""
        ),
        "positions": _stats(positions, 3),
        "delta": delta(train["delta"]),
        "force": _stats(train["force"], force_dim, 3),
        "action": action,
        "explore_positions": _stats(train["explore_graphs"], 3),
        "explore_forces": _stats(train["explore_forces"], force_dim, 3),
        "explore_actions": _stats(train["explore_actions"], 1),
        "params": _nan_stats(params.reshape(len(ids), len(keys))),
        "by_environment": by_env,
    }
