"""The `edopipe` command line: each command parses its arguments and calls one library function."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
import typer._click as click  # typer 0.29 vendors its own click
from rich.console import Console
from rich.markup import escape

from edopipe import __version__
from edopipe.cli import checks as cli_checks
from edopipe.cli import options as o
from edopipe.cli.output import (
    configure_logging,
    print_json,
    progress_bar,
    show_info,
    show_lines,
    show_results,
    stage_summary,
)
from edopipe.errors import (
    EdopipeError,
    ExitCode,
    OutputExistsError,
    UsageError,
)
from edopipe.runtime.allocator import tune_allocator
from edopipe.train.params import train_default

app = typer.Typer(
    name="edopipe",
    help="Data and training toolchain for learning cloth elasticity from graph dynamics.\n\n"
    "Example: edopipe ingest recordings/bag_01 --sample-id t01 --out data/episodes",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help is plain text: "[m]" and "[[stages]]" must show as written
)
# Wide output when piped, so tables are not cut to 80 columns in logs. No markup unless a
# print asks for it (markup=True, with every piece of text in it escaped): a path, topic or
# message holding "[red]" or "[/]" is shown as written, never styled or a MarkupError.
console = Console(stderr=True, width=None if sys.stderr.isatty() else 160, markup=False)
out = Console(width=None if sys.stdout.isatty() else 160, markup=False)


def _version(value: bool) -> None:
    if value:
        out.print(f"edopipe {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
    verbose: o.VerboseOpt = 0,
    quiet: o.QuietOpt = 0,
) -> None:
    """Data and training toolchain for learning cloth elasticity from graph dynamics."""
    configure_logging(console, verbose, quiet)


@app.command()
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


@app.command()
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


@app.command()
def ingest(
    sources: Annotated[list[Path], typer.Argument(help="Bags, .mcap files or cloud folders.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the episodes.")],
    manifest: o.ManifestOpt = None,
    sample_id: Annotated[str | None, typer.Option(help="Sample id (one source only).")] = None,
    environment: Annotated[str, typer.Option(help="pull, lift or bandage.")] = "bandage",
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

    Example: edopipe ingest bags/t01 --sample-id t01 --environment bandage
    --action-topic /bandage/force_cmd:data --sensor world_frame=base_link --out data/episodes
    """
    from edopipe.ingest import ingest as run_ingest

    options, infos = o.ingest_options(
        sources=len(sources),
        manifest=manifest,
        sample_id=sample_id,
        environment=environment,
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

    report = run_ingest(
        sources,
        out_dir,
        infos=infos,
        options=options,
        overwrite=overwrite,
        progress=lambda it, n: progress_bar(console, it, n, "ingest"),
    )
    show_ingest(console, out, report, len(sources))


@app.command("extract-graphs")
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
    graph_source: o.GraphSourceOpt = "mesh",
    sensor_model: o.SensorModelOpt = "none",
    sensor_seed: o.SensorSeedOpt = 0,
    executor: o.ExecutorOpt = "process",
    workers: o.WorkersOpt = None,
) -> None:
    """Extract rows x cols cloth graphs from simulation meshes or real point clouds.

    With --graph-source camera, a simulated episode's graphs come from a simulated depth
    camera instead of its mesh, and the graph error against the mesh is reported.

    Example: edopipe extract-graphs data/episodes --out data/graphs --rows 8 --cols 8
    """
    from edopipe.preprocess.params import ExtractParams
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
        graph_source=graph_source,
        sensor_model=sensor_model,
        seed=sensor_seed,
    )
    stage_summary(
        console,
        out,
        run_stage("extract-graphs", inputs, out_dir, params, executor=executor, workers=workers),
    )


@app.command("smooth-forces")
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
) -> None:
    """Smooth every wrench (Savitzky-Golay) and pair the forces with each graph.

    With --sensor-model rig, the F/T sensors' bias and noise are added before smoothing.

    Example: edopipe smooth-forces data/graphs --out data/forces --window 21 --order 3
    """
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


@app.command()
def simulate(
    out_dir: Annotated[Path | None, typer.Option("--out", help="Folder for the episodes.")] = None,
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
    dry_run: Annotated[bool, typer.Option(help="Print the grid and simulate nothing.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Redo complete episodes too.")] = False,
) -> None:
    """Simulate cloths of a parameter grid in the pull, lift and bandage environments.

    Example: edopipe simulate --env pull,lift,bandage --grid quick --out data/sim
    """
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


