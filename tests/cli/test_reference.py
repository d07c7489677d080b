"""docs/stages.md is what `edopipe stages` prints: every key of every stage, with its help."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer

from edopipe.cli.app import app, main
from edopipe.cli.reference import names_every, stage_reference
from edopipe.pipeline.spec import STAGES

COMMANDS = typer.main.get_command(app).commands  # type: ignore[attr-defined]
DOCS = Path(__file__).parents[2] / "docs" / "stages.md"


def test_docs_stages_md_is_the_generated_reference() -> None:
    assert DOCS.read_text(encoding="utf-8") == stage_reference(COMMANDS), (
        "docs/stages.md is stale: run `edopipe stages > docs/stages.md`"
    )


def test_every_key_and_execution_parameter_is_described() -> None:
    text = stage_reference(COMMANDS)
    for spec in STAGES.values():
        for p in spec.declared():
            row = next(line for line in text.splitlines() if line.startswith(f"| `{p.name}` |"))
            assert not row.endswith("|  |"), f"{spec.name}: {p.name} has no help"
        for name in spec.execution_params:
            assert f"- `{name}`: " in text and f"- `{name}`: \n" not in text


def test_the_stages_command_prints_it(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stages"]) == 0
    assert capsys.readouterr().out == stage_reference(COMMANDS)


def test_every_closed_set_key_names_the_values_it_takes() -> None:
    text = stage_reference(COMMANDS)
    closed = [(s.name, p) for s in STAGES.values() for p in s.declared() if p.choices]
    assert {p.name for _, p in closed} >= {"delta_scale", "schedule", "T_sampling"}, closed
    for stage, p in closed:
        row = next(line for line in text.splitlines() if line.startswith(f"| `{p.name}` |"))
        assert names_every(p.choices, row), (stage, row)
    assert names_every(("per-axis",), "isotropic or per-axis")
    assert not names_every(("axis",), "isotropic or per-axis")
