"""The commands that make, check and learn from datasets: split, export, verify, diff, lineage,
train and evaluate."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Annotated, Any

import typer

from edopipe.cli import checks as cli_checks
from edopipe.cli import options as o
from edopipe.cli.base import command_group, out
from edopipe.cli.output import (
    print_json,
    show_lines,
)
from edopipe.core.params import help_line
from edopipe.datasets.exporter import export as _export
from edopipe.errors import (
    EdopipeError,
    ExitCode,
    OutputExistsError,
)
from edopipe.evaluate.params import DEFAULT_PROBE_T, EvaluateParams
from edopipe.train.params import train_default


def export_default(name: str) -> Any:
    """The default of the keyword ``name`` of :func:`edopipe.datasets.export`, where it is
    declared."""
    return inspect.signature(_export).parameters[name].default


commands = command_group()
"""The commands of this module, added to the application by :mod:`edopipe.cli.app`."""


@commands.command("split")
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
    folds: Annotated[
        int | None,
        typer.Option(help="Cross-validation: cut the samples into this many folds by sample."),
    ] = None,
    fold: Annotated[
        int, typer.Option(help="Cross-validation: the fold (0-based) that is the test split.")
    ] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing split file.")] = False,
) -> None:
    """Split samples (never datapoints) into train/val/test by sample id.

    Example: edopipe split data/forces --out data/split.json --ratios 80/10/10 --seed 0

    Example, fold 2 of a 5-fold cross-validation (the test ratio is then 1/5):
    edopipe split data/forces --out data/split.json --ratios 70/10/20 --folds 5 --fold 2
    """
    from edopipe.cli.output import show_split
    from edopipe.datasets import split
    from edopipe.io.inputs import episode_inputs

    ranges = o.holdout_ranges(holdout)
    result = split(
        episode_inputs(inputs),
        out_file,
        ratios=cli_checks.ratios(ratios),
        seed=seed,
        stratify=stratify,
        holdout=ranges or None,
        folds=folds,
        fold=fold,
        overwrite=overwrite,
    )
    show_split(out, result)


@commands.command("export")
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
    sensors: Annotated[
        str, typer.Option(help="The force/torque sensors to export, comma-separated.")
    ] = ",".join(export_default("sensors")),
    interaction_envs: Annotated[
        str, typer.Option(help="The interaction environments to export, comma-separated.")
    ] = ",".join(export_default("interaction_envs")),
    param_names: Annotated[
        str | None,
        typer.Option(help="Physical parameters the card names, comma-separated; default: all."),
    ] = None,
    shard_rows: Annotated[int, typer.Option(help="Rows per Arrow shard.")] = export_default(
        "shard_rows"
    ),
    check_hashes: Annotated[
        bool, typer.Option(help="Check every episode's recorded hashes before reading it.")
    ] = export_default("check_hashes"),
    delta_scale: Annotated[
        str,
        typer.Option(
            help="How the state change is scaled for training and scoring: isotropic (one "
            "scale for x, y and z) or per-axis."
        ),
    ] = export_default("delta_scale"),
    overwrite: Annotated[bool, typer.Option(help="Replace an existing export.")] = False,
) -> None:
    """Write Arrow IPC shards and the dataset card (dataset.json) for training.

    Example: edopipe export data/forces --split data/split.json --out data/dataset
    """
    from edopipe.cli.output import show_export
    from edopipe.datasets import export
    from edopipe.io.inputs import episode_inputs

    result = export(
        episode_inputs(inputs),
        split_file,
        out_dir,
        rows=rows,
        cols=cols,
        explore_length=explore_length,
        datapoints=datapoints,
        action_tolerance_ms=action_tolerance_ms,
        sensors=cli_checks.names(sensors),
        interaction_envs=cli_checks.names(interaction_envs),
        param_names=None if param_names is None else cli_checks.names(param_names),
        shard_rows=shard_rows,
        check_hashes=check_hashes,
        delta_scale=delta_scale,
        overwrite=overwrite,
    )
    show_export(out, result)


@commands.command()
def verify(
    path: Annotated[
        str,
        typer.Argument(
            help="A dataset, store entry, split file or run; or a store URL (s3://bucket/store, "
            "or one version of it, s3://bucket/store/STAGE/VERSION-ID).",
            show_default=False,
        ),
    ],
    as_json: o.JsonOpt = False,
) -> None:
    """Rehash everything and name any file or byte that changed; exits 1 when one did.

    A store URL is checked where it lies, object by object: every file of every version
    against its manifest, and every ref against the versions the store holds.

    Example: edopipe verify data/dataset

    Example: edopipe verify s3://lab-bucket/edopipe-store
    """
    from edopipe.cli.output import verify_json
    from edopipe.store.urls import is_url

    if is_url(path):
        from edopipe.store.verify import verify_store

        problems = verify_store(path)
    else:
        from edopipe.datasets import verify as check

        problems = check(Path(path))
    if as_json:
        print_json(verify_json(path, problems))
    else:
        show_lines(out, problems)
    if problems:
        raise EdopipeError(f"{path} does not verify: {len(problems)} problem(s).")
    if not as_json:
        out.print(f"{path}: every file matches its recorded hash.")


@commands.command()
def diff(
    a: Annotated[
        str,
        typer.Argument(
            help="First dataset version (export or split file; or a version of a store URL, "
            "s3://bucket/store/export/VERSION-ID).",
            show_default=False,
        ),
    ],
    b: Annotated[str, typer.Argument(help="Second dataset version.", show_default=False)],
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


@commands.command()
def lineage(
    path: Annotated[
        str,
        typer.Argument(
            help="A dataset, store entry, episode or run; or a version of a store URL "
            "(s3://bucket/store/STAGE/VERSION-ID).",
            show_default=False,
        ),
    ],
    as_json: o.JsonOpt = False,
) -> None:
    """Show the chain of inputs and stages that produced a dataset or a model.

    Example: edopipe lineage data/store/train/0123456789abcdef

    Example: edopipe lineage s3://lab-bucket/edopipe-store/export/0123456789abcdef
    """
    from edopipe.datasets import lineage as trace
    from edopipe.store.urls import is_url

    local = None if is_url(path) else Path(path)
    is_run = (
        local is not None
        and (local / "run.json").is_file()
        and not (local / "manifest.json").is_file()
    )
    if local is not None and is_run:
        from edopipe.train.lineage import run_lineage

        chain = run_lineage(local)
    else:
        chain = trace(local if local is not None else path)
    if as_json:
        from edopipe.cli.output import lineage_json

        print_json(lineage_json(chain))
        return
    show_lines(out, chain.lines())


commands.command("log", help="Alias of lineage.\n\nExample: edopipe log data/dataset")(lineage)


@commands.command("train")
def train_cmd(
    dataset: Annotated[Path, typer.Argument(help="An export folder (with dataset.json).")],
    out_dir: Annotated[Path, typer.Option("--out", help="The run folder.")],
    variant: Annotated[
        str, typer.Option(help="EDO-Net (or EDO), NC, EDO1, OF, OS; inverse: OI too.")
    ] = "EDO",
    env: o.TrainEnvOpt = "bandage",
    t: o.TOpt = train_default("T"),
    explore_sampling: o.ExploreSamplingOpt = train_default("explore_sampling"),
    t_sampling: o.TSamplingOpt = train_default("T_sampling"),
    t_max: o.TMaxOpt = train_default("T_max"),
    explore_scale: o.ExploreScaleOpt = train_default("explore_scale"),
    explore_forces: o.ExploreForcesOpt = train_default("explore_forces"),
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

    from edopipe.train.loop import train
    from edopipe.train.params import hyperparameters
    from edopipe.train.runs import LAST_CHECKPOINT, RUN_CARD_NAME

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
        device=device,
        resume=resume,
        init_from=init_from,
        freeze_adaptation=freeze_adaptation,
        **hyperparameters(locals()),  # one option per field of TrainParams
    )
    out.print(
        f"{r.run_dir}: best epoch {r.best_epoch} ({r.selection_split} loss {r.best_loss:.4g}), "
        f"dataset {r.dataset_version}"
    )


@commands.command("evaluate")
def evaluate_cmd(
    runs: Annotated[list[Path], typer.Argument(help="Training run folders.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the report.")],
    split: Annotated[str, typer.Option(help=help_line(EvaluateParams, "split"))] = (
        EvaluateParams.split
    ),
    probe_epochs: Annotated[
        int, typer.Option(help=help_line(EvaluateParams, "probe_epochs"))
    ] = EvaluateParams.probe_epochs,
    seed: Annotated[int, typer.Option(help=help_line(EvaluateParams, "seed"))] = (
        EvaluateParams.seed
    ),
    probe_t: Annotated[
        str,
        typer.Option("--probe-T", help=help_line(EvaluateParams, "probe_T") + " Comma-separated."),
    ] = ",".join(map(str, DEFAULT_PROBE_T)),
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    threads: Annotated[int, typer.Option(help="CPU threads for torch.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace a report already in --out.")] = False,
) -> None:
    """Reproduce the paper's evaluations on unseen test samples: tables and PNG figures.

    Example: edopipe evaluate runs/edo-bandage runs/nc-bandage --out reports/quick
    """
    import torch

    from edopipe.cli.checks import refuse_existing
    from edopipe.evaluate.run import evaluate

    refuse_existing(out_dir, overwrite, "a report")
    torch.set_num_threads(threads)
    report = evaluate(
        runs,
        out_dir,
        split=split,
        probe_epochs=probe_epochs,
        seed=seed,
        probe_T=cli_checks.integers(probe_t, "--probe-T"),
        device=device,
    )
    out.print(report.generalisation, markup=False, highlight=False)
    for name, path in sorted(report.figures.items()):
        out.print(f"figure {name}: {path}")
    out.print(f"report: {report.report}")