@app.command("split")
def split_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="Episodes or folders of them.")],
    out_file: Annotated[Path, typer.Option("--out", help="The split file to write (JSON).")],
    ratios: Annotated[
        str | None,
        typer.Option(help="train/val/test, e.g. 80/10/10 (sim default) or 80/20 (real default)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the assignment.")] = 0,
    stratify: Annotated[
        bool, typer.Option(help="Stratify over the physical-parameter grid.")
    ] = False,
    holdout: Annotated[
        list[str],
        typer.Option(help="Hold out a parameter range for test: NAME=LOW:HIGH (repeatable)."),
    ] = [],  # noqa: B006
    overwrite: Annotated[bool, typer.Option(help="Replace an existing split file.")] = False,
) -> None:
    """Split samples (never datapoints) into train/val/test by sample id.

    Example: edopipe split data/forces --out data/split.json --ratios 80/10/10 --seed 0
    """
    from edopipe.cli.output import show_split
    from edopipe.datasets import split
    from edopipe.preprocess.run import episode_inputs

    ranges = o.holdout_ranges(holdout)
    result = split(
        episode_inputs(inputs),
        out_file,
        ratios=cli_checks.ratios(ratios),
        seed=seed,
        stratify=stratify,
        holdout=ranges or None,
        overwrite=overwrite,
    )
    show_split(out, result)


@app.command("export")
def export_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="Processed episodes or folders of them.")],
    split_file: Annotated[Path, typer.Option("--split", help="The split file (JSON).")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the shards.")],
    rows: Annotated[int, typer.Option(help="Graph rows.")] = 8,
    cols: Annotated[int, typer.Option(help="Graph columns.")] = 8,
    explore_length: Annotated[
        int, typer.Option(help="Observations kept per exploratory sequence.")
    ] = 30,
    datapoints: Annotated[
        int, typer.Option(help="Datapoints per interaction recording, evenly over its levels.")
    ] = 30,
    action_tolerance_ms: Annotated[
        float, typer.Option(help="Oldest action still in force at a graph [ms].")
    ] = 250.0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing export.")] = False,
) -> None:
    """Write Arrow IPC shards and the dataset card (dataset.json) for training.

    Example: edopipe export data/forces --split data/split.json --out data/dataset
    """
    from edopipe.cli.output import show_export
    from edopipe.datasets import export
    from edopipe.preprocess.run import episode_inputs

    result = export(
        episode_inputs(inputs),
        split_file,
        out_dir,
        rows=rows,
        cols=cols,
        explore_length=explore_length,
        datapoints=datapoints,
        action_tolerance_ms=action_tolerance_ms,
        overwrite=overwrite,
    )
    show_export(out, result)


@app.command()
def verify(
    path: Annotated[Path, typer.Argument(help="A dataset, store entry, split file or run.")],
    as_json: o.JsonOpt = False,
) -> None:
    """Rehash everything and name any file or byte that changed; exits 1 when one did.

    Example: edopipe verify data/dataset
    """
    from edopipe.cli.output import verify_json
    from edopipe.datasets import verify as check

    problems = check(path)
    if as_json:
        print_json(verify_json(path, problems))
    else:
        show_lines(out, problems)
    if problems:
        raise EdopipeError(f"{path} does not verify: {len(problems)} problem(s).")
    if not as_json:
        out.print(f"{path}: every file matches its recorded hash.")


@app.command()
def diff(
    a: Annotated[Path, typer.Argument(help="First dataset version (export or split file).")],
    b: Annotated[Path, typer.Argument(help="Second dataset version.")],
    as_json: o.JsonOpt = False,
) -> None:
    """List what differs between two dataset versions.

    Exits 0 when they hold the same data and 1 when they differ, as `git diff --exit-code`.

    Example: edopipe diff data/store/export/1f2e3d4c5b6a7980 data/store/export/0a1b2c3d4e5f6789
    """
    from edopipe.cli.output import diff_json
    from edopipe.datasets import diff as compare

    d = compare(a, b)
    if as_json:
        print_json(diff_json(d))
    else:
        show_lines(out, d.lines())
    if not d.identical:
        raise typer.Exit(int(ExitCode.ERROR))


@app.command()
def lineage(
    path: Annotated[Path, typer.Argument(help="A dataset, store entry, episode or run.")],
    as_json: o.JsonOpt = False,
) -> None:
    """Show the chain of inputs and stages that produced a dataset or a model.

    Example: edopipe lineage data/store/train/0123456789abcdef
    """
    from edopipe.datasets import lineage as trace

    is_run = (path / "run.json").is_file() and not (path / "manifest.json").is_file()
    if is_run:
        from edopipe.train import run_lineage

        chain = run_lineage(path)
    else:
        chain = trace(path)
    if as_json:
        from edopipe.cli.output import lineage_json

        print_json(lineage_json(chain))
        return
    show_lines(out, chain.lines())


