"""Episode-to-episode stages: `extract-graphs` and `smooth-forces`.

Each stage reads canonical episodes and writes new ones under ``--out`` with the same file
names. An output keeps every channel of its input, adds the stage's own channels and appends
a lineage entry (stage, parameters, the input's content hash, edopipe version) to the metadata.
Outputs are atomic and byte-deterministic; a rerun skips outputs whose recorded input hash and
parameters match and whose own content hash still verifies (``<file>.sha256``, written after the
episode), and redoes the rest. A broken input is reported and skipped.

Workers write each output to a temporary file; `run_stage` commits it (fsync, rename, then
the hash record, fsynced and renamed too) in a background thread while the next episodes are
worked on, and fsyncs the folder once at the end. A crash can lose the last renames but never
leave a partial file under an output's name: a rerun finds those outputs missing or their
records stale, and redoes them.

**Sensors.** Both stages can put the rig's sensors (:mod:`edopipe.sim.sensors`) between a
simulation and its data, after simulation, so one simulation serves noise-free and noisy
datasets. extract-graphs takes a simulated episode's graph from its mesh (``graph_source =
"mesh"``, exact) or from a simulated depth camera (``"camera"``, :mod:`edopipe.sim.depthcam`),
whose clouds go through the same :func:`~edopipe.preprocess.graphs.graph_from_cloud` as real clouds;
it then also writes the mesh's surface at the graph's nodes to ``/graph_mesh`` (ground truth,
for a sensor floor) and records the graph error against it (mean and max, mm) in the lineage
notes. smooth-forces adds the F/T sensors' bias and noise to each raw wrench before smoothing
(the raw topics stay exact). Every draw is seeded by ``seed``, the sample id and environment.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from edopipe import __version__
from edopipe.core.frames import TransformTree
from edopipe.core.records import GraphSeries, NodeOrder, PointCloud, WrenchSeries
from edopipe.core.rig import SensorConfig
from edopipe.errors import EdopipeError, InputError, UsageError, choice
from edopipe.io.atomic import (
    Sync,
    commit,
    fsync_dir,
    store_lock,
    write_bytes_atomic,
)
from edopipe.io.episodes import (
    SMOOTHED_PREFIX,
    TOPIC_CLOUD,
    TOPIC_GRAPH,
    TOPIC_GRAPH_MESH,
    TOPIC_MESH,
    WRENCH_PREFIX,
    Episode,
    EpisodeWriter,
    clear_episode_temps,
    hash_record_bytes,
    hash_record_path,
    read_hash_record,
)
from edopipe.sim.sensors import (
    GraphSource,
    SensorModel,
    add_force_noise,
    check_seed,
    stream_rng,
)
from edopipe.sim.sensors import sensor_model as build_sensor_model

PAIRED_PREFIX = "/wrench_paired/"


@dataclass(frozen=True)
class ExtractParams:
    """Parameters of extract-graphs."""

    rows: int = 8
    cols: int = 8
    # Real clouds: gripper frames in the world frame, and the jaw geometry when known. None: the
    # episode's sensor configuration (from ingest), else world, gripper_a and gripper_b.
    world_frame: str | None = None
    gripper_a_frame: str | None = None
    gripper_b_frame: str | None = None
    jaw_width: float | None = None  # m; default: the episode's sensor configuration
    slab: float | None = None  # m, slab thickness; default half the column spacing
    min_points: int = 20  # points a slab needs for a valid curve
    degree: int = 5
    # Simulated episodes: the graph from the mesh ("mesh", exact) or from the simulated depth
    # camera ("camera") of the sensor model "none" (exact) or "rig", some of its figures
    # overridden by name in `camera`; its draws are seeded by `seed` (edopipe.sim.sensors).
    graph_source: str = "mesh"
    sensor_model: str = "none"
    camera: dict[str, Any] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        _choice_of(self.graph_source, GraphSource, "graph source")
        object.__setattr__(self, "camera", _plain(self.camera, "camera"))
        check_seed(self.seed)
        self.sensors()  # every figure checked here, once, before anything runs

    def sensors(self) -> SensorModel:
        """The sensor model these parameters name."""
        return build_sensor_model(self.sensor_model, camera=self.camera)


@dataclass(frozen=True)
class SmoothParams:
    """Parameters of smooth-forces."""

    window: int = 21
    order: int = 3
    rate_hz: float | None = None
    short: str = "error"  # or "shrink"
    pair_tolerance_ms: float = 20.0
    # The F/T sensors' noise and bias of the sensor model "none" (exact) or "rig", some of its
    # figures overridden by name in `force_noise`, added before smoothing; seeded by `seed`.
    sensor_model: str = "none"
    force_noise: dict[str, Any] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "force_noise", _plain(self.force_noise, "force_noise"))
        check_seed(self.seed)
        self.sensors()

    def sensors(self) -> SensorModel:
        """The sensor model these parameters name."""
        return build_sensor_model(self.sensor_model, force_noise=self.force_noise)


def _choice_of(value: Any, kind: type[Enum], what: str) -> str:
    """``value`` when it names a member of ``kind``; else a UsageError listing them."""
    return choice(value, [str(m.value) for m in kind], what, error=UsageError)


def _plain(overrides: Mapping[str, Any] | None, what: str) -> dict[str, Any] | None:
    """Sensor overrides as plain JSON data (tuples as lists), as the lineage will hold them."""
    if overrides is None:
        return None
    if not isinstance(overrides, Mapping):
        raise UsageError(
            f"The sensor overrides {what} must be a table of name = value, not {overrides!r}."
        )
    return {str(k): list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}


@dataclass
class StageReport:
    """What one stage run did, per input."""

    stage: str
    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)
    graph_errors: dict[str, dict[str, Any]] = field(default_factory=dict)  # written, by name

    def notes(self) -> list[str]:
        """Lines worth printing after the counts: the graph error of measured graphs."""
        if not self.graph_errors:
            return []
        measured = {n: e for n, e in self.graph_errors.items() if e["nodes"]}
        nodes = sum(e["nodes"] for e in measured.values())
        invalid = sum(e["invalid_nodes"] for e in self.graph_errors.values())
        head = (
            f"{self.stage}: camera graphs against the mesh, over the {len(self.graph_errors)} "
            "episode(s) written: "
        )
        if not measured:
            return [head + f"no valid node in any ({invalid} nodes invalid)."]
        mean = sum(e["mean"] * e["nodes"] for e in measured.values()) / nodes
        name = max(measured, key=lambda n: measured[n]["max"])
        placed = [e for e in self.graph_errors.values() if e.get("invalid_mean") is not None]
        off = ""
        if placed and invalid:
            placed_mean = sum(e["invalid_mean"] * e["invalid_nodes"] for e in placed) / invalid
            off = f" (placed from the valid nodes beside them, mean {placed_mean:.2f} mm off)"
        return [
            head + f"mean {mean:.2f} mm, max {measured[name]['max']:.1f} mm ({name}); "
            f"{invalid} of {nodes + invalid} nodes invalid{off}."
        ]


class Staged(NamedTuple):
    """A stage output written to its temporary file, waiting for :meth:`commit`."""

    temp: Path
    final: Path
    content_hash: str
    notes: dict[str, Any] | None = None  # the lineage notes of the output

    def commit(self, *, sync_dir: bool = True) -> None:
        """fsync the episode and rename it into place, then write its hash record."""
        commit(self.temp, self.final, sync_dir=False)
        finish_record(self.final, self.content_hash, sync=Sync.FULL if sync_dir else Sync.FILE)


def finish_record(path: Path, digest: str | None = None, *, sync: Sync = Sync.FULL) -> str:
    """Record the content hash of a just-written episode (computed if not given)."""
    if digest is None:
        with Episode(path) as ep:
            digest = ep.content_hash()
    record = hash_record_bytes(path, digest)
    write_bytes_atomic(hash_record_path(path), record, overwrite=True, sync=sync)
    return digest


def is_complete(path: Path, *, stage: str, input_hash: str, params: dict[str, Any]) -> bool:
    """True when ``path`` is a finished output of ``stage`` for this input and parameters."""
    recorded = read_hash_record(path)
    if not path.exists() or recorded is None:
        return False
    try:
        with Episode(path) as ep:
            last = ep.meta.lineage[-1] if ep.meta.lineage else {}
            if (
                last.get("stage") != stage
                or last.get("input_hash") != input_hash
                or last.get("params") != params
            ):
                return False
            return ep.content_hash() == recorded
    except EdopipeError:
        return False


def _copy_channels(src: Episode, w: EpisodeWriter, skip: set[str]) -> None:
    light = [
        t for t, c in src.topics.items() if t not in skip and c.schema_name != PointCloud.SCHEMA
    ]
    digests = src.topic_digests()  # already computed for the input hash: reused for the copy
    batches = src.messages(light)
    for topic in sorted(batches):
        w.add_raw(topic, src.topics[topic].schema_name, batches[topic], digest=digests[topic])
    for topic, c in sorted(src.topics.items()):
        if c.schema_name == PointCloud.SCHEMA and topic not in skip:
            w.add_raw(topic, c.schema_name, ((m.log_time, m.data) for m in src.raw_clouds(topic)))


def _write_stage_output(
    src: Episode,
    dst: Path,
    stage: str,
    params: dict[str, Any],
    input_hash: str,
    add: Callable[[EpisodeWriter], dict[str, Any]],
    replaces: set[str],
) -> Staged:
    # Synced and renamed by Staged.commit, which a run does in the background.
    with EpisodeWriter(dst, src.meta, overwrite=True, compute_hash=True, sync=Sync.DEFER) as w:
        _copy_channels(src, w, replaces)
        notes = add(w)
        entry = {
            "stage": stage,
            "input": src.path.name,
            "input_hash": input_hash,
            "params": params,
            "edopipe_version": __version__,
            **({"notes": notes} if notes else {}),
        }
        w.set_meta(replace(src.meta, lineage=(*src.meta.lineage, entry)))
    assert w.content_hash is not None  # compute_hash=True
    return Staged(w.written_to, dst, w.content_hash, notes or None)


# -- extract-graphs -------------------------------------------------------------------------------


def _graphs_from_mesh(ep: Episode, p: ExtractParams) -> GraphSeries:
    from edopipe.preprocess.graphs import grid_from_mesh

    mesh = ep.graphs(TOPIC_MESH)
    rest = None
    if isinstance(ep.meta.config.get("rest_positions"), list):
        rest = np.asarray(ep.meta.config["rest_positions"], np.float64)
    nodes = grid_from_mesh(mesh.positions, mesh.rows, mesh.cols, p.rows, p.cols, rest=rest)
    return GraphSeries(mesh.t_ns, nodes, p.rows, p.cols, mesh.frame_id, NodeOrder.ROW_MAJOR_A_TO_B)


def _rig(base: SensorConfig, p: ExtractParams) -> SensorConfig:
    """The episode's sensor configuration with what the parameters set."""
    return base.merged(
        SensorConfig(
            jaw_width=p.jaw_width,
            world_frame=p.world_frame,
            gripper_a_frame=p.gripper_a_frame,
            gripper_b_frame=p.gripper_b_frame,
        )
    )


