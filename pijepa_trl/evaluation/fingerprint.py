"""Digests of code and of plain data: what an evaluation unit's cached result depends on.

:func:`code_digest` hashes a module and the ``pijepa_trl`` modules it imports,
transitively (a static walk of their ``import`` statements), with docstrings and
comments left out: editing a report, a docstring or an unrelated module keeps
the cached results, and editing the code a unit runs does not. No library does
this: ``importlib`` finds a module's file, but what its results depend on is its
code, not its bytes (``hashlib`` of the file would re-run everything on a comment).
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
from collections.abc import Mapping
from functools import cache, lru_cache
from pathlib import Path

import torch


def module_file(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return Path(spec.origin) if spec is not None and spec.origin else None


def imported_modules(tree: ast.AST) -> tuple[set[str], set[str]]:
    """(modules, packages) of ``pijepa_trl`` a module imports, local imports included.

    ``packages`` are the parents of the imported modules: their ``__init__``
    runs, so their code counts, but what they re-export is not followed.
    """
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("pijepa_trl"))
        elif (
            isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("pijepa_trl")
        ):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)  # submodules
    parents = set()
    for name in found:
        parts = name.split(".")
        parents.update(".".join(parts[:i]) for i in range(1, len(parts)))
    return found, parents


def code_of(tree: ast.AST) -> str:
    """The module's code without docstrings (comments are not in the AST).

    Every bare string statement goes, not only the first of a body: the field
    docstrings of dataclasses (attribute docstrings) do nothing at run time either.
    """
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if not isinstance(body, list):
            continue
        for i, statement in enumerate(body):
            if (
                isinstance(statement, ast.Expr)
                and isinstance(statement.value, ast.Constant)
                and isinstance(statement.value.value, str)
            ):
                body[i] = ast.Pass()
    return ast.dump(tree, annotate_fields=False)


def parsed_module(path: Path) -> tuple[frozenset[str], frozenset[str], str]:
    """One file's (imported ``pijepa_trl`` modules, their packages, code without docstrings).

    Parsed once per version of the file (its modification time and size): the units'
    digests walk mostly the same modules, and parsing them was most of a digest's time.
    """
    stat = path.stat()
    return _parse(path, stat.st_mtime_ns, stat.st_size)


@cache
def _parse(path: Path, mtime_ns: int, size: int) -> tuple[frozenset[str], frozenset[str], str]:
    tree = ast.parse(path.read_text())
    modules, packages = imported_modules(tree)
    return frozenset(modules), frozenset(packages), code_of(tree)  # code_of edits the tree


@lru_cache(maxsize=16)
def code_digest(entries: tuple[str, ...], leaves: tuple[str, ...] = ()) -> str:
    """SHA-256 of the code of ``entries`` and every ``pijepa_trl`` module they import, transitively.

    ``leaves`` count with their own code only (their imports are not followed).
    Docstrings and comments are left out: editing them re-runs nothing.
    """
    hashed: dict[str, Path] = {}
    todo = [(name, True) for name in entries] + [(name, False) for name in leaves]
    expanded: set[str] = set()
    while todo:
        name, follow = todo.pop()
        path = module_file(name)
        if path is None or path.suffix != ".py":
            continue
        hashed[name] = path
        if not follow or name in expanded:
            continue
        expanded.add(name)
        modules, packages, _ = parsed_module(path)
        todo += [(m, True) for m in modules] + [(p, False) for p in packages]
    h = hashlib.sha256()
    for name in sorted(hashed):
        h.update(name.encode())
        h.update(parsed_module(hashed[name])[2].encode())
    return h.hexdigest()


def plain_digest(h, value) -> None:
    """Feed plain data (dicts, lists, tensors, numbers, strings) into the hash ``h``, exactly."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"tensor{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    elif isinstance(value, Mapping):
        for key in sorted(value, key=str):
            h.update(f"key:{key}".encode())
            plain_digest(h, value[key])
    elif isinstance(value, (list, tuple)):
        h.update(f"list{len(value)}".encode())
        for item in value:
            plain_digest(h, item)
    else:
        h.update(json.dumps(value, default=str).encode())


__all__ = [
    "code_digest",
    "code_of",
    "imported_modules",
    "module_file",
    "parsed_module",
    "plain_digest",
]
