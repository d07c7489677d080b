"""`edopipe ingest`: turn recordings (ROS bags, cloud folders, MCAP files) into episodes."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from edopipe.episodes import EpisodeWriter, episode_filename
from edopipe.errors import (
    ConfigError,
    DuplicateSampleError,
    EdopipeError,
    InputError,
    UsageError,
)
from edopipe.ingest.base import Converter, ConvertReport, IngestOptions, SampleInfo, SourceKind
from edopipe.io.atomic import store_lock
from edopipe.io.mcapfile import McapFile
from edopipe.records import METADATA_NAME, EpisodeMeta, Source, check_name

__all__ = [
    "IngestOptions",
    "IngestReport",
    "SampleInfo",
    "SourceKind",
    "detect",
    "ingest",
    "ingest_one",
    "load_topic_map",
]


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
        try:
            with McapFile(source) as m:
                if m.has_summary:
                    names = [name for name, _ in m.metadata()]
                    encodings = {c.message_encoding for c in m.channels.values()}
                else:
                    names, encodings = [], set()
                    for kind, rec in m.walk(salvage=True):
                        if kind == "metadata":
                            names.append(rec[0])
                        elif kind == "channel":
                            encodings.add(rec.message_encoding)
        except EdopipeError:
            encodings, names = {"cdr"}, []
        if METADATA_NAME in names or encodings == {"protobuf"}:
            return SourceKind.EPISODE
        return SourceKind.ROS2_MCAP
    raise InputError(
        f"{source} is not a recording edopipe reads: expected a rosbag2 folder, a ROS 1 .bag, "
        "an .mcap file or a folder of .ply/.pcd clouds."
    )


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
    from edopipe.ingest import rosbag

    return {
        SourceKind.ROS2_BAG: rosbag.convert_ros2_bag,
        SourceKind.ROS2_MCAP: rosbag.convert_ros2_mcap,
        SourceKind.ROS1_BAG: rosbag.convert_ros1_bag,
    }[kind]


@dataclass
class IngestReport:
    """What one `ingest` run did."""

    written: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)
    lossy: list[tuple[Path, str]] = field(default_factory=list)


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
    kind = detect(source)
    meta = EpisodeMeta(
        sample_id=info.sample_id,
        source=Source.REAL,
        environment=info.environment,  # type: ignore[arg-type]
        physical=dict(info.physical),
        textile=dict(info.textile),
        config={"sensor": dict(info.sensor)},
    )
    target = out_dir / episode_filename(meta)
    opts = options
    if info.sensor.get("world_frame") and not options.world_frame:
        opts = replace(options, world_frame=str(info.sensor["world_frame"]))
    with EpisodeWriter(target, meta, overwrite=overwrite) as writer:
        report = _converter(kind)(source, writer, opts)
        if kind is SourceKind.EPISODE:
            # A copied episode keeps its own identity; the manifest only fills what it lacks.
            base = writer.meta
        else:
            base = meta
        config = dict(base.config)
        config["ingest"] = report.as_config()
        lineage = [
            *base.lineage,
            {"stage": "ingest", "source_kind": kind.value, "source_name": source.name},
        ]
        writer.set_meta(replace(base, config=config, lineage=tuple(lineage)))
    return target, report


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
    out_dir.mkdir(parents=True, exist_ok=True)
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
                if conv.losses:
                    report.lossy.append(
                        (source, "; ".join(loss.describe() for loss in conv.losses))
                    )
            except EdopipeError as err:
                report.failed.append((source, str(err)))
    return report
