"""Generated C: compiled with the system compiler, run, and compared with Python; golden files; hostile names."""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import MODEL_CC, run_cli

from poecal.estimation import residual, streaming
from poecal.geometry import lie, urdf
from poecal.outputs import codegen

REPO = Path(__file__).resolve().parent.parent
DYROS = REPO / "datasets" / "dyros_jet"
GOLDEN = Path(__file__).resolve().parent / "golden"
CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")  # the python machine ships gcc

#: CasADi's kernels take arguments they do not read (iw, mem): the one warning excused.
STRICT = ["-Wall", "-Wextra", "-Werror", "-Wno-unused-parameter"]

HARNESS = r"""
#include <stdio.h>
#include <string.h>
#include "poecal_robot.h"
/* reads: CHAIN qa(n) qb(n) dg(16) p(P); prints r (6) and J (6 x P) */
int main(void) {
    char chain[16];
    double qa[16], qb[16], dg[16], p[POECAL_N_PARAMS], r[6], J[6 * POECAL_N_PARAMS];
    while (scanf("%15s", chain) == 1) {
        int n = strcmp(chain, "left") == 0 ? POECAL_LEFT_N_JOINTS : POECAL_RIGHT_N_JOINTS;
        for (int i = 0; i < n; ++i) if (scanf("%lf", &qa[i]) != 1) return 1;
        for (int i = 0; i < n; ++i) if (scanf("%lf", &qb[i]) != 1) return 1;
        for (int i = 0; i < 16; ++i) if (scanf("%lf", &dg[i]) != 1) return 1;
        for (int i = 0; i < POECAL_N_PARAMS; ++i) if (scanf("%lf", &p[i]) != 1) return 1;
        int rc = strcmp(chain, "left") == 0 ? poecal_residual_left(qa, qb, dg, p, r, J)
                                            : poecal_residual_right(qa, qb, dg, p, r, J);
        if (rc) return 1;
        for (int i = 0; i < 6; ++i) printf("%.17g ", r[i]);
        for (int i = 0; i < 6 * POECAL_N_PARAMS; ++i) printf("%.17g ", J[i]);
        printf("\n");
    }
    for (int i = 0; i < POECAL_N_PARAMS; ++i) fprintf(stderr, "%s\n", poecal_param_names[i]);
    return 0;
}
"""


HARNESS_ANCHORED = r"""
#include <stdio.h>
#include <string.h>
#include "poecal_robot.h"
/* reads: CHAIN q(n) T(16) A(16) p(P); prints r (6), J_A (6 x 6) and J (6 x P) */
int main(void) {
    char chain[16];
    double q[16], T[16], A[16], p[POECAL_N_PARAMS], r[6], JA[36], J[6 * POECAL_N_PARAMS];
    while (scanf("%15s", chain) == 1) {
        int n = strcmp(chain, "left") == 0 ? POECAL_LEFT_N_JOINTS : POECAL_RIGHT_N_JOINTS;
        for (int i = 0; i < n; ++i) if (scanf("%lf", &q[i]) != 1) return 1;
        for (int i = 0; i < 16; ++i) if (scanf("%lf", &T[i]) != 1) return 1;
        for (int i = 0; i < 16; ++i) if (scanf("%lf", &A[i]) != 1) return 1;
        for (int i = 0; i < POECAL_N_PARAMS; ++i) if (scanf("%lf", &p[i]) != 1) return 1;
        int rc = strcmp(chain, "left") == 0 ? poecal_anchored_residual_left(q, T, A, p, r, JA, J)
                                            : poecal_anchored_residual_right(q, T, A, p, r, JA, J);
        if (rc) return 1;
        for (int i = 0; i < 6; ++i) printf("%.17g ", r[i]);
        for (int i = 0; i < 36; ++i) printf("%.17g ", JA[i]);
        for (int i = 0; i < 6 * POECAL_N_PARAMS; ++i) printf("%.17g ", J[i]);
        printf("\n");
    }
    return 0;
}
"""


