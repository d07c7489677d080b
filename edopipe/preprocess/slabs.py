"""The slab fit of a cloud graph (Section V-A of the EDO-Net paper): in the slab of the cloud
around the plane through each pair of corresponding jaw nodes, an anchored polynomial fitted
robustly, cut into equal arc lengths; and the placement of the nodes the points do not support.

:func:`edopipe.preprocess.graphs.graph_from_cloud` calls :func:`fit_slabs`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from edopipe.errors import InputError

MIN_GRIPPER_DISTANCE_M = 1e-3
"""Jaw nodes closer than this [m] define no slab."""
_CURVE_SAMPLES = 257


class GraphExtractionError(InputError):
    """A mesh or point cloud that cannot give a cloth graph."""


def check_grid_size(rows: int, cols: int, where: str) -> None:
    """GraphExtractionError unless the graph has at least 2 rows and 2 columns."""
    if rows < 2 or cols < 2:
        raise GraphExtractionError(
            f"{where}: a graph needs at least 2 rows and 2 columns, not {rows} x {cols}."
        )


def unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``v`` scaled to length 1 (a zero vector as it is)."""
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def fit_slabs(
    pts: NDArray[np.float64],
    nodes_a: NDArray[np.float64],
    nodes_b: NDArray[np.float64],
    axis_a: NDArray[np.float64],
    axis_b: NDArray[np.float64],
    rows: int,
    thickness: float,
    degree: int,
    min_points: int,
    max_gap: float,
    where: str,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[int], list[float]]:
    """Fit every slab and place its nodes: the (rows, cols, 3) grid, which nodes are valid
    (supported by points), each slab's point count and the RMS of its fit [m] (NaN when it
    has too few points)."""
    cols = len(nodes_a)
    d = nodes_b - nodes_a
    length = np.linalg.norm(d, axis=1)
    if (length < MIN_GRIPPER_DISTANCE_M).any():
        j = int(np.argmin(length))
        raise GraphExtractionError(
            f"{where}: slab {j}: its jaw nodes on grippers A and B coincide, so the slab is "
            "undefined; check the gripper poses and the jaw axis."
        )
    dhat = d / length[:, None]
    mean_axis = unit(axis_a + axis_b)
    normal = mean_axis - (dhat @ mean_axis)[:, None] * dhat
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    across = np.cross(normal, dhat)
    w = pts @ normal.T - np.einsum("ij,ij->i", nodes_a, normal)
    t = (pts @ dhat.T - np.einsum("ij,ij->i", nodes_a, dhat)) / length
    h = pts @ across.T - np.einsum("ij,ij->i", nodes_a, across)
    in_slab = (np.abs(w) <= 0.5 * thickness) & (t >= 0.0) & (t <= 1.0)

    n_coef = degree - 1
    tg = np.linspace(0.0, 1.0, _CURVE_SAMPLES)
    basis_g = _basis(tg, n_coef)
    frac = np.linspace(0.0, 1.0, rows)
    grid = np.empty((rows, cols, 3))
    valid = np.ones((rows, cols), np.bool_)
    counts: list[int] = []
    rms: list[float] = []
    for j in range(cols):
        m = in_slab[:, j]
        tj, hj = t[m, j], h[m, j]
        coef, keep = _robust_fit(tj, hj, n_coef)
        n_in = int(keep.sum())
        counts.append(n_in)
        if n_in < max(min_points, n_coef + 1):
            rms.append(float("nan"))
            grid[:, j] = nodes_a[j] + frac[:, None] * d[j]  # its jaw nodes; the rest below
            valid[1:-1, j] = False
            continue
        resid = hj[keep] - _basis(tj[keep], n_coef) @ coef
        rms.append(float(np.sqrt(np.mean(resid**2))))
        tk = _place(grid, j, coef, nodes_a, d, across, frac, tg, basis_g, n_coef)
        support = np.concatenate([[0.0], np.sort(tj[keep]), [1.0]])
        gaps = np.flatnonzero(np.diff(support) > max_gap)
        for g in gaps:
            inside = (tk > support[g]) & (tk < support[g + 1])
            valid[inside, j] = False
        valid[0, j] = valid[-1, j] = True
    _place_invalid(grid, valid, nodes_a, d, frac)
    return grid, valid, counts, rms


