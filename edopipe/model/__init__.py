"""The EDO-Net models (paper Sections III-IV, V-B): one implementation switched by variant."""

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
