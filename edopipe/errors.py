"""The exception tree of edopipe and the exit codes the CLI maps it to."""

from __future__ import annotations

from collections.abc import Iterable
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
    """A manifest, grid, mapping or pipeline file that is missing or malformed: a usage
    mistake, like a bad option (exit 2)."""

    exit_code = ExitCode.USAGE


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


class UnknownChoiceError(UsageError):
    """A value that is not one of a fixed set of names (an environment, variant, stage...)."""


def did_you_mean(value: object, choices: Iterable[str]) -> str:
    """`` Did you mean 'x'?`` for the choice closest to ``value``, or an empty string."""
    from difflib import get_close_matches

    options = [str(c) for c in choices]
    text = str(value)
    close = get_close_matches(text, options, n=1, cutoff=0.6)
    if not close:
        lowered = {o.lower(): o for o in options}
        close = get_close_matches(text.lower(), list(lowered), n=1, cutoff=0.6)
        close = [lowered[c] for c in close]
    return f" Did you mean {close[0]!r}?" if close else ""


def choice(
    value: object,
    choices: Iterable[str],
    what: str,
    where: str = "",
    error: type[EdopipeError] = UnknownChoiceError,
) -> str:
    """``value`` when it is one of ``choices``; else raise ``error`` listing them, with a hint.

    ``where`` (a file and entry, or an option such as ``--env``) starts the message.
    """
    options = [str(c) for c in choices]
    if isinstance(value, str) and value in options:
        return value
    prefix = f"{where}: " if where else ""
    raise error(
        f"{prefix}the {what} {value!r} is not one of {', '.join(options)}."
        f"{did_you_mean(value, options)} Use one of them."
    )
