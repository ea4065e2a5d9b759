"""Attacks and accidents: the kernel cache (foreign owners, write bits, planted and corrupt libraries, unusable
folders), results that are all-or-nothing (kill -9 while writing, a failed run, wrong destinations), silently
wrong inputs caught, and the readers fuzzed."""

from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import DYROS_DIR, one_line_error, preload_commands, run_cli

from poecal import datasets
from poecal.estimation import compiled, kernel_cache
from poecal.geometry import urdf
from poecal.jobs import study
from poecal.walking import data
from poecal.errors import InputError

NEEDS_CC = pytest.mark.skipif(kernel_cache.compiler() is None, reason="no C compiler")  # gcc ships here


def kernel_in(cache: Path, extra_env=None, code=None) -> subprocess.CompletedProcess:
    """Load the paper chain's kernel in a fresh process with ``cache`` as POECAL_CACHE."""
    code = code or ("import warnings\nwarnings.simplefilter('always')\nfrom poecal import datasets\nfrom poecal.estimation import compiled, kernel_cache\n"
                    "f, ok = compiled.kernel(datasets.paper_left_chain())\nprint('compiled' if ok else 'vm')\n")
    env = {**os.environ, "POECAL_CACHE": str(cache), **(extra_env or {})}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)


@pytest.fixture(scope="module")
def warm_cache(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache") / "poecal"
    r = kernel_in(cache)
    assert r.returncode == 0 and r.stdout.strip() == "compiled", r.stderr
    return cache


# ------------------------------------------------------------------------------------------------------------
# the kernel cache


@NEEDS_CC
def test_cache_folder_is_private(warm_cache):
    assert (warm_cache.stat().st_mode & 0o777) == 0o700
    libs = list(warm_cache.glob("*.so"))
    assert libs and all((p.stat().st_mode & 0o077) == 0 for p in libs + list(warm_cache.glob("*.json")))


@NEEDS_CC
def test_a_cache_others_can_write_is_refused(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o777)
    os.chmod(shared, 0o777)  # as under umask 002 on a shared POECAL_CACHE
    r = kernel_in(shared)
    assert r.returncode != 0 and "writable by group or others" in r.stderr and "chmod go-w" in r.stderr
    if os.geteuid() == 0:  # root can give the folder to another user
        os.chmod(shared, 0o700)
        os.chown(shared, 12345, 12345)
        r = kernel_in(shared)
        assert r.returncode != 0 and "belongs to uid 12345, not to you" in r.stderr


@NEEDS_CC
def test_a_planted_library_never_runs(warm_cache, tmp_path):
    """Another user's library with a constructor, swapped in for a cached kernel: its digest does not match the
    one recorded at build time, so it is rebuilt, never loaded; the run says so."""
    cache = tmp_path / "poecal"
    subprocess.run(["cp", "-a", str(warm_cache), str(cache)], check=True)
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.c"
    evil.write_text(f'#include <stdio.h>\n__attribute__((constructor)) static void x(void) {{\n'
                    f'  FILE* f = fopen("{marker}", "w"); if (f) fclose(f); }}\n')
    so = next(cache.glob("poecal_hoisted_*.so"))
    subprocess.run([kernel_cache.compiler(), "-shared", "-fPIC", str(evil), "-o", str(so)], check=True)
    os.chmod(so, 0o600)
    r = kernel_in(cache)
    assert r.returncode == 0 and r.stdout.strip() == "compiled", r.stderr
    assert "does not match its recorded digest; rebuilding it" in r.stderr
    assert not marker.exists()
    assert kernel_in(cache).stderr.count("rebuilding") == 0  # rebuilt once, verified afterwards


@NEEDS_CC
def test_a_truncated_library_is_rebuilt_not_a_crash(warm_cache, tmp_path):
    cache = tmp_path / "poecal"
    subprocess.run(["cp", "-a", str(warm_cache), str(cache)], check=True)
    so = next(cache.glob("poecal_hoisted_*.so"))
    so.write_bytes(so.read_bytes()[:4096])  # a half-written file (a crash before the rename, a full disk)
    r = kernel_in(cache)
    assert r.returncode == 0 and r.stdout.strip() == "compiled" and "rebuilding" in r.stderr, r.stderr


@NEEDS_CC
@pytest.mark.parametrize("case", ["file", "proc"])
def test_an_unusable_cache_falls_back_to_a_private_temporary_one(tmp_path, case):
    if case == "file":
        bad = tmp_path / "afile"
        bad.write_text("not a folder")
        r = kernel_in(bad)
    else:
        env = {"HOME": "/proc", "XDG_CACHE_HOME": ""}
        r = kernel_in(Path(""), {**env, "POECAL_CACHE": ""})
    assert r.returncode == 0 and r.stdout.strip() == "compiled", r.stderr
    assert "compiling into a temporary folder for this run" in r.stderr and "Traceback" not in r.stderr


@NEEDS_CC
@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders; needs an unprivileged user")
def test_a_read_only_cache_serves_its_kernels(warm_cache, tmp_path):
    cache = tmp_path / "poecal"
    subprocess.run(["cp", "-a", str(warm_cache), str(cache)], check=True)
    os.chmod(cache, 0o500)
    try:
        r = kernel_in(cache)
        assert r.returncode == 0 and r.stdout.strip() == "compiled" and "temporary" not in r.stderr
    finally:
        os.chmod(cache, 0o700)


@NEEDS_CC
def test_a_full_cache_disk_says_once_that_the_kernels_run_slower(tmp_path):
    """Compiled, but the library cannot be written (ENOSPC): the virtual machine serves, said once per run."""
    code = ("import errno, warnings\nwarnings.simplefilter('always')\nfrom poecal import datasets\nfrom poecal.estimation import compiled, kernel_cache\nfrom poecal.geometry import urdf\n"
            "def full(path, data):\n    raise OSError(errno.ENOSPC, 'No space left on device', str(path))\n"
            "kernel_cache._write_durably = full\n"
            "ok1 = compiled.kernel(datasets.paper_left_chain())[1]\n"
            f"m = urdf.build_model(urdf.load({str(DYROS_DIR / 'nominal.urdf')!r}), {{'right': ('R_Sole', 'Camera')}})\n"
            "ok2 = compiled.kernel(m.chains['right'])[1]\nprint(ok1, ok2)\n")
    r = kernel_in(tmp_path / "poecal", code=code)
    assert r.returncode == 0 and r.stdout.strip() == "False False", r.stderr
    assert r.stderr.count("virtual machine for this run") == 1 and "No space left on device" in r.stderr, r.stderr
    assert not list((tmp_path / "poecal").glob("*.so"))


def test_kernel_keys_name_the_cpu():
    """-march=native code is keyed by the CPU: another machine sharing the folder builds its own."""
    chain = datasets.paper_left_chain()
    key = compiled.structure_key(chain, "hoisted")
    assert "-march=native" in kernel_cache.CFLAGS and kernel_cache.cpu_identity()
    kernel_cache.cpu_identity.cache_clear()
    real = kernel_cache.cpu_identity
    try:
        kernel_cache.cpu_identity = lambda: "another cpu"
        assert compiled.structure_key(chain, "hoisted") != key
    finally:
        kernel_cache.cpu_identity = real


# ------------------------------------------------------------------------------------------------------------
# results are all-or-nothing


def calibrate_args(walk, out, *extra):
    return ("calibrate", "--urdf", walk / "nominal.urdf", "--joints", walk / "joints.csv", "--poses",
            walk / "camera.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
            "--out", out, "--no-report", *extra)


def test_swapped_contact_columns_are_named_as_the_cause(walk_files, tmp_path):
    """Contact forces given right foot first: every "support" sole is the swinging one, the fit is refused, and
    the refusal names the swapped --contacts columns first (tried on the data: read the other way the residuals
    at nominal are the noise's); in the right order the same file calibrates."""
    import pandas as pd

    from poecal.geometry.robot import Robot, RobotSpec

    robot = Robot.load(RobotSpec.from_dir(DYROS_DIR))
    joints = pd.read_csv(walk_files / "joints.csv")
    chains = robot.support.chains
    z = {side: chains[side].fk(joints[list(chains[side].joint_names)].to_numpy())[:, 2, 3] for side in ("left", "right")}
    lift = z["left"] - z["right"]  # the pelvis over the left sole higher: the left foot carries the robot
    joints["left_fz"] = np.where(lift > 0.05, 300.0, np.where(lift < -0.05, 2.0, 150.0))
    joints["right_fz"] = np.where(lift < -0.05, 300.0, np.where(lift > 0.05, 2.0, 150.0))
    joints.to_csv(tmp_path / "joints.csv", index=False)
    args = ["calibrate", "--robot", DYROS_DIR, "--joints", tmp_path / "joints.csv", "--poses",
            walk_files / "camera.tum", "--contact-threshold", "30", "--no-report"]
    assert run_cli(*args, "--contacts", "left_fz", "right_fz", "--out", tmp_path / "ok").returncode == 0
    r = run_cli(*args, "--contacts", "right_fz", "left_fz", "--out", tmp_path / "swapped")
    assert one_line_error(r) and "likely causes: the --contacts columns are swapped" in r.stderr, r.stderr
    assert not (tmp_path / "swapped").exists()


def assert_complete(folder: Path) -> str:
    """The folder is one whole result: every file matches the manifest, nothing else is inside; returns
    the run's identity (the summary's wall time)."""
    from poecal.outputs import results

    res = results.read(folder)  # verifies every file's digest
    listed = set(res.manifest["entries"]) | set(res.manifest["derived"]) | {results.MANIFEST}
    assert set(os.listdir(folder)) == listed
    return str(res.summary["wall_time_s"])


def killed_while_writing(args: list[str], delay_s: float) -> None:
    """``poecal ARGS`` in a child forked from this process (its modules loaded: the delay counts from the
    command's start, not the interpreter's), every file it writes 0.15 s slower, killed with SIGKILL after
    ``delay_s``."""
    import poecal.cli
    from poecal import files

    preload_commands()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            real = files.write_text

            def slow(target, text):
                time.sleep(0.15)
                real(target, text)

            files.write_text = slow
            poecal.cli.main(args)
        finally:
            os._exit(0)
    time.sleep(delay_s)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)


