"""Cloth graphs picked from simulation meshes: regular, shuffled and irregular meshes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edopipe.preprocess.mesh import grid_from_mesh, mesh_grid_indices
from edopipe.preprocess.slabs import GraphExtractionError


@settings(max_examples=40, deadline=None, database=None, derandomize=True)
@given(st.data())
def test_regular_mesh_picks_evenly_spaced_indices(data: st.DataObject) -> None:
    rows, cols = data.draw(st.integers(2, 9)), data.draw(st.integers(2, 9))
    mr, mc = data.draw(st.integers(rows, 40)), data.draw(st.integers(cols, 40))
    n = data.draw(st.integers(1, 3))
    pos = np.arange(n * mr * mc * 3, dtype=np.float32).reshape(n, mr * mc, 3)
    idx = mesh_grid_indices(mr * mc, mr, mc, rows, cols)
    out = grid_from_mesh(pos, idx)
    assert out.shape == (n, rows * cols, 3)
    np.testing.assert_array_equal(out, pos[:, idx])
    r, c = np.divmod(idx.reshape(rows, cols), mc)
    assert (r == r[:, :1]).all() and (c == c[:1, :]).all()  # a row-major grid of vertices
    for picked, last, count in ((r[:, 0], mr - 1, rows), (c[0], mc - 1, cols)):
        assert picked[0] == 0 and picked[-1] == last  # both edges included
        assert (np.diff(picked) > 0).all()
        assert np.abs(picked - np.linspace(0, last, count)).max() <= 0.5  # evenly spaced


def test_regular_mesh_example() -> None:
    idx = mesh_grid_indices(25 * 15, 25, 15, 3, 4)
    assert idx.tolist() == [0, 5, 9, 14, 180, 185, 189, 194, 360, 365, 369, 374]


def test_shuffled_mesh_by_rest_shape_matches_the_index_picks() -> None:
    mr, mc = 29, 22
    uu, vv = np.meshgrid(np.linspace(0, 0.2, mr), np.linspace(-0.1, 0.1, mc), indexing="ij")
    rest = np.stack([uu.ravel(), vv.ravel()], axis=1)
    rng = np.random.default_rng(4)
    perm = rng.permutation(mr * mc)
    pos = rng.normal(size=(2, mr * mc, 3)).astype(np.float32)
    expected = grid_from_mesh(pos, mesh_grid_indices(mr * mc, mr, mc))
    # The same mesh with its vertices in another order, found by rest-shape coordinates.
    got = grid_from_mesh(pos[:, perm], mesh_grid_indices(mr * mc, mr, mc, rest=rest[perm]))
    np.testing.assert_array_equal(got, expected)
    explicit_idx = mesh_grid_indices(mr * mc, mr, mc, rest=rest[perm], explicit=True)
    explicit = grid_from_mesh(pos[:, perm], explicit_idx)
    np.testing.assert_array_equal(explicit, expected)


def test_irregular_mesh_takes_the_nearest_rest_vertices() -> None:
    rng = np.random.default_rng(5)
    rest = np.concatenate(
        [[[0, 0], [0, 0.2], [0.3, 0], [0.3, 0.2]], rng.uniform([0, 0], [0.3, 0.2], (800, 2))]
    )
    pos = np.concatenate([rest, np.zeros((len(rest), 1))], axis=1)[None]
    idx = mesh_grid_indices(len(rest), 0, 0, 4, 3, rest)
    assert idx[[0, 2, 9, 11]].tolist() == [0, 1, 2, 3]  # the corners
    gu, gv = np.meshgrid(np.linspace(0, 0.3, 4), np.linspace(0, 0.2, 3), indexing="ij")
    targets = np.stack([gu.ravel(), gv.ravel()], axis=1)
    brute = np.argmin(((rest[None] - targets[:, None]) ** 2).sum(-1), axis=1)
    assert idx.tolist() == brute.tolist()
    out = grid_from_mesh(pos, idx)
    np.testing.assert_allclose(out[0, :, :2], rest[idx], atol=1e-7)


def test_mesh_errors() -> None:
    with pytest.raises(GraphExtractionError, match=r"^m: the 5 x 9 mesh is coarser than .* 8 x 8"):
        mesh_grid_indices(45, 5, 9, where="m")
    with pytest.raises(
        GraphExtractionError,
        match=r"^m: the mesh is not a regular 10 x 10 grid \(90 vertices\), .* pass them as `rest`",
    ):
        mesh_grid_indices(90, 10, 10, where="m")
    with pytest.raises(GraphExtractionError, match=r"explicit topology\), .* `rest`"):
        mesh_grid_indices(100, 10, 10, explicit=True, where="m")
    with pytest.raises(GraphExtractionError, match=r"^m: the rest shape must hold finite \(u, v\)"):
        mesh_grid_indices(4, 2, 2, 2, 2, np.zeros((4, 3)), where="m")
    coarse = np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]])
    with pytest.raises(
        GraphExtractionError, match=r"^m: the mesh has too few vertices for a 3 x 3"
    ):
        mesh_grid_indices(4, 2, 2, 3, 3, coarse, where="m")
    with pytest.raises(
        GraphExtractionError, match=r"^m: mesh positions must have shape \(N, V, 3\)"
    ):
        grid_from_mesh(np.zeros((4, 3)), [0, 1], where="m")
    with pytest.raises(
        GraphExtractionError, match=r"^m: the graph's node indices must be vertices"
    ):
        grid_from_mesh(np.zeros((1, 4, 3)), [0, 4], where="m")
