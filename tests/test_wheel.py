"""The installed wheel works outside the source tree: built from a copy of the sources, installed into a fresh
virtual environment (its dependencies seen through a ``.pth`` file naming this interpreter's site-packages, so
that no download is needed; the new environment's own site-packages, with the wheel, comes first), and run
from another folder: ``poecal --version``, ``poecal demo`` and ``poecal simulate --robot dyros_jet`` read the
shipped datasets from the installed package."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

from helpers import REPO

from poecal import __version__

IGNORE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache",
                                "poecal-demo", "results", "*.pyc")


def run(*args, cwd, **kw):
    r = subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{args}: {r.stderr[-3000:]}"
    return r


def test_wheel_installs_and_runs_outside_the_source_tree(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    dist = tmp_path / "dist"
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, src, cwd=tmp_path)
    wheels = list(dist.glob("poecal-*.whl"))
    assert len(wheels) == 1, wheels
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", venv, cwd=tmp_path)
    py, exe = venv / "bin" / "python", venv / "bin" / "poecal"
    site = Path(run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp_path).stdout.strip())
    here = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (site / "_poecal_test_dependencies.pth").write_text("\n".join(here) + "\n")
    run(py, "-m", "pip", "install", "--no-deps", "-q", wheels[0], cwd=tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = run(py, "-c", "import poecal, poecal.datasets as d; print(poecal.__file__); print(d.root())",
                cwd=elsewhere).stdout.split()
    assert all(Path(p).resolve().is_relative_to(venv.resolve()) for p in where), where  # the wheel, not the sources
    assert run(exe, "--version", cwd=elsewhere).stdout.strip() == f"poecal {__version__}"
    assert run(py, "-m", "poecal", "--version", cwd=elsewhere).stdout.strip() == f"poecal {__version__}"
    run(exe, "demo", "--out", "demo", cwd=elsewhere)
    summ = json.loads((elsewhere / "demo" / "summary.json").read_text())
    assert summ["rank"] > 0 and (elsewhere / "demo" / "report.html").is_file()
    # the monitor's C templates ship as package data
    run(exe, "codegen", "--result", "demo", "--out", "c", cwd=elsewhere)
    assert "int poecal_monitor_solve(" in (elsewhere / "c" / "poecal_monitor.h").read_text()
    run(exe, "simulate", "--robot", "dyros_jet", "--duration", "4", "--out", "sim", cwd=elsewhere)
    assert (elsewhere / "sim" / "joints.csv").is_file()
    # the real tracker file ships too
    run(exe, "calibrate-tracker", "--urdf", Path(where[1]) / "tiago_qualisys" / "tiago_48_schunk.urdf",
        "--base", "base_footprint", "--tool", "wrist_ft_tool_link", "--measurements",
        Path(where[1]) / "tiago_qualisys" / "qualysis_base_hand_calibration.csv", "--out", "tiago", "--no-report",
        cwd=elsewhere)
    assert json.loads((elsewhere / "tiago" / "summary.json").read_text())["postures"] == 34
    # and the real iCub walk with its licence notes, and its robot setup
    shipped = {p.name for p in (Path(where[1]) / "icub_walking").iterdir()}
    assert shipped == {p.name for p in (REPO / "datasets" / "icub_walking").iterdir()}, shipped
    run(py, "-c", "from poecal import datasets; from poecal.geometry.robot import Robot; "
                  "Robot.load(datasets.robot_spec('icub'))", cwd=elsewhere)
