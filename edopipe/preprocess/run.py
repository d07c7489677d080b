"""Episode-to-episode stages: `extract-graphs` and `smooth-forces`.

Each stage reads canonical episodes and writes new ones under ``--out`` with the same file
names. An output keeps every channel of its input, adds the stage's own channels and appends
a lineage entry (stage, parameters, the input's content hash, edopipe version) to the metadata.
Outputs are atomic and byte-deterministic; a rerun skips outputs whose recorded input hash and
parameters match and whose own content hash still verifies (``<file>.sha256``, written after the
episode), and redoes the rest. A broken input is reported and skipped.

Workers share no disk with the driver: `run_stage` hands each worker the bytes of its input
episode (read on the driver as the task is handed out, a few per worker at a time), the worker
writes it to a private temporary folder, runs the stage there and returns the output's bytes,
and the driver writes them (temporary file, fsync, rename, then the hash record, fsynced and
renamed too) in a background thread while the next episodes are worked on, and fsyncs the
folder once at the end. So the same code runs in a local process pool and on Ray nodes that
cannot see the driver's store. A crash can lose the last renames but never leave a partial
file under an output's name: a rerun finds those outputs missing or their records stale, and
redoes them. Outputs that are up to date (their hash record, input hash and parameters match)
are found on the driver and never sent.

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
import hashlib
import os
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

from edopipe import __version__
from edopipe.core.series import PointCloud, WrenchSeries
from edopipe.errors import EdopipeError, InputError, UsageError
from edopipe.io.atomic import (
    Sync,
    commit,
    fsync_dir,
    store_lock,
    write_bytes_atomic,
)
from edopipe.io.episodes import (
    SMOOTHED_PREFIX,
    TOPIC_GRAPH,
    TOPIC_GRAPH_MESH,
    TOPIC_MESH,
    WRENCH_PREFIX,
    Episode,
    EpisodeWriter,
    clear_episode_temps,
    file_sha256,
    hash_record_bytes,
    hash_record_path,
    read_hash_record,
    recorded_content_hash,
)
from edopipe.io.inputs import episode_inputs
from edopipe.preprocess.camera import graphs_from_camera
from edopipe.preprocess.clouds import graphs_from_clouds, graphs_from_mesh
from edopipe.preprocess.params import ExtractParams, SmoothParams
from edopipe.sim.sensors import (
    GraphSource,
    add_force_noise,
    stream_rng,
)

PAIRED_PREFIX = "/wrench_paired/"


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


class Produced(NamedTuple):
    """A stage output made by a worker, as bytes for the driver to write."""

    name: str
    data: bytes
    content_hash: str
    notes: dict[str, Any] | None = None  # the lineage notes of the output

    def commit(self, final: Path, *, sync_dir: bool = True) -> None:
        """Write the episode to ``final`` atomically, then its hash record."""
        write_bytes_atomic(final, self.data, overwrite=True, sync=Sync.FILE)
        sync = Sync.FULL if sync_dir else Sync.FILE
        finish_record(final, self.content_hash, hashlib.sha256(self.data).hexdigest(), sync=sync)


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


def finish_record(
    path: Path, digest: str | None = None, file_digest: str | None = None, *,
    sync: Sync = Sync.FULL,
) -> str:  # fmt: skip
    """Record the content hash of a just-written episode, and the SHA-256 of its bytes (each
    computed if not given)."""
    if digest is None:
        with Episode(path) as ep:
            digest = ep.content_hash()
    record = hash_record_bytes(path, digest, file_digest or file_sha256(path))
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
            # the record is of these very bytes (a SHA-256 of the file), or of their content
            return recorded_content_hash(path) == recorded or ep.content_hash() == recorded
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
                graphs, truth, notes = graphs_from_camera(src, params)
                w.add_graphs(truth, TOPIC_GRAPH_MESH)
            elif TOPIC_MESH in src.topics:
                graphs = graphs_from_mesh(src, params)
                notes["from"] = "simulation mesh"
            else:
                graphs, extra = graphs_from_clouds(src, params)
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


def _up_to_date(stage: str, src: Path, dst: Path, params: ExtractParams | SmoothParams) -> bool:
    """Whether ``dst`` is already ``stage``'s output of ``src`` with ``params`` (read on the
    driver; the input is opened only when ``dst`` has a hash record)."""
    if read_hash_record(dst) is None:
        return False
    try:
        with Episode(src) as ep:  # opened (and checked) even when its record gives the hash
            h = recorded_content_hash(src) or ep.content_hash()
    except EdopipeError:
        return False  # the worker reports the damaged input
    return is_complete(dst, stage=stage, input_hash=h, params=asdict(params))


def _prepare(task: tuple[str, str, Any]) -> tuple[str, str, bytes | str, Any]:
    """A task as its worker receives it: the input's bytes read on the driver (or, where they
    cannot be read, the sentence saying so, which the worker raises as the task's error)."""
    stage, src, params = task
    try:
        data: bytes | str = Path(src).read_bytes()
    except OSError as err:
        data = f"Cannot read {src} ({err.strerror or err}); check the path and its permissions."
    return stage, src, data, params


