"""Cost of the on-board monitor per camera frame: the generated C (``poecal codegen``: ``poecal_monitor_update``
per frame pair, ``poecal_monitor_solve`` per support phase) against the Python monitor (``poecal monitor``'s
:func:`poecal.estimation.streaming.update`) in the same run, on a replayed 120 s walk of DYROS-JET knocked at 40 s.

Run by hand: ``python benchmarks/monitor.py [--cflags "-O2"]``. Prints a table; asserts nothing. It needs a C
compiler; building the generated kinematics at -O2 takes about half a minute.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from poecal import datasets  # noqa: E402
from poecal.estimation import streaming
from poecal import simulate as S  # noqa: E402
from poecal.jobs import deploy, simulation  # noqa: E402
from poecal.outputs import results  # noqa: E402
from poecal.geometry.robot import Robot  # noqa: E402
from poecal.estimation import monitoring
from poecal.estimation import pipeline
from poecal.outputs import stored

#: Times each call with a monotonic clock; the replay input is read into memory first.
HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "poecal_monitor.h"
static poecal_monitor_state state;
static double now_us(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e6 + t.tv_nsec * 1e-3;
}
enum { MAX_ITEMS = 200000 };
static int chain_of[MAX_ITEMS]; /* -1: end of a phase */
static double data[MAX_ITEMS][2 * 16 + 16];
int main(void) {
    char word[32];
    int n_items = 0;
    while (n_items < MAX_ITEMS && scanf("%31s", word) == 1) {
        if (strcmp(word, "end") == 0) { chain_of[n_items++] = -1; continue; }
        int c = strcmp(word, "left") == 0 ? POECAL_MONITOR_CHAIN_LEFT : POECAL_MONITOR_CHAIN_RIGHT;
        int n = c == POECAL_MONITOR_CHAIN_LEFT ? POECAL_LEFT_N_JOINTS : POECAL_RIGHT_N_JOINTS;
        double* d = data[n_items];
        for (int i = 0; i < 2 * n + 16; ++i) if (scanf("%lf", &d[i]) != 1) return 1;
        chain_of[n_items++] = c;
    }
    poecal_monitor_report report;
    printf("%zu\n", sizeof(state));
    for (int rep = 0; rep < 3; ++rep) {
        double t_update = 0.0, t_solve = 0.0, max_solve = 0.0;
        int updates = 0, solves = 0, alarms = 0;
        poecal_monitor_init(&state);
        for (int k = 0; k < n_items; ++k) {
            double t0 = now_us();
            if (chain_of[k] < 0) {
                if (poecal_monitor_solve(&state, &report)) return 1;
                double dt = now_us() - t0;
                t_solve += dt; solves++; alarms += report.alarm;
                if (dt > max_solve) max_solve = dt;
            } else {
                int n = chain_of[k] == POECAL_MONITOR_CHAIN_LEFT ? POECAL_LEFT_N_JOINTS : POECAL_RIGHT_N_JOINTS;
                const double* d = data[k];
                if (poecal_monitor_update(&state, chain_of[k], d, d + n, d + 2 * n)) return 1;
                t_update += now_us() - t0; updates++;
            }
        }
        printf("%d %d %d %.3f %.3f %.3f\n", updates, solves, alarms, t_update / updates, t_solve / solves,
               max_solve);
    }
    return 0;
}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cflags", default="-O2", help="compiler flags of the generated code and the harness")
    ap.add_argument("--keep", default=None, help="keep the work folder here")
    args = ap.parse_args(argv)
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        print("no C compiler", file=sys.stderr)
        return 2
    work = Path(args.keep or tempfile.mkdtemp(prefix="poecal-monitor-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    robot = Robot.load(datasets.robot_spec("dyros_jet"))
    actual = S.random_actual(robot.model, 1)
    S.write(S.simulate(robot, S.Gait(duration_s=60), S.Noise.preset("paper"), seed=1, actual=actual),
            work / "train")
    subprocess.run([sys.executable, "-m", "poecal.cli", "calibrate", "--urdf", work / "train" / "nominal.urdf",
                    "--joints", work / "train" / "joints.csv", "--poses", work / "train" / "camera.tum",
                    "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera", "--pelvis",
                    "base_link", "--noise-std", "0.11547mm,0.057735mrad", "--no-report", "--out", work / "cal"],
                   check=True, capture_output=True)
    changed = simulation.changed_parameters(robot, actual, {"R_AnklePitch.wz": 0.02})
    S.write(S.simulate(robot, S.Gait(duration_s=120), S.Noise.preset("paper"), seed=52, actual=actual,
                       change=(40.0, changed)), work / "knock")

    res = results.read(work / "cal")
    calibrated = Robot.load(res.robot_spec("calibrated"))
    walk = pipeline.WalkSource(work / "knock" / "joints.csv", work / "knock" / "camera.tum", None, "s")
    prep, _ = stored.read_walk(res, walk, calibrated, "calibrated", lambda _m: None)
    mon = stored.monitor_of(res, calibrated, monitoring.MonitorOptions())
    phases = list(monitoring.walk_phases(prep.walking.pairs, calibrated))
    lines = []
    for _, foot, qa, qb, dg in phases:
        lines += [foot + " " + " ".join(repr(float(x)) for x in np.concatenate([a, b, d.ravel()]))
                  for a, b, d in zip(qa, qb, dg)]
        lines.append("end")

    py_ms = []
    for _ in range(3):
        state = streaming.MonitorState.start(mon)
        t0 = time.perf_counter()
        for _, foot, qa, qb, dg in phases:
            streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg})
        py_ms.append((time.perf_counter() - t0) / len(phases) * 1e3)

    t0 = time.perf_counter()
    deploy.generate_for_result(work / "cal", work / "c")
    build = work / "build"  # the generated folder holds only what poecal wrote
    build.mkdir(exist_ok=True)
    (build / "bench.c").write_text(HARNESS)
    flags = args.cflags.split()
    objs = []
    for src in (work / "c" / "poecal_model.c", work / "c" / "poecal_robot.c", work / "c" / "poecal_monitor.c",
                build / "bench.c"):
        obj = build / (src.stem + ".o")
        subprocess.run([cc, *flags, "-std=c99", "-D_POSIX_C_SOURCE=199309L", "-I", work / "c", "-c", src, "-o", obj],
                       check=True)
        objs.append(obj)
    subprocess.run([cc, *flags, "-o", build / "bench", *objs, "-lm"], check=True)
    t_build = time.perf_counter() - t0
    out = subprocess.run([build / "bench"], input="\n".join(lines) + "\n", capture_output=True, text=True,
                         check=True).stdout.split("\n")
    state_bytes = int(out[0])
    runs = [list(map(float, line.split())) for line in out[1:] if line.strip()]
    updates, solves, alarms = (int(v) for v in runs[0][:3])
    upd_us = min(r[3] for r in runs)
    solve_us = min(r[4] for r in runs)
    max_solve_us = min(r[5] for r in runs)
    per_frame_us = upd_us + solve_us * solves / updates
    py_frame_us = min(py_ms) * 1e3 * solves / updates
    print(f"DYROS-JET, {mon.n_params} parameters, windows {'/'.join(map(str, mon.windows))} phases; replayed "
          f"{updates} frame pairs in {solves} single-support phases ({updates / solves:.1f} per phase), "
          f"{alarms} alarm(s); C built with {args.cflags} in {t_build:.0f} s (best of 3 runs); state "
          f"{state_bytes / 1e6:.1f} MB")
    per_phase_c_us = upd_us * updates / solves + solve_us
    rows = [("update, per frame pair [us]", upd_us, None), ("solve, per phase [us]", solve_us, None),
            ("solve, slowest phase [us]", max_solve_us, None),
            ("a whole phase [us]", per_phase_c_us, min(py_ms) * 1e3),
            ("per camera frame [us]", per_frame_us, py_frame_us)]
    print(f"{'':34s}{'C':>12s}{'Python':>12s}{'Python / C':>12s}")
    for label, c_us, py_us in rows:
        tail = f"{py_us:12.1f}{py_us / c_us:12.1f}" if py_us is not None else ""
        print(f"{label:34s}{c_us:12.1f}{tail}")
    print("(a whole phase: its frames' updates and the solve; per camera frame: that over the frames of a phase;")
    print(" 30 Hz leaves 33333 us per frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
