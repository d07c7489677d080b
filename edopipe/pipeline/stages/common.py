"""What the built-in stage adapters share: the code version bumped by hand, the execution-only
parameters, and the wrapping of a parameter check."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from edopipe.errors import ConfigError, UsageError
from edopipe.pipeline.codeversion import code_version
from edopipe.pipeline.spec import ParamCheck

STAGE_CODE_VERSION = "2"


EXECUTION = ("workers", "executor")


STORE_KEY = "store_key"
"""The keyword under which split and export get their folder's version id (never a param)."""


def checked(body: Callable[[Mapping[str, Any], str], None]) -> ParamCheck:
    """A stage's parameter check whose every message starts with the file and the stage."""

    def check(params: Mapping[str, Any], where: str) -> None:
        try:
            body(params, where)
        except (ConfigError, UsageError) as err:  # a bad value keeps its kind
            text = str(err)
            raise type(err)(text if text.startswith(where) else f"{where}: {text}") from err

    return check


def stage_version(*modules: str) -> str:
    """The code version of a built-in stage that runs ``modules`` (and what they import)."""
    return code_version(*modules, manual=STAGE_CODE_VERSION)