def test_a_run_killed_while_writing_leaves_the_old_or_the_new_result(walk_files, tmp_path):
    out = tmp_path / "result"
    r = run_cli(*calibrate_args(walk_files, out))
    assert r.returncode == 0, r.stderr
    old = assert_complete(out)
    seen = {"old": 0, "new": 0}
    args = [str(a) for a in calibrate_args(walk_files, out)]
    for delay in (0.05, 0.2, 0.4, 0.6, 0.8, 1.0, 1.3, 1.9, 2.8):
        killed_while_writing(args, delay)
        now = assert_complete(out)
        seen["old" if now == old else "new"] += 1
        old = now
        strays = [q.name for q in out.iterdir() if q.name.endswith(".tmp")]
        assert not strays
    print(f"kill -9 at 9 points: {seen}")
    assert seen["old"] >= 1  # killed before the swap: the old result stands
    # leftovers of killed runs beside the folder are removed by the next run into it
    r = run_cli(*calibrate_args(walk_files, out))
    assert r.returncode == 0 and not [q for q in tmp_path.iterdir() if q.name.startswith(".result.poecal-")]


def test_a_failed_run_changes_nothing(walk_files, tmp_path):
    out = tmp_path / "result"
    assert run_cli(*calibrate_args(walk_files, out)).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = run_cli(*calibrate_args(walk_files, out, "--epsilon", "0.5"))  # too few pairs: fails after reading
    assert one_line_error(r)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_wrong_destinations_are_refused_before_any_work(walk_files, tmp_path):
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "clock_offset.parquet").write_text("a user's own file")
    for out, match in ((tmp_path / "a_file", "is a file, not a folder"),
                       (tmp_path / "dangling", "is a symbolic link to"),
                       (walk_files, "holds the input"),
                       (mine, "is not empty and is not a poecal result folder")):
        t = time.perf_counter()
        r = run_cli(*calibrate_args(walk_files, out))
        assert one_line_error(r) and match in r.stderr, r.stderr
        assert time.perf_counter() - t < 20  # refused at once, not after the fit
    assert (mine / "clock_offset.parquet").read_text() == "a user's own file"
    assert (tmp_path / "a_file").read_text() == "x"


