"""The reference of the built-in stages and their parameters, as ``edopipe stages`` prints it
and ``docs/stages.md`` holds it: generated from each stage's declaration
(:meth:`edopipe.pipeline.spec.StageSpec.declared`), with the help of the typed record's field,
or else of the command's option of the same name."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

from edopipe.pipeline.spec import NO_DEFAULT, STAGES, StageSpec
from edopipe.pipeline.stages import register_builtin

EXECUTION_HELP = {
    "workers": "How many tasks run at once (default: the cores).",
    "executor": "Where the tasks run: process (a local pool), ray or serial.",
    "threads": "CPU threads for torch in each run.",
    "device": "auto (CUDA when present), cpu, cuda or cuda:N.",
}
"""What each execution parameter does, whatever the stage (none is part of a version id)."""


def _value(value: Any) -> str:
    """A default as a pipeline file (TOML) writes it."""
    if value is NO_DEFAULT:
        return "(none)"
    if value is None:
        return "(unset)"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, float) and math.isfinite(value):
        return f"`{value:g}`"
    if isinstance(value, list | tuple):
        return "`[" + ", ".join(_value(v).strip("`") for v in value) + "]`"
    if isinstance(value, dict) or dataclasses.is_dataclass(value):
        return "`{}`"
    return f"`{value}`"


def _option_help(command: Any, name: str) -> str:
    if command is None:
        return ""
    for p in command.params:
        if p.name == name.lower():
            return " ".join(str(p.help or "").split())
    return ""


def names_every(values: tuple[str, ...], text: str) -> bool:
    """Whether ``text`` names each of ``values`` as a word of its own (``per-axis``, not the
    ``axis`` inside it); a key's help that does so needs no list of its values after it."""
    return all(re.search(rf"(?<![\w-]){re.escape(v)}(?![\w-])", text) for v in values)


def _section(spec: StageSpec, command: Any) -> list[str]:
    reads = ", ".join(spec.consumes) or "its sources"
    about = spec.description[:1].upper() + spec.description[1:]
    lines = [f"## {spec.name}", "", f"{about}. Reads {reads}; writes {spec.produces}."]
    lines += ["", "| key | default | what |", "|---|---|---|"]
    for p in spec.declared():
        what = p.help or _option_help(command, p.name)
        if p.choices and not names_every(p.choices, what):
            what = f"{what} One of {', '.join(f'`{c}`' for c in p.choices)}.".lstrip()
        lines.append(f"| `{p.name}` | {_value(p.default)} | {what} |")
    execution = sorted(spec.execution_params)
    if execution:
        lines += ["", "How it runs (left out of its version id):", ""]
        lines += [f"- `{name}`: {EXECUTION_HELP.get(name, '')}" for name in execution]
    return lines


def stage_reference(commands: Mapping[str, Any]) -> str:
    """The reference of every registered stage, in the usual order of a pipeline, as
    Markdown; ``commands`` (the application's, by name) give the help a stage's declaration
    lacks."""
    register_builtin()
    lines = [
        "# The stages and their parameters",
        "",
        "Every key a pipeline file may give a stage in `[stages.params]`, with its default.",
        "Generated from the stages' declarations by `edopipe stages` (a test keeps this file",
        "equal to its output); a key the command line also takes has the same default there.",
    ]
    for spec in STAGES.values():
        lines += ["", *_section(spec, commands.get(spec.name))]
    return "\n".join(lines) + "\n"