app.command("log", help="Alias of lineage.\n\nExample: edopipe log data/dataset")(lineage)


@app.command()
def run(
    pipeline: Annotated[Path, typer.Argument(help="A pipeline file (TOML).")],
    store: Annotated[
        Path | None, typer.Option(help="Store folder (default: the pipeline's own).")
    ] = None,
    force: Annotated[bool, typer.Option(help="Rerun every stage.")] = False,
    until: Annotated[str | None, typer.Option(help="Stop after this stage.")] = None,
    dry_run: Annotated[
        bool, typer.Option(help="Check every parameter and show what would run; write nothing.")
    ] = False,
) -> None:
    """Run a declared pipeline, skipping stages whose inputs and parameters are unchanged.

    Example: edopipe run pipelines/sim-quick.toml --dry-run
    """
    if dry_run:
        from edopipe.pipeline.status import status as plan

        show_lines(out, plan(pipeline, store=store, force=force, until=until).dry_run_lines())
        return
    from edopipe.pipeline.runner import run as run_pipeline

    report = run_pipeline(
        pipeline, store=store, force=force, until=until, progress=lambda line: out.print(line)
    )
    out.print(f"{report.pipeline}: {len(report.ran)} stage(s) ran, {len(report.skipped)} skipped")
    show_results(out, report)


@app.command()
def status(
    pipeline: Annotated[Path, typer.Argument(help="A pipeline file (TOML).")],
    store: Annotated[
        Path | None, typer.Option(help="Store folder (default: the pipeline's own).")
    ] = None,
    as_json: o.JsonOpt = False,
) -> None:
    """Show each stage as cached, stale or never run, and why (parameter, input or code).

    Compares with the versions the pipeline's last run recorded (<store>/refs/<name>.json).

    Example: edopipe status pipelines/sim-quick.toml --json
    """
    from edopipe.pipeline.status import status as stage_status

    report = stage_status(pipeline, store=store)
    if as_json:
        print_json(report.to_json())
        return
    show_lines(out, report.lines())


@app.command()
def dag(
    pipeline: Annotated[Path, typer.Argument(help="A pipeline file (TOML).")],
) -> None:
    """Show the stages of a pipeline and the stages and sources each reads.

    Example: edopipe dag pipelines/sim-quick.toml
    """
    from edopipe.pipeline.status import dag as stage_graph

    show_lines(out, stage_graph(pipeline).lines())


@app.command()
def gc(
    store: Annotated[Path, typer.Argument(help="A store folder (e.g. data/store).")],
    keep: Annotated[
        list[str], typer.Option(help="Also keep this version: STAGE/VERSION-ID (repeatable).")
    ] = [],  # noqa: B006 - typer needs a literal default
    dry_run: Annotated[bool, typer.Option(help="List what would go, with sizes.")] = False,
) -> None:
    """Remove the versions no pipeline ref and no --keep reaches (their inputs stay).

    Example: edopipe gc data/store --dry-run
    """
    from edopipe.store.gc import gc as collect

    show_lines(out, collect(store, keep=keep, dry_run=dry_run).lines())


@app.command()
def push(
    store: Annotated[Path, typer.Argument(help="The store folder to copy from (data/store).")],
    remote: Annotated[Path, typer.Argument(help="The remote: another store folder or share.")],
    pipeline: o.PipelinesOpt = [],  # noqa: B006 - typer needs a literal default
    keep: o.KeepOpt = [],  # noqa: B006
    dry_run: o.TransferDryRunOpt = False,
    overwrite: o.OverwriteRefsOpt = False,
    as_json: o.JsonOpt = False,
) -> None:
    """Copy the versions the refs reach, and then the refs, to a remote store folder.

    Versions the remote holds complete are not copied again; each copied one is verified
    there before it appears. Exits 3 when a version or ref could not be copied.

    Example: edopipe push data/store ../shared-store --pipeline sim-quick
    """
    from edopipe.store.remote import push as send

    _transfer(send, store, remote, pipeline, keep, dry_run, overwrite, as_json)


@app.command()
def pull(
    remote: Annotated[Path, typer.Argument(help="The remote store folder to copy from.")],
    store: Annotated[Path, typer.Argument(help="The store folder to copy into (data/store).")],
    pipeline: o.PipelinesOpt = [],  # noqa: B006 - typer needs a literal default
    keep: o.KeepOpt = [],  # noqa: B006
    dry_run: o.TransferDryRunOpt = False,
    overwrite: o.OverwriteRefsOpt = False,
    as_json: o.JsonOpt = False,
) -> None:
    """Copy the versions a remote's refs reach, and then the refs, into a store folder.

    Every file is rehashed against its manifest before the version appears in the store: a
    damaged one is named and left out. Exits 3 when a version or ref could not be copied.

    Example: edopipe pull ../shared-store data/store --dry-run
    """
    from edopipe.store.remote import pull as fetch

    _transfer(fetch, remote, store, pipeline, keep, dry_run, overwrite, as_json)


