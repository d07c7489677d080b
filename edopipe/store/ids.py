"""The store's cache key: a stage output's version id, from its inputs, parameters and code version.

A version id names the output's folder (``<store>/<stage>/<version-id>``); the same inputs,
parameters and code give the same id on any machine."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from typing import Any

from edopipe.core.records import canonical_json
from edopipe.errors import InputError
from edopipe.io.jsonio import ID_LENGTH, jsonable


def version_id(
    stage: str,
    inputs: Mapping[str, str] | Sequence[str],
    params: Mapping[str, Any],
    code_version: str,
) -> str:
    """Content address of a stage output: hash of input hashes, params and the code version.

    ``inputs`` maps input names to their content hashes (or is a plain list of hashes); the order
    they are given in does not matter.
    """
    if isinstance(inputs, Mapping):
        keyed: list[Any] = sorted([str(k), str(v)] for k, v in inputs.items())
    else:
        keyed = sorted(str(v) for v in inputs)
    payload = {
        "stage": stage,
        "code_version": str(code_version),
        "params": jsonable(params),
        "inputs": keyed,
    }
    try:
        text = canonical_json(payload)
    except (TypeError, ValueError) as err:
        raise InputError(
            f"The parameters of stage {stage!r} are not plain JSON data ({err}); use numbers, "
            "strings, booleans, lists and tables only."
        ) from err
    return hashlib.sha256(b"edopipe-version-v1\0" + text.encode()).hexdigest()[:ID_LENGTH]


def is_id(name: str) -> bool:
    """Whether ``name`` looks like a version id or content id (16 lowercase hex digits)."""
    return len(name) == ID_LENGTH and all(c in "0123456789abcdef" for c in name)
