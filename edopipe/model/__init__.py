"""The EDO-Net models (paper Sections III-IV, V-B): one implementation switched by variant.

The names are loaded on first use (PEP 562), so that reading a model's configuration
(:mod:`edopipe.model.config`: its sizes, switches and closed sets) loads no torch: the command
line and the pipeline's checks read them before anything trains.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from edopipe.model.config import (
        FORWARD_VARIANTS,
        INVERSE_VARIANTS,
        Connectivity,
        ModelConfig,
        ObservationScale,
        Variant,
    )
    from edopipe.model.edonet import (
        MLP,
        AdaptationModule,
        EdoNet,
        ForwardModule,
        ForwardOutput,
        InverseModel,
        InverseOutput,
        count_parameters,
    )
    from edopipe.model.grid import GridNeighbours, grid_neighbours

_WHERE = {
    "config": (
        "FORWARD_VARIANTS",
        "INVERSE_VARIANTS",
        "Connectivity",
        "ModelConfig",
        "ObservationScale",
        "Variant",
    ),
    "edonet": (
        "MLP",
        "AdaptationModule",
        "EdoNet",
        "ForwardModule",
        "ForwardOutput",
        "InverseModel",
        "InverseOutput",
        "count_parameters",
    ),
    "grid": ("GridNeighbours", "grid_neighbours"),
}

__all__ = [
    "FORWARD_VARIANTS",
    "INVERSE_VARIANTS",
    "MLP",
    "AdaptationModule",
    "Connectivity",
    "EdoNet",
    "ForwardModule",
    "ForwardOutput",
    "GridNeighbours",
    "InverseModel",
    "InverseOutput",
    "ModelConfig",
    "ObservationScale",
    "Variant",
    "count_parameters",
    "grid_neighbours",
]


def __getattr__(name: str) -> Any:
    import importlib

    for module, names in _WHERE.items():
        if name in names:
            value = getattr(importlib.import_module(f"edopipe.model.{module}"), name)
            globals()[name] = value
            return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
