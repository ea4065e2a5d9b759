"""The layering the developers' guide promises, checked on the source: imports point down only, and no module
uses another module's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import poecal

ROOT = Path(poecal.__file__).resolve().parent
TESTS = Path(__file__).resolve().parent
#: Lower layers first; a module may import its own layer and those below it.
LAYERS = {"errors": 0, "files": 0, "options": 0, "linalg": 0, "__version__": 0, "geometry": 1, "walking": 2,
          "datasets": 2, "estimation": 3, "simulate": 3, "inverse_kinematics": 3, "physics": 3, "planning": 3.5, "outputs": 4, "jobs": 5,
          "cli": 6, "__main__": 7}  # (``python -m poecal``: the command itself)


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


def _module_graph() -> dict[str, set[str]]:
    """poecal module -> the poecal modules it imports (``from pkg import module`` resolved to the module)."""
    graph = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        module = ".".join(rel.parts[:-1] if path.name == "__init__.py" else rel.parts)
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        deps = set()
        for target, names, _ in _imports(path, package):
            for name in names or [None]:
                full = f"{target}.{name}" if name else target
                if (ROOT.parent / Path(*full.split("."))).with_suffix(".py").exists():
                    deps.add(full)
                elif (ROOT.parent / Path(*target.split("."))).with_suffix(".py").exists() or target == "poecal":
                    deps.add(target)
        deps.discard(module)
        graph[module] = deps
    return graph


def test_no_job_imports_another_job():
    """A job reads options, calls the library and writes files: what two jobs share lives below them."""
    wrong = [f"{m} imports {d}" for m, deps in _module_graph().items() if m.startswith("poecal.jobs.")
             for d in deps if d.startswith("poecal.jobs.")]
    assert not wrong, wrong


def test_no_import_cycles():
    """Within a layer too, imports form no cycle (at module level or inside functions)."""
    graph = _module_graph()
    state, cycles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph.get(m, ())):
            if d == "poecal":
                continue
            if state.get(d) == "open":
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_the_graph_sees_the_imports():
    """The checks above read real edges: the calibrate job imports the calibration, the planner's excitation
    its constraints."""
    graph = _module_graph()
    assert "poecal.estimation.calibration" in graph["poecal.jobs.calibrate"]
    assert "poecal.planning.constraints" in graph["poecal.planning.excitation"]


def test_every_module_declares_its_public_names():
    """``__all__`` in every module, naming only what it defines or re-exports on purpose, and only names that
    exist."""
    import importlib

    missing, wrong = [], []
    for path in ROOT.rglob("*.py"):
        if path.name == "__main__.py":  # importing it runs the command
            continue
        rel = path.relative_to(ROOT.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if path.name == "__init__.py" else rel.parts)
        module = importlib.import_module(name)
        if not hasattr(module, "__all__"):
            missing.append(name)
            continue
        wrong += [f"{name}.{n}" for n in module.__all__ if not hasattr(module, n)]
    assert not missing and not wrong, (missing, wrong)


def test_the_package_exports_a_small_api():
    """``poecal`` exports a handful of names, each resolving to its owner; a module has one import path."""
    import importlib

    assert len(poecal.__all__) <= 30
    for name in poecal.__all__:
        assert getattr(poecal, name) is not None, name
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("poecal.urdf")  # only poecal.geometry.urdf
    with pytest.raises(AttributeError):
        poecal.no_such_name


def test_no_module_or_function_is_too_long():
    """No module over 700 lines, no function over 100: a reader sees a concept, not a grab-bag."""
    long = []
    for path in ROOT.rglob("*.py"):
        text = path.read_text()
        if text.count("\n") > 700:
            long.append(f"{path.relative_to(ROOT)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 100:
                long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {node.end_lineno - node.lineno + 1}")
    assert not long, long
