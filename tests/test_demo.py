"""The demo on a shortened walk, and the report it writes."""

import base64
import json
import re
import subprocess
import sys

import pytest

from poecal import demo, report
from poecal.errors import InputError

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sys.executable, "-m", "poecal.cli", "demo", "--out", str(out), "--duration", "8"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "held-out walk" in r.stdout and "random configurations" in r.stdout and "report" in r.stdout
    assert "simulating DYROS-JET" in r.stderr  # progress
    return out


def test_demo_beats_nominal_on_the_held_out_walk(demo_dir):
    s = json.loads((demo_dir / "summary.json").read_text())
    ev = s["evaluation"]
    assert ev["held-out walk"]["calibrated_mm"] < 0.5 * ev["held-out walk"]["nominal_mm"]
    assert ev["random configurations"]["calibrated_mm"] <= ev["random configurations"]["nominal_mm"]
    assert ev["training"]["calibrated_mm"] < ev["training"]["nominal_mm"]
    for name in ("calibrated.urdf", "parameters.parquet", "pairs.parquet", "history.parquet", "summary.json",
                 "inputs/joints.csv", "inputs/camera.tum", "inputs/actual.urdf", "inputs/meta.json"):
        assert (demo_dir / name).exists(), name


def test_report_embeds_all_five_figures(demo_dir):
    page = (demo_dir / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == 5
    for b64 in images:
        assert base64.b64decode(b64).startswith(PNG)
    for name in report.FIGURES:
        assert (demo_dir / f"{name}.png").read_bytes().startswith(PNG)
    assert "unidentified directions" in page and "L_Sole_joint" in page


def test_report_command_regenerates(demo_dir):
    (demo_dir / "support.png").unlink()
    (demo_dir / "report.html").unlink()
    r = subprocess.run([sys.executable, "-m", "poecal.cli", "report", str(demo_dir)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (demo_dir / "support.png").exists() and (demo_dir / "report.html").exists()


def test_report_of_a_non_result_folder(tmp_path):
    with pytest.raises(InputError, match="not a poecal result folder"):
        report.render(tmp_path)
    r = subprocess.run([sys.executable, "-m", "poecal.cli", "report", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "not a poecal result folder" in r.stderr and "Traceback" not in r.stderr


def test_demo_library_call_is_deterministic(tmp_path):
    a = demo.run(tmp_path / "a", duration_s=4.0, seed=3)
    b = demo.run(tmp_path / "b", duration_s=4.0, seed=3)
    assert a["evaluation"] == b["evaluation"]
