"""Reading a typed record of parameters: names, defaults, help, and building it from a pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from edopipe.core.params import build, default, help_line, names
from edopipe.errors import ConfigError


@dataclass(frozen=True)
class _Params:
    rows: int = field(default=8, metadata={"help": "Graph rows."})
    frames: tuple[str, ...] = field(default_factory=lambda: ("a", "b"))

    def __post_init__(self) -> None:
        if self.rows < 2:
            raise ValueError(f"rows must be at least 2, not {self.rows}.")


def test_names_defaults_and_help_come_from_the_fields() -> None:
    assert names(_Params) == ("rows", "frames")
    assert default(_Params, "rows") == 8
    assert default(_Params, "frames") == ("a", "b")
    assert help_line(_Params, "rows") == "Graph rows."
    assert help_line(_Params, "frames") == ""


def test_build_refuses_an_unknown_key_with_a_suggestion_and_a_bad_value_with_where() -> None:
    assert build(_Params, {"rows": 4}, "p.toml, stage 2") == _Params(rows=4)
    with pytest.raises(ConfigError, match=r"p\.toml, stage 2: unknown key\(s\) 'rwos'.*'rows'\?"):
        build(_Params, {"rwos": 4}, "p.toml, stage 2")
    with pytest.raises(ConfigError, match=r"^p\.toml, stage 2: rows must be at least 2, not 1\.$"):
        build(_Params, {"rows": 1}, "p.toml, stage 2")
