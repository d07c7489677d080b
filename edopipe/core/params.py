"""Reading a typed record of parameters (a frozen dataclass whose fields carry ``help`` in their
metadata): its names, defaults and help lines, and building it from a pipeline's plain values.

:mod:`dataclasses` gives the fields; what it lacks is the lookup by name and a refusal that
names the stage, the unknown key and the closest valid one, which is all this adds."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

from edopipe.errors import ConfigError, did_you_mean

R = TypeVar("R")


def names(record: type) -> tuple[str, ...]:
    """The field names of the record class ``record``, in their declared order."""
    return tuple(f.name for f in dataclasses.fields(record))


def _field(record: type, name: str) -> dataclasses.Field[Any]:
    for f in dataclasses.fields(record):
        if f.name == name:
            return f
    raise KeyError(f"{record.__name__} has no field {name!r}")


def default(record: type, name: str) -> Any:
    """The default of the field ``name`` of ``record`` (a factory's value for a mutable one)."""
    f = _field(record, name)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def help_line(record: type, name: str) -> str:
    """The one-line description of the field ``name`` (its metadata's ``help``)."""
    return str(_field(record, name).metadata.get("help", ""))


def build(record: type[R], values: Mapping[str, Any], where: str) -> R:
    """``record(**values)``; ConfigError starting with ``where`` for a key the record lacks
    (naming the valid ones and the closest) or a value its ``__post_init__`` refuses."""
    valid = sorted(names(record))
    unknown = sorted(set(values) - set(valid))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; the valid keys are "
            f"{', '.join(valid)}.{did_you_mean(unknown[0], valid)}"
        )
    try:
        return record(**values)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err
