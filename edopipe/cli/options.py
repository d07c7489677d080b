"""Options of the commands that take many, and the parsing of their values into records.

Kept out of :mod:`edopipe.cli.app`, so that each command there is its signature, one library call
and its output: the option types (``Annotated`` typer options) that are long to declare or
shared by several commands, and the checks and conversions that turn ``ingest``'s and
``split``'s option strings into the library's records before anything is read or written.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer

from edopipe.cli import checks as cli_checks
from edopipe.errors import UsageError
from edopipe.train.params import train_help

JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print one JSON document on stdout (docs/cli-json.md).")
]
VerboseOpt = Annotated[
    int,
    typer.Option(
        "--verbose", "-v", count=True, show_default=False, help="Also show debug messages."
    ),
]
QuietOpt = Annotated[
    int,
    typer.Option(
        "--quiet",
        "-q",
        count=True,
        show_default=False,
        help="Only warnings and errors (-qq: errors).",
    ),
]
ExecutorOpt = Annotated[str, typer.Option(help="process (local pool), ray or serial.")]
WorkersOpt = Annotated[int | None, typer.Option(help="Parallel workers (default: cores).")]
RayAddressOpt = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        envvar="RAY_ADDRESS",
        help="The Ray cluster that executor ray sends tasks to (ray://head:10001, head:6379 or "
        "auto); default: RAY_ADDRESS, else a local Ray started for the tasks.",
        show_default=False,
    ),
]


def use_ray_address(address: str | None) -> None:
    """Point the ray executor at ``address``: Ray's own setting, ``RAY_ADDRESS``, which
    ``ray.init`` and :mod:`edopipe.runtime.raytasks` read."""
    if address:
        os.environ["RAY_ADDRESS"] = address


# extract-graphs and smooth-forces: the sensor model (edopipe.sim.sensors)
GraphSourceOpt = Annotated[
    str,
    typer.Option(
        help="Simulated episodes: the graph from the mesh, or from the simulated depth "
        "camera (camera) of --sensor-model."
    ),
]
SensorModelOpt = Annotated[
    str,
    typer.Option(
        help="Sensor model: none (exact) or rig (the paper's rig: HEX-E F/T sensors, a "
        "RealSense D435 depth camera)."
    ),
]
SensorSeedOpt = Annotated[
    int, typer.Option(help="Seed of the sensor noise, drawn with each sample id and environment.")
]

# ingest
ManifestOpt = Annotated[
    Path | None, typer.Option(help="TOML or CSV mapping recordings to sample ids.")
]
ParamOpt = Annotated[list[str], typer.Option(help="Physical parameter KEY=FLOAT (repeatable).")]
TextileOpt = Annotated[list[str], typer.Option(help="Textile descriptor KEY=VALUE (repeatable).")]
SensorOpt = Annotated[
    list[str],
    typer.Option(
        "--sensor",
        help="Sensor key KEY=VALUE (repeatable): jaw_width, jaw_axis, world_frame, "
        "cloud_frame, gripper_a_frame, gripper_b_frame, camera, ft_sensor.",
    ),
]
ActionTopicOpt = Annotated[
    str | None,
    typer.Option(help="Command topic of the action, TOPIC[:FIELD] (field default: data)."),
]
ActionFromOpt = Annotated[
    str | None,
    typer.Option(help="Derive the action: tf:separation, tf:height or wrench:SENSOR:FIELD."),
]
ActionUnitOpt = Annotated[
    str | None, typer.Option(help="Unit of the action, N or m (default: the environment's).")
]
ActionToleranceOpt = Annotated[
    float, typer.Option(help="Oldest command still in force at a cloud [ms].")
]
WrenchTopicOpt = Annotated[
    list[str], typer.Option(help="Wrench topic TOPIC=SENSOR_ID (repeatable).")
]
TopicsOpt = Annotated[
    Path | None, typer.Option(help="TOML topic mapping (cloud_topic, [wrench_topics], ...).")
]
SalvageOpt = Annotated[
    bool, typer.Option(help="Recover what is intact of truncated MCAP; exit 3 if lossy.")
]

# train
TrainEnvOpt = Annotated[str, typer.Option(help="Interaction environment: bandage or lift.")]
# The hyperparameters of a run: names, defaults and help from edopipe.train.params.TrainParams.
TOpt = Annotated[int | None, typer.Option("--observations", "-T", help=train_help("T"))]
ExploreSamplingOpt = Annotated[str, typer.Option(help=train_help("explore_sampling"))]
TSamplingOpt = Annotated[str, typer.Option("--T-sampling", help=train_help("T_sampling"))]
TMaxOpt = Annotated[int | None, typer.Option("--T-max", help=train_help("T_max"))]
EpochsOpt = Annotated[int, typer.Option(help=train_help("epochs"))]
BatchSizeOpt = Annotated[int, typer.Option(help=train_help("batch_size"))]
LrOpt = Annotated[float, typer.Option(help=train_help("lr"))]
WeightDecayOpt = Annotated[float, typer.Option(help=train_help("weight_decay"))]
ScheduleOpt = Annotated[str, typer.Option(help=train_help("schedule"))]
WarmupOpt = Annotated[int | None, typer.Option(help=train_help("warmup_epochs"))]
SeedOpt = Annotated[int, typer.Option(help=train_help("seed"))]
InverseOpt = Annotated[bool, typer.Option(help=train_help("inverse"))]
OsWeightOpt = Annotated[float, typer.Option(help=train_help("os_weight"))]
ExploreScaleOpt = Annotated[str, typer.Option(help=train_help("explore_scale"))]
ExploreForcesOpt = Annotated[bool, typer.Option(help=train_help("explore_forces"))]
InitFromOpt = Annotated[
    Path | None, typer.Option(help="A run to start from (e.g. bandage f_φ for lift).")
]
FreezeOpt = Annotated[bool, typer.Option(help="Keep the loaded adaptation module f_φ fixed.")]

# push and pull
PipelinesOpt = Annotated[
    list[str],
    typer.Option("--pipeline", help="Only this pipeline's ref (repeatable; default: all)."),
]
KeepOpt = Annotated[
    list[str], typer.Option(help="Also copy this version: STAGE/VERSION-ID (repeatable).")
]
TransferDryRunOpt = Annotated[bool, typer.Option(help="List what would be copied; copy nothing.")]
OverwriteRefsOpt = Annotated[
    bool, typer.Option(help="Replace a ref the destination holds with other content.")
]


def ingest_options(
    *,
    sources: int,
    manifest: Path | None,
    sample_id: str | None,
    environment: str | None,
    param: list[str],
    textile: list[str],
    jaw_width: float | None,
    sensor_key: list[str],
    action_topic: str | None,
    action_from: str | None,
    action_unit: str | None,
    action_tolerance_ms: float,
    cloud_topic: str | None,
    wrench_topic: list[str],
    world_frame: str | None,
    topics: Path | None,
    salvage: bool,
) -> tuple[Any, Any]:
    """The :class:`edopipe.ingest.IngestOptions` and the sample resolver of ``edopipe ingest``
    from its options, each checked (UsageError, or the rig's ConfigError)."""
    from edopipe.core.rig import SensorConfig, parse_action_from_option, parse_action_option
    from edopipe.ingest import IngestOptions, SampleInfo, load_topic_map, sample_resolver

    if environment is not None:
        cli_checks.environment(environment)
    if sample_id and environment is None:
        raise UsageError(
            "--sample-id needs --env (pull, lift or bandage): the environment of a recording "
            "is never guessed."
        )
    if sample_id and sources > 1:
        raise UsageError("--sample-id names one recording; use --manifest for several.")
    if action_topic and action_from:
        raise UsageError("Give --action-topic or --action-from, not both.")
    if not action_tolerance_ms > 0:
        raise UsageError(f"--action-tolerance-ms must be above 0, not {action_tolerance_ms}.")
    sensor_raw: dict[str, object] = dict(cli_checks.kv(sensor_key, "sensor"))
    if jaw_width is not None:
        sensor_raw["jaw_width"] = jaw_width
    sensor = SensorConfig.parse(sensor_raw, "--sensor")
    action = (
        parse_action_option(action_topic, action_unit)
        if action_topic
        else parse_action_from_option(action_from, action_unit)
        if action_from
        else None
    )
    options = IngestOptions(
        cloud_topic=cloud_topic,
        wrench_topics={k: str(v) for k, v in cli_checks.kv(wrench_topic, "wrench-topic").items()},
        world_frame=world_frame,
        salvage=salvage,
        action=action,
        sensor=sensor,
        action_tolerance_ms=action_tolerance_ms,
    )
    if topics is not None:
        options = load_topic_map(topics, options)
    physical = {k: float(v) for k, v in cli_checks.kv(param, "param", float).items()}  # type: ignore[arg-type]
    textiles = {k: str(v) for k, v in cli_checks.kv(textile, "textile").items()}
    infos = sample_resolver(
        manifest=manifest,
        sample=None
        if sample_id is None
        else SampleInfo(sample_id, str(environment), physical, textiles),
    )
    return options, infos


def holdout_ranges(items: list[str]) -> dict[str, tuple[float, float]]:
    """``--holdout NAME=LOW:HIGH`` items as ``{name: (low, high)}``; UsageError otherwise."""
    ranges: dict[str, tuple[float, float]] = {}
    for item in items:
        name, sep, rng = item.partition("=")
        lo, sep2, hi = rng.partition(":")
        try:
            ranges[name] = (float(lo), float(hi))
        except ValueError as err:
            raise UsageError(f"--holdout expects NAME=LOW:HIGH, got {item!r}.") from err
        if not (sep and sep2 and name):
            raise UsageError(f"--holdout expects NAME=LOW:HIGH, got {item!r}.")
    return ranges


PipelineArg = Annotated[
    str,
    typer.Argument(
        metavar="PIPELINE",
        help="A pipeline file (TOML), or a built-in pipeline by name (edopipe pipelines).",
        show_default=False,
    ),
]
StoreOpt = Annotated[
    str | None,
    typer.Option(
        help="Store folder or URL (s3://bucket/store; default: the pipeline's own; for a "
        "built-in, ./data/store).",
        show_default=False,
    ),
]