def test_a_result_folder_describes_one_run(walk_files, tmp_path):
    """A second run replaces the first completely (no stale report, no profile of an earlier clock search);
    a file the user put into a result folder stops the next run instead of being deleted."""
    out = tmp_path / "result"
    assert run_cli(*calibrate_args(walk_files, out, "--clock-offset", "auto")).returncode == 0
    assert (out / "clock_offset.parquet").exists()
    assert run_cli(*calibrate_args(walk_files, out)).returncode == 0
    assert not (out / "clock_offset.parquet").exists()
    assert_complete(out)
    (out / "notes.txt").write_text("mine")
    r = run_cli(*calibrate_args(walk_files, out))
    assert one_line_error(r) and "holds files this result did not write (notes.txt)" in r.stderr
    assert (out / "notes.txt").read_text() == "mine"


# ------------------------------------------------------------------------------------------------------------
# silently wrong inputs


@pytest.fixture(scope="module")
def wrong_inputs(walk_files, tmp_path_factory):
    import pandas as pd

    d = tmp_path_factory.mktemp("wrong")
    lines = (walk_files / "camera.tum").read_text().splitlines()
    wxyz = [ln if ln.startswith("#") else " ".join(np.array(ln.split())[[0, 1, 2, 3, 7, 4, 5, 6]]) for ln in lines]
    (d / "wxyz.tum").write_text("\n".join(wxyz) + "\n")
    j = pd.read_csv(walk_files / "joints.csv")
    swap = {c: ("R_" + c[2:] if c.startswith("L_") else "L_" + c[2:] if c.startswith("R_") else c) for c in j.columns}
    j.rename(columns=swap).to_csv(d / "swapped.csv", index=False)
    mm = [ln if ln.startswith("#") else " ".join([ln.split()[0]] + [str(float(v) * 1e3) for v in ln.split()[1:4]]
                                                 + ln.split()[4:]) for ln in lines]
    (d / "mm.tum").write_text("\n".join(mm) + "\n")
    return d


