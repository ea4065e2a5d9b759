"""The layering the developers' guide promises, checked on the source: imports point down only, and no module
uses another module's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import poecal

ROOT = Path(poecal.__file__).resolve().parent
TESTS = Path(__file__).resolve().parent
#: Lower layers first; a module may import its own layer and those below it.
LAYERS = {"errors": 0, "files": 0, "options": 0, "linalg": 0, "__version__": 0, "geometry": 1, "walking": 2,
          "datasets": 2, "estimation": 3, "simulate": 3, "outputs": 4, "jobs": 5, "cli": 6}


def _imports(path: Path, package: str):
    """(target module, imported names) of every ``from ... import`` of poecal in a file."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == "poecal" or target.startswith("poecal."):
                yield target, [a.name for a in node.names], [a.asname or a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("poecal"):
                    yield a.name, [], [a.asname or a.name]


def _layer(target: str, name: str | None = None) -> tuple[str, int]:
    parts = target.split(".")[1:] + ([name] if name else [])
    top = parts[0] if parts else "__init__"
    return top, LAYERS.get(top, -1)


def _private_uses(path: Path, package: str) -> list[str]:
    """``from poecal.x import _name`` and ``x._name`` on a poecal module bound in this file."""
    out, modules = [], set()
    for target, names, bound in _imports(path, package):
        for n, b in zip(names, bound):
            if n.startswith("_") and not n.startswith("__"):
                out.append(f"{path.name}: from {target} import {n}")
            modules.add(b)
        if not names:
            modules.update(bound)
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            out.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr}")
    return out


def test_imports_point_down_only():
    wrong = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        module = ".".join(rel.parts)
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        own, own_rank = _layer(module)
        if own == "__init__":
            continue
        for target, names, _ in _imports(path, package):
            for name in names or [None]:
                top, rank = _layer(target, name if target == "poecal" else None)
                if top != own and rank > own_rank:
                    wrong.append(f"{module} imports {target}{'.' + name if name else ''} (layer {top})")
    assert not wrong, wrong


def test_no_module_uses_another_modules_private_names():
    found = []
    for path in list(ROOT.rglob("*.py")) + list(TESTS.glob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("") if ROOT in path.parents else Path("tests") / path.stem
        module = ".".join(rel.parts)
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        found += _private_uses(path, package)
    assert not found, found


def test_every_public_module_name_resolves():
    import importlib

    for name, package in poecal.MODULES.items():
        target = f"poecal.{package}.{name}" if package else f"poecal.{name}"
        assert importlib.import_module(target) is importlib.import_module(f"poecal.{name}"), name
