"""`edopipe evaluate RUN... --out REPORT_DIR`: the paper's experiments on unseen test samples.

Every given run (a folder written by :func:`edopipe.train.train`) is evaluated on the ``test``
split of the export it was trained on (found through its run card, or among ``dataset_dirs``),
and sorted by its card into the experiments of Section VI:

1. **Generalisation** (Table II): forward runs trained directly on their environment.
   Test MSE of the predicted state, in normalised units: the MSE of the normalised
   displacement δĜ against δG (the state error Ĝ_t - G_t divided by the train std of δG), per
   test sample (mean over its datapoints, nodes and axes), then mean ± std (population std)
   across the test samples, per environment.
2. **Decoding physical properties** (the regression figure): for every forward EDO, EDO1 or OS
   run, f_φ is frozen and an MLP (3 hidden layers of 64, ReLU) is trained, full batch with Adam,
   from z to the normalised ground-truth parameters of the train samples; MSE against T on the
   train (seen) and test (unseen) samples. T observations are taken as in training (evenly
   spaced, ending at the last recorded one); EDO1 only at T = 1. Only the samples that have
   every physical property are probed (the table gives how many); without any, it is skipped.
3. **Bandage2Lifting** (Table I a): forward runs started from another environment's run
   (``init_from``), against the runs trained directly on the target environment: NC, OF and
   EDO as EDO(L)-Net.
4. **Inverse dynamics** (Table I b): runs with ``inverse=True``; MSE of the normalised action.
5. **Qualitative figure**: for two test cloths with the most different parameters, the initial,
   true and predicted graphs (at the largest action) of EDO-Net and NC side by side.

Models that need physical properties (OF, OI, a forward OS, see :mod:`edopipe.train.groundtruth`)
are scored on the test cloths that have them all; their cells then say ``(n = k of N)``.

**Reference floors.** Every δG table (generalisation, Bandage2Lifting) and the inverse table
also carry rows ``floor: ...``: predictors that learn nothing (:mod:`edopipe.evaluate.floors`: the
per-level mean of the training δG, the nearest training cloth by G0 and by true parameters; for
inverse models the train mean action and the nearest cloths' actions), computed from the train
split of the export the column's runs were trained on and scored exactly like the models: the
same split, environment, normalised tensors (:meth:`~edopipe.evaluate.scoring.Data.split` and
:func:`edopipe.train.prepare_data`) and per-cloth averaging
(:func:`~edopipe.evaluate.scoring.cloth_mse`). They tell whether an environment can be solved
without the exploratory action.

**Seeds.** Runs that differ only by their seed (the same config otherwise, role and dataset)
are one table row: the mean over the seeds, ± the std across test cloths of the seed-averaged
per-cloth MSE, then ``(k seeds: ± s)``, the std across seeds of the runs' MSEs (population
stds). A row of one run looks as it always did.

The package: :mod:`~edopipe.evaluate.scoring` (runs, their data, every MSE and the floors),
:mod:`~edopipe.evaluate.tables` (rows, seeds, Markdown and CSV), :mod:`~edopipe.evaluate.probe`
and :mod:`~edopipe.evaluate.qualitative`; here :func:`evaluate` calls one function per table or
figure.

Outputs in ``out_dir``: ``<table>.md`` and ``<table>.csv`` per table, ``results.csv`` (every
number), ``per_cloth.csv`` (every row of ``results.csv`` once per cloth it scored: its
``sample_id`` and ``mse``, in the units of ``results.csv``'s ``mean``, so that a mean can be read
apart or two rows compared on the cloths both scored; ``per_cloth.png`` draws them for the
generalisation table), PNG figures and ``report.md`` linking them all. The CSVs hold one row per run
(``kind`` model, its ``seed``), one per group of seeds (``kind`` model, ``seed`` empty,
``seeds`` k, ``seed_std``, ``run`` the runs joined by ``;``) and one per floor (``kind``
reference, ``variant`` the floor's key, ``run`` empty).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from edopipe.datasets.shards import model_param_names
from edopipe.errors import UsageError
from edopipe.evaluate.params import DEFAULT_PROBE_T, EvaluateParams
from edopipe.evaluate.probe import probe_run
from edopipe.evaluate.qualitative import qualitative
from edopipe.evaluate.report import (
    Line,
    ProbeRow,
    csv_bytes,
    markdown_table,
    plot_bars,
    plot_lines,
    write_probe,
    write_text,
)
from edopipe.evaluate.scoring import Data, Run, find_dataset, run_role, score, spread
from edopipe.evaluate.tables import (
    CSV_HEADER,
    FLOORS_PURPOSE,
    FORWARD_ORDER,
    FORWARD_SCALE,
    INVERSE_ORDER,
    PER_CLOTH_HEADER,
    ResultRow,
    Scored,
    Tables,
    b2l_key,
    b2l_row,
    column_name,
    csv_rows,
    ordered,
    per_cloth_rows,
    seed_lines,
)
from edopipe.runtime.bars import bar
from edopipe.train.config import display_name, resolve_device
from edopipe.train.groundtruth import not_probed, used_in_run
from edopipe.train.runs import load_run

Advance = Callable[[str], None]  # called after each step of the evaluation, with its name


@dataclass(frozen=True)
class EvaluateReport:
    """What :func:`evaluate` wrote: table and figure paths, and every number."""

    out_dir: Path
    report: Path
    tables: Mapping[str, Path]  # name -> Markdown
    csv: Mapping[str, Path]  # name -> CSV
    figures: Mapping[str, Path]  # name -> PNG
    generalisation: str  # the Markdown generalisation table (Table II), for printing
    rows: tuple[ResultRow, ...]  # one per run and table it is in
    probe: tuple[ProbeRow, ...]
    skipped: Mapping[str, str] = field(default_factory=dict)  # section -> why it is empty
    seed_groups: tuple[ResultRow, ...] = ()  # one per group of runs that differ by seed only
    references: tuple[ResultRow, ...] = ()  # the floors, per table and column

    def paths(self) -> list[Path]:
        """Every written file."""
        return [self.report, *self.tables.values(), *self.csv.values(), *self.figures.values()]

    def results(self) -> tuple[ResultRow, ...]:
        """Every row of ``results.csv`` (which orders them per table): runs, groups, floors."""
        return (*self.rows, *self.seed_groups, *self.references)


def score_runs(runs: Sequence[Run], data: Data, split: str, advance: Advance) -> list[Scored]:
    """Every run's test MSE per cloth, and its table row."""
    scored: list[Scored] = []
    for run in runs:
        scores = score(run, data, split)
        mean, std = spread(scores.per)
        cfg = run.cfg
        row = ResultRow(
            table="inverse" if run.role == "inverse" else "generalisation",
            label=display_name(cfg.variant),
            variant=cfg.variant.value,
            env=run.env,
            dataset_version=run.loaded.dataset_version,
            run=run.loaded.name,
            T=cfg.T,
            split=split,
            samples=int(scores.per.numel()),
            mean=mean,
            std=std,
            selection=str(run.loaded.card["selection"]["split"]),
            samples_of=scores.samples_of,
            seed=cfg.seed,
            per_cloth=scores.pairs(),
        )
        scored.append(Scored(run, row))
        advance(f"scored {run.loaded.name}")
    return scored