def _place_invalid(
    grid: NDArray[np.float64],
    valid: NDArray[np.bool_],
    nodes_a: NDArray[np.float64],
    d: NDArray[np.float64],
    frac: NDArray[np.float64],
) -> None:
    """Place every invalid node (of a slab with too few points, or inside a gap of a slab's
    points) from what was measured, in place.

    A node goes where the valid nodes of the same row in the nearest slabs on either side lie
    relative to their own straight line between the jaws (interpolated across the slab index,
    or copied from the nearest side), since the cloth is continuous across the jaw. A node with
    no valid node in its row goes on the straight line between the nodes on either side of it
    in its slab (the jaw nodes always are valid). Either way it stays where the measured cloth
    is: a polynomial far from its points, which a slab's curve is there, may run anywhere.
    """
    rows, cols = valid.shape
    line = nodes_a[None, :, :] + frac[:, None, None] * d[None, :, :]  # (rows, cols, 3)
    placed = valid.copy()
    for k in range(1, rows - 1):
        if valid[k].all() or not valid[k].any():
            continue
        offsets = [grid[k, j] - line[k, j] if valid[k, j] else None for j in range(cols)]
        for j, off in enumerate(_borrowed(offsets)):
            if not valid[k, j] and off is not None:
                grid[k, j] = line[k, j] + off
                placed[k, j] = True
    for j in range(cols):
        good = np.flatnonzero(placed[:, j])
        bad = np.flatnonzero(~placed[:, j])
        for axis in range(3):
            grid[bad, j, axis] = np.interp(bad, good, grid[good, j, axis])


def _borrowed(
    items: Sequence[NDArray[np.float64] | None],
) -> list[NDArray[np.float64] | None]:
    """Each slab's own array, or for a slab without one its neighbours': interpolated
    linearly across the slab index between the nearest slab on each side that has one, or
    copied from the nearest where only one side has one. None when no slab has one."""
    have = {j: c for j, c in enumerate(items) if c is not None}
    out: list[NDArray[np.float64] | None] = []
    for j, c in enumerate(items):
        if c is not None or not have:
            out.append(c)
            continue
        left = [i for i in have if i < j]
        right = [i for i in have if i > j]
        if left and right:
            lo, hi = left[-1], right[0]
            w = (j - lo) / (hi - lo)
            out.append((1 - w) * have[lo] + w * have[hi])
        else:
            out.append(have[left[-1] if left else right[0]])
    return out


def _place(
    grid: NDArray[np.float64],
    j: int,
    coef: NDArray[np.float64],
    nodes_a: NDArray[np.float64],
    d: NDArray[np.float64],
    across: NDArray[np.float64],
    frac: NDArray[np.float64],
    tg: NDArray[np.float64],
    basis_g: NDArray[np.float64],
    n_coef: int,
) -> NDArray[np.float64]:
    """Place slab j's nodes at equal arc length along its curve; returns their positions along
    the line between its jaw nodes, in [0, 1]."""
    curve = nodes_a[j] + tg[:, None] * d[j] + (basis_g @ coef)[:, None] * across[j]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    tk = np.interp(frac * s[-1], s, tg)
    grid[:, j] = nodes_a[j] + tk[:, None] * d[j] + (_basis(tk, n_coef) @ coef)[:, None] * across[j]
    grid[0, j], grid[-1, j] = nodes_a[j], nodes_a[j] + d[j]
    return tk


def _basis(t: NDArray[np.float64], n_coef: int) -> NDArray[np.float64]:
    """Columns t (1 - t) t^k, k < n_coef: polynomials that vanish at both jaw nodes."""
    return (t * (1 - t))[:, None] * np.vander(t, n_coef, increasing=True)


def _robust_fit(
    t: NDArray[np.float64], h: NDArray[np.float64], n_coef: int
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Least-squares anchored polynomial, refitted without points beyond 3 robust sigmas."""
    if len(t) <= n_coef:
        return np.zeros(n_coef), np.zeros(len(t), np.bool_)
    a = _basis(t, n_coef)
    keep = np.ones(len(t), np.bool_)
    try:
        coef = np.linalg.solve(a.T @ a, a.T @ h)
        for _ in range(4):
            r = np.abs(h - a @ coef)
            rk = r[keep]
            sigma = 1.4826 * float(np.partition(rk, len(rk) // 2)[len(rk) // 2])
            new = r <= max(3.0 * sigma, 1e-4)
            if np.array_equal(new, keep) or new.sum() <= n_coef:
                break
            keep = new
            ak = a[keep]
            coef = np.linalg.solve(ak.T @ ak, ak.T @ h[keep])
    except np.linalg.LinAlgError:
        return np.zeros(n_coef), np.zeros(len(t), np.bool_)
    return np.asarray(coef, np.float64), keep
