"""Tables (Markdown, CSV) and figures (PNG, matplotlib's Agg canvas) of `edopipe evaluate`.

Figures are drawn on :class:`matplotlib.figure.Figure` with an Agg canvas, never through pyplot,
so no global backend or figure state is touched. Every file is written atomically; nothing
written depends on the clock.
"""

from __future__ import annotations

import csv
import io
import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edopipe.io.atomic import write_bytes_atomic

PNG_METADATA = {"Software": "edopipe"}
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")


def mean_std(mean: float, std: float, scale: float = 1.0, digits: int = 3) -> str:
    """'m ± s' of ``mean`` and ``std`` multiplied by ``scale``."""
    if not math.isfinite(mean):
        return "-"
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


def seed_spread(seeds: int, seed_std: float, scale: float = 1.0, digits: int = 3) -> str:
    """' (3 seeds: ± s)': the std across seeds of a row of several runs, multiplied by ``scale``."""
    return f" ({seeds} seeds: ± {seed_std * scale:.{digits}f})"


def _numeric(cell: str) -> bool:
    head = cell.split(" ± ")[0].strip()
    try:
        float(head)
    except ValueError:
        return head == "-"
    return True


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table; columns of numbers right-aligned, text left-aligned."""
    widths = [len(h) for h in headers]
    for r in rows:
        widths = [max(w, len(c)) for w, c in zip(widths, r, strict=True)]
    right = [bool(rows) and all(_numeric(r[i]) for r in rows) for i in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        out = [
            c.rjust(w) if a else c.ljust(w) for c, w, a in zip(cells, widths, right, strict=True)
        ]
        return "| " + " | ".join(out) + " |"

    rule = "|".join(
        ("-" * (w + 1) + ":") if a else "-" * (w + 2) for w, a in zip(widths, right, strict=True)
    )
    return "\n".join([line(headers), "|" + rule + "|", *(line(r) for r in rows)]) + "\n"


def csv_bytes(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> bytes:
    """CSV text (``\\n`` line ends) of a header and rows; floats written with repr precision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else repr(v) if isinstance(v, float) else v for v in r])
    return buf.getvalue().encode()


