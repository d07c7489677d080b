"""The commands that run and keep pipelines and their store: run, status, dag, gc, push, pull and
demo."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from edopipe.cli import options as o
from edopipe.cli.base import command_group, console, out
from edopipe.cli.episodes import info
from edopipe.cli.output import (
    print_json,
    show_lines,
    show_results,
    shown,
)

commands = command_group()
"""The commands of this module, added to the application by :mod:`edopipe.cli.app`."""


@commands.command()
def run(
    pipeline: o.PipelineArg,
    store: o.StoreOpt = None,
    force: Annotated[bool, typer.Option(help="Rerun every stage.")] = False,
    until: Annotated[str | None, typer.Option(help="Stop after this stage.")] = None,
    dry_run: Annotated[
        bool, typer.Option(help="Check every parameter and show what would run; write nothing.")
    ] = False,
    ray_address: o.RayAddressOpt = None,
) -> None:
    """Run a declared pipeline, skipping stages whose inputs and parameters are unchanged.

    Example: edopipe run sim-quick --dry-run

    Example: edopipe run pipelines/my-lab.toml --store /data/edopipe

    Example: edopipe run pipelines/my-lab.toml --ray-address ray://head:10001 (for stages with
    executor = "ray")
    """
    o.use_ray_address(ray_address)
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


@commands.command()
def crossval(
    pipeline: o.PipelineArg,
    out_dir: Annotated[
        Path, typer.Option("--out", help="Folder for the pooled table (crossval.md and .csv).")
    ],
    folds: Annotated[int, typer.Option(help="Folds by sample; the test ratio is 1/folds.")] = 5,
    store: o.StoreOpt = None,
    overwrite: Annotated[
        bool, typer.Option(help="Replace a cross-validation already in --out.")
    ] = False,
) -> None:
    """Run a pipeline once per fold of a K-fold split by sample and pool the folds' scores.

    Fold k is the pipeline with folds = K and fold = k in its split stage, under the name
    NAME-foldkofK; the stages before the split run once for all folds. Every sample is tested
    once, so the pooled table scores each model and floor on every sample of the set.

    Example: edopipe crossval real-bandage --folds 5 --out data/crossval/real-bandage
    """
    from edopipe.pipeline.crossval import cross_validate

    report = cross_validate(
        pipeline,
        out_dir,
        folds=folds,
        store=store,
        overwrite=overwrite,
        progress=lambda line: out.print(line),
    )
    out.print(report.table.read_text(encoding="utf-8"), markup=False, highlight=False)
    out.print(f"table: {shown(report.table)}")


@commands.command()
def status(
    pipeline: o.PipelineArg,
    store: o.StoreOpt = None,
    as_json: o.JsonOpt = False,
) -> None:
    """Show each stage as cached, stale or never run, and why (parameter, input or code).

    Compares with the versions the pipeline's last run recorded (STORE/refs/NAME.json).

    Example: edopipe status sim-quick --json
    """
    from edopipe.pipeline.status import status as stage_status

    report = stage_status(pipeline, store=store)
    if as_json:
        print_json(report.to_json())
        return
    show_lines(out, report.lines())


@commands.command()
def dag(
    pipeline: o.PipelineArg,
) -> None:
    """Show the stages of a pipeline and the stages and sources each reads.

    Example: edopipe dag real-bandage
    """
    from edopipe.pipeline.status import dag as stage_graph

    show_lines(out, stage_graph(pipeline).lines())


@commands.command()
def gc(
    target: Annotated[
        str,
        typer.Argument(
            metavar="STORE",
            help="A store folder or URL (s3://bucket/store), or a pipeline (file or built-in "
            "name) whose store to clean.",
            show_default=False,
        ),
    ],
    keep: Annotated[
        list[str], typer.Option(help="Also keep this version: STAGE/VERSION-ID (repeatable).")
    ] = [],  # noqa: B006 - typer needs a literal default
    dry_run: Annotated[bool, typer.Option(help="List what would go, with sizes.")] = False,
) -> None:
    """Remove the versions no pipeline ref and no --keep reaches (their inputs stay).

    On object storage, versions without a manifest (writes that were cut) go too, once they
    are a day old.

    Example: edopipe gc data/store --dry-run

    Example: edopipe gc sim-quick --dry-run

    Example: edopipe gc s3://lab-bucket/edopipe-store --dry-run
    """
    from edopipe.store.urls import is_url

    if is_url(target):
        from edopipe.store.gcurl import gc_url

        show_lines(out, gc_url(target, keep=keep, dry_run=dry_run).lines())
        return
    from edopipe.pipeline.file import store_of
    from edopipe.store.gc import gc as collect

    show_lines(out, collect(store_of(target), keep=keep, dry_run=dry_run).lines())


@commands.command()
def pipelines(
    copy: Annotated[
        Path | None,
        typer.Option(help="Copy the built-in pipelines and their grids into this folder."),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace files already in --copy.")] = False,
) -> None:
    """List the built-in pipelines, or copy them (with their grids) to edit.

    A built-in runs by name from any folder (edopipe run sim-quick), its store and recordings
    under ./data; a copy runs as a file (edopipe run my-pipelines/real-bandage.toml).

    Example: edopipe pipelines --copy my-pipelines
    """
    from edopipe.runtime.builtin import builtin_pipelines, copy_builtins

    if copy is not None:
        for path in copy_builtins(copy, overwrite=overwrite):
            out.print(f"wrote {path}", markup=False, highlight=False)
        return
    for p in builtin_pipelines():
        out.print(f"{p.name}: {p.description}", markup=False, highlight=False)
        out.print(f"  stages: {' -> '.join(p.stages)}", markup=False, highlight=False)


def _transfer_command(
    name: str, source: tuple[str, str], destination: tuple[str, str], doc: str
) -> None:
    """Register ``edopipe push`` or ``pull``: copy from the store folder ``source`` to
    ``destination`` (each a metavar and its help), with the options both commands share."""

    def command(
        src: str,
        dst: str,
        pipeline: o.PipelinesOpt = [],  # noqa: B006 - typer needs a literal default
        keep: o.KeepOpt = [],  # noqa: B006
        dry_run: o.TransferDryRunOpt = False,
        overwrite: o.OverwriteRefsOpt = False,
        as_json: o.JsonOpt = False,
    ) -> None:
        from edopipe.cli.output import show_transfer, transfer_bar
        from edopipe.store import remote

        with transfer_bar(console) as bar:
            options = remote.TransferOptions(tuple(pipeline), tuple(keep), dry_run, overwrite, bar)
            report = getattr(remote, name)(src, dst, options)
        show_transfer(out, report, as_json)

    # The arguments' names and help differ between push and pull; the annotations are real
    # objects here (this module's are strings, read in its globals, where these are not).
    command.__annotations__["src"] = Annotated[
        str, typer.Argument(metavar=source[0], help=source[1], show_default=False)
    ]
    command.__annotations__["dst"] = Annotated[
        str, typer.Argument(metavar=destination[0], help=destination[1], show_default=False)
    ]
    command.__doc__ = doc
    command.__name__ = name
    commands.command(name)(command)


_transfer_command(
    "push",
    ("STORE", "The store folder to copy from (data/store)."),
    ("REMOTE", "The remote: another store folder, or a URL (s3://bucket/store, gs://...)."),
    """Copy the versions the refs reach, and then the refs, to a remote store folder.

    Versions the remote holds complete are not copied again; each copied one is verified
    there before it appears. Exits 3 when a version or ref could not be copied.

    Example: edopipe push data/store ../shared-store --pipeline sim-quick
    """,
)
_transfer_command(
    "pull",
    ("REMOTE", "The remote store to copy from: a folder, or a URL (s3://bucket/store)."),
    ("STORE", "The store folder to copy into (data/store)."),
    """Copy the versions a remote's refs reach, and then the refs, into a store folder.

    Every file is rehashed against its manifest before the version appears in the store: a
    damaged one is named and left out. Exits 3 when a version or ref could not be copied.

    Example: edopipe pull ../shared-store data/store --dry-run
    """,
)


@commands.command()
def stages(ctx: typer.Context) -> None:
    """List the built-in stages and every parameter a pipeline file may give them.

    Each key with its default and what it does; the same text as docs/stages.md.

    Example: edopipe stages
    """
    from edopipe.cli.reference import stage_reference

    root: Any = ctx.find_root().command  # the application's group
    out.print(stage_reference(root.commands), markup=False, highlight=False, soft_wrap=True, end="")


@commands.command()
def demo(
    pipeline: Annotated[
        str,
        typer.Option(help="A built-in pipeline (sim-quick, sim-paper, ...) or a pipeline file."),
    ] = "sim-quick",
    store: Annotated[Path, typer.Option(help="Store folder.")] = Path("data/store"),
) -> None:
    """Run the main job on the embedded default: the sim-quick pipeline, then show its results.

    Simulates the quick grid, extracts graphs, smooths forces, splits, exports, trains every
    model of the paper's tables for 30 epochs (EDO-Net, NC, EDO1, OF, OS, Bandage2Lifting and
    the inverse models), evaluates them, shows `edopipe info` of one simulated episode and
    prints the generalisation table and the figure paths. Works from any directory: the built-in
    pipelines ship with edopipe, and the store is ./data/store unless --store says otherwise.

    Example: edopipe demo --store scratch/store
    """
    from edopipe.pipeline.runner import run as run_pipeline

    report = run_pipeline(pipeline, store=store, progress=lambda line: out.print(line))
    for stage in report.stages:
        if stage.stage in ("simulate", "ingest"):
            episode = next(iter(sorted(stage.out_dir.glob("*.mcap"))), None)
            if episode is not None:
                info(episode)
            break
    show_results(out, report)
