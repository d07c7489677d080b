"""The typed, immutable metadata of an episode and the closed sets it names (source,
environment, action kind), with its JSON form; the series of its streams are
:mod:`edopipe.core.series`."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from edopipe import __version__
from edopipe.errors import CorruptFileError, InputError, SchemaVersionError, UnsafeNameError

SCHEMA_VERSION = "1.0"
"""Version of the episode format: major.minor. A reader refuses a newer major version."""

METADATA_NAME = "edopipe.episode"

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._\-]{0,127}$")


def check_name(name: str, what: str) -> str:
    """Return ``name`` when it is safe as one path component, else raise UnsafeNameError."""
    if not _SAFE_NAME.fullmatch(name) or ".." in name:
        raise UnsafeNameError(
            f"The {what} {name!r} is not allowed: use 1-128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit, with no path separators and no '..'."
        )
    return name


class Source(StrEnum):
    """Where an episode comes from."""

    SIM = "sim"
    REAL = "real"


class Environment(StrEnum):
    """The interaction recorded in an episode."""

    PULL = "pull"
    LIFT = "lift"
    BANDAGE = "bandage"


class ActionKind(StrEnum):
    """How an action is commanded."""

    DISPLACEMENT = "displacement"
    FORCE = "force"


def canonical_json(value: Any) -> str:
    """Serialise ``value`` as canonical JSON: sorted keys, no spaces, finite numbers only."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


@dataclass(frozen=True)
class EpisodeMeta:
    """Episode metadata, stored as one MCAP metadata record named ``edopipe.episode``."""

    sample_id: str
    source: Source
    environment: Environment
    physical: Mapping[str, float] = field(default_factory=dict)
    textile: Mapping[str, str] = field(default_factory=dict)
    seed: int | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    lineage: Sequence[Mapping[str, Any]] = ()
    schema_version: str = SCHEMA_VERSION
    edopipe_version: str = __version__

    def __post_init__(self) -> None:
        check_name(self.sample_id, "sample id")
        object.__setattr__(self, "source", Source(self.source))
        object.__setattr__(self, "environment", Environment(self.environment))
        for key, value in self.physical.items():
            if not math.isfinite(float(value)):
                raise InputError(
                    f"Physical parameter {key!r} of sample {self.sample_id!r} is {value}; "
                    "give a finite number or leave it out."
                )

    def to_mcap(self) -> dict[str, str]:
        """Encode as the string map of an MCAP metadata record."""
        return {
            "sample_id": self.sample_id,
            "source": self.source.value,
            "environment": self.environment.value,
            "physical": canonical_json({k: float(v) for k, v in self.physical.items()}),
            "textile": canonical_json({k: str(v) for k, v in self.textile.items()}),
            "seed": "" if self.seed is None else str(int(self.seed)),
            "config": canonical_json(self.config),
            "lineage": canonical_json(list(self.lineage)),
            "schema_version": self.schema_version,
            "edopipe_version": self.edopipe_version,
        }

    @classmethod
    def from_mcap(cls, data: Mapping[str, str], *, where: str) -> EpisodeMeta:
        """Decode a metadata record read from ``where``; raise on a missing key or newer major."""
        version = data.get("schema_version", "")
        check_schema_version(version, where=where)
        try:
            seed = data.get("seed", "")
            return cls(
                sample_id=data["sample_id"],
                source=Source(data["source"]),
                environment=Environment(data["environment"]),
                physical=json.loads(data.get("physical", "{}")),
                textile=json.loads(data.get("textile", "{}")),
                seed=int(seed) if seed else None,
                config=json.loads(data.get("config", "{}")),
                lineage=tuple(json.loads(data.get("lineage", "[]"))),
                schema_version=version,
                edopipe_version=data.get("edopipe_version", ""),
            )
        except KeyError as err:
            raise CorruptFileError(
                f"{where}: the episode metadata has no {err.args[0]!r} key; "
                "re-ingest the recording with `edopipe ingest`."
            ) from err
        except (ValueError, TypeError) as err:
            raise CorruptFileError(
                f"{where}: the episode metadata is malformed ({err}); "
                "re-ingest the recording with `edopipe ingest`."
            ) from err


def check_schema_version(version: str, *, where: str) -> None:
    """Raise unless ``version`` is a major.minor this edopipe can read."""
    match = re.fullmatch(r"(\d+)\.(\d+)", version)
    if not match:
        raise CorruptFileError(
            f"{where}: the schema version {version!r} is not of the form MAJOR.MINOR; "
            "the file was not written by edopipe."
        )
    ours = int(SCHEMA_VERSION.split(".")[0])
    if int(match.group(1)) > ours:
        raise SchemaVersionError(
            f"{where}: written with episode schema version {version}, newer than the "
            f"{SCHEMA_VERSION} this edopipe {__version__} reads; upgrade edopipe."
        )
