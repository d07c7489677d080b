"""The commands that make and inspect episodes: info, validate, ingest, extract-graphs,
smooth-forces, simulate and the sample recordings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from edopipe.cli import checks as cli_checks
from edopipe.cli import options as o
from edopipe.cli.base import command_group, console, out
from edopipe.cli.output import (
    print_json,
    progress_bar,
    show_info,
    show_lines,
    stage_summary,
)
from edopipe.errors import (
    EdopipeError,
    UsageError,
)
from edopipe.preprocess.params import ExtractParams

commands = command_group()
"""The commands of this module, added to the application by :mod:`edopipe.cli.app`."""


@commands.command()
def info(
    path: Annotated[Path, typer.Argument(help="An MCAP file.")],
    as_json: o.JsonOpt = False,
) -> None:
    """Show channels, schemas, counts, time span, rates and metadata of an MCAP file.

    Example: edopipe info data/episodes/t01.bandage.mcap --json
    """
    from edopipe.cli.output import info_json
    from edopipe.io.mcapinfo import info as file_info

    fi = file_info(path)
    if as_json:
        print_json(info_json(fi))
    else:
        show_info(out, fi)


@commands.command()
def validate(
    paths: Annotated[list[Path], typer.Argument(help="MCAP files or folders of them.")],
    as_json: o.JsonOpt = False,
) -> None:
    """Check CRCs, schema decoding, metadata and time order; one line per problem.

    Exits 1 when a file has a problem.

    Example: edopipe validate data/episodes
    """
    from edopipe.cli.output import validate_json
    from edopipe.io.mcapinfo import mcap_files
    from edopipe.io.mcapinfo import validate as check

    files = mcap_files(paths)
    if not files:
        raise UsageError(f"No .mcap files found in {', '.join(map(str, paths))}.")
    problems = [p for f in files for p in check(f)]
    if as_json:
        print_json(validate_json(files, problems))
    else:
        show_lines(out, [str(p) for p in problems])
    if problems:
        bad = len({p.path for p in problems})
        raise EdopipeError(f"{bad} of {len(files)} file(s) failed validation.")
    if not as_json:
        out.print(f"{len(files)} file(s) valid.")


@commands.command()
def ingest(
    sources: Annotated[list[Path], typer.Argument(help="Bags, .mcap files or cloud folders.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the episodes.")],
    manifest: o.ManifestOpt = None,
    sample_id: Annotated[str | None, typer.Option(help="Sample id (one source only).")] = None,
    env: Annotated[
        str | None,
        typer.Option(
            help="The recording's environment, pull, lift or bandage (with --sample-id; a "
            "manifest gives each recording's).",
            show_default=False,
        ),
    ] = None,
    param: o.ParamOpt = [],  # noqa: B006 - typer needs a literal default
    textile: o.TextileOpt = [],  # noqa: B006
    jaw_width: Annotated[float | None, typer.Option(help="Gripper jaw width [m].")] = None,
    sensor_key: o.SensorOpt = [],  # noqa: B006
    action_topic: o.ActionTopicOpt = None,
    action_from: o.ActionFromOpt = None,
    action_unit: o.ActionUnitOpt = None,
    action_tolerance_ms: o.ActionToleranceOpt = 250.0,
    cloud_topic: Annotated[str | None, typer.Option(help="Point cloud topic.")] = None,
    wrench_topic: o.WrenchTopicOpt = [],  # noqa: B006
    world_frame: Annotated[str | None, typer.Option(help="The robot's world frame.")] = None,
    topics: o.TopicsOpt = None,
    salvage: o.SalvageOpt = False,
    overwrite: Annotated[bool, typer.Option(help="Replace existing episodes.")] = False,
) -> None:
    """Turn recordings into validated, typed MCAP episodes.

    Accepts rosbag2 folders (mcap or sqlite3), ROS 1 .bag files, bare ROS 2 .mcap files,
    edopipe episodes (re-validated and copied) and folders of PLY/PCD clouds with a
    wrench CSV.

    Example: edopipe ingest bags/t01 bags/t02 --manifest textiles.toml --out data/episodes

    Example: edopipe ingest bags/t01 --sample-id t01 --env bandage
    --action-topic /bandage/force_cmd:data --sensor world_frame=base_link --out data/episodes
    """
    from edopipe.ingest import ingest as run_ingest

    options, infos = o.ingest_options(
        sources=len(sources),
        manifest=manifest,
        sample_id=sample_id,
        environment=env,
        param=param,
        textile=textile,
        jaw_width=jaw_width,
        sensor_key=sensor_key,
        action_topic=action_topic,
        action_from=action_from,
        action_unit=action_unit,
        action_tolerance_ms=action_tolerance_ms,
        cloud_topic=cloud_topic,
        wrench_topic=wrench_topic,
        world_frame=world_frame,
        topics=topics,
        salvage=salvage,
    )
    from edopipe.cli.output import show_ingest
    from edopipe.ingest.run import recordings

    sources = recordings(sources, manifest)
    report = run_ingest(
        sources,
        out_dir,
        infos=infos,
        options=options,
        overwrite=overwrite,
        progress=lambda it, n: progress_bar(console, it, n, "ingest"),
    )
    show_ingest(console, out, report, len(sources))


@commands.command("extract-graphs")
def extract_graphs(
    inputs: Annotated[list[Path], typer.Argument(help="Episodes or folders of them.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the output episodes.")],
    rows: Annotated[int, typer.Option(help="Graph rows (gripper A to gripper B).")] = 8,
    cols: Annotated[int, typer.Option(help="Graph columns (along the jaw).")] = 8,
    jaw_width: Annotated[
        float | None, typer.Option(help="Jaw width [m]; default: the episode's sensor config.")
    ] = None,
    world_frame: Annotated[
        str | None,
        typer.Option(help="The world frame; default: the episode's sensor config, or world."),
    ] = None,
    gripper_frames: Annotated[
        str | None,
        typer.Option(
            help="Frames of gripper A and B, comma-separated; default: the episode's sensor "
            "config, or gripper_a,gripper_b."
        ),
    ] = None,
    slab: Annotated[
        float | None, typer.Option(help="Slab thickness [m]; default: half the column spacing.")
    ] = ExtractParams.slab,
    min_points: Annotated[
        int, typer.Option(help="Cloud points a slab needs for a valid curve.")
    ] = ExtractParams.min_points,
    degree: Annotated[
        int, typer.Option(help="Degree of the curve fitted to each slab's points.")
    ] = ExtractParams.degree,
    graph_source: o.GraphSourceOpt = "mesh",
    sensor_model: o.SensorModelOpt = "none",
    sensor_seed: o.SensorSeedOpt = 0,
    executor: o.ExecutorOpt = "process",
    workers: o.WorkersOpt = None,
    ray_address: o.RayAddressOpt = None,
) -> None:
    """Extract rows x cols cloth graphs from simulation meshes or real point clouds.

    With --graph-source camera, a simulated episode's graphs come from a simulated depth
    camera instead of its mesh, and the graph error against the mesh is reported.

    Example: edopipe extract-graphs data/episodes --out data/graphs --rows 8 --cols 8
    """
    o.use_ray_address(ray_address)
    from edopipe.preprocess.run import run_stage

    cli_checks.executor(executor)
    cli_checks.sensors(sensor_model, graph_source)
    frames: list[str | None] = [None, None]
    if gripper_frames is not None:
        frames = [f.strip() for f in gripper_frames.split(",")]  # type: ignore[misc]
        if len(frames) != 2 or not all(frames):
            raise UsageError(f"--gripper-frames needs two frames, got {gripper_frames!r}.")
    params = ExtractParams(
        rows=rows,
        cols=cols,
        world_frame=world_frame,
        gripper_a_frame=frames[0],
        gripper_b_frame=frames[1],
        jaw_width=jaw_width,
        slab=slab,
        min_points=min_points,
        degree=degree,
        graph_source=graph_source,
        sensor_model=sensor_model,
        seed=sensor_seed,
    )
    stage_summary(
        console,
        out,
        run_stage("extract-graphs", inputs, out_dir, params, executor=executor, workers=workers),
    )


@commands.command("smooth-forces")
def smooth_forces(
    inputs: Annotated[list[Path], typer.Argument(help="Episodes or folders of them.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the output episodes.")],
    window: Annotated[int, typer.Option(help="Savitzky-Golay window (odd).")] = 21,
    order: Annotated[int, typer.Option(help="Savitzky-Golay polynomial order.")] = 3,
    rate: Annotated[
        float | None, typer.Option(help="Resample to this rate [Hz]; default: median rate.")
    ] = None,
    short: Annotated[
        str, typer.Option(help="Streams shorter than the window: error, or shrink the window.")
    ] = "error",
    pair_tolerance_ms: Annotated[
        float, typer.Option(help="Max distance from a graph to the nearest wrench sample [ms].")
    ] = 20.0,
    sensor_model: o.SensorModelOpt = "none",
    sensor_seed: o.SensorSeedOpt = 0,
    executor: o.ExecutorOpt = "process",
    workers: o.WorkersOpt = None,
    ray_address: o.RayAddressOpt = None,
) -> None:
    """Smooth every wrench (Savitzky-Golay) and pair the forces with each graph.

    With --sensor-model rig, the F/T sensors' bias and noise are added before smoothing.

    Example: edopipe smooth-forces data/graphs --out data/forces --window 21 --order 3
    """
    o.use_ray_address(ray_address)
    from edopipe.preprocess.params import SmoothParams
    from edopipe.preprocess.run import run_stage

    cli_checks.executor(executor)
    cli_checks.sensors(sensor_model)
    params = SmoothParams(
        window=window,
        order=order,
        rate_hz=rate,
        short=short,
        pair_tolerance_ms=pair_tolerance_ms,
        sensor_model=sensor_model,
        seed=sensor_seed,
    )
    stage_summary(
        console,
        out,
        run_stage("smooth-forces", inputs, out_dir, params, executor=executor, workers=workers),
    )


@commands.command()
def simulate(
    out_dir: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Folder for the episodes (required, but with --dry-run).",
            show_default=False,
        ),
    ] = None,
    env: Annotated[str, typer.Option(help="Environments, comma-separated.")] = (
        "pull,lift,bandage"
    ),
    grid: Annotated[str, typer.Option(help="quick, paper, or a grid TOML file.")] = "quick",
    seed: Annotated[int, typer.Option(help="Seed of the simulation noise.")] = 0,
    cloud: Annotated[
        bool, typer.Option(help="Also record a synthetic point cloud with noise and holes.")
    ] = False,
    executor: o.ExecutorOpt = "process",
    workers: o.WorkersOpt = None,
    ray_address: o.RayAddressOpt = None,
    dry_run: Annotated[bool, typer.Option(help="Print the grid and simulate nothing.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Redo complete episodes too.")] = False,
) -> None:
    """Simulate cloths of a parameter grid in the pull, lift and bandage environments.

    Example: edopipe simulate --env pull,lift,bandage --grid quick --out data/sim
    """
    o.use_ray_address(ray_address)
    from edopipe.sim.grid import load_grid
    from edopipe.sim.run import simulate as run_sim

    cli_checks.executor(executor)
    cli_checks.environments(env)
    the_grid = load_grid(grid)
    if dry_run:
        from edopipe.cli.output import show_grid

        show_grid(out, the_grid)
    if out_dir is None:
        if dry_run:
            return
        raise UsageError("Give --out DIR for the episodes.")
    report = run_sim(
        env,
        the_grid,
        out_dir,
        workers=workers,
        executor=executor,
        seed=seed,
        cloud=cloud,
        dry_run=dry_run,
        overwrite=overwrite,
    )
    out.print(report.summary(), markup=False, highlight=False)
    report.raise_for_failures()


samples_app = typer.Typer(
    help="Write sample recordings, to try edopipe without a robot.\n\n"
    "Example: edopipe samples real data/recordings/try --textiles 4",
    no_args_is_help=True,
)
commands.add_typer(samples_app, name="samples")


@samples_app.command("real")
def samples_real(
    out_dir: Annotated[Path, typer.Argument(help="A new (or empty) folder for the set.")],
    textiles: Annotated[int, typer.Option(help="Textiles; each gets a pull and a bandage.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the textiles and the sensor noise.")] = 0,
    small: Annotated[
        bool, typer.Option(help="Fewer cloud points, 0.2 s levels, a 3.5 s pull (for tests).")
    ] = False,
    sensor_seed: Annotated[
        int | None,
        typer.Option(
            help="Seed of the camera and F/T noise alone (default: --seed): the same textiles "
            "recorded again, a second measurement of every graph."
        ),
    ] = None,
) -> None:
    """Write realistic rosbag2 recordings of textiles and the manifest that ingest reads.

    Each textile gets a pull and a partial bandage (30 force levels).

    Clouds from a tilted depth camera, two 500 Hz force/torque sensors, tf, a force command.

    The manifest gives frames, actions and (but for the last textile) physical properties.

    Example: edopipe samples real data/recordings/try --textiles 4

    Example: edopipe samples real data/recordings/again --textiles 4 --sensor-seed 1
    """
    from edopipe.cli.output import show_sample_set
    from edopipe.ingest.synthetic import write_real_samples

    written = write_real_samples(
        out_dir, textiles=textiles, seed=seed, small=small, sensor_seed=sensor_seed
    )
    show_sample_set(out, written)