def _transfer(
    fn: Callable[..., Any],
    src: Path,
    dst: Path,
    pipelines: list[str],
    keep: list[str],
    dry_run: bool,
    overwrite: bool,
    as_json: bool,
) -> None:
    """Call push or pull with a progress bar on stderr, and print its report."""
    from edopipe.cli.output import show_transfer, transfer_bar

    with transfer_bar(console) as bar:
        opts = {"pipelines": pipelines, "keep": keep, "dry_run": dry_run, "progress": bar}
        report = fn(src, dst, overwrite_refs=overwrite, **opts)
    show_transfer(out, report, as_json)


@app.command("train")
def train_cmd(
    dataset: Annotated[Path, typer.Argument(help="An export folder (with dataset.json).")],
    out_dir: Annotated[Path, typer.Option("--out", help="The run folder.")],
    variant: Annotated[str, typer.Option(help="EDO, NC, EDO1, OF, OS (inverse: OI too).")] = "EDO",
    env: o.TrainEnvOpt = "bandage",
    t: o.TOpt = train_default("T"),
    explore_sampling: o.ExploreSamplingOpt = train_default("explore_sampling"),
    t_sampling: o.TSamplingOpt = train_default("T_sampling"),
    t_max: o.TMaxOpt = train_default("T_max"),
    epochs: o.EpochsOpt = train_default("epochs"),
    batch_size: o.BatchSizeOpt = train_default("batch_size"),
    lr: o.LrOpt = train_default("lr"),
    weight_decay: o.WeightDecayOpt = train_default("weight_decay"),
    schedule: o.ScheduleOpt = train_default("schedule"),
    warmup_epochs: o.WarmupOpt = train_default("warmup_epochs"),
    seed: o.SeedOpt = train_default("seed"),
    inverse: o.InverseOpt = train_default("inverse"),
    os_weight: o.OsWeightOpt = train_default("os_weight"),
    device: Annotated[str, typer.Option(help="auto (CUDA when present), cpu or cuda.")] = "auto",
    init_from: o.InitFromOpt = None,
    freeze_adaptation: o.FreezeOpt = False,
    resume: Annotated[bool, typer.Option(help="Continue from the run's last checkpoint.")] = False,
    threads: Annotated[int, typer.Option(help="CPU threads for torch.")] = 1,
) -> None:
    """Train EDO-Net or a baseline on exported shards; keeps the best checkpoint on val.

    Example: edopipe train data/dataset --out runs/edo-bandage --variant EDO --env bandage
    """
    import torch

    from edopipe.train import LAST_CHECKPOINT, RUN_CARD_NAME, train

    cli_checks.train_options(variant, env, schedule, device, explore_sampling, t_sampling)
    if not resume and any((out_dir / n).exists() for n in (RUN_CARD_NAME, LAST_CHECKPOINT)):
        raise OutputExistsError(
            f"{out_dir} already holds a training run; pass --resume to continue it, or choose "
            "another --out folder."
        )
    torch.set_num_threads(threads)
    r = train(
        dataset,
        out_dir,
        variant=variant,
        env=env,
        T=t,
        explore_sampling=explore_sampling,
        T_sampling=t_sampling,
        T_max=t_max,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        schedule=schedule,
        warmup_epochs=warmup_epochs,
        seed=seed,
        device=device,
        resume=resume,
        inverse=inverse,
        os_weight=os_weight,
        init_from=init_from,
        freeze_adaptation=freeze_adaptation,
    )
    out.print(
        f"{r.run_dir}: best epoch {r.best_epoch} ({r.selection_split} loss {r.best_loss:.4g}), "
        f"dataset {r.dataset_version}"
    )


