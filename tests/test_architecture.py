"""The package's layout rules (``docs/design.md``), checked on the source.

* no module holds more than :data:`MAX_CODE_LINES` lines of code (docstrings, comments
  and blank lines aside);
* no private name (leading underscore) of one module is used by another module of the
  package (``from m import _x``, ``import m`` then ``m._x``);
* every sub-package face (``__init__.py``) declares ``__all__`` and each name in it
  exists;
* every old module path in :data:`plenoptrack._moved.MOVED` imports as the new module,
  with a :class:`DeprecationWarning` naming the new path, and no old path is still a
  file of the package.
"""

from __future__ import annotations

import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

import plenoptrack
from plenoptrack._moved import MOVED

SRC = Path(plenoptrack.__file__).resolve().parent
MAX_CODE_LINES = 500

MODULES = sorted(p for p in SRC.rglob("*.py") if "__pycache__" not in p.parts)


def _dotted(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _code_lines(path: Path) -> int:
    src = path.read_text()
    tree = ast.parse(src)
    skip: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef
                       | ast.AsyncFunctionDef) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            skip.update(range(body[0].lineno, body[0].end_lineno + 1))
    return sum(1 for i, line in enumerate(src.splitlines(), 1)
               if i not in skip and line.strip() and not line.strip().startswith("#"))


def test_no_module_is_longer_than_the_budget():
    long = {_dotted(p): n for p in MODULES if (n := _code_lines(p)) > MAX_CODE_LINES}
    assert not long, f"modules over {MAX_CODE_LINES} lines of code: {long}"


def _module_of(node: ast.ImportFrom, here: str) -> str:
    if node.level == 0:
        return node.module or ""
    base = here.split(".")[: -node.level]
    return ".".join(base + ([node.module] if node.module else []))


def _private_uses(path: Path, here: str | None = None) -> list[str]:
    """``module:name`` of every private name of another package module used in ``path``
    (the module ``here``, by default the dotted name of ``path``)."""
    here = here or _dotted(path)
    tree = ast.parse(path.read_text())
    aliases: dict[str, str] = {}  # local name -> package module
    found: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = _module_of(node, here if path.name != "__init__.py" else here + ".x")
            if not mod.startswith("plenoptrack"):
                continue
            for a in node.names:
                full = f"{mod}.{a.name}"
                if _is_module(full):
                    aliases[a.asname or a.name] = full
                elif a.name.startswith("_") and not a.name.startswith("__") and mod != here:
                    found.append(f"{mod}:{a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("plenoptrack"):
                    aliases[a.asname or a.name.split(".")[0]] = (
                        a.name if a.asname else a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") \
                and not node.attr.startswith("__"):
            target = _dotted_attr(node.value, aliases)
            if target and target != here and _is_module(target):
                found.append(f"{target}:{node.attr}")
    return found


def _dotted_attr(node: ast.AST, aliases: dict[str, str]) -> str | None:
    if isinstance(node, ast.Name):
        return aliases.get(node.id)
    if isinstance(node, ast.Attribute):
        base = _dotted_attr(node.value, aliases)
        return f"{base}.{node.attr}" if base else None
    return None


def _is_module(dotted: str) -> bool:
    rel = Path(*dotted.split("."))
    return ((SRC.parent / rel).with_suffix(".py").is_file()
            or (SRC.parent / rel / "__init__.py").is_file())


def test_no_private_name_is_used_across_modules():
    uses = {_dotted(p): u for p in MODULES if (u := _private_uses(p))}
    assert not uses, f"private names used across modules: {uses}"


FACES = [p for p in MODULES if p.name == "__init__.py" and p.parent != SRC]


@pytest.mark.parametrize("face", FACES, ids=[_dotted(p) for p in FACES])
def test_every_face_declares_its_public_names(face):
    mod = importlib.import_module(_dotted(face))
    assert hasattr(mod, "__all__"), f"{_dotted(face)} has no __all__"
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, f"{_dotted(face)}.__all__ names missing attributes: {missing}"


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_module_path_imports_the_new_module(old):
    assert not _is_module(old), f"{old} is still a file of the package"
    new = importlib.import_module(MOVED[old])
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert mod is new
    assert any(issubclass(w.category, DeprecationWarning) and MOVED[old] in str(w.message)
               for w in caught)


def test_the_checks_catch_what_they_look_for(tmp_path):
    """The checkers flag a long module and a private import (they can fail)."""
    long = tmp_path / "long.py"
    long.write_text('"""doc\nstring"""\n' + "x = 1\n" * (MAX_CODE_LINES + 1) + "# c\n\n")
    assert _code_lines(long) == MAX_CODE_LINES + 1
    probe = tmp_path / "probe.py"
    probe.write_text("from plenoptrack.camera import _thin\nimport plenoptrack.io as pio\n"
                     "from plenoptrack import lightfield\n"
                     "pio._private()\nlightfield._hidden\n")
    assert sorted(_private_uses(probe, "plenoptrack._probe")) == [
        "plenoptrack.camera:_thin", "plenoptrack.io:_private", "plenoptrack.lightfield:_hidden"]
