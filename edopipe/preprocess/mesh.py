"""Cloth graphs from simulation meshes: the rows x cols grid of mesh vertices (the node order
of :mod:`edopipe.preprocess.graphs`), and points on the mesh surface for the depth camera."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edopipe.preprocess.slabs import GraphExtractionError, check_grid_size


def mesh_grid_indices(
    vertex_count: int,
    mesh_rows: int,
    mesh_cols: int,
    rows: int = 8,
    cols: int = 8,
    rest: ArrayLike | None = None,
    *,
    explicit: bool = False,
    where: str = "the mesh",
) -> NDArray[np.int64]:
    """Return the (rows * cols,) mesh vertex indices of the graph nodes, in row-major A-to-B order.

    A regular grid mesh (``vertex_count == mesh_rows * mesh_cols``, vertices row-major with mesh
    row 0 at gripper A's edge, no ``rest`` and not ``explicit``) gives evenly spaced rows and
    columns, both edges included, rounded to the nearest index. Otherwise each node is the vertex
    nearest to a regular rows x cols grid spanning the bounding box of ``rest``: (V, 2)
    rest-shape coordinates, column 0 running from gripper A's edge to gripper B's, column 1 along
    the jaw. Ties go to the lowest vertex index.
    """
    check_grid_size(rows, cols, where)
    if rest is None and not explicit and vertex_count == mesh_rows * mesh_cols:
        if mesh_rows < rows or mesh_cols < cols:
            raise GraphExtractionError(
                f"{where}: the {mesh_rows} x {mesh_cols} mesh is coarser than the requested "
                f"{rows} x {cols} graph; ask for at most {mesh_rows} x {mesh_cols} nodes."
            )
        r = np.rint(np.linspace(0, mesh_rows - 1, rows)).astype(np.int64)
        c = np.rint(np.linspace(0, mesh_cols - 1, cols)).astype(np.int64)
        return (r[:, None] * mesh_cols + c[None, :]).ravel()
    if rest is None:
        raise GraphExtractionError(
            f"{where}: the mesh is not a regular {mesh_rows} x {mesh_cols} grid "
            f"({vertex_count} vertices{', explicit topology' if explicit else ''}), so the graph "
            "nodes need the rest-shape coordinates of the vertices; pass them as `rest`."
        )
    uv = np.asarray(rest, np.float64)
    if uv.shape != (vertex_count, 2) or not np.isfinite(uv).all():
        raise GraphExtractionError(
            f"{where}: the rest shape must hold finite (u, v) coordinates for each of the "
            f"{vertex_count} vertices, but it has shape {uv.shape}; pass one (u, v) row per vertex."
        )
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    gu = np.linspace(lo[0], hi[0], rows)
    gv = np.linspace(lo[1], hi[1], cols)
    out = np.empty(rows * cols, np.int64)
    for k, (u, v) in enumerate((u, v) for u in gu for v in gv):
        out[k] = int(np.argmin((uv[:, 0] - u) ** 2 + (uv[:, 1] - v) ** 2))
    if len(np.unique(out)) != len(out):
        raise GraphExtractionError(
            f"{where}: the mesh has too few vertices for a {rows} x {cols} graph: several nodes "
            "fall on the same nearest rest vertex; use a finer mesh or fewer nodes."
        )
    return out


def grid_from_mesh(
    positions: ArrayLike, nodes: ArrayLike, *, where: str = "the mesh"
) -> NDArray[np.float32]:
    """The (N, rows * cols, 3) graph nodes out of (N, V, 3) mesh positions: the vertices
    ``nodes`` (from :func:`mesh_grid_indices`), in their order."""
    pos = np.asarray(positions, np.float32)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise GraphExtractionError(
            f"{where}: mesh positions must have shape (N, V, 3), not {pos.shape}."
        )
    idx = np.asarray(nodes, np.int64)
    if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= pos.shape[1])):
        raise GraphExtractionError(
            f"{where}: the graph's node indices must be vertices of the {pos.shape[1]}-vertex mesh."
        )
    return np.ascontiguousarray(pos[:, idx])


def grid_on_mesh(
    positions: ArrayLike,
    faces: ArrayLike,
    rest: ArrayLike,
    rows: int = 8,
    cols: int = 8,
    *,
    where: str = "the mesh",
) -> NDArray[np.float32]:
    """The (N, rows * cols, 3) points of a triangle mesh at evenly spaced rest coordinates.

    Node ``(r, c)`` sits at the ``r``-th of ``rows`` evenly spaced values of the rest shape's
    first coordinate (gripper A's edge to B's, both included) and the ``c``-th of ``cols`` of
    its second (along the jaw), on the triangle of ``faces`` (F, 3) that holds it in the rest
    shape ``rest`` (V, 2), by the same barycentric weights in every one of the (N, V, 3)
    ``positions``. These are the material points a graph from a point cloud estimates, so this
    is its ground truth; where they fall on vertices it equals :func:`grid_from_mesh`.
    """
    check_grid_size(rows, cols, where)
    pos = np.asarray(positions, np.float64)
    tri = np.asarray(faces, np.int64)
    uv = np.asarray(rest, np.float64)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    gu, gv = np.meshgrid(np.linspace(lo[0], hi[0], rows), np.linspace(lo[1], hi[1], cols))
    targets = np.stack([gu.T.ravel(), gv.T.ravel()], axis=1)  # row-major: r * cols + c
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    m = np.stack([b - a, c - a], axis=2)  # (F, 2, 2): columns b - a, c - a
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    usable = np.abs(det) > 1e-15
    rel = targets[:, None, :] - a[None]  # (K, F, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (rel[..., 0] * m[:, 1, 1] - rel[..., 1] * m[:, 0, 1]) / det
        t = (rel[..., 1] * m[:, 0, 0] - rel[..., 0] * m[:, 1, 0]) / det
    slack = np.minimum(np.minimum(s, t), 1.0 - s - t)  # >= 0 inside the triangle
    slack = np.where(usable[None], slack, -np.inf)
    face = np.argmax(slack, axis=1)  # the triangle that holds it best (ties: the lowest)
    k = np.arange(len(targets))
    if (slack[k, face] < -1e-9).any():
        raise GraphExtractionError(
            f"{where}: a graph node lies outside every triangle of the rest shape; the mesh "
            "must cover its rest shape's bounding box."
        )
    w1, w2 = s[k, face], t[k, face]
    weights = np.stack([1.0 - w1 - w2, w1, w2], axis=1)  # (K, 3)
    corners = pos[:, tri[face]]  # (N, K, 3, 3)
    return np.einsum("nkij,ki->nkj", corners, weights).astype(np.float32)
