"""The closed sets of edopipe, each declared once: an Enum, and the choices derived from it.

An option, a pipeline key or a manifest field that takes one of a closed set of names checks
it against the tuples here (with :func:`edopipe.errors.choice`, which suggests the nearest), so
the command line, the pipeline files and the library accept and list the same names. The
environments are :class:`edopipe.core.records.Environment`; the model variants are
:class:`edopipe.model.config.Variant`, beside the models; the observation rules and T
sampling are :class:`edopipe.train.params.ObservationRule` and ``TSampling``; the sensor
presets and graph sources are in :mod:`edopipe.sim.sensors`.
"""

from __future__ import annotations

from enum import Enum, StrEnum

from edopipe.core.records import Environment


class ExecutorKind(StrEnum):
    """Where a stage's tasks run (:mod:`edopipe.runtime.executors`)."""

    SERIAL = "serial"
    PROCESS = "process"
    RAY = "ray"


class Schedule(StrEnum):
    """The learning-rate schedules (:mod:`edopipe.train.schedule`)."""

    CONSTANT = "constant"
    COSINE = "cosine"
    ONECYCLE = "onecycle"


class DeltaScale(StrEnum):
    """How an export scales the state change δG it trains on and scores (``export --delta-scale``).

    ``isotropic``: one scale for the three axes of a node's displacement (the root mean of the
    per-axis variances), so an error weighs by its size in metres whatever its direction.
    ``per-axis``: each axis by its own std; an axis the cloth barely moves along (a few mm,
    next to the centimetres of the others) then weighs as much as the others, and any sensor
    noise along it with it.
    """

    ISOTROPIC = "isotropic"
    PER_AXIS = "per-axis"


def values(kind: type[Enum]) -> tuple[str, ...]:
    """The names a closed set accepts, in the order it declares them."""
    return tuple(str(member.value) for member in kind)


ENVIRONMENTS = values(Environment)
"""Every environment an episode can record: pull (the exploratory action), lift, bandage."""
INTERACTIONS = (Environment.BANDAGE.value, Environment.LIFT.value)
"""The environments a model trains on (the interactions; pull is the exploratory action)."""
EXECUTORS = tuple(sorted(values(ExecutorKind)))
"""The executors, as the command line and pipeline checks list them (by name)."""
SCHEDULES = values(Schedule)
DELTA_SCALES = values(DeltaScale)
DEVICES = ("auto", "cpu", "cuda")
"""The devices a run names (besides ``cuda:N``)."""
