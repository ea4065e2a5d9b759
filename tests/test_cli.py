"""The command line: output of the runnable example and one-line errors without tracebacks."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DYROS = REPO / "datasets" / "dyros_jet" / "nominal.urdf"


def run(*args):
    return subprocess.run([sys.executable, "-m", "poecal.cli", *args], capture_output=True, text=True, cwd=REPO)


def test_chain_command_prints_the_chain():
    r = run("chain", "--urdf", str(DYROS), "--from", "L_Sole", "--to", "Camera")
    assert r.returncode == 0, r.stderr
    assert "6 joints, 48 parameters" in r.stdout
    assert "block camera_mount" in r.stdout and "[ 0.       0.       0.524" in r.stdout


def test_bad_input_is_one_line_without_traceback(tmp_path):
    r = run("chain", "--urdf", str(DYROS), "--from", "L_sole", "--to", "Camera")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert "unknown link 'L_sole'; closest names: L_Sole" in r.stderr
    bad = tmp_path / "b.urdf"
    bad.write_text("<robot><link name='a'>")
    r = run("chain", "--urdf", str(bad), "--from", "a", "--to", "b")
    assert r.returncode == 2 and "malformed XML" in r.stderr and "Traceback" not in r.stderr
    r = run("chain", "--urdf", str(DYROS), "--from", "L_Sole", "--to", "Camera", "--freeze", "L_KneePitch")
    assert r.returncode == 2 and "expected JOINT=VALUE" in r.stderr