def generalisation_table(t: Tables, scored: Sequence[Scored]) -> str:
    """Table II and ``generalisation.png``; the table's Markdown ("" without a direct run)."""
    split = t.split
    gen = ordered(seed_lines([e for e in scored if e.run.role == "generalisation"]), FORWARD_ORDER)
    if not gen:
        t.skipped["generalisation"] = "no forward run trained directly on its environment"
        return ""
    md, shown, floors = t.emit(
        "generalisation",
        f"Generalisation to unseen cloths (Table II): {split} MSE of the predicted state, "
        "normalised units, mean ± std across samples",
        gen,
        FORWARD_SCALE,
        " (×10⁻³)",
    )
    multi = len({r.dataset_version for r in shown}) > 1

    def panel(r: ResultRow) -> str:
        return column_name((r.env, r.dataset_version), multi, t.names)

    seeds = any(r.seeds > 1 for r in shown)
    caption = (
        f"bars: mean over the {split} cloths; error bars: ± std across the {split} cloths "
        "(population std"
        + (", of the seed-averaged MSE for rows of several seeds" if seeds else "")
        + ")"
        + ("; lines: reference floors" if floors else "")
    )
    panels = list(dict.fromkeys(panel(r) for r in shown))
    t.figures["generalisation"] = plot_bars(
        {p: [(r.label, r.mean, r.std) for r in shown if panel(r) == p] for p in panels},
        t.out_dir / "generalisation.png",
        ylabel=f"{split} MSE of δG (normalised units)",
        title="Generalisation to unseen cloths",
        caption=caption,
        references={p: [(r.label, r.mean) for r in floors if panel(r) == p] for p in panels},
    )
    t.figures["per_cloth"] = per_cloth_figure(
        {p: [r for r in (*shown, *floors) if panel(r) == p] for p in panels},
        t.out_dir / "per_cloth.png",
        split,
    )
    return md


