"""`edopipe ingest`: turn recordings (ROS bags, cloud folders, MCAP files) into episodes."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from edopipe.core.frames import TransformTree
from edopipe.core.records import METADATA_NAME, Environment, EpisodeMeta, Source
from edopipe.core.rig import ActionFrom, ActionSpec, SensorConfig
from edopipe.core.series import ActionSeries, TransformSeries, WrenchSeries
from edopipe.errors import (
    ConfigError,
    DuplicateSampleError,
    EdopipeError,
    ExitCode,
    InputError,
    UsageError,
    choice,
)
from edopipe.ingest.actions import check_coverage, derive_action
from edopipe.ingest.base import Converter, ConvertReport, IngestOptions, SampleInfo, SourceKind
from edopipe.ingest.manifest import ENVIRONMENTS, check_name
from edopipe.io.atomic import store_lock
from edopipe.io.episodes import TOPIC_ACTION, TOPIC_CLOUD, TOPIC_TF, EpisodeWriter, episode_filename
from edopipe.io.mcapfile import McapFile


def detect(source: Path) -> SourceKind:
    """Tell what kind of recording ``source`` is, from its layout and first bytes."""
    if source.is_dir():
        if (source / "metadata.yaml").is_file():
            return SourceKind.ROS2_BAG
        from edopipe.ingest.folder import is_cloud_folder

        if is_cloud_folder(source) or any(
            p.suffix.lower() in (".ply", ".pcd") for p in source.iterdir()
        ):
            return SourceKind.CLOUD_FOLDER
        raise InputError(
            f"{source} is a folder but neither a rosbag2 bag (no metadata.yaml) nor a folder "
            "of .ply/.pcd clouds; point ingest at a bag, a cloud folder or a file."
        )
    if not source.exists():
        raise InputError(f"{source} does not exist.")
    with source.open("rb") as f:
        head = f.read(13)
    if head.startswith(b"#ROSBAG V2.0"):
        return SourceKind.ROS1_BAG
    if head.startswith(b"\x89MCAP0\r\n"):
        # Nothing is decompressed: the header's profile, the summary, and the records outside
        # chunks (an episode's metadata record is the first of its data section).
        try:
            with McapFile(source) as m:
                names, encodings = m.outline()
                profile = m.header.profile
        except EdopipeError:
            names, encodings, profile = [], set(), ""
        if METADATA_NAME in names or (profile != "ros2" and "cdr" not in encodings):
            return SourceKind.EPISODE
        return SourceKind.ROS2_MCAP
    raise InputError(
        f"{source} is not a recording edopipe reads: expected a rosbag2 folder, a ROS 1 .bag, "
        "an .mcap file or a folder of .ply/.pcd clouds."
    )


def recordings(sources: Sequence[Path], manifest: Path | None) -> list[Path]:
    """The recordings among ``sources``: every one but the manifest itself (``bags/*`` holds
    it when it lies in the set, as ``samples real`` writes it) and hidden files."""
    skip = os.path.realpath(manifest) if manifest is not None else None  # no raise on a loop
    return [
        Path(s) for s in sources if os.path.realpath(s) != skip and not Path(s).name.startswith(".")
    ]


def sample_resolver(
    *, manifest: Path | None = None, sample: SampleInfo | None = None
) -> Callable[[Path], SampleInfo]:
    """How :func:`ingest` names each recording's sample (the CLI and the pipeline stage alike).

    By the recording's entry in ``manifest`` (TOML or CSV, read and validated now); else as the
    one ``sample`` given (its id checked now); else, for an episode being re-ingested, as the
    sample its own metadata names. Any other recording raises a UsageError that says how to name
    it.
    """
    if manifest is not None:
        from edopipe.ingest.manifest import load_manifest, lookup

        table = load_manifest(manifest)
        return lambda source: lookup(table, source)
    if sample is not None:
        check_name(sample.sample_id, "sample id (--sample-id)")
        return lambda _source: sample

    def from_episode(source: Path) -> SampleInfo:
        if detect(source) is not SourceKind.EPISODE:
            raise UsageError(f"{source}: give --sample-id or --manifest to name the sample.")
        from edopipe.ingest.copy import read_meta

        m = read_meta(source)
        return SampleInfo(m.sample_id, m.environment.value, m.physical, m.textile)

    return from_episode


def load_topic_map(path: Path, base: IngestOptions = IngestOptions()) -> IngestOptions:
    """Read a topic mapping file (TOML) into ingest options.

    Keys: ``cloud_topic = "/camera/points"``, ``world_frame = "world"``,
    ``tf_topics = ["/tf", "/tf_static"]`` and a ``[wrench_topics]`` table mapping each wrench
    topic to its sensor id (``"/ft_left/wrench" = "a"``).
    """
    import tomllib

    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"Cannot read the topic mapping {path}: {err.strerror}.") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"The topic mapping {path} is not valid TOML: {err}.") from err
    known = {"cloud_topic", "world_frame", "tf_topics", "wrench_topics"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"The topic mapping {path} has unknown key(s) {', '.join(unknown)}; "
            f"use {', '.join(sorted(known))}."
        )
    wrench = data.get("wrench_topics", {})
    tf = data.get("tf_topics", list(base.tf_topics))
    if not isinstance(wrench, dict) or not all(isinstance(v, str) for v in wrench.values()):
        raise ConfigError(f"In {path}, [wrench_topics] must map topic names to sensor ids.")
    if not isinstance(tf, list) or not all(isinstance(t, str) for t in tf):
        raise ConfigError(f"In {path}, tf_topics must be a list of topic names.")
    for key in ("cloud_topic", "world_frame"):
        if key in data and not isinstance(data[key], str):
            raise ConfigError(f"In {path}, {key} must be a string.")
    return replace(
        base,
        cloud_topic=data.get("cloud_topic", base.cloud_topic),
        world_frame=data.get("world_frame", base.world_frame),
        tf_topics=tuple(tf),
        wrench_topics={**wrench, **base.wrench_topics},
    )


def _converter(kind: SourceKind) -> Converter:
    if kind is SourceKind.EPISODE:
        from edopipe.ingest.copy import convert_episode

        return convert_episode
    if kind is SourceKind.CLOUD_FOLDER:
        from edopipe.ingest.folder import convert_folder

        return convert_folder
    if kind is SourceKind.ROS2_BAG:
        from edopipe.ingest.rosbag2 import convert_ros2_bag

        return convert_ros2_bag
    if kind is SourceKind.ROS2_MCAP:
        from edopipe.ingest.ros2_mcap import convert_ros2_mcap

        return convert_ros2_mcap
    from edopipe.ingest.ros1 import convert_ros1_bag

    return convert_ros1_bag


@dataclass
class IngestReport:
    """What one `ingest` run did."""

    written: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)
    # the failed recordings whose error is a usage mistake (a manifest entry, a missing option)
    mistakes: list[Path] = field(default_factory=list)
    lossy: list[tuple[Path, str]] = field(default_factory=list)
    warnings: list[tuple[Path, str]] = field(default_factory=list)


class _Tap:
    """Forwards a converter's output to the episode writer, keeping what ingest checks after.

    Derived actions, the coverage of the clouds by the action stream and the frame checks need
    the light series and the cloud times, which the writer does not hand back.
    """

    def __init__(self, writer: EpisodeWriter) -> None:
        self.writer = writer
        self.cloud_t: list[int] = []
        self.wrenches: dict[str, WrenchSeries] = {}
        self.transforms: list[TransformSeries] = []
        self.actions: ActionSeries | None = None

    def add_cloud(self, cloud: Any, topic: str = TOPIC_CLOUD) -> None:
        self.cloud_t.append(int(cloud.t_ns))
        self.writer.add_cloud(cloud, topic)

    def add_wrench(self, series: Any, topic: str | None = None) -> None:
        self.wrenches[series.sensor_id] = series
        self.writer.add_wrench(series, topic)

    def add_transforms(self, series: Any, topic: str = TOPIC_TF) -> None:
        self.transforms.extend(series)
        self.writer.add_transforms(series, topic)

    def add_actions(self, series: Any, topic: str = TOPIC_ACTION) -> None:
        self.actions = series
        self.writer.add_actions(series, topic)


def frame_warnings(tree: TransformTree, sensor: SensorConfig) -> list[str]:
    """Say which world or gripper frame the recording's tf tree lacks, listing what it has."""
    world, grippers = sensor.world, sensor.grippers
    named = {
        world: "world_frame" if sensor.world_frame else "the default world frame",
        grippers[0]: "gripper_a_frame" if sensor.gripper_a_frame else "the default gripper A frame",
        grippers[1]: "gripper_b_frame" if sensor.gripper_b_frame else "the default gripper B frame",
    }
    out = []
    for frame, what in named.items():
        if frame not in tree.frames:
            out.append(
                f"the frame {frame!r} ({what}) is not in the recording's tf tree, so "
                f"extract-graphs cannot locate the grippers; the frames are: {tree.listing()}. "
                "Name them with sensor = { world_frame = ..., gripper_a_frame = ..., "
                "gripper_b_frame = ... } in the manifest, or --sensor on the command line."
            )
    if not out:
        for frame in grippers:
            if not tree.connected(world, frame):
                out.append(
                    f"no chain of transforms links the world frame {world!r} to the "
                    f"gripper frame {frame!r}; the frames are: {tree.listing()}."
                )
    return out


def ingest_one(
    source: Path,
    out_dir: Path,
    info: SampleInfo,
    options: IngestOptions,
    *,
    overwrite: bool = False,
) -> tuple[Path, ConvertReport]:
    """Convert one recording into ``out_dir/<sample>.<environment>.mcap``; atomic."""
    check_name(info.sample_id, "sample id")
    env = Environment(choice(info.environment, ENVIRONMENTS, "environment", str(source)))
    kind = detect(source)
    sensor = info.sensor.merged(options.sensor)
    if options.world_frame:  # --world-frame, or world_frame in a topic mapping: wins too
        sensor = replace(sensor, world_frame=options.world_frame)
    spec = options.action or info.action
    if spec is not None:
        spec = replace(spec, unit=spec.unit_for(env))
    config: dict[str, Any] = {"sensor": sensor.as_config()}
    if spec is not None and kind is not SourceKind.EPISODE:
        config["action"] = spec.as_config(env)
    meta = EpisodeMeta(
        sample_id=info.sample_id,
        source=Source.REAL,
        environment=env,
        physical=dict(info.physical),
        textile=dict(info.textile),
        config=config,
    )
    target = out_dir / episode_filename(meta)
    opts = replace(options, action=spec)
    if sensor.world_frame and not options.world_frame:
        opts = replace(opts, world_frame=sensor.world_frame)
    if sensor.wrench_topics and not options.wrench_topics:  # the rig's, from the manifest
        opts = replace(opts, wrench_topics=dict(sensor.wrench_topics))
    if spec is not None and spec.source is ActionFrom.TOPIC and kind in _NO_TOPICS:
        raise InputError(
            f"{source}: the action is named as the command topic {spec.topic}, but a "
            f'{kind.value} has no topics; derive it with action = {{ from = "tf", ... }} or '
            '{ from = "wrench", ... }, or ingest without an action.'
        )
    with EpisodeWriter(target, meta, overwrite=overwrite) as writer:
        tap = _Tap(writer)
        # A copied episode goes straight to the writer: it copies raw channels, not series.
        report = _converter(kind)(source, writer if kind is SourceKind.EPISODE else tap, opts)
        if kind is SourceKind.EPISODE:
            # A copied episode keeps its own identity; the manifest only fills what it lacks.
            base = writer.meta
        else:
            base = meta
            _check_actions(source, tap, spec, sensor, opts, report)
        config = dict(base.config)
        config["ingest"] = report.as_config()
        lineage = [
            *base.lineage,
            {"stage": "ingest", "source_kind": kind.value, "source_name": source.name},
        ]
        writer.set_meta(replace(base, config=config, lineage=tuple(lineage)))
    return target, report


_NO_TOPICS = (SourceKind.CLOUD_FOLDER, SourceKind.EPISODE)


def _check_actions(
    source: Path,
    tap: _Tap,
    spec: ActionSpec | None,
    sensor: SensorConfig,
    options: IngestOptions,
    report: ConvertReport,
) -> None:
    """Derive the action where asked, check it covers the clouds, and check the frames."""
    tree = TransformTree(tap.transforms)
    report.warnings.extend(frame_warnings(tree, sensor))
    if spec is None:
        report.warnings.append(
            "no action source is named, so the episode has no /action and cannot be "
            "exported; name one with action = { topic = ... } in the manifest or "
            "--action-topic TOPIC[:FIELD]."
        )
        return
    if spec.source is not ActionFrom.TOPIC:
        assert spec.unit is not None
        tap.add_actions(
            derive_action(spec, tap.transforms, tap.wrenches, sensor, spec.unit, str(source))
        )
    assert tap.actions is not None
    what = spec.topic if spec.source is ActionFrom.TOPIC else spec.describe()
    check_coverage(
        tap.actions,
        np.asarray(tap.cloud_t, np.int64),
        options.action_tolerance_ms,
        f"{source} {what}",
    )


def ingest(
    sources: Sequence[Path],
    out_dir: Path,
    *,
    infos: Callable[[Path], SampleInfo],
    options: IngestOptions = IngestOptions(),
    overwrite: bool = False,
    progress: Callable[[Iterator[Path], int], Iterator[Path]] | None = None,
) -> IngestReport:
    """Ingest every source; a failing source is reported and the others are still written."""
    if not sources:
        raise UsageError("Give at least one recording to ingest.")
    report = IngestReport()
    claimed: dict[tuple[str, str], Path] = {}
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(
            f"Cannot create the output folder {out_dir} ({err.strerror}); give --out a folder "
            "you can write to."
        ) from err
    with store_lock(out_dir):
        items: Iterator[Path] = iter(sources)
        if progress is not None:
            items = progress(items, len(sources))
        for source in items:
            try:
                info = infos(source)
                key = (info.sample_id, info.environment)
                if key in claimed:
                    raise DuplicateSampleError(
                        f"{source} and {claimed[key]} both claim sample id {info.sample_id!r} "
                        f"for environment {info.environment}; give each recording its own id."
                    )
                claimed[key] = source
                path, conv = ingest_one(source, out_dir, info, options, overwrite=overwrite)
                report.written.append(path)
                report.warnings.extend((source, w) for w in conv.warnings)
                if conv.losses:
                    report.lossy.append(
                        (source, "; ".join(loss.describe() for loss in conv.losses))
                    )
            except EdopipeError as err:
                report.failed.append((source, str(err)))
                if err.exit_code == ExitCode.USAGE:
                    report.mistakes.append(source)
            except (OSError, RuntimeError) as err:  # a link loop, an unreadable file...
                why = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
                report.failed.append(
                    (
                        source,
                        f"{source} could not be read ({type(err).__name__}: {why}); check "
                        "the files and links of the recording.",
                    )
                )
    if created and not report.written:  # a failed ingest leaves no empty folder behind
        with contextlib.suppress(OSError):
            out_dir.rmdir()
    return report
