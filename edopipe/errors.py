"""The exception tree of edopipe and the exit codes the CLI maps it to."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Process exit codes of the edopipe CLI."""

    OK = 0
    ERROR = 1
    USAGE = 2
    LOSSY = 3


class EdopipeError(Exception):
    """Base class of every error edopipe raises on purpose; the message is shown to the user."""

    exit_code: ExitCode = ExitCode.ERROR


class UsageError(EdopipeError):
    """Arguments or options that cannot work together."""

    exit_code = ExitCode.USAGE


class ConfigError(EdopipeError):
    """A manifest, grid, mapping or pipeline file that is missing or malformed."""


class InputError(EdopipeError):
    """Input data (a recording, cloud, CSV, bag) that cannot be turned into an episode."""


class CorruptFileError(InputError):
    """A file whose bytes do not parse: truncated, bit-flipped or not the format it claims."""


class SchemaVersionError(InputError):
    """A file written with a newer major schema version than this edopipe understands."""


class UnsafeNameError(InputError):
    """A sample id, topic or frame name that would escape the output folder."""


class DuplicateSampleError(InputError):
    """Two recordings or splits claim the same sample id."""


class OutputExistsError(EdopipeError):
    """An output that already exists and would be overwritten silently."""


class LockedError(EdopipeError):
    """An output store held by another running edopipe process."""


class SimulationError(EdopipeError):
    """A simulation that became unstable or could not be built."""


class LossyResult(EdopipeError):
    """The command finished, but some input was lost or skipped (e.g. salvage, failed items)."""

    exit_code = ExitCode.LOSSY


class PartialFailure(EdopipeError):
    """Some items of a batch failed; the others were written. The message lists the failures."""

    def __init__(self, message: str, failures: list[tuple[str, str]] | None = None) -> None:
        super().__init__(message)
        self.failures = failures or []