@pytest.mark.parametrize("case,cause", [
    ("wxyz", "quaternions are w x y z"),
    ("swapped", "joint columns are swapped"),
    ("mm", "positions are millimetres"),
    ("knee", "a wrong camera link"),
    ("base", "a wrong camera link"),
    ("lag", "camera clock is off by about"),
])
def test_wrong_inputs_are_errors_naming_the_likely_cause(walk_files, wrong_inputs, tmp_path, case, cause):
    args = list(calibrate_args(walk_files, tmp_path / "out"))
    if case in ("wxyz", "mm"):
        args[args.index("--poses") + 1] = wrong_inputs / f"{case}.tum"
    elif case == "swapped":
        args[args.index("--joints") + 1] = wrong_inputs / "swapped.csv"
    elif case in ("knee", "base"):
        args[args.index("--camera") + 1] = {"knee": "L_KneePitch_Link", "base": "base_link"}[case]
    else:
        args += ["--clock-offset", "0.06"]
    r = run_cli(*args)
    assert one_line_error(r) and "the data contradict the model" in r.stderr and cause in r.stderr, r.stderr
    assert ("--accept-misfit" in r.stderr or "no calibration explains them" in r.stderr)
    assert not (tmp_path / "out").exists()
    if case == "wxyz":  # accepted on purpose: written, with the warning recorded
        r = run_cli(*args, "--accept-misfit")
        assert r.returncode == 0 and "poecal: warning: the data contradict the model" in r.stderr
        assert "quaternions are w x y z" in json.loads((tmp_path / "out" / "summary.json").read_text())["misfit"]


def test_a_frozen_joint_that_moves_and_bad_numbers_are_errors(walk_files, tmp_path):
    for extra, match in ((("--freeze", "L_KneePitch=0"), "frozen at 0 but the log has it at"),
                         (("--epsilon", "-0.05"), "'-0.05' must be positive"),
                         (("--noise-std", "nanmm,0.1mrad"), "positive finite length"),
                         (("--bandwidth", "inf"), "not a finite number")):
        r = run_cli(*calibrate_args(walk_files, tmp_path / "o", *extra))
        assert one_line_error(r) and match in r.stderr, r.stderr


# ------------------------------------------------------------------------------------------------------------
# parsing and the smaller cases


def chain_urdf(n_links: int, deep: bool) -> str:
    """A URDF of n links: one deep chain, or a star of n - 1 links on the root."""
    links = "".join(f'<link name="l{k}"/>' for k in range(n_links))
    joints = "".join(f'<joint name="j{k}" type="revolute"><parent link="l{k - 1 if deep else 0}"/>'
                     f'<child link="l{k}"/><origin xyz="0 0 0.01"/><axis xyz="0 0 1"/>'
                     f'<limit lower="-1" upper="1"/></joint>' for k in range(1, n_links))
    return f'<robot name="big">{links}{joints}</robot>'


def test_large_and_deep_urdfs_parse(tmp_path):
    """40k links and a 20k-deep chain (quadratic parsing took minutes); a chain through 20k joints builds."""
    for n, deep in ((40_000, False), (20_000, True)):
        p = tmp_path / f"big_{deep}.urdf"
        p.write_text(chain_urdf(n, deep))
        d = urdf.load(p)
        assert len(d.links) == n and d.root == "l0"
    up, down = urdf.path_joints(d, "l0", "l19999")
    assert up == [] and len(down) == 19_999
    cyclic = chain_urdf(5, True).replace('<link name="l0"/>', '<link name="l0"/><link name="x"/>') \
        .replace('<parent link="l0"/>', '<parent link="l4"/>').replace("</robot>", "") + \
        '<joint name="jx" type="fixed"><parent link="x"/><child link="l0"/></joint></robot>'
    (tmp_path / "cycle.urdf").write_text(cyclic)
    with pytest.raises(InputError, match="cycle|exactly one root"):
        urdf.load(tmp_path / "cycle.urdf")


def test_export_with_transmissions_comments_and_character_references(tmp_path):
    """Real URDFs name joints inside <transmission> blocks and comment joints out; names may be written with
    character references. The export edits the kinematic joint and nothing else."""
    text = (DYROS_DIR / "nominal.urdf").read_text()
    trans = ('<transmission name="t"><type>transmission_interface/SimpleTransmission</type>'
             '<joint name="L_KneePitch"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>'
             '<actuator name="m"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>\n'
             '<!-- <joint name="L_HipPitch" type="revolute"><origin xyz="9 9 9"/></joint> -->\n')
    text = text.replace("<robot", "<!-- a comment --><robot", 1)
    text = text.replace('<joint name="L_HipYaw"', trans + '<joint name="L_HipYaw"', 1)
    text = text.replace('name="L_AnkleRoll"', 'name="&#76;_AnkleRoll"')  # L written as a character reference
    p = tmp_path / "real.urdf"
    p.write_text(text)
    robot = urdf.load(p)
    assert "L_AnkleRoll" in robot.joints
    model = urdf.build_model(robot, {"left": ("L_Sole", "Camera")})
    params = model.nominal + np.random.default_rng(0).uniform(-0.01, 0.01, model.n_params)
    out = urdf.export(model, params, tmp_path / "cal.urdf")
    again = urdf.build_model(urdf.load(out), {"left": ("L_Sole", "Camera")})
    np.testing.assert_allclose(again.nominal, params, atol=1e-12)
    new = out.read_text()
    assert trans.split("\n")[0] in new and '<origin xyz="9 9 9"/>' in new and "&#76;_AnkleRoll" in new