def per_cloth_figure(panels: Mapping[str, Sequence[ResultRow]], path: Path, split: str) -> Path:
    """``per_cloth.png``: every model's and floor's MSE on each cloth of the split, one panel per
    table column, the cloths in split order; so that one cloth that carries a mean shows."""
    cloths = {
        p: list(dict.fromkeys(c for r in rows for c in r.cloths)) for p, rows in panels.items()
    }
    lines: dict[str, list[Line]] = {}
    for p, rows in panels.items():
        where = {c: i for i, c in enumerate(cloths[p])}
        for k, r in enumerate(rows):
            x = [float(where[c]) for c in r.cloths]
            y = [m for _, m in r.per_cloth]
            lines.setdefault(p, []).append(Line(x, y, r.label, r.kind == "reference", k))
    return plot_lines(
        lines,
        path,
        xlabel=f"{split} cloth (sample id)",
        ylabel=f"{split} MSE of δG (normalised units)",
        title=f"Each {split} cloth's error (models solid, floors dashed)",
        xticks=cloths,
        legend_below=True,
    )


def probe_figure(
    t: Tables,
    runs: Sequence[Run],
    T_values: Sequence[int],
    epochs: int,
    seed: int,
) -> list[ProbeRow]:
    """The probe table and ``probe_mse_vs_T.png`` for every forward run with an f_φ."""
    data, split = t.data, t.split
    probe_runs = [r for r in runs if r.role == "generalisation" and r.cfg.variant.uses_observations]
    why_not = {
        r.loaded.name: not_probed(
            data.card(r.dataset_dir),
            {n: data.split(r.dataset_dir, n, r.cfg.env).params for n in ("train", split)},
        )
        for r in probe_runs
    }
    rows: list[ProbeRow] = []
    for pr in probe_runs:
        if why_not[pr.loaded.name] is None:
            Ts = sorted(set(T_values) | {pr.cfg.T})
            rows.extend(probe_run(pr, data, split, Ts, epochs, seed))
    if rows:
        section, t.tables["probe"], t.csvs["probe"], t.figures["probe"] = write_probe(
            rows, t.out_dir
        )
        t.sections.append(section)
    elif not probe_runs:
        t.skipped["probe"] = "no forward EDO, EDO1 or OS run"
    else:
        t.skipped["probe"] = "; ".join(sorted({str(v) for v in why_not.values()}))
    left_out = {k: v for k, v in why_not.items() if v is not None}
    if left_out and rows:
        t.skipped["probe (some runs)"] = "; ".join(f"{k}: {v}" for k, v in left_out.items())
    return rows


