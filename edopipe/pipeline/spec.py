"""What a stage is to the runner: its callable, code version, parameter check and the files its
parameters name; the registry of stages by name, and the checks every stage's parameters share.

Nothing here imports a stage: the built-in stages register themselves through
:func:`register_stage` when :func:`edopipe.pipeline.stages.register_builtin` runs."""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import inspect
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from edopipe.errors import ConfigError, choice, did_you_mean


class StageFn(Protocol):
    """A stage: read ``inputs``, write plain files into the empty ``out_dir``; no return value."""

    def __call__(self, inputs: list[Path], out_dir: Path, params: dict[str, Any]) -> None: ...


@dataclass(frozen=True)
class ParamFile:
    """The file a stage parameter names, found, and the digest of the content that matters.

    ``shown`` names it in the version id, the manifest and ``status`` (``grid:quick``), so it
    never depends on where the pipeline or the package lies: a built-in's name, or the path as
    the pipeline file gives it. ``path`` is what the stage is given in place of the value.
    """

    path: Path
    shown: str
    digest: str


class FileResolver(Protocol):
    """Finds the file a parameter's ``value`` names and digests it; raises ConfigError.

    ``base`` is the pipeline file's folder; ``sources`` are the stage's sources (paths).
    """

    def __call__(self, value: Any, base: Path, sources: Sequence[Path]) -> ParamFile: ...


@dataclass(frozen=True)
class FileParam:
    """A stage parameter that names a file whose content the stage's output depends on.

    The file's digest (as ``resolve`` computes it: of the parsed content where comments must
    not count) is part of the stage's version id, under the input name ``<name>:<shown>``.
    ``default`` is the value when the pipeline file leaves the parameter out (None: no file).
    """

    name: str
    resolve: FileResolver
    default: Any = None


class ParamCheck(Protocol):
    """Checks a stage's declared parameters before anything runs; raises ConfigError.

    ``where`` names the pipeline file and the stage, to start the message with.
    """

    def __call__(self, params: Mapping[str, Any], where: str) -> None: ...


NO_DEFAULT: Any = inspect.Parameter.empty
"""The default of a parameter that has none (it must be given)."""


@dataclass(frozen=True)
class Param:
    """One parameter of a stage: its key, its default (:data:`NO_DEFAULT` when it must be
    given), its one-line help (empty when its declaration gives none) and, for a closed set,
    the values it accepts."""

    name: str
    default: Any = NO_DEFAULT
    help: str = ""
    choices: tuple[str, ...] = ()
    """The values a closed set accepts (the Enum in its annotation); empty for an open one."""


def record_params(record: type, skip: Iterable[str] = ()) -> tuple[Param, ...]:
    """The parameters a typed record (a dataclass) declares, in its order: each field with its
    default, the ``help`` of its metadata and, where its type names an Enum, its values; but
    those in ``skip`` and those whose metadata says ``"pipeline": False``."""
    out = []
    hints = typing.get_type_hints(record)
    for f in dataclasses.fields(record):
        if f.name in set(skip) or not f.metadata.get("pipeline", True):
            continue
        if f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = NO_DEFAULT if f.default is dataclasses.MISSING else f.default
        help_ = str(f.metadata.get("help", ""))
        out.append(Param(f.name, value, help_, enum_values(hints.get(f.name))))
    return tuple(out)


def keyword_params(fn: Callable[..., Any], skip: Iterable[str] = ()) -> tuple[Param, ...]:
    """The parameters a library function declares: its keyword-only parameters with their
    defaults and, where the annotation names an Enum (``DeltaScale | str``), its values; but
    those in ``skip`` (the ones the stage decides itself)."""
    return tuple(
        Param(p.name, p.default, choices=enum_values(p.annotation))
        for p in inspect.signature(fn, eval_str=True).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name not in set(skip)
    )


def enum_values(annotation: Any) -> tuple[str, ...]:
    """The values of the Enum an annotation names, alone or in a union; empty for none."""
    kinds = typing.get_args(annotation) or (annotation,)
    for kind in kinds:
        if isinstance(kind, type) and issubclass(kind, enum.Enum):
            return tuple(str(m.value) for m in kind)
    return ()


def check_choices(params: Mapping[str, Any], declared: Iterable[Param], where: str) -> None:
    """Raise ConfigError naming the key of any closed-set parameter whose value is not one of
    its choices, with a suggestion: the check every closed set gets from its annotation."""
    for p in declared:
        if p.choices and p.name in params:
            choice(params[p.name], p.choices, p.name, where, error=ConfigError)


