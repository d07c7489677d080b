"""Where a train stage's runs compute, and what of that enters its version id.

``device = "auto"`` is decided on the driver (:func:`run_device`), so that every executor
trains a run where the driver said and a Ray task can book the GPU it needs. A run on a GPU
computes other floats than the same run on the CPU, so the device is part of a GPU run's
identity (:func:`train_identity`, the train stage's ``identity``); runs on the CPU add nothing
to their version id.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def run_device(device: Any = "auto") -> str:
    """The device a run trains on, decided on the driver: ``auto`` is CUDA when this machine
    has it, else the CPU; a named device is kept as given and checked where the run trains
    (a Ray worker may have the GPU that the driver lacks)."""
    if str(device) != "auto":
        return str(device)
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def train_identity(params: Mapping[str, Any]) -> dict[str, Any]:
    """What of the train stage's execution changes its bytes: the device. A run on a GPU
    computes other floats than the same run on the CPU, so when any declared run trains on
    CUDA the version id gets each declared run's device (in the order of ``runs``); runs all on
    the CPU add nothing, and keep the version ids they had."""
    stage = params.get("device", "auto")
    runs = params.get("runs")
    declared = runs if isinstance(runs, list) and runs else [{}]
    devices = [
        run_device(r.get("device", stage) if isinstance(r, Mapping) else stage) for r in declared
    ]
    if all(torch_type(d) == "cpu" for d in devices):
        return {}
    return {"devices": devices}


def torch_type(device: str) -> str:
    """The kind of a device name: ``cuda:1`` -> ``cuda``."""
    return device.split(":", 1)[0]
