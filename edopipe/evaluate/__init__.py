"""`edopipe evaluate`: the paper's experiments on unseen test samples (:mod:`edopipe.evaluate.run`).

One module per table or figure: scores, tables, the probe, the qualitative figure, the floors
and the report; :mod:`~edopipe.evaluate.params` declares what an evaluation computes. Every
public name is importable from ``edopipe.evaluate``, loaded on first use: importing the package
loads no torch, so that the command line and the stage check can read the parameters."""

from __future__ import annotations

from typing import Any

_MODULE = {
    "DEFAULT_PROBE_T": "params",
    "EvaluateParams": "params",
    "EvaluateReport": "run",
    "ProbeRow": "report",
    "ResultRow": "tables",
    "bandage2lifting_table": "run",
    "evaluate": "run",
    "generalisation_table": "run",
    "inverse_table": "run",
    "pick_samples": "qualitative",
    "probe_figure": "run",
    "qualitative_figures": "run",
}


def __getattr__(name: str) -> Any:
    """A public name, from the module that defines it, imported on first use."""
    module = _MODULE.get(name)
    if module == "params":
        from edopipe.evaluate import params

        return getattr(params, name)
    if module == "qualitative":
        from edopipe.evaluate import qualitative

        return getattr(qualitative, name)
    if module == "report":
        from edopipe.evaluate import report

        return getattr(report, name)
    if module == "run":
        from edopipe.evaluate import run

        return getattr(run, name)
    if module == "tables":
        from edopipe.evaluate import tables

        return getattr(tables, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = sorted(_MODULE)
