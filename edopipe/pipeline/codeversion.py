"""A stage's code version: a hash of the source of every module it runs, found statically.

A stage names the library modules it calls (``edopipe.sim.run``, ``edopipe.datasets.export``);
:func:`code_version` follows every import of the same top-level package from there, at module
level and inside functions, and hashes the source of each module it reaches together with the
non-Python files beside it (the C++ sources compiled at run time, schemas). A module added
later, or a module split into several, is covered as soon as something the stage runs imports
it: no list of modules to keep up to date.

Imports are read with :mod:`ast` from the files, so versioning imports nothing (torch and
pybullet stay unloaded until a stage runs). Importing ``a.b.c`` runs ``a/__init__.py`` and
``a/b/__init__.py``: their source is hashed, but their own imports are followed only when a
module imports a name from the package itself (``from a.b import name``), since only then does
the stage use what they import. Imports built at run time (``importlib.import_module``) are not
seen; name such a module as a root.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from edopipe.errors import ConfigError

# Files beside a module that are not its code, or that a build writes next to it.
_NOT_CODE = {".py", ".pyc", ".pyo", ".so", ".pyd", ".dll", ".dylib", ".o", ".typed"}


@dataclass(frozen=True)
class _Module:
    name: str
    path: Path
    package: bool  # an __init__.py


def _root_dir(top: str) -> Path:
    spec = importlib.util.find_spec(top)  # a top-level name: imports nothing
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError(f"Cannot find the package {top} to version a stage.")
    return Path(next(iter(spec.submodule_search_locations)))


def _locate(name: str) -> _Module | None:
    """The file of module ``name`` inside its top-level package, or None if there is none."""
    top, *rest = name.split(".")
    base = _root_dir(top).joinpath(*rest)
    if (base / "__init__.py").is_file():
        return _Module(name, base / "__init__.py", True)
    if base.with_suffix(".py").is_file():
        return _Module(name, base.with_suffix(".py"), False)
    return None


@cache
def _imports(
    source: bytes, name: str, package: bool
) -> tuple[tuple[str, tuple[str, ...] | None], ...]:
    """``(module, None)`` for each ``import module`` in the ``source`` of module ``name``, and
    ``(module, names)`` for each ``from module import names`` (cached by the source)."""
    tree = ast.parse(source, filename=name)
    here = name if package else name.rpartition(".")[0]
    found: list[tuple[str, tuple[str, ...] | None]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = here.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            found.append((module, tuple(alias.name for alias in node.names)))
    return tuple(found)


def _closure(roots: Iterable[str]) -> list[_Module]:
    """Every module of the roots' top-level packages that the roots reach, sorted by name."""
    tops = {r.split(".")[0] for r in roots}
    seen: dict[str, _Module] = {}
    followed: set[str] = set()
    todo = list(roots)
    for r in roots:
        if _locate(r) is None:
            raise ConfigError(f"Cannot find the module {r} to version a stage.")
    while todo:
        name = todo.pop()
        if name.split(".")[0] not in tops or name in followed:
            continue
        mod = _locate(name)
        if mod is None:
            continue
        parts = name.split(".")
        for k in range(1, len(parts)):  # the packages above it run their __init__.py
            parent = _locate(".".join(parts[:k]))
            if parent is not None:
                seen.setdefault(parent.name, parent)
        seen[name] = mod
        followed.add(name)
        for module, names in _imports(mod.path.read_bytes(), name, mod.package):
            if module.split(".")[0] not in tops:
                continue
            if names is None:
                todo.append(module)
                continue
            subs = [n for n in names if n != "*" and _locate(f"{module}.{n}") is not None]
            todo += [f"{module}.{n}" for n in subs]
            if len(subs) < len(names):  # names defined in the module itself: it runs
                todo.append(module)
            else:
                located = _locate(module)
                if located is not None:
                    seen.setdefault(module, located)  # imported from, not run for its names
    return [seen[k] for k in sorted(seen)]


def modules_of(*roots: str) -> list[str]:
    """The names of the modules :func:`code_version` hashes for ``roots``, sorted."""
    return [m.name for m in _closure(roots)]


def code_version(*roots: str, manual: str = "1") -> str:
    """``<manual>+<hash>``: the hash covers every module the ``roots`` reach and their files.

    Editing any of them, or any file beside them that is not Python (such as a C++ source
    compiled at run time), changes the version, so a cached output is never reused across a
    code change. ``manual`` is bumped by hand for a change that no hashed file shows.
    """
    h = hashlib.sha256(b"edopipe-code-v2\0" + manual.encode() + b"\0")
    mods = _closure(roots)
    root_dirs = {_root_dir(m.name.split(".")[0]) for m in mods}
    data: set[Path] = set()
    for m in mods:
        h.update(m.name.encode() + b"\0" + m.path.read_bytes() + b"\0")
        data.update(
            p
            for p in m.path.parent.iterdir()
            if p.is_file() and p.suffix not in _NOT_CODE and not p.name.startswith(".")
        )
    for p in sorted(data):
        top = next((r for r in root_dirs if p.is_relative_to(r)), p.parent)
        h.update(p.relative_to(top).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return f"{manual}+{h.hexdigest()[:12]}"