def test_a_tum_file_with_a_byte_order_mark(tmp_path):
    p = tmp_path / "bom.tum"
    p.write_text("\ufeff# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", encoding="utf-8")
    assert data.read_poses(p).time_s.size == 2


def test_nanosecond_stamps_are_named(tmp_path):
    t = 1.7e18 + np.arange(50) * 5e6
    (tmp_path / "j.csv").write_text("time,a\n" + "\n".join(f"{int(x)},{np.sin(k / 9)}" for k, x in enumerate(t)))
    with pytest.raises(InputError, match=r"looks like ns: set time_unit='ns'"):
        data.read_joints(tmp_path / "j.csv", ["a"])
    log = data.read_joints(tmp_path / "j.csv", ["a"], time_unit="ns")
    np.testing.assert_allclose(np.diff(log.time_s), 0.005, rtol=1e-4)  # float64 resolves epoch ns to 256 ns


def test_a_report_of_names_with_dollars_and_backslashes(tmp_path):
    """Joint names are drawn as plain text, never read as matplotlib math."""
    text = (DYROS_DIR / "nominal.urdf").read_text().replace('"L_KneePitch"', '"$\\foo$_knee"')
    (tmp_path / "odd.urdf").write_text(text)
    from poecal import simulate as S
    from poecal.geometry.robot import Robot, RobotSpec

    spec = RobotSpec(tmp_path / "odd.urdf", "L_Sole", "R_Sole", "Camera")
    robot = Robot.load(spec)
    sim = S.simulate(robot, S.Gait(duration_s=4.0), S.Noise.preset("paper"), seed=1, actual=S.random_actual(robot.model, 1))
    S.write(sim, tmp_path / "walk")
    out = tmp_path / "res"
    r = run_cli("calibrate", "--urdf", tmp_path / "odd.urdf", "--joints", tmp_path / "walk" / "joints.csv",
                "--poses", tmp_path / "walk" / "camera.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                "--camera", "Camera", "--out", out, "--noise-std", "0.115mm,0.058mrad")
    assert r.returncode == 0, r.stderr
    assert "$\\foo$_knee" in (out / "report.html").read_text() or "$\\foo$_knee".replace("\\", "&#x5C;") in \
        (out / "report.html").read_text()


@pytest.mark.parametrize("prefix", ["int", "main", "casadi", "9lives", "__"])
def test_codegen_prefixes_that_are_keywords(tmp_path, prefix):
    from poecal.outputs import codegen

    model = urdf.build_model(urdf.load(DYROS_DIR / "nominal.urdf"), {"left": ("L_Sole", "Camera")})
    written = codegen.generate(model, tmp_path / "c", prefix=prefix)
    assert all(p.exists() for p in written)


def test_study_workers_exit_when_the_run_is_killed(tmp_path):
    (tmp_path / "s.toml").write_text("[study]\nseeds = 4\n[fixed]\nduration_s = 15.0\n[grid]\nnoise_level = [1.0]\n")
    p = subprocess.Popen([sys.executable, "-m", "poecal.cli", "study", "run", str(tmp_path / "s.toml"), "--out",
                          str(tmp_path / "out"), "--workers", "2", "--quiet"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)

    def children(pid):
        try:
            return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
        except OSError:
            return []

    deadline = time.time() + 60
    workers = []
    while time.time() < deadline and len(workers) < 2:
        time.sleep(0.2)
        workers = [c for c in children(p.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(workers) >= 2
    p.send_signal(signal.SIGKILL)  # the parent only, as a crash or an OOM kill would
    p.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{w}").exists() and
                                         "Z" not in Path(f"/proc/{w}/stat").read_text().split()[2] for w in workers):
        time.sleep(0.2)
    alive = [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in Path(f"/proc/{w}/stat").read_text().split()[2]]
    for w in alive:
        os.kill(w, signal.SIGKILL)
    assert not alive


# ------------------------------------------------------------------------------------------------------------
# fuzzing the readers

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FUZZ = settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck))
GOOD_TUM = b"# t\n0 0 0 0 0 0 0 1\n0.1 0.01 0 0 0 0 0.1 0.995\n0.2 0.02 0 0 0 0 0.2 0.98\n"
GOOD_CSV = b"time,a,b\n0,0.1,0.2\n0.005,0.11,0.21\n0.01,0.12,0.22\n0.015,0.13,0.23\n0.02,0.14,0.24\n"
GOOD_URDF = (b'<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="revolute"><parent link="a"/>'
             b'<child link="b"/><origin xyz="0 0 1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1"/>'
             b'</joint></robot>')


def mutated(seed_bytes: bytes):
    """Random edits of a valid file: flips, deletions, insertions of interesting bytes, truncation."""
    pieces = st.sampled_from([b"nan", b"inf", b"-", b"1e308", b",", b" ", b"\n", b"#", b"\xff", b"\x00", b'"', b"<",
                              b">", b"&#76;", b"<!DOCTYPE x>", "\ufeff".encode(), b"e", b"0x1"])

    @st.composite
    def edit(draw):
        b = bytearray(seed_bytes)
        for _ in range(draw(st.integers(1, 6))):
            if not b:
                break
            k = draw(st.integers(0, len(b) - 1))
            op = draw(st.integers(0, 3))
            if op == 0:
                b[k] = draw(st.integers(0, 255))
            elif op == 1:
                del b[k: k + draw(st.integers(1, 8))]
            elif op == 2:
                b[k:k] = draw(pieces)
            else:
                b = b[:k]
        return bytes(b)

    return edit()


def only_input_errors(fn, path: Path, content: bytes):
    path.write_bytes(content)
    try:
        fn(path)
    except InputError as e:
        assert "\n" not in str(e)


@FUZZ
@given(mutated(GOOD_TUM))
def test_fuzz_tum(tmp_path_factory, content):
    only_input_errors(data.read_poses, tmp_path_factory.getbasetemp() / "f.tum", content)


def test_a_huge_quaternion_component_is_one_line_without_a_numpy_warning(tmp_path):
    # what the fuzzing found: a component of 1e200 overflowed in the norm's square (a RuntimeWarning before
    # the right error)
    path = tmp_path / "huge.tum"
    path.write_bytes(GOOD_TUM.replace(b"0.1 0.995", b"1e200 0.995"))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match=r"row 3 quaternion norm is inf, not 1"):
            data.read_poses(path)