@dataclass(frozen=True)
class StageSpec:
    """A registered stage: its callable, code version, and the kinds of output it reads/writes.

    ``consumes`` names output kinds ("episodes", "split", "dataset", "model"); each is resolved
    to the latest earlier stage producing it, unless the pipeline file gives ``inputs``.
    """

    name: str
    fn: StageFn
    code_version: str
    consumes: tuple[str, ...] = ("episodes",)
    produces: str = "episodes"
    execution_params: frozenset[str] = frozenset({"workers"})
    description: str = ""
    check: ParamCheck | None = None
    keyed: bool = False
    file_params: tuple[FileParam, ...] = ()
    params: Callable[[], Sequence[Param]] | None = None
    identity: Callable[[Mapping[str, Any]], Mapping[str, Any]] | None = None
    resumable: bool = False

    def keyed_params(self, params: Mapping[str, Any]) -> dict[str, Any]:
        """The parameters that enter the stage's version id: all but the execution ones, and
        what ``identity`` says of how the stage runs that changes the bytes it writes (the
        train stage: a run on a GPU)."""
        out = {k: v for k, v in params.items() if k not in self.execution_params}
        if self.identity is not None:
            out.update(self.identity(params))
        return out

    def declared(self) -> tuple[Param, ...]:
        """The parameters the stage computes with, as its ``params`` derives them from the
        stage's typed record or library function (read when asked, so that registering loads
        nothing heavy); its execution parameters are not among them."""
        return tuple(self.params()) if self.params is not None else ()

    def accepted(self) -> frozenset[str]:
        """The keys a pipeline file may give this stage: its declared parameters and its
        execution parameters."""
        return frozenset({*(p.name for p in self.declared()), *self.execution_params})


STAGES: dict[str, StageSpec] = {}
"""The stage registry, by name."""


def register_stage(
    name: str,
    fn: StageFn,
    code_version: str,
    *,
    consumes: Sequence[str] = ("episodes",),
    produces: str = "episodes",
    execution_params: Iterable[str] = ("workers",),
    description: str = "",
    replace: bool = True,
    check: ParamCheck | None = None,
    keyed: bool = False,
    file_params: Sequence[FileParam] = (),
    params: Callable[[], Sequence[Param]] | None = None,
    identity: Callable[[Mapping[str, Any]], Mapping[str, Any]] | None = None,
    resumable: bool = False,
) -> StageSpec:
    """Register (or with ``replace`` re-register) a stage callable under ``name``.

    ``check`` validates the stage's parameters when a pipeline is loaded, before any stage runs.
    A ``keyed`` stage is also given the version id of its output, as the keyword ``store_key``
    (``fn(inputs, out_dir, params, store_key=...)``), to record in what it writes.
    ``file_params`` are the parameters that name files whose content counts (see
    :class:`FileParam`); the stage is given each one's path in place of its value. ``params``
    gives the parameters the stage takes, derived from where they are declared (a typed
    record, :func:`record_params`, or the library function's keywords, :func:`keyword_params`;
    see :meth:`StageSpec.accepted`). ``identity`` gives the keys of execution parameters that
    change the output's bytes, which then enter its version id (:meth:`StageSpec.keyed_params`).
    A ``resumable`` stage finds what an interrupted attempt at the same version left in its
    output folder (the runner keeps it, rather than starting from an empty one) and redoes
    only the missing work; its outputs must then be the same bytes as an uninterrupted run's.
    """
    if not replace and name in STAGES:
        raise ConfigError(f"A stage named {name!r} is already registered.")
    spec = StageSpec(
        name=name,
        fn=fn,
        code_version=str(code_version),
        consumes=tuple(consumes),
        produces=produces,
        execution_params=frozenset(execution_params),
        description=description,
        check=check,
        keyed=keyed,
        file_params=tuple(file_params),
        params=params,
        identity=identity,
        resumable=resumable,
    )
    STAGES[name] = spec
    return spec


def unknown_keys(
    given: Iterable[str], allowed: Iterable[str], what: str, where: str, hint: str = ""
) -> None:
    """Raise ConfigError naming the keys of ``given`` not in ``allowed``, the valid keys and a
    suggestion for the first unknown one."""
    names = sorted(set(allowed))
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ConfigError(
            f"{where}: unknown {what} key(s) {', '.join(map(repr, unknown))}; the valid keys "
            f"are {', '.join(names)}.{did_you_mean(unknown[0], names)}{hint}"
        )


def check_params(
    params: Mapping[str, Any], allowed: Iterable[str], stage: str, where: str = ""
) -> dict[str, Any]:
    """A copy of a stage's parameters; raise ConfigError naming any the stage does not take,
    with the valid ones and a suggestion."""
    taken = set(allowed)
    names = sorted(taken - {"overwrite"})  # the ones worth listing
    unknown = sorted(set(params) - taken)
    if unknown:
        raise ConfigError(
            f"{where or 'The pipeline'}: stage {stage!r} has no parameter(s) "
            f"{', '.join(map(repr, unknown))}; it takes {', '.join(names)}."
            f"{did_you_mean(unknown[0], names)} Fix [stages.params]."
        )
    return dict(params)


@contextlib.contextmanager
def registered(name: str, fn: StageFn, code_version: str, **kw: Any) -> Any:
    """Register a stage for the duration of a ``with`` block (for tests and scripts)."""
    previous = STAGES.get(name)
    register_stage(name, fn, code_version, **kw)
    try:
        yield STAGES[name]
    finally:
        if previous is None:
            STAGES.pop(name, None)
        else:
            STAGES[name] = previous