def write_text(path: Path, text: str | bytes) -> Path:
    """Write a text file atomically, replacing an earlier one."""
    data = text.encode() if isinstance(text, str) else text
    write_bytes_atomic(Path(path), data, overwrite=True)
    return Path(path)


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Any, path: Path) -> Path:
    """Render ``fig`` to PNG bytes and write them atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata=PNG_METADATA)
    return write_text(path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# Figures


@dataclass(frozen=True)
class Line:
    """One line of a line plot: x values, y values, a label, and a style."""

    x: Sequence[float]
    y: Sequence[float]
    label: str
    dashed: bool = False
    colour: int = 0


def plot_lines(
    panels: Mapping[str, Sequence[Line]],
    path: Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    styles: tuple[str, str] | None = None,
    xticks: Mapping[str, Sequence[str]] | None = None,
    legend_below: bool = False,
) -> Path:
    """One subplot per panel (e.g. per environment) of lines; log-scaled y when it spans >20x.

    With ``styles`` (what a solid line means, what a dashed one means), the legend names each
    colour once and adds two grey entries for the line styles, so that a reader can tell the two
    kinds of line apart; otherwise every line has its own entry. ``xticks`` names, per panel,
    the points x = 0, 1, ... (e.g. the cloths), the names written under the axis.
    ``legend_below``: one legend for every panel, under them, clear of the lines (for many).
    """
    from matplotlib.lines import Line2D

    n = max(len(panels), 1)
    title = textwrap.fill(title, int(10 * 4.6 * n))  # a long title wraps to the figure's width
    labels_all = list(dict.fromkeys(ln.label for lines in panels.values() for ln in lines))
    columns = min(4, 2 * n)  # two legend entries fit side by side under each panel
    legend_rows = math.ceil(len(labels_all) / columns) if legend_below else 0
    height = 3.6 + (0.3 if styles else 0.0) + 0.2 * title.count("\n") + 0.22 * legend_rows
    fig = _figure(4.6 * n, height)
    below: dict[str, Any] = {}  # label -> its line, for the legend under the panels
    for k, (name, lines) in enumerate(panels.items()):
        ax = fig.add_subplot(1, n, k + 1)
        ys = [v for ln in lines for v in ln.y if math.isfinite(v) and v > 0]
        named: set[str] = set()
        for ln in lines:
            label = ln.label
            if styles is not None:  # one entry per colour: the first line of that label
                label = "_nolegend_" if ln.label in named else ln.label
                named.add(ln.label)
            (drawn,) = ax.plot(
                ln.x,
                ln.y,
                linestyle="--" if ln.dashed else "-",
                marker="o",
                markersize=4,
                color=_COLOURS[ln.colour % len(_COLOURS)],
                label=label,
            )
            below.setdefault(ln.label, drawn)
        if ys and max(ys) / min(ys) > 20:
            ax.set_yscale("log")
        names = (xticks or {}).get(name)
        if names:
            upright = sum(len(n) for n in names) > 48  # too long to stand side by side
            ax.set_xticks(range(len(names)), names, rotation=90 if upright else 0, fontsize=7)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(name)
        ax.grid(True, alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if styles is not None:
            handles.append(Line2D([], [], color="0.35", linestyle="-", linewidth=1.5))
            handles.append(Line2D([], [], color="0.35", linestyle="--", linewidth=1.5))
            labels.extend(styles)
        if not legend_below:
            ax.legend(handles, labels, fontsize=7)
    fig.suptitle(title)
    if legend_below:
        fig.legend(
            [below[k] for k in labels_all], labels_all, loc="lower center", ncol=columns, fontsize=7
        )
        fig.tight_layout(rect=(0, (0.22 * legend_rows + 0.1) / height, 1, 1))
    else:
        fig.tight_layout()
    return save_png(fig, path)


def plot_bars(
    panels: Mapping[str, Sequence[tuple[str, float, float]]],
    path: Path,
    *,
    ylabel: str,
    title: str,
    references: Mapping[str, Sequence[tuple[str, float]]] | None = None,
    caption: str = "",
) -> Path:
    """One subplot per panel of (label, mean, std) bars with error bars, log-scaled y.

    ``references`` adds, per panel, (label, value) dashed horizontal lines with a legend;
    ``caption`` is a smaller line under the title (say there what the bars and error bars are).
    """
    n = max(len(panels), 1)
    refs = references or {}
    extra = max((len(v) for v in refs.values()), default=0)
    width = max(5.0, 0.9 * max((len(v) for v in panels.values()), default=1) + 1.5) * n
    lines_of_caption = len(textwrap.wrap(caption, int(12 * width)))
    height = 3.6 + (0.2 * extra + 0.2 if extra else 0.0) + 0.2 * lines_of_caption
    fig = _figure(width, height)
    for k, (name, bars) in enumerate(panels.items()):
        ax = fig.add_subplot(1, n, k + 1)
        x = np.arange(len(bars))
        means = np.array([b[1] for b in bars])
        stds = np.array([b[2] for b in bars])
        ax.bar(x, means, yerr=stds, capsize=3, color=[_COLOURS[i % 7] for i in range(len(bars))])
        ax.set_xticks(x, [b[0] for b in bars], rotation=20, fontsize=8)
        lines = [(label, v) for label, v in refs.get(name, ()) if math.isfinite(v)]
        for j, (label, value) in enumerate(lines):
            ax.axhline(
                value,
                linestyle=("--", ":", "-.", (0, (1, 3)))[j % 4],  # four floors, four styles
                linewidth=1.2,
                color=("0.2", "0.45", "0.65", "tab:brown")[j % 4],
                label=label,
            )
        if lines:  # below the axes, clear of the bars
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), frameon=False)
        shown = np.concatenate([means, np.array([v for _, v in lines])])
        if len(shown) and np.all(shown > 0):
            ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.set_title(name)
        ax.grid(True, axis="y", alpha=0.3)
    if caption:
        fig.suptitle(f"{title}\n{textwrap.fill(caption, int(12 * width))}", fontsize=10)
    else:
        fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


@dataclass(frozen=True)
class GraphPanel:
    """One drawn cloth graph: (V, 3) positions on a rows x cols grid, with a title."""

    title: str
    positions: NDArray[np.floating[Any]]
    rows: int
    cols: int
    reference: NDArray[np.floating[Any]] | None = None  # drawn over it, dashed (the truth)


def _draw_grid(ax: Any, pos: NDArray[np.floating[Any]], rows: int, cols: int, **kw: Any) -> None:
    g = pos.reshape(rows, cols, 3)
    for r in range(rows):
        ax.plot(g[r, :, 0], g[r, :, 1], g[r, :, 2], **kw)
    for c in range(cols):
        ax.plot(g[:, c, 0], g[:, c, 1], g[:, c, 2], **kw)


def plot_graphs(
    rows_of_panels: Sequence[tuple[str, Sequence[GraphPanel]]],
    path: Path,
    *,
    title: str,
    unit: str = "m",
) -> Path:
    """A grid of 3D wireframe cloth graphs: one figure row per case, panels side by side.

    Every axis is labelled with its unit and carries three ticks, so that no tick labels
    overlap; a panel's ``reference`` (the truth) is drawn over it as a black dashed wireframe,
    named in the panel's legend.
    """
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3d projection)
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    nrows = max(len(rows_of_panels), 1)
    ncols = max((len(p) for _, p in rows_of_panels), default=1)
    fig = _figure(3.6 * ncols, 3.5 * nrows + 0.5)
    for i, (row_title, panels) in enumerate(rows_of_panels):
        # Each axis spans its own range (shared along the row), so that small deformations of
        # a flat cloth stay visible: the axes are not to scale.
        pts = np.concatenate([p.positions.reshape(-1, 3) for p in panels])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-6) * 1.08
        for j, p in enumerate(panels):
            ax = fig.add_subplot(nrows, ncols, i * ncols + j + 1, projection="3d")
            colour = _COLOURS[j % len(_COLOURS)]
            _draw_grid(ax, p.positions, p.rows, p.cols, color=colour, linewidth=1.0)
            ax.scatter(*p.positions.reshape(-1, 3).T, s=4, color=colour)
            if p.reference is not None:  # drawn last, over the prediction
                _draw_grid(
                    ax, p.reference, p.rows, p.cols, color="black", linewidth=0.9, linestyle="--"
                )
                ax.legend(
                    [Line2D([], [], color=colour), Line2D([], [], color="black", linestyle="--")],
                    ["predicted", "true Gt"],
                    fontsize=6,
                    loc="upper left",
                )
            for k, axis in enumerate((ax.xaxis, ax.yaxis, ax.zaxis)):
                (ax.set_xlim, ax.set_ylim, ax.set_zlim)[k](mid[k] - half[k], mid[k] + half[k])
                axis.set_major_locator(MaxNLocator(3))
            ax.set_xlabel(f"x [{unit}]", fontsize=6, labelpad=-2)
            ax.set_ylabel(f"y [{unit}]", fontsize=6, labelpad=-2)
            ax.set_zlabel(f"z [{unit}]", fontsize=6, labelpad=-2)
            # The row title (sample and parameters) is wrapped to the panel's width.
            head = f"{p.title}\n{textwrap.fill(row_title, 44)}" if j == 0 else p.title
            ax.set_title(head, fontsize=8)
            ax.tick_params(labelsize=5, pad=0)
            ax.view_init(elev=12, azim=-60)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


# --------------------------------------------------------------------------------------------
# The probe of z (the regression figure)


@dataclass(frozen=True)
class ProbeRow:
    """MSE of the parameters decoded from a frozen f_φ's z, at one T."""

    label: str
    variant: str
    env: str
    run: str
    T: int
    train_T: int
    seen: float
    unseen: float
    seen_n: tuple[int, int] = (0, 0)  # train cloths probed (with every property), of all
    unseen_n: tuple[int, int] = (0, 0)  # the same on the evaluated split
    params: tuple[str, ...] = ()  # the parameters probed, in the order of the two below
    seen_each: tuple[float, ...] = ()  # seen MSE of each parameter (``seen`` is their mean)
    unseen_each: tuple[float, ...] = ()  # unseen MSE of each parameter


