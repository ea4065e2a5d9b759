"""The demo on a shortened walk, and the report it writes."""

import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from poecal.jobs import demo
from poecal.outputs import report
from poecal.errors import InputError

from helpers import run_cli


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


def test_report_embeds_every_figure_and_answers_the_questions(demo_dir):
    page = (demo_dir / "report.html").read_text()
    images = dict(re.findall(r'<figure id="fig-([a-z_]+)">(<svg .*?</svg>)', page, flags=re.S))
    assert list(images) == list(report.FIGURES) and len(images) == 5
    for name, svg in images.items():  # each figure drawn inline, and the same as its file, well-formed XML
        assert ET.fromstring(svg).tag == "{http://www.w3.org/2000/svg}svg"
        assert (demo_dir / f"{name}.svg").read_text() == svg
        assert svg.count("<path") > 3, name
    bare = page.replace('xmlns="http://www.w3.org/2000/svg"', "")  # the SVG namespace's name is not fetched
    assert "http://" not in bare and "https://" not in bare  # nothing fetched from outside
    # the verdict, the determined combinations (with the truth in simulation), the error distributions
    s = json.loads((demo_dir / "summary.json").read_text())
    assert f"This motion determines {s['rank']} of the 90" in page and "poecal plan" in page
    assert "if this one was planned already, plan a longer one" in page  # the advice holds for a planned motion too
    assert "directions not determined, by name" in page and "L_Sole_joint" in page
    import pandas as pd

    d = pd.read_parquet(demo_dir / "directions.parquet")
    assert len(d) == s["rank"] and (d.std_mm > 0).all() and d.std_mm.is_monotonic_increasing
    z = (d.estimate_mm - d.actual_mm) / d.std_mm  # the truth lies within the reported std, as it should
    assert np.mean(np.abs(z) <= 2) >= 0.75
    ev = pd.read_parquet(demo_dir / "evaluation.parquet")
    assert set(ev.kind) == {"held-out walk", "random configurations"} and (ev.pred_std_pos_mm > 0).all()
    assert s["demo"]["same_as"].startswith("poecal calibrate --urdf inputs/nominal.urdf")


def test_report_command_regenerates(demo_dir):
    (demo_dir / "support.svg").unlink()
    (demo_dir / "report.html").unlink()
    r = run_cli("report", demo_dir)
    assert r.returncode == 0, r.stderr
    assert (demo_dir / "support.svg").exists() and (demo_dir / "report.html").exists()


def test_report_of_a_non_result_folder(tmp_path):
    with pytest.raises(InputError, match="not a poecal result folder"):
        report.render(tmp_path)
    r = run_cli("report", tmp_path)
    assert r.returncode == 2 and "not a poecal result folder" in r.stderr and "Traceback" not in r.stderr


def test_demo_library_call_is_deterministic(tmp_path):
    a = demo.run(tmp_path / "a", duration_s=4.0, seed=3)
    b = demo.run(tmp_path / "b", duration_s=4.0, seed=3)
    assert a.extra["evaluation"] == b.extra["evaluation"]


def test_the_demo_command_it_names_gives_the_same_calibration(demo_dir, tmp_path):
    """One set of numbers: ``poecal calibrate`` on the demo's inputs, as the demo's summary writes it, gives
    the same parameters, iterations and determined directions."""
    import shlex

    import pandas as pd

    s = json.loads((demo_dir / "summary.json").read_text())
    args = shlex.split(s["demo"]["same_as"].replace("OUT", str(tmp_path / "again")))[1:]
    r = run_cli(*args, cwd=demo_dir)
    assert r.returncode == 0, r.stderr
    again = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert (again["iterations"], again["rank"], again["solver_status"]) == (s["iterations"], s["rank"],
                                                                            s["solver_status"])
    a = pd.read_parquet(demo_dir / "parameters.parquet").calibrated.to_numpy()
    b = pd.read_parquet(tmp_path / "again" / "parameters.parquet").calibrated.to_numpy()
    # the demo calibrates from memory, the command from the files it wrote: the camera.tum quaternions make the
    # poses orthonormal again (they differ by ~5e-15), which the estimator's stopping rule turns into ~1e-9
    np.testing.assert_allclose(b, a, atol=1e-8)


def test_a_long_walks_distribution_is_drawn_through_few_quantiles():
    """The report draws a cumulative distribution through at most CDF_POINTS quantiles: the same curve (within
    one quantile step) for the 3600 pairs of a 120 s walk, a ninth of the drawing."""
    from poecal.outputs import report

    x = np.random.default_rng(0).lognormal(size=3600)
    xs, ys = report.cdf_points(x)
    assert len(xs) <= report.CDF_POINTS and xs[0] == x.min() and xs[-1] == x.max() and ys[-1] == 1.0
    exact = np.searchsorted(np.sort(x), xs, side="right") / x.size
    np.testing.assert_allclose(ys, exact, atol=0, rtol=0)  # every drawn point lies on the exact distribution
    gaps = np.diff(ys)
    assert gaps.max() <= 1.0 / (report.CDF_POINTS - 1) + 1.0 / x.size


def test_the_report_of_a_walk_without_truth_describes_only_the_training_panel(tmp_path, walk_files):
    """A calibration from logs alone (no truth to compare with): one error panel, and a caption that says so,
    not the held-out and random panels of a simulation's report; direction labels end on whole terms."""

    r = run_cli("calibrate", "--robot", "dyros_jet", "--joints", walk_files / "joints.csv", "--poses",
                walk_files / "camera.tum", "--out", tmp_path / "cal")
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "cal" / "report.html").read_text()
    assert report.TRAINING_ONLY_CAPTION in text and "random configurations are against" not in text
    assert report.short_label("+0.5*a.wx " * 20).endswith(" ...")
    # a validation into the result folder reaches its report
    r = run_cli("validate", "--result", tmp_path / "cal", "--joints", walk_files / "joints.csv", "--poses",
                walk_files / "camera.tum")
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "cal" / "report.html").read_text()
    assert "validation note" in text and "training check" in text and "validation verdict" in text