def _check_grippers(tree: TransformTree, rig: SensorConfig, label: str) -> None:
    for frame in rig.grippers:
        if not tree.connected(rig.world, frame):
            raise InputError(
                f"{label}: no chain of transforms links {rig.world} to {frame}, so the grippers "
                f"cannot be located; the episode's frames are: {tree.listing()}. Name the frames "
                "with sensor.world_frame and sensor.gripper_a_frame/gripper_b_frame in the "
                "manifest and re-ingest, or pass --world-frame/--gripper-frames."
            )


def _graphs_of_clouds(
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


def _graphs_from_clouds(ep: Episode, p: ExtractParams) -> tuple[GraphSeries, dict[str, Any]]:
    from edopipe.preprocess.graphs import transform_points

    label = f"{ep.path} (sample {ep.meta.sample_id})"
    tree = TransformTree(ep.transforms())
    rig = _rig(SensorConfig.from_config(ep.meta.config.get("sensor"), label), p)
    world = rig.world
    _check_grippers(tree, rig, label)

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

    series, estimated = _graphs_of_clouds(clouds(), tree, rig, p, label)
    if series is None:
        raise InputError(
            f"{ep.path} (sample {ep.meta.sample_id}) has neither a simulation mesh "
            f"({TOPIC_MESH}) nor point clouds ({TOPIC_CLOUD}) to extract graphs from."
        )
    return series, {"jaw_width_estimated_from_points": estimated}


def _graphs_from_camera(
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
    from edopipe.preprocess.graphs import grid_on_mesh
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
    rig = _rig(base, p)
    _check_grippers(tree, rig, label)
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

    series, _ = _graphs_of_clouds(clouds(), tree, rig, p, label)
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


def extract_episode(src_path: Path, dst: Path, params: ExtractParams) -> str:
    """Extract the rows x cols graph of one episode into ``dst``; returns 'written' or 'skipped'."""
    return _committed(_extract(src_path, dst, params))


def _committed(result: Staged | str) -> str:
    if isinstance(result, Staged):
        result.commit()
        return "written"
    return result


def _extract(src_path: Path, dst: Path, params: ExtractParams) -> Staged | str:
    p = asdict(params)
    with Episode(src_path) as src:
        h = src.content_hash()
        if is_complete(dst, stage="extract-graphs", input_hash=h, params=p):
            return "skipped"

        def add(w: EpisodeWriter) -> dict[str, Any]:
            notes: dict[str, Any] = {}
            if TOPIC_MESH in src.topics and params.graph_source == GraphSource.CAMERA:
                graphs, truth, notes = _graphs_from_camera(src, params)
                w.add_graphs(truth, TOPIC_GRAPH_MESH)
            elif TOPIC_MESH in src.topics:
                graphs = _graphs_from_mesh(src, params)
                notes["from"] = "simulation mesh"
            else:
                graphs, extra = _graphs_from_clouds(src, params)
                notes.update(extra, **{"from": "point clouds"})
            w.add_graphs(graphs, TOPIC_GRAPH)
            return notes

        replaced = {TOPIC_GRAPH, TOPIC_GRAPH_MESH}
        return _write_stage_output(src, dst, "extract-graphs", p, h, add, replaced)


# -- smooth-forces --------------------------------------------------------------------------------


def smooth_episode(src_path: Path, dst: Path, params: SmoothParams) -> str:
    """Smooth every wrench of one episode and pair it with the graphs; 'written' or 'skipped'."""
    return _committed(_smooth(src_path, dst, params))


def _smooth(src_path: Path, dst: Path, params: SmoothParams) -> Staged | str:
    from edopipe.preprocess.forces import pair, smooth

    if params.short not in ("error", "shrink"):
        raise UsageError(f"--short must be 'error' or 'shrink', not {params.short!r}.")
    p = asdict(params)
    with Episode(src_path) as src:
        h = src.content_hash()
        if is_complete(dst, stage="smooth-forces", input_hash=h, params=p):
            return "skipped"
        where = f"{src.path} (sample {src.meta.sample_id})"
        raw = src.wrenches(WRENCH_PREFIX)
        if not raw:
            raise InputError(f"{where} has no wrench topics ({WRENCH_PREFIX}<sensor>) to smooth.")
        graphs = src.graphs(TOPIC_GRAPH) if TOPIC_GRAPH in src.topics else None
        noise = params.sensors().force
        smoothed, paired, used = {}, {}, {}
        for sensor, series in sorted(raw.items()):
            if not noise.exact:  # the sensor as the rig reads it; the raw topic stays exact
                rng = stream_rng(params.seed, src.meta.sample_id, src.meta.environment.value,
                                 f"force/{sensor}")  # fmt: skip
                series = add_force_noise(series, noise, rng)
            s = smooth(
                series,
                window=params.window,
                order=params.order,
                rate_hz=params.rate_hz,
                short=params.short,  # type: ignore[arg-type]
                where=where,
            )
            smoothed[sensor], used[sensor] = s.series, s.parameters()
            if graphs is not None:
                ft = pair(
                    graphs.t_ns,
                    s.series,
                    tolerance_ns=round(params.pair_tolerance_ms * 1e6),
                    where=where,
                )
                paired[sensor] = WrenchSeries(
                    sensor, series.frame_id, graphs.t_ns, ft[:, :3], ft[:, 3:]
                )

        def add(w: EpisodeWriter) -> dict[str, Any]:
            for sensor in sorted(smoothed):
                w.add_wrench(smoothed[sensor], SMOOTHED_PREFIX + sensor)
            for sensor in sorted(paired):
                w.add_wrench(paired[sensor], PAIRED_PREFIX + sensor)
            notes: dict[str, Any] = {"smoothing": used, "paired": bool(paired)}
            if not noise.exact:
                notes["force_noise"] = dataclasses.asdict(noise)
            return notes

        replaced = {SMOOTHED_PREFIX + s for s in raw} | {PAIRED_PREFIX + s for s in raw}
        return _write_stage_output(src, dst, "smooth-forces", p, h, add, replaced)


# -- running a stage over many episodes -----------------------------------------------------------


def _task(args: tuple[str, str, str, Any]) -> Staged | str:
    stage, src, dst, params = args
    fn = _extract if stage == "extract-graphs" else _smooth
    return fn(Path(src), Path(dst), params)  # run_stage commits what is written


def episode_inputs(inputs: Sequence[Path]) -> list[Path]:
    """Expand folders into their episode files, sorted; refuse an empty selection."""
    from edopipe.io.mcapinfo import mcap_files

    files = mcap_files(inputs, recursive=False)
    if not files:
        raise UsageError(f"No episodes (.mcap) found in {', '.join(map(str, inputs))}.")
    names = [f.name for f in files]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise UsageError(f"Two inputs share the file name {dupes[0]}; outputs would collide.")
    return files


def run_stage(
    stage: str,
    inputs: Sequence[Path],
    out_dir: Path,
    params: ExtractParams | SmoothParams,
    *,
    executor: str = "process",
    workers: int | None = None,
) -> StageReport:
    """Run extract-graphs or smooth-forces over episodes with the chosen executor."""
    from edopipe.runtime.executors import run_tasks

    if stage not in ("extract-graphs", "smooth-forces"):
        raise UsageError(f"Unknown stage {stage!r}.")
    files = episode_inputs(inputs)
    out_dir = Path(out_dir)
    report = StageReport(stage)
    # Outputs are committed (fsync, rename, hash record) by one background thread, in order,
    # while the next episodes are worked on: the fsyncs leave the critical path.
    with store_lock(out_dir), ThreadPoolExecutor(1, "edopipe-commit") as committer:
        if any(f.resolve().parent == out_dir.resolve() for f in files):
            raise UsageError(f"--out {out_dir} must differ from the input folder.")
        tasks = [(stage, str(f), str(out_dir / f.name), params) for f in files]
        clear_episode_temps(out_dir, [f.name for f in files])
        pending: list[tuple[Path, Staged, Future[None]]] = []
        for task, result in run_tasks(
            _task,
            tasks,
            executor=executor,
            workers=workers or os.cpu_count() or 1,
            progress=stage,
        ):
            src = Path(task[1])
            if isinstance(result, BaseException):
                if not isinstance(result, EdopipeError):
                    raise result
                report.failed.append((src, str(result)))
                with contextlib.suppress(FileNotFoundError):
                    hash_record_path(Path(task[2])).unlink()
            elif isinstance(result, Staged):
                pending.append((src, result, committer.submit(result.commit, sync_dir=False)))
            else:
                report.skipped.append(Path(task[2]))
        for src, staged, done in pending:
            try:
                done.result()
            except (OSError, EdopipeError) as err:
                report.failed.append(
                    (src, f"{staged.final} could not be put in place ({err}); run the stage again.")
                )
            else:
                report.written.append(staged.final)
                error = (staged.notes or {}).get("graph_error_mm")
                if isinstance(error, dict):
                    report.graph_errors[staged.final.name] = error
        if report.written:
            fsync_dir(out_dir)  # the renames of every output and hash record, at once
    return report