@FUZZ
@given(mutated(GOOD_CSV))
def test_fuzz_joint_csv(tmp_path_factory, content):
    only_input_errors(lambda p: data.read_joints(p, ["a", "b"]), tmp_path_factory.getbasetemp() / "f.csv", content)


@FUZZ
@given(mutated(GOOD_URDF))
def test_fuzz_urdf(tmp_path_factory, content):
    only_input_errors(urdf.load, tmp_path_factory.getbasetemp() / "f.urdf", content)


@FUZZ
@given(mutated(b'[study]\nseeds = 2\n[fixed]\nduration_s = 4.0\n[grid]\nnoise_level = [0.5, 1.0]\n'))
def test_fuzz_study_files(tmp_path_factory, content):
    only_input_errors(lambda p: study.trials(study.load(p)), tmp_path_factory.getbasetemp() / "f.toml", content)


@FUZZ
@given(mutated(GOOD_TUM.replace(b" ", b",").replace(b"# t", b"timestamp,tx,ty,tz,qx,qy,qz,qw")))
def test_fuzz_pose_csv(tmp_path_factory, content):
    only_input_errors(data.read_poses, tmp_path_factory.getbasetemp() / "f.csv", content)


@pytest.mark.parametrize("estimator", [("--prior", "2mm,4mrad"), ("--max-std", "2"), ("--prior-groups", "joint"),
                                       ("--prior-groups", "component")], ids=lambda e: " ".join(e))
def test_every_estimator_option_deploys_and_monitors(walk_files, tmp_path, estimator):
    """A result of any estimator option gives its monitor (the prior it was calibrated with) and the C."""
    from poecal.outputs import results
    from poecal.estimation.monitoring import MonitorOptions
    from poecal.outputs.stored import monitor_of
    from poecal.geometry.robot import Robot

    out = tmp_path / "result"
    r = run_cli(*calibrate_args(walk_files, out, *estimator))
    assert r.returncode == 0, r.stderr
    res = results.read(out)
    robot = Robot.load(res.robot_spec("calibrated"))
    mon = monitor_of(res, robot, MonitorOptions())
    std = np.sqrt(np.diag(mon.covariance))
    if res.summary["estimator"]["kind"] != "truncate":  # the monitor trusts the model as the fit did
        np.testing.assert_allclose(std, np.asarray(res.columns("parameters")["std"], float), rtol=0.02)
    if estimator[0] == "--prior":  # the first link, which relative poses cannot see, keeps the fixed 2 mm / 4 mrad
        rot = np.array([n.rsplit(".", 1)[1].startswith("w") for n in robot.model.param_names[:6]])
        np.testing.assert_allclose(std[:6], np.where(rot, 4e-3, 2e-3), rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(mon.covariance) > 0)
    r = run_cli("monitor", "--result", out, "--joints", walk_files / "joints.csv", "--poses",
                walk_files / "camera.tum", "--out", tmp_path / "monitor")
    assert r.returncode == 0 and "no change" in r.stdout, r.stderr
    if estimator[0] == "--prior":  # the C of the same result (the kernels are the same for every estimator)
        r = run_cli("codegen", "--result", out, "--out", out / "c")
        assert r.returncode == 0 and "poecal_monitor.h (init/update/solve)" in r.stdout, r.stderr
        assert "<prefix>" not in r.stdout