def _work(payload: tuple[str, str, bytes | str, Any]) -> Produced:
    """Run ``stage`` on one input's bytes in a private temporary folder; the output's bytes.

    Error messages name the driver's input, not the worker's copy of it."""
    stage, src, data, params = payload
    if isinstance(data, str):
        raise InputError(data)
    name = Path(src).name
    with tempfile.TemporaryDirectory(prefix="edopipe-stage-") as tmp:
        here = Path(tmp) / "in" / name
        here.parent.mkdir()
        here.write_bytes(data)
        del data
        fn = _extract if stage == "extract-graphs" else _smooth
        try:
            staged = fn(here, Path(tmp) / "out" / name, params)
        except EdopipeError as err:
            raise type(err)(str(err).replace(str(here), src)) from None
        assert isinstance(staged, Staged)  # a fresh folder holds no earlier output
        return Produced(name, staged.temp.read_bytes(), staged.content_hash, staged.notes)


def _distinct_names(inputs: Sequence[Path]) -> list[Path]:
    """The episodes ``inputs`` name (:func:`edopipe.io.inputs.episode_inputs`), refused when two
    share a file name, under which both outputs would be written."""
    files = episode_inputs(inputs)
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
    files = _distinct_names(inputs)
    out_dir = Path(out_dir)
    report = StageReport(stage)
    # Outputs are committed (fsync, rename, hash record) by one background thread, in order,
    # while the next episodes are worked on: the fsyncs leave the critical path.
    with store_lock(out_dir), ThreadPoolExecutor(1, "edopipe-commit") as committer:
        if any(f.resolve().parent == out_dir.resolve() for f in files):
            raise UsageError(f"--out {out_dir} must differ from the input folder.")
        clear_episode_temps(out_dir, [f.name for f in files])
        tasks = []
        for f in files:
            if _up_to_date(stage, f, out_dir / f.name, params):
                report.skipped.append(out_dir / f.name)
            else:
                tasks.append((stage, str(f), params))
        pending: list[tuple[Path, Path, Produced, Future[None]]] = []
        for task, result in run_tasks(
            _work,
            tasks,
            executor=executor,
            workers=workers or os.cpu_count() or 1,
            progress=stage,
            prepare=_prepare,
        ):
            src = Path(task[1])
            final = out_dir / src.name
            if isinstance(result, BaseException):
                if not isinstance(result, EdopipeError):
                    raise result
                report.failed.append((src, str(result)))
                with contextlib.suppress(FileNotFoundError):
                    hash_record_path(final).unlink()
            else:
                done = committer.submit(result.commit, final, sync_dir=False)
                pending.append((src, final, result, done))
        for src, final, produced, done in pending:
            try:
                done.result()
            except (OSError, EdopipeError) as err:
                report.failed.append(
                    (src, f"{final} could not be put in place ({err}); run the stage again.")
                )
            else:
                report.written.append(final)
                error = (produced.notes or {}).get("graph_error_mm")
                if isinstance(error, dict):
                    report.graph_errors[final.name] = error
        if report.written:
            fsync_dir(out_dir)  # the renames of every output and hash record, at once
    return report
