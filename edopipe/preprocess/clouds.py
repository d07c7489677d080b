"""Graphs of an episode from what it holds: the simulator's mesh, or the recorded point clouds
moved into the world frame, each through the slab fit of :mod:`edopipe.preprocess.graphs`."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.core.frames import TransformTree
from edopipe.core.rig import SensorConfig
from edopipe.core.series import GraphSeries, NodeOrder
from edopipe.errors import InputError
from edopipe.io.episodes import (
    TOPIC_CLOUD,
    TOPIC_MESH,
    Episode,
)
from edopipe.preprocess.params import ExtractParams


def graphs_from_mesh(ep: Episode, p: ExtractParams) -> GraphSeries:
    from edopipe.preprocess.mesh import grid_from_mesh, mesh_grid_indices

    mesh = ep.graphs(TOPIC_MESH)
    rest = None
    if isinstance(ep.meta.config.get("rest_positions"), list):
        rest = np.asarray(ep.meta.config["rest_positions"], np.float64)
    vertices = mesh.positions.shape[1]
    picked = mesh_grid_indices(vertices, mesh.rows, mesh.cols, p.rows, p.cols, rest)
    nodes = grid_from_mesh(mesh.positions, picked)
    return GraphSeries(mesh.t_ns, nodes, p.rows, p.cols, mesh.frame_id, NodeOrder.ROW_MAJOR_A_TO_B)


def rig_config(base: SensorConfig, p: ExtractParams) -> SensorConfig:
    """The episode's sensor configuration with what the parameters set."""
    return base.merged(
        SensorConfig(
            jaw_width=p.jaw_width,
            world_frame=p.world_frame,
            gripper_a_frame=p.gripper_a_frame,
            gripper_b_frame=p.gripper_b_frame,
        )
    )


def check_grippers(tree: TransformTree, rig: SensorConfig, label: str) -> None:
    for frame in rig.grippers:
        if not tree.connected(rig.world, frame):
            raise InputError(
                f"{label}: no chain of transforms links {rig.world} to {frame}, so the grippers "
                f"cannot be located; the episode's frames are: {tree.listing()}. Name the frames "
                "with sensor.world_frame and sensor.gripper_a_frame/gripper_b_frame in the "
                "manifest and re-ingest, or pass --world-frame/--gripper-frames."
            )


def graphs_of_clouds(
    clouds: Iterable[tuple[int, NDArray[np.float32]]],
    tree: TransformTree,
    rig: SensorConfig,
    p: ExtractParams,
    label: str,
) -> tuple[GraphSeries | None, bool]:
    """The graph of each (time, world-frame points) cloud, by graph_from_cloud; whether a jaw
    was estimated from the points. None when there are no clouds."""
    from edopipe.preprocess.graphs import GripperPose, graph_from_cloud

    world, grippers = rig.world, rig.grippers
    jaw, jaw_axis, jaw_axis_local = rig.jaw_width, rig.jaw_axis, rig.jaw_axis_local
    times, positions, valid = [], [], []
    estimated = False
    for t_ns, pts in clouds:
        g = graph_from_cloud(
            pts,
            GripperPose(*tree.pose(world, grippers[0], t_ns)),
            GripperPose(*tree.pose(world, grippers[1], t_ns)),
            rows=p.rows,
            cols=p.cols,
            jaw_width=float(jaw) if jaw is not None else None,
            jaw_axis=np.asarray(jaw_axis, np.float64) if jaw_axis is not None else None,
            jaw_axis_local=(
                np.asarray(jaw_axis_local, np.float64) if jaw_axis_local is not None else None
            ),
            slab=p.slab,
            min_points=p.min_points,
            degree=p.degree,
            where=f"{label} cloud at t = {t_ns} ns",
        )
        estimated = estimated or g.estimated_jaw
        times.append(t_ns)
        positions.append(g.positions)
        valid.append(g.valid)
    if not times:
        return None, False
    series = GraphSeries(
        np.array(times, np.int64),
        np.stack(positions),
        p.rows,
        p.cols,
        world,
        NodeOrder.ROW_MAJOR_A_TO_B,
        valid=np.stack(valid),
    )
    return series, estimated


def graphs_from_clouds(ep: Episode, p: ExtractParams) -> tuple[GraphSeries, dict[str, Any]]:
    from edopipe.preprocess.graphs import transform_points

    label = f"{ep.path} (sample {ep.meta.sample_id})"
    tree = TransformTree(ep.transforms())
    rig = rig_config(SensorConfig.from_config(ep.meta.config.get("sensor"), label), p)
    world = rig.world
    check_grippers(tree, rig, label)

    def clouds() -> Iterable[tuple[int, NDArray[np.float32]]]:
        for cloud in ep.clouds(TOPIC_CLOUD):
            pts = cloud.points
            frame_id = rig.cloud_frame or cloud.frame_id
            if frame_id != world:
                if not tree.connected(world, frame_id):
                    raise InputError(
                        f"{label} cloud at t = {cloud.t_ns} ns: the cloud is in frame "
                        f"{frame_id!r} and no chain of transforms links {world} to it, so it "
                        f"cannot be moved into the world frame; the frames are: "
                        f"{tree.listing()}. Set sensor.cloud_frame if the clouds' frame_id is "
                        "wrong."
                    )
                pts = transform_points(pts, tree.matrix(world, frame_id, cloud.t_ns))
            yield cloud.t_ns, pts

    series, estimated = graphs_of_clouds(clouds(), tree, rig, p, label)
    if series is None:
        raise InputError(
            f"{ep.path} (sample {ep.meta.sample_id}) has neither a simulation mesh "
            f"({TOPIC_MESH}) nor point clouds ({TOPIC_CLOUD}) to extract graphs from."
        )
    return series, {"jaw_width_estimated_from_points": estimated}