def test_codegen_and_others_refuse_a_poecal_folder_of_another_kind(walk_files, tmp_path):
    """The manifest says what a poecal folder holds: no command replaces a folder of another kind."""
    out = tmp_path / "result"
    assert run_cli(*calibrate_args(walk_files, out)).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = run_cli("codegen", "--result", out, "--out", out)
    assert one_line_error(r) and "holds the input" in r.stderr, r.stderr
    r = run_cli("simulate", "--robot", DYROS_DIR, "--duration", "2", "--out", out)
    assert one_line_error(r) and "holds a poecal walking calibration result" in r.stderr, r.stderr
    other = tmp_path / "other"
    assert run_cli(*calibrate_args(walk_files, other)).returncode == 0
    r = run_cli("codegen", "--result", out, "--out", other)
    assert one_line_error(r) and "holds a poecal walking calibration result" in r.stderr, r.stderr
    sim = tmp_path / "sim"
    assert run_cli("simulate", "--robot", DYROS_DIR, "--duration", "3", "--out", sim).returncode == 0
    r = run_cli(*calibrate_args(walk_files, sim))
    assert one_line_error(r) and "holds a poecal simulated walk" in r.stderr, r.stderr
    assert run_cli("codegen", "--result", out, "--out", out / "c").returncode == 0  # inside the result: derived
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name not in ("c", "manifest.json")} == {
        k: v for k, v in before.items() if k != "manifest.json"}


def test_devices_and_named_pipes_are_refused_not_read(walk_files, tmp_path):
    """/dev/zero has no end (it slipped past the URDF size limit) and a named pipe blocks until written."""
    fifo = tmp_path / "joints.csv"
    os.mkfifo(fifo)
    args = list(calibrate_args(walk_files, tmp_path / "out"))
    for flag, path, what in (("--urdf", "/dev/zero", "a character device"), ("--joints", fifo, "a named pipe"),
                             ("--poses", fifo, "a named pipe")):
        a = list(args)
        a[a.index(flag) + 1] = path
        r = run_cli(*a)
        assert one_line_error(r) and f"not a regular file ({what})" in r.stderr, r.stderr
    for reader, what in ((lambda: urdf.load(fifo), "URDF"), (lambda: data.read_poses(fifo), "camera pose"),
                         (lambda: study.load(fifo), "study (TOML)")):
        with pytest.raises(InputError, match=f"not a regular file \\(a named pipe\\); give the {re.escape(what)} file"):
            reader()


def plan_args(urdf_path, out, *extra):
    return ("plan", "--urdf", urdf_path, "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
            "--pelvis", "base_link", "--duration", "15", "--out", out, *extra)


def test_plan_options_beyond_the_robot_or_the_machine_are_refused_at_once(tmp_path):
    """Each was a CasADi assertion, a broadcast error, a 521 GiB allocation or a run without end."""
    import re as re_mod

    nominal = DYROS_DIR / "nominal.urdf"
    text = nominal.read_text()
    no_limits = tmp_path / "no_limits.urdf"
    no_limits.write_text(re_mod.sub(r'<limit lower="[^"]*" upper="[^"]*"', "<limit", text, count=3))
    slow = tmp_path / "slow.urdf"
    slow.write_text(text.replace('velocity="3"', 'velocity="1e-9"'))
    cases = [
        (plan_args(no_limits, tmp_path / "p"), "(and 2 more) has no <limit lower upper>"),
        (plan_args(nominal, tmp_path / "p", "--limit-margin", "10"), "give a margin from 0 to 0.5 rad"),
        (plan_args(nominal, tmp_path / "p", "--limit-margin", "0.49"), "leaves empty: give a smaller --limit-margin"),
        (plan_args(nominal, tmp_path / "p", "--velocity", "1e-6"), "needs"),
        (plan_args(slow, tmp_path / "p"), "check the URDF's velocity limits (rad/s)"),
        (plan_args(nominal, tmp_path / "p", "--duration", "1e6"), "duration_s is 1e+06; at most 600"),
        (plan_args(nominal, tmp_path / "p", "--rate", "1e6"), "rate_hz is 1e+06; at most 1000"),
        (plan_args(nominal, tmp_path / "p", "--camera-rate", "1e6"), "camera_rate_hz is 1e+06; at most 1000"),
        (plan_args(nominal, tmp_path / "p", "--seed", "-1"), "'-1' must not be negative"),
        (("simulate", "--robot", DYROS_DIR, "--seed", "-3", "--out", tmp_path / "s"), "'-3' must not be negative"),
        (("demo", "--seed", "-1", "--out", tmp_path / "d"), "'-1' must not be negative"),
    ]
    args = list(plan_args(nominal, tmp_path / "p"))
    args[args.index("--camera") + 1] = "L_KneePitch_Link"
    cases.append((args, "the camera link 'L_KneePitch_Link' is on a leg"))
    for a, says in cases:
        t = time.perf_counter()
        r = run_cli(*a)
        assert one_line_error(r) and says in r.stderr, (a, r.stderr)
        assert time.perf_counter() - t < 30, a  # before the work, not after it
    assert not (tmp_path / "p").exists() and not (tmp_path / "s").exists()


