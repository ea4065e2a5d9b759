"""Studies: a tiny grid end to end, killed midway and resumed, and on a Dask LocalCluster, same rows."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from poecal.jobs import study
from poecal.errors import InputError

TINY = """
[study]
name = "tiny"
seeds = 1

[fixed]
duration_s = 3.0
actual = "random"

[grid]
noise_level = [0.5, 2.0]
pairs = ["consecutive", "span"]
"""


def deterministic(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=list(study.TIMING_COLUMNS)).sort_values("trial_id").reset_index(drop=True)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    (d / "tiny.toml").write_text(TINY)
    return study.load(d / "tiny.toml"), d


@pytest.fixture(scope="module")
def reference(tiny):
    spec, d = tiny
    out = d / "serial"
    assert study.run(spec, out, workers=1, progress=False) == 4
    return deterministic(study.read(out))


def test_study_rows(reference):
    assert len(reference) == 4 and reference.trial_id.is_unique
    assert (reference.status != "failed").all(), reference.error.tolist()
    for col in ("noise_level", "pairs", "seed", "rank", "condition_number", "heldout_err_pos_mm_calibrated",
                "heldout_err_pos_mm_nominal", "random_err_pos_mm_calibrated", "heldout_pred_std_pos_mm",
                "iterations", "status", "error"):
        assert col in reference.columns
    # consecutive pairs suit this increment noise (span pairs accumulate it: see studies/pairs.toml)
    cons = reference[reference.pairs == "consecutive"]
    assert (cons.heldout_err_pos_mm_calibrated < cons.heldout_err_pos_mm_nominal).all()


def test_rerun_skips_finished_trials(tiny, reference):
    spec, d = tiny
    assert study.run(spec, d / "serial", workers=1, progress=False) == 0
    pd.testing.assert_frame_equal(deterministic(study.read(d / "serial")), reference)


def test_process_pool_gives_the_same_rows(tiny, reference):
    spec, d = tiny
    study.run(spec, d / "pool", workers=2, progress=False)
    pd.testing.assert_frame_equal(deterministic(study.read(d / "pool")), reference)


def test_killed_run_resumes_without_lost_or_duplicated_rows(tiny, reference):
    spec, d = tiny
    out = d / "killed"
    cmd = [sys.executable, "-m", "poecal.cli", "study", "run", str(d / "tiny.toml"), "--out", str(out),
           "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("trial-*.parquet"))) < 1:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # mid-run: at least one trial done, others in flight or pending
    proc.wait()
    done = len(list(out.glob("trial-*.parquet")))
    assert 1 <= done < 4
    for part in out.glob("trial-*.parquet"):  # every file that exists is complete
        assert len(pd.read_parquet(part)) == 1
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{4 - done} trial(s) run now, {done} already finished" in r.stdout
    pd.testing.assert_frame_equal(deterministic(study.read(out)), reference)


def test_dask_local_cluster_gives_the_same_rows(tiny, reference):
    distributed = pytest.importorskip("dask.distributed")  # in the test extra; always installed by .ci/run
    spec, d = tiny
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  scheduler_port=0) as cluster, distributed.Client(cluster) as client:
        study.run(spec, d / "dask", client=client, progress=False)
    pd.testing.assert_frame_equal(deterministic(study.read(d / "dask")), reference)


def test_summarize_tables_and_plots(tiny, reference):
    spec, d = tiny
    table = study.summarize(d / "serial")
    assert set(study.varying_factors(study.read(d / "serial"))) == {"noise_level", "pairs"}
    assert len(table) == 4 and (table.trials == 1).all() and (table.failed == 0).all()
    assert "heldout_err_pos_mm_calibrated_median" in table.columns
    assert (d / "serial" / "_summary" / "summary.csv").exists()
    for f in ("noise_level", "pairs"):
        assert (d / "serial" / "_summary" / f"effect_{f}.png").read_bytes().startswith(b"\x89PNG")
    # readable with plain pandas
    assert len(pd.read_parquet(d / "serial")) == 4


def test_failed_trials_are_rows_with_an_error(tmp_path):
    (tmp_path / "bad.toml").write_text('[study]\nseeds = 1\n[fixed]\nduration_s = 2.0\nsolver = "gn"\n'
                                       '[grid]\nbounds_mm = [5.0]\nbounds_mrad = [5.0]\n')
    spec = study.load(tmp_path / "bad.toml")
    study.run(spec, tmp_path / "out", progress=False)
    df = study.read(tmp_path / "out")
    assert df.status.tolist() == ["failed"] and "bounds need solver='ipopt'" in df.error[0]


def test_clock_offset_modes():
    """A 30 ms camera lag: estimated (auto) within its std, as the command would; ignored (zero), it spoils
    the fit; an unknown mode is a failed row that says so."""
    base = {**study.DEFAULTS, "duration_s": 8.0, "clock_offset_s": 0.03, "seed": 7}
    rows = {m: study.run_trial({**base, "clock_offset_mode": m}) for m in ("auto", "zero", "nonsense")}
    auto, zero = rows["auto"], rows["zero"]
    assert auto["status"] == "converged" and zero["status"] == "converged", (auto["error"], zero["error"])
    assert abs(auto["clock_offset_err_s"]) < 3 * auto["clock_offset_std_s"] < 0.01
    assert auto["heldout_err_pos_mm_calibrated"] < 0.5 * zero["heldout_err_pos_mm_calibrated"]
    assert rows["nonsense"]["status"] == "failed" and "use known, zero or auto" in rows["nonsense"]["error"]


def test_bad_study_files(tmp_path):
    cases = {
        "[study]\nseeds = 0\n": r"\[study\] seeds = 0; it must be a positive whole number",
        "[study]\nseeds = 100000000\n": "at most 1000 seeds",
        "[study]\nseed = 'abc'\n": r"\[study\] seed = 'abc'; it must be a non-negative whole number",
        "[study]\nseedz = 3\n": r"unknown key 'seedz' in \[study\] \(did you mean 'seed' or 'seeds'\?\)",
        "[fixd]\nsolver = 'gn'\n": r"unknown table \[fixd\] \(did you mean 'fixed'",
        "[grid]\nnoise_levl = [1]\n": r"unknown factor 'noise_levl' in \[grid\] \(did you mean 'noise_level'",
        "[grid]\nnoise_level = 1\n": "must be a non-empty list",
        "[grid]\nnoise_level = ['high']\n": "noise_level = 'high'; it must be a finite number",
        "[grid]\nsolver = ['newton']\n": "solver = 'newton'; use one of gn, lm, ipopt",
        "[fixed]\nduration_s = -3.0\n": "duration_s = -3.0; it must not be negative",
        "[fixed]\nsolver='gn'\n[grid]\nsolver = ['lm']\n": "both fixed and in the grid",
        "[grid]\nnoise_level = " + str(list(range(400))) + "\nradius_m = " + str(list(range(1, 400))) + "\n":
            "more than 100000 trials",
        "[study\n": "invalid TOML",
    }
    for text, match in cases.items():
        (tmp_path / "s.toml").write_text(text)
        with pytest.raises(InputError, match=match):
            study.load(tmp_path / "s.toml")
    (tmp_path / "latin1.toml").write_bytes(b"[study]\nname = '\xe9t\xe9'\n")
    with pytest.raises(InputError, match="not UTF-8"):
        study.load(tmp_path / "latin1.toml")
    with pytest.raises(InputError, match="is a folder"):
        study.load(tmp_path)
    with pytest.raises(InputError, match="no trial results"):
        study.read(tmp_path)


def test_shipped_studies_load():
    root = Path(__file__).resolve().parent.parent / "studies"
    counts = {p.stem: len(study.trials(study.load(p))) for p in sorted(root.glob("*.toml"))}
    assert counts == {"clock": 27, "estimator": 324, "identifiability": 12, "noise": 15, "pairs": 15, "solvers": 33}


def test_a_folder_holds_one_study_definition(tiny, reference, tmp_path):
    """An edited grid rerun into the same folder is refused (its rows would mix with the removed levels'), or
    with fresh started again; a file or a dangling link as --out is a one-line error."""
    import shutil

    from helpers import one_line_error, run_cli

    spec, d = tiny
    out = tmp_path / "copy"
    shutil.copytree(d / "serial", out)
    edited = TINY.replace("noise_level = [0.5, 2.0]", "noise_level = [0.5]")
    (tmp_path / "edited.toml").write_text(edited)
    spec2 = study.load(tmp_path / "edited.toml")
    with pytest.raises(InputError, match="holds 4 trial\\(s\\) of another definition \\(study 'tiny'\\)"):
        study.run(spec2, out, workers=1, progress=False)
    assert len(study.read(out)) == 4  # refused before anything changed
    assert study.run(spec2, out, workers=1, progress=False, fresh=True) == 2
    rows = deterministic(study.read(out))
    assert len(rows) == 2 and set(rows.noise_level) == {0.5}
    pd.testing.assert_frame_equal(rows, reference[reference.noise_level == 0.5].reset_index(drop=True))
    assert study.run(spec2, out, workers=1, progress=False) == 0  # the same definition resumes as before
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "link_to_file").symlink_to(tmp_path / "a_file")
    for target, says in (("a_file", "is a file, not a folder"), ("link_to_file", "is a file, not a folder"),
                         ("dangling", "which does not exist")):
        r = run_cli("study", "run", tmp_path / "edited.toml", "--out", tmp_path / target, "--quiet")
        assert one_line_error(r) and says in r.stderr, r.stderr
    r = run_cli("study", "run", tmp_path / "edited.toml", "--out", d / "serial", "--quiet")
    assert one_line_error(r) and "--fresh to remove them" in r.stderr, r.stderr