def bandage2lifting_table(t: Tables, scored: Sequence[Scored]) -> None:
    """Table I a: transferred runs against the runs trained on the target environment."""
    transfer = [e.run for e in scored if e.run.role == "transfer"]
    if not transfer:
        t.skipped["bandage2lifting"] = (
            "no run trained with init_from on another environment (train(..., init_from=RUN, "
            "freeze_adaptation=True, env='lift'))"
        )
        return
    targets = {(run.env, run.loaded.dataset_version) for run in transfer}
    b2l = [
        Scored(e.run, b2l_row(e.run, e.row))
        for e in scored
        if e.run.role != "inverse" and (e.run.env, e.row.dataset_version) in targets
    ]
    t.emit(
        "bandage2lifting",
        "Bandage2Lifting (Table I a): f_φ pretrained on another environment and frozen, "
        f"g fine-tuned; {t.split} MSE of δG, normalised units (X(L): trained on the target "
        "environment directly)",
        sorted(seed_lines(b2l), key=lambda line: b2l_key(line.shown)),
        FORWARD_SCALE,
        " (×10⁻³)",
    )


def inverse_table(t: Tables, scored: Sequence[Scored]) -> None:
    """Table I b: the inverse models' MSE of the normalised action."""
    inv = ordered(seed_lines([e for e in scored if e.run.role == "inverse"]), INVERSE_ORDER)
    if not inv:
        t.skipped["inverse"] = "no run trained with inverse=True"
        return
    t.emit(
        "inverse",
        f"Inverse dynamics (Table I b): {t.split} MSE of the normalised action",
        inv,
        1.0,
        "",
        inverse=True,
    )


def qualitative_figures(t: Tables, runs: Sequence[Run]) -> None:
    """One ``qualitative_<env>.png`` per environment (and export) with EDO-Net or NC runs."""
    gen_runs = [r for r in runs if r.role == "generalisation"]
    multi = len({r.loaded.dataset_version for r in gen_runs}) > 1
    for env, version in sorted({(r.env, r.loaded.dataset_version) for r in gen_runs}):
        env_runs = [r for r in gen_runs if r.env == env and r.loaded.dataset_version == version]
        key = f"qualitative_{env}" + (f"_{version}" if multi else "")
        pn = list(model_param_names(t.data.card(env_runs[0].dataset_dir)))
        path = qualitative(env_runs, t.data, t.split, t.out_dir / f"{key}.png", pn)
        if path is not None:
            t.figures[key] = path
    if not any(k.startswith("qualitative") for k in t.figures):
        t.skipped["qualitative"] = "no EDO-Net or NC forward run"


def write_index(t: Tables, runs: Sequence[Run]) -> Path:
    """``results.csv`` (every number), ``per_cloth.csv`` (every cloth of every row) and
    ``report.md``, which links every table and figure."""
    t.csvs["results"] = write_text(
        t.out_dir / "results.csv", csv_bytes(CSV_HEADER, csv_rows(t.results))
    )
    t.csvs["per_cloth"] = write_text(
        t.out_dir / "per_cloth.csv", csv_bytes(PER_CLOTH_HEADER, per_cloth_rows(t.results))
    )
    headers = ["run", "model", "env", "T", "seed", "role", "dataset", "best epoch", "selection"]
    runs_md = markdown_table(
        [*headers, "cloths"],
        [
            [
                r.loaded.name,
                display_name(r.cfg.variant) + (" (inverse)" if r.cfg.inverse else ""),
                r.env,
                str(r.cfg.T),
                str(r.cfg.seed),
                r.role,
                r.loaded.dataset_version,
                str(r.loaded.card["metrics"]["best_epoch"]),
                str(r.loaded.card["selection"]["split"]),
                used_in_run(r.loaded.card),
            ]
            for r in runs
        ],
    )
    fig_md = "\n".join(f"![{k}]({p.name})" for k, p in t.figures.items())
    skip_md = "\n".join(f"- {k}: {v}" for k, v in t.skipped.items())
    text = "# EDO-Net evaluation\n\n## Runs\n\n" + runs_md + "\n"
    if t.references:
        text += FLOORS_PURPOSE + "\n\n"
    text += "\n".join(t.sections)
    if fig_md:
        text += "\n## Figures\n\n" + fig_md + "\n"
    if skip_md:
        text += "\n## Not evaluated\n\n" + skip_md + "\n"
    return write_text(t.out_dir / "report.md", text)