def _cloths(counts: tuple[int, int]) -> str:
    """'4' when every cloth was probed, else '3 of 4'."""
    k, n = counts
    return str(n) if k == n else f"{k} of {n}"


def _each(p: ProbeRow, values: Sequence[float], names: Sequence[str]) -> list[float | None]:
    """``values`` (one per parameter of ``p``) in the order of ``names``; None where ``p``
    did not probe that parameter (another export's)."""
    mine = dict(zip(p.params, values, strict=True))
    return [mine.get(n) for n in names]


def write_probe(rows: Sequence[ProbeRow], out_dir: Path) -> tuple[str, Path, Path, Path]:
    """The probe's Markdown section, ``probe.md``, ``probe.csv`` and ``probe_mse_vs_T.png``.

    Where only the cloths with every physical property were probed, the title says so and the
    table, CSV and legend give how many (k of N). The table gives the unseen MSE of each
    parameter as well, and ``probe.csv`` both MSEs of each (``seen_<name>``,
    ``unseen_<name>``; empty for a run whose export lacks that parameter).
    """
    out_dir = Path(out_dir)
    names = list(dict.fromkeys(n for p in rows for n in p.params))  # every parameter probed
    head = ["Model", "env", "run", "T", "seen MSE", "unseen MSE"]
    head += [f"unseen: {n}" for n in names] + ["cloths seen", "unseen"]
    body = [
        [
            p.label,
            p.env,
            p.run,
            str(p.T),
            f"{p.seen:.4f}",
            f"{p.unseen:.4f}",
            *(f"{v:.4f}" if v is not None else "" for v in _each(p, p.unseen_each, names)),
            _cloths(p.seen_n),
            _cloths(p.unseen_n),
        ]
        for p in rows
    ]
    part = any(p.seen_n[0] < p.seen_n[1] or p.unseen_n[0] < p.unseen_n[1] for p in rows)
    title = (
        "Decoding physical properties from z (frozen f_φ, MLP 3 x 64): MSE of the normalised "
        "parameters against T" + ("; only the cloths with every physical property" if part else "")
    )
    section = f"## {title}\n\n{markdown_table(head, body)}"
    md = write_text(out_dir / "probe.md", section)
    header = ["label", "variant", "env", "run", "T", "train_T", "seen", "unseen"]
    header += ["seen_samples", "seen_of", "unseen_samples", "unseen_of"]
    header += [f"{kind}_{n}" for n in names for kind in ("seen", "unseen")]
    csv_path = write_text(
        out_dir / "probe.csv",
        csv_bytes(
            header,
            [
                [
                    p.label,
                    p.variant,
                    p.env,
                    p.run,
                    p.T,
                    p.train_T,
                    p.seen,
                    p.unseen,
                    *p.seen_n,
                    *p.unseen_n,
                    *(
                        v
                        for pair in zip(
                            _each(p, p.seen_each, names),
                            _each(p, p.unseen_each, names),
                            strict=True,
                        )
                        for v in pair
                    ),
                ]
                for p in rows
            ],
        ),
    )
    lines: dict[str, list[Line]] = {}
    runs_seen = list(dict.fromkeys((p.env, p.run, p.label) for p in rows))
    colours = list(dict.fromkeys(label for _, _, label in runs_seen))
    for env, run_name, label in runs_seen:
        pts = [p for p in rows if p.run == run_name]
        many = sum(1 for e, _, lab in runs_seen if e == env and lab == label) > 1
        name = f"{label} [{run_name}]" if many else label
        x, c, p0 = [float(p.T) for p in pts], colours.index(label), pts[0]
        if p0.unseen_n[0] < p0.unseen_n[1] or p0.seen_n[0] < p0.seen_n[1]:
            name += f" ({_cloths(p0.unseen_n)} unseen, {_cloths(p0.seen_n)} seen cloths)"
        lines.setdefault(env, []).append(Line(x, [p.unseen for p in pts], name, False, c))
        lines.setdefault(env, []).append(Line(x, [p.seen for p in pts], name, True, c))
    png = plot_lines(
        lines,
        out_dir / "probe_mse_vs_T.png",
        xlabel="T (exploratory observations)",
        ylabel="MSE of the parameters (normalised)",
        title="Decoding physical properties from z"
        + (" (cloths with every physical property only)" if part else ""),
        styles=("solid: unseen (test) cloths", "dashed: seen (train) cloths"),
    )
    return section, md, csv_path, png