def dyros_model(path=DYROS / "nominal.urdf"):
    return urdf.build_model(urdf.load(path), {"left": ("L_Sole", "Camera"), "right": ("R_Sole", "Camera")})


def build(src: Path, harness: bool = True) -> Path:
    objs = []
    # the generated model (3.3 MB of straight-line C for DYROS-JET) at -O0: gcc 12 s against 22 s at -O1 (no
    # fast-math at either level: what the tests compare to 1e-12 does not depend on it)
    for name, level in (("poecal_model.c", "-O0"), ("poecal_robot.c", "-O1")):
        obj = src / (name[:-2] + ".o")
        cc = MODEL_CC if name == "poecal_model.c" else CC
        subprocess.run([cc, level, "-std=c99", *STRICT, "-c", str(src / name), "-o", str(obj)], check=True)
        objs.append(str(obj))
    subprocess.run([CC, "-O1", "-std=c99", *STRICT, "-o", str(src / "example"), str(src / "example.c"), *objs, "-lm"],
                   check=True)
    if harness:
        for name, text in (("harness", HARNESS), ("harness_anchored", HARNESS_ANCHORED)):
            (src / f"{name}.c").write_text(text)
            subprocess.run([CC, "-O1", "-std=c99", "-o", str(src / name), str(src / f"{name}.c"), *objs, "-lm"],
                           check=True)
    return src


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A model with non-nominal parameters, as a calibration would give."""
    model = dyros_model()
    rng = np.random.default_rng(3)
    p = model.nominal + rng.uniform(-0.01, 0.01, model.n_params)
    return model.with_nominal(p)


#: The tests of one compiled example run on one test worker: the build (14 s) is made once.
one_build = pytest.mark.xdist_group("codegen_example")


@pytest.fixture(scope="module")
def compiled(tmp_path_factory, calibrated):
    out = tmp_path_factory.mktemp("c")
    codegen.generate(calibrated, out)
    return build(out)


@one_build
def test_example_program_matches_python_fk(compiled, calibrated):
    rng = np.random.default_rng(0)
    lines, expected = [], []
    for chain_name, chain in calibrated.chains.items():
        lim = urdf.joint_limits(calibrated.source.robot, chain.joint_names)
        qs = rng.uniform(lim[:, 0], lim[:, 1], (20, chain.n_joints))
        for q in qs:
            lines.append(chain_name + " " + " ".join(repr(float(v)) for v in q))
        expected.append(chain.fk(qs))
    r = subprocess.run([str(compiled / "example"), "-"], input="\n".join(lines) + "\n", capture_output=True,
                       text=True, check=True)
    got = np.array([[float(v) for v in line.split()[1:]] for line in r.stdout.splitlines()]).reshape(-1, 4, 4)
    np.testing.assert_allclose(got, np.concatenate(expected), atol=1e-12, rtol=0)
    default = subprocess.run([str(compiled / "example")], capture_output=True, text=True, check=True).stdout
    assert "left residual of a still pair: 0 0 0 0 0 0" in default


@one_build
def test_residual_and_jacobian_match_python(compiled, calibrated):
    rng = np.random.default_rng(1)
    lines, expected = [], []
    actual = calibrated.nominal + rng.uniform(-0.005, 0.005, calibrated.n_params)
    for chain_name, chain in calibrated.chains.items():
        qa = rng.uniform(-0.5, 0.5, (10, chain.n_joints))
        qb = qa + rng.uniform(-0.05, 0.05, qa.shape)
        dg = chain.relative_pose(qa, qb, actual)
        r, J = residual.relative_residuals(chain, qa, qb, dg, calibrated.nominal)
        for k in range(len(qa)):
            vals = [*qa[k], *qb[k], *dg[k].reshape(-1), *calibrated.nominal]  # dg row-major
            lines.append(chain_name + " " + " ".join(repr(float(v)) for v in vals))
            expected.append(np.r_[r[k], J[k].reshape(-1)])  # J row-major
    out = subprocess.run([str(compiled / "harness")], input="\n".join(lines) + "\n", capture_output=True,
                         text=True, check=True)
    got = np.array([[float(v) for v in line.split()] for line in out.stdout.splitlines()])
    np.testing.assert_allclose(got, np.array(expected), atol=1e-12, rtol=0)
    assert out.stderr.splitlines() == list(calibrated.param_names)


@one_build
def test_anchored_residual_matches_python(compiled, calibrated):
    from poecal.geometry import lie

    rng = np.random.default_rng(2)
    lines, expected = [], []
    for chain_name, chain in calibrated.chains.items():
        q = rng.uniform(-0.5, 0.5, (10, chain.n_joints))
        A = np.asarray(lie.exp(rng.normal(0, 0.3, (10, 6)))).reshape(-1, 4, 4)
        T = A @ chain.fk(q, calibrated.nominal + rng.uniform(-0.005, 0.005, calibrated.n_params))
        r, J_A, J = residual.anchored_residuals(chain, q, T, A, calibrated.nominal)
        for k in range(len(q)):
            vals = [*q[k], *T[k].reshape(-1), *A[k].reshape(-1), *calibrated.nominal]
            lines.append(chain_name + " " + " ".join(repr(float(v)) for v in vals))
            expected.append(np.r_[r[k], J_A[k].reshape(-1), J[k].reshape(-1)])
    out = subprocess.run([str(compiled / "harness_anchored")], input="\n".join(lines) + "\n", capture_output=True,
                         text=True, check=True)
    got = np.array([[float(v) for v in line.split()] for line in out.stdout.splitlines()])
    np.testing.assert_allclose(got, np.array(expected), atol=1e-12, rtol=0)


def test_golden_files(tmp_path):
    """poecal's own generated files for the shipped DYROS-JET model, byte for byte; regenerate on purpose
    with: python -c "from tests.test_codegen import regenerate_golden; regenerate_golden()"."""
    codegen.generate(dyros_model(), tmp_path)
    for name in ("poecal_robot.h", "poecal_robot.c", "example.c", "Makefile"):
        assert (tmp_path / name).read_text() == (GOLDEN / name).read_text(), f"{name} changed"
    # CasADi's kernel file is deterministic for a given CasADi version
    again = tmp_path / "again"
    codegen.generate(dyros_model(), again)
    assert (again / "poecal_model.c").read_text() == (tmp_path / "poecal_model.c").read_text()
    assert "poecal_fk_left_kernel" in (tmp_path / "poecal_model.h").read_text()


def regenerate_golden():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        codegen.generate(dyros_model(), Path(d) / "c")
        for name in ("poecal_robot.h", "poecal_robot.c", "example.c", "Makefile"):
            (GOLDEN / name).write_text((Path(d) / "c" / name).read_text())


def test_hostile_names_compile_and_stay_strings(tmp_path):
    evil = 'J1"; } int x = system("rm -rf /"); /* ??= */ const char* y = {"'
    # the small robot: what is tested is the names, in every generated file (its model compiles in a third of the time)
    (tmp_path / "evil.urdf").write_text(SMALL_URDF.replace('"l_knee"', '"' + evil.replace('"', "&quot;") + '"'))
    model = small_model(tmp_path / "evil.urdf")
    assert f"{evil}.wx" in model.param_names
    out = tmp_path / "c"
    P = model.n_params
    mon = streaming.Monitor(model, model.nominal.copy(), np.eye(P) * 1e-8, np.full(6, 1e4), np.full(P, 0.005))
    codegen.generate(model, out, prefix='robot"; evil', monitor=mon)
    assert not (out / "poecal_model.c").exists() and (out / "robot_evil_robot.h").exists()
    import re

    for name in ("robot_evil_robot.c", "robot_evil_robot.h", "example.c", "robot_evil_monitor.c",
                 "robot_evil_monitor.h", "monitor_replay.c"):
        code = re.sub(r'"(\\.|[^"\\])*"', '""', (out / name).read_text())  # drop string literals
        code = re.sub(r"/\*.*?\*/", "", code, flags=re.S)  # and comments
        assert "system" not in code and "rm -rf" not in code
    objs = []
    for name in ("robot_evil_model.c", "robot_evil_robot.c", "robot_evil_monitor.c"):
        cc = MODEL_CC if name.endswith("_model.c") else CC
        subprocess.run([cc, "-O0", "-std=c99", "-Wall", "-Werror=implicit-function-declaration", "-c",
                        str(out / name), "-o", str(out / (name + ".o"))], check=True, capture_output=True)
        objs.append(str(out / (name + ".o")))
    prog = out / "names.c"
    prog.write_text('#include <stdio.h>\n#include "robot_evil_robot.h"\nint main(void) {\n'
                    '  for (int i = 0; i < ROBOT_EVIL_N_PARAMS; ++i) printf("%s\\n", robot_evil_param_names[i]);\n'
                    '  return 0;\n}\n')
    subprocess.run([CC, "-O0", "-std=c99", "-o", str(out / "names"), str(prog), *objs, "-lm"], check=True)
    names = subprocess.run([str(out / "names")], capture_output=True, text=True, check=True).stdout.splitlines()
    assert names == list(model.param_names)
    # the monitor names joints by the same escaped literals
    prog.write_text('#include <stdio.h>\n#include "robot_evil_monitor.h"\nint main(void) {\n'
                    '  for (int i = 0; i < ROBOT_EVIL_MONITOR_N_BLOCKS; ++i) printf("%s\\n", robot_evil_monitor_block_names[i]);\n'
                    '  return 0;\n}\n')
    subprocess.run([CC, "-O0", "-std=c99", "-o", str(out / "names"), str(prog), *objs, "-lm"], check=True)
    blocks = subprocess.run([str(out / "names")], capture_output=True, text=True, check=True).stdout.splitlines()
    assert blocks == streaming.joint_blocks(model.param_names)[0] and evil in blocks


def test_codegen_command(tmp_path):
    # the interpreter running the tests (a bare "python" is whatever PATH finds first, without poecal's packages)
    r = run_cli("codegen", "--result", tmp_path, "--out", tmp_path / "c")
    assert r.returncode == 2 and "not a poecal result folder" in r.stderr and "Traceback" not in r.stderr


def test_identifiers():
    assert codegen.c_identifier("int") == "poecal_int" and codegen.c_identifier("main") == "poecal_main"
    assert codegen.c_identifier("") == "poecal"
    assert codegen.c_identifier("Left Leg/2") == "left_leg_2"
    lit = codegen.c_string('x"*/\\n\u00e9')
    assert lit.startswith('"') and lit.endswith('"') and '*/' not in lit and "\u00e9" not in lit
    np.testing.assert_allclose(lie.exp(np.zeros(6)), np.eye(4))


# ---- portability: every generated file in the build modes robot code uses ----

#: A two-leg robot small enough to compile in every mode quickly; CasADi emits the same constructs (helpers,
#: casts, work arrays) for any chain, and the DYROS-JET kernels are compiled by the tests above.
SMALL_URDF = """<robot name="small">
  <link name="pelvis"/><link name="camera"/>
  <joint name="neck" type="fixed"><parent link="pelvis"/><child link="camera"/><origin xyz="0.05 0 0.4"/></joint>
