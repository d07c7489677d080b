"""What an evaluation computes, declared once with defaults and help: the keys of the evaluate
stage (besides how it runs: ``threads``, ``device``), the keywords of
:func:`edopipe.evaluate.evaluate` and the options of ``edopipe evaluate``. Free of torch, so
that the command line and the stage check read it without loading torch."""

from __future__ import annotations

from dataclasses import dataclass, field

DEFAULT_PROBE_T = (1, 2, 5, 10, 20, 30)
"""The T at which the probe of z is refitted (the paper's Fig. 5 goes to T = 30)."""


@dataclass(frozen=True)
class EvaluateParams:
    """The parameters of an evaluation; a test checks that the stage's keys, the keywords of
    ``evaluate()`` and the options of ``edopipe evaluate`` agree with them."""

    split: str = field(
        default="test", metadata={"help": "The export's split to score (train, val or test)."}
    )
    probe_epochs: int = field(
        default=1000, metadata={"help": "Epochs of the probe from z to the parameters."}
    )
    seed: int = field(default=0, metadata={"help": "Seed of the probe."})
    probe_T: tuple[int, ...] = field(
        default=DEFAULT_PROBE_T,
        metadata={"help": "The numbers of observations T at which the probe is refitted."},
    )

    def __post_init__(self) -> None:
        if not isinstance(self.split, str) or not self.split:
            raise ValueError(f"split must name a split of the export, not {self.split!r}.")
        if isinstance(self.probe_epochs, bool) or not isinstance(self.probe_epochs, int):
            raise ValueError(f"probe_epochs must be an integer, not {self.probe_epochs!r}.")
        if self.probe_epochs < 1:
            raise ValueError(f"probe_epochs must be at least 1, not {self.probe_epochs}.")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, not {self.seed!r}.")
        T = tuple(self.probe_T)
        if not T or not all(isinstance(t, int) and not isinstance(t, bool) and t >= 1 for t in T):
            raise ValueError(f"probe_T must be a list of integers >= 1, not {self.probe_T!r}.")
        object.__setattr__(self, "probe_T", tuple(sorted(set(T))))


EVALUATE_EXECUTION = ("threads", "device")
"""How the evaluate stage runs (never what it computes): left out of its version id."""
