"""The README's Python example runs as printed and calibrates exactly on its noise-free poses."""

import os
import re
from pathlib import Path

import numpy as np

from poecal.estimation import evaluate
from poecal.geometry import urdf

REPO = Path(__file__).resolve().parent.parent


def test_readme_python_example_runs(tmp_path, capsys):
    text = (REPO / "README.md").read_text()
    block = re.search(r"<!-- example: tests/test_readme.py runs this block -->\n```python\n(.*?)```", text, re.S)
    assert block, "the README's Python example is missing its marker"
    code = block.group(1).replace('"datasets/', f'"{REPO}/datasets/')
    cwd = os.getcwd()
    os.chdir(tmp_path)  # the example writes leg_calibrated.urdf next to itself
    try:
        scope: dict = {}
        exec(compile(code, "README.md", "exec"), scope)
    finally:
        os.chdir(cwd)
    assert capsys.readouterr().out.strip() == "converged 24 identified directions"
    # the exported URDF reproduces the actual leg's relative poses (noise-free poses: exact recovery)
    build = {"leg": ("Camera", "L_Sole")}
    exported = urdf.build_model(urdf.load(tmp_path / "leg_calibrated.urdf"), build).chains["leg"]
    actual = urdf.build_model(urdf.load(REPO / "datasets/dyros_jet/actual.urdf"), build)
    lim = urdf.joint_limits(urdf.load(REPO / "datasets/dyros_jet/nominal.urdf"), exported.joint_names)
    qa, qb = (evaluate.random_configurations(lim, 100, s) for s in (1, 2))
    err = evaluate.model_errors(exported, qa, qb, exported.nominal, actual.nominal)[0]
    assert err.max() < 1e-6 and np.isfinite(err).all()


def test_ci_runs_exactly_the_readme_test_command():
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```\n(python3 -m venv .venv && .*?)\n```", text)
    assert len(blocks) == 2, blocks  # the demo command and the test command
    demo, tests = blocks
    assert demo.endswith("poecal demo") and tests.endswith("python -m pytest")
    ci = [ln for ln in (REPO / ".ci" / "run").read_text().splitlines() if ln and not ln.startswith(("#", "set ", "cd "))]
    # the one step before it: clang for the generated C's second compiler, installed when it can be
    assert ci[-1] == tests and ci[0].startswith("if ! command -v clang") and ci[-2] == "fi", ci
    assert all("clang" in ln for ln in ci[:-2] if ln.strip() != "|| echo \"clang could not be installed: the generated "
               "C is compiled with gcc and g++ only\"")
    assert "installs clang first" in text
