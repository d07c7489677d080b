"""A simulated episode seen by the rig's depth camera: the graphs of its rendered clouds, by the
same slab fit as real clouds, with the mesh's surface at their nodes as ground truth and their
error against it."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.frames import TransformTree
from edopipe.core.rig import SensorConfig
from edopipe.core.series import GraphSeries, NodeOrder
from edopipe.errors import InputError
from edopipe.io.episodes import (
    TOPIC_GRAPH_MESH,
    TOPIC_MESH,
    Episode,
)
from edopipe.preprocess.clouds import check_grippers, graphs_of_clouds, rig_config
from edopipe.preprocess.params import ExtractParams
from edopipe.sim.sensors import (
    stream_rng,
)


def graphs_from_camera(
    ep: Episode, p: ExtractParams
) -> tuple[GraphSeries, GraphSeries, dict[str, Any]]:
    """A simulated episode seen by the sensor model's depth camera: the graphs of its clouds,
    the mesh's surface at the same nodes (ground truth), and the notes (graph error, figures).

    The grippers hold the mesh's first and last rows over the whole cloth width, along world x
    (:mod:`edopipe.sim.cloth`); the camera looks at the point midway between them at the first
    observation, from the camera's offset. The scene at each observation is the mesh, both
    grippers and the environment's obstacles (:func:`edopipe.sim.depthcam.sim_scene`), which
    occlude the cloth; of what the camera sees, only the cloth's pixels are kept, as a rig's
    colour segmentation of the textile would keep them (here the segmentation is exact: the
    table, the sphere on the cloth and the arm would otherwise enter the slab fits).
    """
    from edopipe.preprocess.mesh import grid_on_mesh
    from edopipe.sim import depthcam
    from edopipe.sim.cloth import grid_mesh

    label = f"{ep.path} (sample {ep.meta.sample_id})"
    env = ep.meta.environment.value
    sim = ep.meta.config.get("sim")
    if not isinstance(sim, Mapping) or not isinstance(sim.get("width"), int | float):
        raise InputError(
            f"{label} has no simulator configuration (config.sim with the cloth's width), so "
            "the camera's scene cannot be built; extract its graphs from the mesh "
            "(graph_source = mesh) or re-simulate it with this edopipe."
        )
    mesh = ep.graphs(TOPIC_MESH)
    if mesh.edges is not None or mesh.node_order is not NodeOrder.MESH_VERTEX_ORDER:
        raise InputError(
            f"{label}: its mesh ({TOPIC_MESH}) is not the simulator's regular grid in vertex "
            "order, so the camera's scene cannot be built; extract its graphs from the mesh "
            "(graph_source = mesh)."
        )
    tree = TransformTree(ep.transforms())
    base = SensorConfig(jaw_width=float(sim["width"]), jaw_axis=(1.0, 0.0, 0.0))
    rig = rig_config(base, p)
    check_grippers(tree, rig, label)
    world, (frame_a, frame_b) = rig.world, rig.grippers
    cloth = grid_mesh(mesh.rows, mesh.cols, float(sim["width"]), float(sim["length"]))
    model = p.sensors()
    t0 = int(mesh.t_ns[0])
    target = 0.5 * (tree.pose(world, frame_a, t0)[0] + tree.pose(world, frame_b, t0)[0])
    view = depthcam.CameraView.looking_at(model.camera, target)
    rng = stream_rng(p.seed, ep.meta.sample_id, env, "camera")
    tracked = [
        c for c in tree.frames if c not in (world, frame_a, frame_b) and tree.connected(world, c)
    ]

    def clouds() -> Iterable[tuple[int, NDArray[np.float32]]]:
        for t_ns, nodes in zip(mesh.t_ns.tolist(), mesh.positions, strict=True):
            grippers = (tree.pose(world, frame_a, t_ns)[0], tree.pose(world, frame_b, t_ns)[0])
            bodies = {c: tree.pose(world, c, t_ns)[0] for c in tracked}
            scene = depthcam.sim_scene(env, sim, nodes, cloth.faces, grippers, bodies)
            frame = depthcam.render(view, scene, rng)
            yield t_ns, depthcam.points_in_world(frame, view.pose, only=depthcam.CLOTH)

    series, _ = graphs_of_clouds(clouds(), tree, rig, p, label)
    assert series is not None  # a mesh has at least one observation
    truth = GraphSeries(
        mesh.t_ns,
        grid_on_mesh(mesh.positions, cloth.faces, cloth.vertices[:, [1, 0]], p.rows, p.cols),
        p.rows,
        p.cols,
        mesh.frame_id,
        NodeOrder.ROW_MAJOR_A_TO_B,
    )
    error = _graph_error(series, truth)
    notes = {
        "from": "simulated depth camera",
        "graph_error_mm": error,
        "camera": model.to_json()["camera"],
        "ground_truth": TOPIC_GRAPH_MESH,
    }
    return series, truth, notes


def _graph_error(series: GraphSeries, truth: GraphSeries) -> dict[str, Any]:
    """The camera graphs' error against the mesh's surface at their nodes [mm]: mean and max
    over the valid nodes, their count, and the mean over the invalid ones."""
    err = np.linalg.norm(series.positions - truth.positions, axis=2) * 1e3  # mm
    ok = series.valid if series.valid is not None else np.ones(err.shape, np.bool_)
    return {
        "mean": round(float(err[ok].mean()), 4) if ok.any() else None,
        "max": round(float(err[ok].max()), 4) if ok.any() else None,
        "nodes": int(ok.sum()),
        "invalid_nodes": int((~ok).sum()),
        # the nodes placed from the valid ones beside them, which the models read too
        "invalid_mean": round(float(err[~ok].mean()), 4) if (~ok).any() else None,
    }
