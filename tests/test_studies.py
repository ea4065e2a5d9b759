"""The shipped studies (``studies/``) still run against the library: their study files load under the strict
schema, and their scripts import and name only what poecal has (a study script is run by hand, so a renamed
function or option would otherwise surface only in the next study run)."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest
from helpers import REPO

from poecal.jobs import study

STUDIES = REPO / "studies"


def poecal_names_used(path: Path) -> list[tuple[str, str]]:
    """(module, name) of every ``from poecal... import name`` and every ``alias.name`` on a poecal module bound by
    an import in the script."""
    tree = ast.parse(path.read_text())
    bound: dict[str, str] = {}
    used = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "poecal":
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if importlib.util.find_spec(node.module) and _is_module(full):
                    bound[a.asname or a.name] = full
                else:
                    used.append((node.module, a.name))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "poecal" and a.asname:
                    bound[a.asname] = a.name
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound:
            used.append((bound[node.value.id], node.attr))
    return used


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.parametrize("path", sorted(STUDIES.glob("*.toml")), ids=lambda p: p.name)
def test_every_study_file_loads(path):
    spec = study.load(path)
    assert spec["seeds"] >= 1 and spec["grids"]


@pytest.mark.parametrize("path", sorted(STUDIES.glob("*.py")), ids=lambda p: p.name)
def test_every_study_script_names_only_what_poecal_has(path):
    used = poecal_names_used(path)
    assert used, f"{path.name} uses nothing of poecal?"
    missing = [f"{m}.{n}" for m, n in used if not hasattr(importlib.import_module(m), n)]
    assert not missing, f"{path.name} names what poecal does not have: {missing}"