def test_parquet_joint_logs_with_integer_nanosecond_stamps(walk_files, tmp_path):
    """ROS stamps as int64 nanoseconds since 1970 (1.7e18, beyond float64's exact integers) read as the same
    log as seconds in a CSV: 256 ns resolution, far below a joint period."""
    import pandas as pd

    names = urdf.load(walk_files / "nominal.urdf").joints
    df = pd.read_csv(walk_files / "joints.csv")
    joint_names = [c for c in df.columns if c != "time" and c in names]
    ref = data.read_joints(walk_files / "joints.csv", joint_names)
    epoch_ns = 1_700_000_000_000_000_000
    df["time"] = np.round(df["time"].to_numpy() * 1e9).astype(np.int64) + epoch_ns
    df.to_parquet(tmp_path / "joints.parquet")
    log = data.read_joints(tmp_path / "joints.parquet", joint_names, time_unit="ns")
    np.testing.assert_allclose(log.time_s - epoch_ns * 1e-9, ref.time_s, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(log.q, ref.q)


def test_a_bad_cell_is_named_in_its_own_column_when_the_order_differs_from_the_urdf(tmp_path):
    path = tmp_path / "joints.csv"
    path.write_text("b_joint,time,a_joint\n0.1,0.00,0.2\n0.1,0.01,0.2\n0.1,0.02,oops\n0.1,0.03,0.2\n")
    with pytest.raises(InputError, match="column 'a_joint' line 4 is 'oops', not a number"):
        data.read_joints(path, ["a_joint", "b_joint"])


def test_a_shipped_robot_name_is_the_shipped_robot_whatever_the_current_folder_holds(tmp_path, monkeypatch):
    local = tmp_path / "dyros_jet"
    local.mkdir()
    (local / "robot.json").write_text('{"urdf": "missing.urdf", "left_foot": "a", "right_foot": "b", "camera": "c"}')
    monkeypatch.chdir(tmp_path)
    assert datasets.robot_spec("dyros_jet").urdf == datasets.root() / "dyros_jet" / "nominal.urdf"
    assert datasets.robot_spec(f".{os.sep}dyros_jet").urdf.resolve() == local / "missing.urdf"


def test_validate_writes_to_its_own_folder_and_a_read_only_result_says_so(walk_files, tmp_path, monkeypatch, capsys):
    from poecal import cli
    from poecal.jobs import validate

    out = tmp_path / "result"
    assert run_cli(*calibrate_args(walk_files, out)).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    walk = ("--joints", walk_files / "joints.csv", "--poses", walk_files / "camera.tum")
    r = run_cli("validate", "--result", out, *walk, "--out", tmp_path / "val")
    assert r.returncode == 0, r.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the result is only read
    summary = json.loads((tmp_path / "val" / "validation.json").read_text())
    import pandas as pd

    rows = pd.read_parquet(tmp_path / "val" / "validation.parquet")
    moved = rows.frame_a != rows.frame_b
    assert summary["err_pos_mm"]["calibrated"]["mean"] == pytest.approx(rows.err_pos_mm_calibrated[moved].mean())
    r = run_cli("validate", "--result", out, *walk, "--out", out / "calibrated.urdf")
    assert one_line_error(r) and "is a file, not a folder" in r.stderr
    monkeypatch.setattr(validate.os, "access", lambda *a, **k: False)  # a read-only mount (root ignores modes)
    assert cli.main(["validate", "--result", str(out), *map(str, walk)]) == 2
    err = capsys.readouterr().err
    assert "cannot write validation.parquet into the result (read-only); give --out FOLDER" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize("code,says", [(28, "the disk is full"), (30, "the file system is read-only")])
def test_a_full_disk_or_read_only_folder_is_one_line_and_replaces_nothing(walk_files, tmp_path, monkeypatch, capsys,
                                                                         code, says):
    from poecal import cli, files

    out = tmp_path / "result"
    assert run_cli(*calibrate_args(walk_files, out)).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = files.write_table

    def failing(target, columns, metadata=None):
        if str(target).endswith("pairs.parquet"):  # part way through the result
            raise OSError(code, os.strerror(code), str(target))
        return real(target, columns, metadata)

    monkeypatch.setattr(files, "write_table", failing)
    assert cli.main([str(a) for a in calibrate_args(walk_files, out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len([ln for ln in err if "error" in ln]) == 1 and says in err[-1] and "pairs.parquet" in err[-1]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left
    walk = ("--joints", walk_files / "joints.csv", "--poses", walk_files / "camera.tum")
    monkeypatch.setattr(files, "write_table", lambda target, columns, metadata=None: failing(str(target) + "/pairs.parquet", 0))
    assert cli.main(["validate", "--result", str(out), *map(str, walk)]) == 2
    assert says in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