@app.command("evaluate")
def evaluate_cmd(
    runs: Annotated[list[Path], typer.Argument(help="Training run folders.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the report.")],
    probe_epochs: Annotated[int, typer.Option(help="Epochs of the z -> parameters probe.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the probe.")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    threads: Annotated[int, typer.Option(help="CPU threads for torch.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace a report already in --out.")] = False,
) -> None:
    """Reproduce the paper's evaluations on unseen test samples: tables and PNG figures.

    Example: edopipe evaluate runs/edo-bandage runs/nc-bandage --out reports/quick
    """
    import torch

    from edopipe.cli.checks import refuse_existing
    from edopipe.evaluate import evaluate

    refuse_existing(out_dir, overwrite, "a report")
    torch.set_num_threads(threads)
    report = evaluate(runs, out_dir, probe_epochs=probe_epochs, seed=seed, device=device)
    out.print(report.generalisation, markup=False, highlight=False)
    for name, path in sorted(report.figures.items()):
        out.print(f"figure {name}: {path}")
    out.print(f"report: {report.report}")


@app.command()
def demo(
    pipeline: Annotated[
        str,
        typer.Option(help="A built-in pipeline (sim-quick, sim-paper, ...) or a pipeline file."),
    ] = "sim-quick",
    store: Annotated[Path, typer.Option(help="Store folder.")] = Path("data/store"),
) -> None:
    """Run the main job on the embedded default: the sim-quick pipeline, then show its results.

    Simulates the quick grid, extracts graphs, smooths forces, splits, exports, trains EDO-Net
    and NC, evaluates them, shows `edopipe info` of one simulated episode and prints the
    generalisation table and the figure paths. Works from any directory: the built-in
    pipelines ship with edopipe, and the store is ./data/store unless --store says otherwise.

    Example: edopipe demo --store scratch/store
    """
    from edopipe.pipeline.runner import run as run_pipeline
    from edopipe.runtime.builtin import pipeline_file

    report = run_pipeline(
        pipeline_file(pipeline), store=store, progress=lambda line: out.print(line)
    )
    for stage in report.stages:
        if stage.stage in ("simulate", "ingest"):
            episode = next(iter(sorted(stage.out_dir.glob("*.mcap"))), None)
            if episode is not None:
                info(episode)
            break
    show_results(out, report)


samples_app = typer.Typer(
    help="Write sample recordings, to try edopipe without a robot.\n\n"
    "Example: edopipe samples real data/recordings/try --textiles 4",
    no_args_is_help=True,
)
app.add_typer(samples_app, name="samples")


@samples_app.command("real")
def samples_real(
    out_dir: Annotated[Path, typer.Argument(help="A new (or empty) folder for the set.")],
    textiles: Annotated[int, typer.Option(help="Textiles; each gets a pull and a bandage.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the textiles and the sensor noise.")] = 0,
    small: Annotated[
        bool, typer.Option(help="Fewer cloud points, 0.2 s levels, a 3.5 s pull (for tests).")
    ] = False,
) -> None:
    """Write realistic rosbag2 recordings of textiles and the manifest that ingest reads.

    Each textile gets a pull and a partial bandage (30 force levels).

    Clouds from a tilted depth camera, two 500 Hz force/torque sensors, tf, a force command.

    The manifest gives frames, actions and (but for the last textile) physical properties.

    Example: edopipe samples real data/recordings/try --textiles 4
    """
    from edopipe.cli.output import show_sample_set
    from edopipe.ingest.synthetic import write_real_samples

    show_sample_set(out, write_real_samples(out_dir, textiles=textiles, seed=seed, small=small))


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; map exceptions to exit codes (0 ok, 1 error, 2 usage, 3 lossy).

    The ``edopipe`` logger is set up for the command and put back as it was afterwards, so a
    script (or a test) that calls ``main`` keeps its own logging.
    """
    logger = logging.getLogger("edopipe")
    saved = (list(logger.handlers), logger.level, logger.propagate)
    try:
        return _main(argv)
    finally:
        logger.handlers[:] = saved[0]
        logger.setLevel(saved[1])
        logger.propagate = saved[2]


def _main(argv: list[str] | None) -> int:
    tune_allocator()
    command = typer.main.get_command(app)
    try:
        rc = command.main(args=argv, prog_name="edopipe", standalone_mode=False)
    except click.exceptions.UsageError as err:
        err.show()
        return int(ExitCode.USAGE)
    except click.exceptions.ClickException as err:
        err.show()
        return int(ExitCode.ERROR)
    except typer.Abort:
        console.print("aborted")
        return int(ExitCode.ERROR)
    except typer.Exit as err:
        return int(err.exit_code)
    except EdopipeError as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False, markup=True)
        return int(err.exit_code)
    except OSError as err:  # a path that cannot be created or read, a lost disk
        from edopipe.cli.checks import os_error_message

        console.print(
            f"[red]error:[/] {escape(os_error_message(err))}", highlight=False, markup=True
        )
        return int(ExitCode.ERROR)
    except KeyboardInterrupt:
        console.print("interrupted")
        return 130
    return int(rc) if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())