@contextlib.contextmanager
def _progress(enabled: bool, total: int) -> Iterator[Advance]:
    """A rich bar on stderr advanced after each step (each run scored, each table or figure)."""
    if not enabled:
        yield lambda what: None
        return
    from rich.markup import escape

    steps = bar("evaluate", eta=False)
    task = steps.add_task("", total=total)
    with steps:
        yield lambda what: steps.update(task, advance=1, description=escape(what))


def evaluate(
    runs: Sequence[Path],
    out_dir: Path,
    *,
    probe_epochs: int = EvaluateParams.probe_epochs,
    seed: int = EvaluateParams.seed,
    split: str = EvaluateParams.split,
    probe_T: Sequence[int] = DEFAULT_PROBE_T,
    dataset_dirs: Sequence[Path] = (),
    device: str | torch.device = "auto",
    not_trained: Sequence[Mapping[str, Any]] = (),
    progress: bool = False,
) -> EvaluateReport:
    """Evaluate finished runs on unseen samples; write Markdown/CSV tables and PNG figures.

    ``not_trained`` lists runs a pipeline's train stage skipped (``name``, ``label`` and
    ``reason``, see :func:`edopipe.train.groundtruth.write_not_trained`); the report names them.
    ``progress`` draws a bar on stderr: one step per run scored, per table and per figure.
    """
    if not runs:
        raise UsageError("Give at least one training run folder to evaluate.")
    try:
        params = EvaluateParams(split, probe_epochs, seed, tuple(probe_T))
    except ValueError as err:
        raise UsageError(f"The evaluation's {err}") from err
    out_dir = Path(out_dir)
    dev = resolve_device(device)
    data = Data(dev)
    loaded_runs: list[Run] = []
    for r in runs:
        lr = load_run(Path(r), device=dev)
        ds = find_dataset(Path(r), lr.card, dataset_dirs)
        loaded_runs.append(Run(lr, ds, run_role(lr)))
        data.split(ds, split, lr.config.env)  # a missing split is refused before any work
    out_dir.mkdir(parents=True, exist_ok=True)
    names = {
        r.loaded.dataset_version: str(r.loaded.card["dataset"].get("name") or "")
        or r.loaded.dataset_version
        for r in loaded_runs
    }
    t = Tables(
        out_dir=out_dir,
        split=split,
        data=data,
        names=names,
        sources={  # each table column, (env, version) -> (export, the env to load from it)
            (r.env, r.loaded.dataset_version): (r.dataset_dir, r.cfg.env) for r in loaded_runs
        },
        skipped={
            f"run {r.get('name')} ({r.get('label')})": str(r.get("reason")) for r in not_trained
        },
    )
    T_values = list(params.probe_T)
    with _progress(progress, len(loaded_runs) + 6) as advance:
        scored = score_runs(loaded_runs, data, split, advance)
        generalisation_md = generalisation_table(t, scored)
        advance("generalisation")
        probe_rows = probe_figure(t, loaded_runs, T_values, probe_epochs, seed)
        advance("probe")
        bandage2lifting_table(t, scored)
        advance("bandage2lifting")
        inverse_table(t, scored)
        advance("inverse")
        qualitative_figures(t, loaded_runs)
        advance("qualitative")
        report = write_index(t, loaded_runs)
        advance("report")
    return EvaluateReport(
        out_dir=out_dir,
        report=report,
        tables=t.tables,
        csv=t.csvs,
        figures=t.figures,
        generalisation=generalisation_md,
        rows=tuple(t.rows),
        probe=tuple(probe_rows),
        skipped=t.skipped,
        seed_groups=tuple(t.seed_groups),
        references=tuple(t.references),
    )