""" + "".join(f"""
  <link name="{s}_thigh"/><link name="{s}_shin"/><link name="{s}_sole"/>
  <joint name="{s}_hip" type="revolute"><parent link="pelvis"/><child link="{s}_thigh"/>
    <origin xyz="0 {y} -0.05" rpy="0.01 0 0"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="{s}_knee" type="revolute"><parent link="{s}_thigh"/><child link="{s}_shin"/>
    <origin xyz="0 0 -0.3"/><axis xyz="0 1 0"/><limit lower="0" upper="2" effort="1" velocity="1"/></joint>
  <joint name="{s}_ankle" type="revolute"><parent link="{s}_shin"/><child link="{s}_sole"/>
    <origin xyz="0 0 -0.3"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
""" for s, y in (("l", 0.1), ("r", -0.1))) + "</robot>"



def small_model(path):
    return urdf.build_model(urdf.load(path), {"left": ("l_sole", "camera"), "right": ("r_sole", "camera")})


C_MODES = [("gcc", ["-std=c99"]), ("gcc", ["-std=gnu17"]), ("gcc", ["-std=c11"]),
           ("g++", ["-x", "c++", "-std=c++17"]), ("clang", ["-std=c99"]), ("clang", ["-std=gnu17"]),
           ("clang++", ["-x", "c++", "-std=c++17"])]

CPP_USER = r"""
#include <cstdio>
#include "small_robot.h"
#include "small_monitor.h"
static small_monitor_state state;
int main() {
    double q[SMALL_LEFT_N_JOINTS] = {0.1, 0.4, -0.2}, T[16];
    if (small_fk_left(q, T) || small_monitor_init(&state)) return 1;
    for (int i = 0; i < 16; ++i) std::printf("%.17g ", T[i]);
    std::printf("\n");
    return 0;
}
"""


@pytest.fixture(scope="module")
def small_sources(tmp_path_factory):
    folder = tmp_path_factory.mktemp("small")
    (folder / "small.urdf").write_text(SMALL_URDF)
    model = small_model(folder / "small.urdf")
    P = model.n_params
    mon = streaming.Monitor(model, model.nominal.copy(), np.eye(P) * 1e-8, np.full(6, 1e4), np.full(P, 0.005))
    codegen.generate(model, folder / "c", prefix="small", monitor=mon)
    return model, folder / "c"


@pytest.mark.parametrize("compiler,flags", C_MODES, ids=lambda v: v if isinstance(v, str) else " ".join(v))
def test_every_generated_file_compiles_strictly(small_sources, compiler, flags, tmp_path):
    """No identifier a system header may declare (glibc's <math.h> declares finite(), y0(), j1() outside strict
    ISO mode), headers usable from C++, no warning under -Wall -Wextra."""
    exe = shutil.which(compiler)
    if exe is None:
        assert compiler.startswith("clang"), f"{compiler} is missing: the python machine ships gcc and g++"
        pytest.skip(f"{compiler} is not installed (.ci/run installs clang)")
    _, src = small_sources
    sources = sorted(src.glob("*.c"))
    assert {p.name for p in sources} == {"small_model.c", "small_robot.c", "small_monitor.c", "example.c",
                                         "monitor_replay.c"}
    for path in sources:
        # CasADi's model file (1.7 MB) through the front end only (its declarations and warnings: 2 s against 7 s
        # for code at -O0); gcc warns of an unused static function only when it generates code, so poecal's own
        # files are compiled, and the DYROS-JET model is compiled with these warnings by build() above
        out = ["-fsyntax-only"] if path.name == "small_model.c" else ["-O0", "-c", "-o", str(tmp_path / (path.stem + ".o"))]
        r = subprocess.run([exe, *flags, *STRICT, *out, str(path)], capture_output=True, text=True)
        assert r.returncode == 0, f"{compiler} {' '.join(flags)} {path.name}:\n{r.stderr[:2000]}"


def test_generated_headers_link_from_cpp(small_sources, tmp_path):
    """The C objects called from a C++ program through the generated headers (extern "C"), same FK as Python."""
    gxx = shutil.which("g++")
    assert gxx is not None, "the python machine ships g++"
    model, src = small_sources
    objs = []
    for name in ("small_model.c", "small_robot.c", "small_monitor.c"):
        obj = tmp_path / (name[:-2] + ".o")
        cc = MODEL_CC if name.endswith("_model.c") else CC
        subprocess.run([cc, "-std=gnu17", "-O0", "-c", str(src / name), "-o", str(obj)], check=True)
        objs.append(str(obj))
    (tmp_path / "user.cpp").write_text(CPP_USER)
    subprocess.run([gxx, "-std=c++17", *STRICT, "-I", str(src), "-o", str(tmp_path / "user"),
                    str(tmp_path / "user.cpp"), *objs, "-lm"], check=True)
    out = subprocess.run([str(tmp_path / "user")], capture_output=True, text=True, check=True).stdout
    T = np.array([float(v) for v in out.split()]).reshape(4, 4)
    np.testing.assert_allclose(T, model.chains["left"].fk(np.array([[0.1, 0.4, -0.2]]))[0], atol=1e-12, rtol=0)


DEFLECTED = r"""
#include <stdio.h>
#include "leg_robot.h"
/* reads: q(n) tau(n) per line; prints T (16) of the deflected FK */
int main(void) {
    double q[LEG_LEG_N_JOINTS], tau[LEG_LEG_N_JOINTS], T[16];
    for (;;) {
        for (int i = 0; i < LEG_LEG_N_JOINTS; ++i) if (scanf("%lf", &q[i]) != 1) return 0;
        for (int i = 0; i < LEG_LEG_N_JOINTS; ++i) if (scanf("%lf", &tau[i]) != 1) return 1;
        if (leg_fk_leg_deflected(q, tau, T)) return 1;
        for (int i = 0; i < 16; ++i) printf("%.17g ", T[i]);
        printf("\n");
    }
}
"""


def test_the_generated_fk_with_joint_deflection_matches_python(tmp_path):
    """With a calibration's compliances the generated C also has each chain's FK from joint values and torques
    (link angle q + c tau): compiled and run, it equals the Python chain's FK at those link angles to 1e-12, and
    the compliances are in the header's order."""
    model = urdf.build_model(urdf.load(DYROS / "nominal.urdf"), {"leg": ("L_Sole", "base_link")})
    chain = model.chains["leg"]
    factor = {"L_KneePitch": 2e-3, "L_HipRoll": -1e-3}
    codegen.generate(model, tmp_path / "c", "leg", deflection=codegen.Deflection(factor, "a test torque (N m)"))
    src = tmp_path / "c"
    header = (src / "leg_robot.h").read_text()
    assert "leg_fk_leg_deflected" in header and "a test torque (N m)" in header
    (src / "deflected.c").write_text(DEFLECTED)
    subprocess.run([MODEL_CC, "-O0", "-std=c99", *STRICT, "-o", str(src / "deflected"), str(src / "deflected.c"),
                    str(src / "leg_robot.c"), str(src / "leg_model.c"), "-lm"], check=True)
    rng = np.random.default_rng(4)
    q = rng.uniform(-0.5, 0.5, (6, chain.n_joints))
    tau = rng.uniform(-80.0, 80.0, (6, chain.n_joints))
    text = "".join(" ".join(repr(float(v)) for v in np.r_[a, b]) + "\n" for a, b in zip(q, tau))
    out = subprocess.run([str(src / "deflected")], input=text, capture_output=True, text=True, check=True).stdout
    got = np.array([line.split() for line in out.splitlines()], float).reshape(-1, 4, 4)
    c = np.array([factor.get(j, 0.0) for j in chain.joint_names])
    np.testing.assert_allclose(got, chain.fk(q + c * tau), atol=1e-12, rtol=0)
    assert not np.allclose(got, chain.fk(q), atol=1e-4)  # the deflection matters at these torques


def test_a_results_compliance_reaches_the_generated_fk_with_its_sign():
    """A tracker result's compliances deflect as q + c tau (gravity torque), a walk's as the encoders less c tau
    (the torque the joint holds): the generated factor is c and -c."""
    from poecal.jobs import deploy
    from poecal.outputs import results

    comp = {"compliance": {"values_rad_per_Nm": {"knee": 0.002}}}
    walk = deploy.deflection_of(results.ResultFolder(Path("w"), comp, {"kind": "walking"}))
    arm = deploy.deflection_of(results.ResultFolder(Path("a"), comp, {"kind": "tracker"}))
    assert walk.factor == {"knee": -0.002} and "holds" in walk.torque
    assert arm.factor == {"knee": 0.002} and "gravity" in arm.torque
    assert deploy.deflection_of(results.ResultFolder(Path("r"), {"compliance": {"values_rad_per_Nm": {}}},
                                                     {"kind": "walking"})) is None
