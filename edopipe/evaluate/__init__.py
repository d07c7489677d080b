"""`edopipe evaluate`: the paper's experiments on unseen test samples (:mod:`edopipe.evaluate.run`).

One module per table or figure: scores, tables, the probe, the qualitative figure, the floors
and the report."""

from edopipe.evaluate.qualitative import pick_samples
from edopipe.evaluate.report import ProbeRow
from edopipe.evaluate.run import (
    DEFAULT_PROBE_T,
    EvaluateReport,
    bandage2lifting_table,
    evaluate,
    generalisation_table,
    inverse_table,
    probe_figure,
    qualitative_figures,
)
from edopipe.evaluate.tables import ResultRow

__all__ = [
    "DEFAULT_PROBE_T",
    "EvaluateReport",
    "ProbeRow",
    "ResultRow",
    "bandage2lifting_table",
    "evaluate",
    "generalisation_table",
    "inverse_table",
    "pick_samples",
    "probe_figure",
    "qualitative_figures",
]
