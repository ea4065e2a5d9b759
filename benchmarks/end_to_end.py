"""The whole ``poecal calibrate`` process against a plain scipy calibrator (benchmarks/scipy_baseline.py) on the
same files, as ratios measured in one run; ``poecal --help``; and an hour of walking (time and peak memory).

    python benchmarks/end_to_end.py [--hour]

Each process is timed from start to exit (imports included) as the median of 3 runs after one warm-up run
(which compiles poecal's kernels into the cache); peak memory is the process's maximum resident set.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TIMES = 3


def timed(cmd: list[str], cwd: Path) -> tuple[float, float]:
    """(wall seconds, peak RSS MB) of one process.

    The peak is GNU time's (``/usr/bin/time -f %M``): the process is its child, so that the peak is its own. A
    process forked from this one would report at least this one's resident size (Linux carries a forked image's
    peak across exec into the child's ``ru_maxrss``)."""
    import tempfile

    with tempfile.NamedTemporaryFile("r", suffix=".rss") as f:
        t = time.perf_counter()
        p = subprocess.run(["/usr/bin/time", "-q", "-f", "%M", "-o", f.name, *cmd], cwd=cwd,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        wall = time.perf_counter() - t
        if p.returncode != 0:
            raise SystemExit(f"failed: {' '.join(cmd)}\n{p.stderr.decode()}")
        return wall, float(f.read().split()[-1]) / 1024


def median_of(cmd, cwd, warm=True):
    if warm:
        timed(cmd, cwd)
    runs = [timed(cmd, cwd) for _ in range(TIMES)]
    return float(np.median([r[0] for r in runs])), float(max(r[1] for r in runs))


def held_out_error(robot, params, actual, seed):
    from poecal.estimation import evaluate
    from poecal import simulate as S

    held = S.simulate(robot, S.Gait(duration_s=15.0), S.Noise(), seed=seed + 500, actual=actual)
    return float(evaluate.walk_errors(held, params)[0].mean())


def baseline_params(robot, origins: dict) -> np.ndarray:
    """The baseline's fitted origins as poecal's parameter vector (DYROS-JET: one joint per block)."""
    from poecal.geometry import lie

    src = robot.model.source
    p = robot.model.nominal.copy().reshape(-1, 6)
    for i, b in enumerate(robot.model.blocks):
        bs = src.blocks[b]
        if bs.owner in origins and len(bs.joints) == 1:
            p[i] = np.asarray(lie.log(bs.prefix @ np.asarray(origins[bs.owner]) @ bs.suffix))
    return p.reshape(-1)


def main():
    import json

    from poecal import datasets
    from poecal import simulate as S
    from poecal.geometry.robot import Robot

    hour = "--hour" in sys.argv
    robot = Robot.load(datasets.robot_spec("dyros_jet"))
    seed = 5
    actual = S.random_actual(robot.model, seed)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        sim = S.simulate(robot, S.Gait(duration_s=120.0), S.Noise.preset("paper"), seed=seed, actual=actual)
        S.write(sim, d / "walk")
        w = d / "walk"
        poecal = [sys.executable, "-m", "poecal.cli"]
        default = poecal + ["calibrate", "--urdf", str(w / "nominal.urdf"), "--joints", str(w / "joints.csv"),
                            "--poses", str(w / "camera.tum"), "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                            "--camera", "Camera", "--noise-std", "0.115mm,0.058mrad", "--out", str(d / "poecal_report")]
        cal = default[:-2] + ["--no-report", "--out", str(d / "poecal_out")]
        base = [sys.executable, str(HERE / "scipy_baseline.py"), str(w / "nominal.urdf"), str(w / "joints.csv"),
                str(w / "camera.tum"), "L_Sole", "R_Sole", "Camera", str(d / "baseline.json")]
        t_help, _ = median_of(poecal + ["--help"], d)
        t_cal, m_cal = median_of(cal, d)
        t_def, m_def = median_of(default, d)
        t_base, m_base = median_of(base, d)
        summ = json.loads((d / "poecal_out" / "summary.json").read_text())
        import pandas as pd

        p_cal = pd.read_parquet(d / "poecal_out" / "parameters.parquet").calibrated.to_numpy()
        p_base = baseline_params(robot, json.loads((d / "baseline.json").read_text())["origins"])
        pairs = summ["pairs"]["left"] + summ["pairs"]["right"]
        print(f"DYROS-JET 120 s circle walk, paper noise, random +-5 mm / +-10 mrad deformation: {pairs} pairs")
        print(f"{'process (median of 3, warm cache)':44s} {'wall [s]':>9s} {'peak RSS [MB]':>14s} {'held-out [mm]':>14s}")
        print(f"{'scipy least_squares, analytic Jacobian':44s} {t_base:9.2f} {m_base:14.0f} "
              f"{held_out_error(robot, p_base, actual, seed):14.3f}")
        print(f"{'poecal calibrate (the default: with its report)':44s} {t_def:9.2f} {m_def:14.0f} "
              f"{held_out_error(robot, p_cal, actual, seed):14.3f}")
        print(f"{'poecal calibrate --no-report':44s} {t_cal:9.2f} {m_cal:14.0f} "
              f"{held_out_error(robot, p_cal, actual, seed):14.3f}")
        print(f"{'poecal --help':44s} {t_help:9.3f}")
        print(f"poecal / scipy: {t_def / t_base:.2f}x the time with the report, {t_cal / t_base:.2f}x without (solve "
              f"{summ['solve_time_s']:.2f} s of the job's {summ['wall_time_s']:.2f} s)")
        if hour:
            sim = S.simulate(robot, S.Gait(duration_s=3600.0), S.Noise.preset("paper"), seed=seed, actual=actual)
            S.write(sim, d / "hour")
            h = d / "hour"
            cmd = [a.replace(str(w), str(h)) for a in cal[:-1]] + [str(d / "hour_result")]
            cmd_report = [a.replace(str(w), str(h)) for a in default[:-1]] + [str(d / "hour_report")]
            t_h, m_h = median_of(cmd, d, warm=False)
            t_hr, m_hr = median_of(cmd_report, d, warm=False)
            s = json.loads((d / "hour_result" / "summary.json").read_text())
            n = s["pairs"]["left"] + s["pairs"]["right"]
            print(f"an hour of walking: {n} pairs, {sim.joint_time_s.size} joint samples: {t_h:.1f} s, peak RSS "
                  f"{m_h:.0f} MB (solve {s['solve_time_s']:.1f} s); with the report {t_hr:.1f} s, {m_hr:.0f} MB")
            hour_stages(h, s, robot)


def hour_stages(h: Path, s: dict, robot) -> None:
    """The hour's stages (summary.json timings_s) against their floors measured here: the log files' bytes read
    (from the page cache: the machine's best case), and one residual-and-Jacobian evaluation of every pair per
    Gauss-Newton iteration (the kernel, nothing else)."""
    from poecal.estimation import compiled, pipeline
    from poecal.geometry.robot import RobotSpec

    t = time.perf_counter()
    size = sum(len((h / f).read_bytes()) for f in ("joints.csv", "camera.tum"))
    t_bytes = time.perf_counter() - t
    spec = RobotSpec(h / "nominal.urdf", "L_Sole", "R_Sole", "Camera")
    prep = pipeline.prepare(pipeline.Inputs(robot=spec, joints=h / "joints.csv", poses=h / "camera.tum"))
    def evaluate_all():
        for name, chain in prep.model.chains.items():
            qa, qb, dg = prep.observations.pairs[name]
            compiled.evaluate_kernel(chain, qa, qb, dg, compiled.factors_at(chain, chain.nominal)[0])

    evaluate_all()  # the kernels loaded and mapped
    t = time.perf_counter()
    evaluate_all()
    t_eval = time.perf_counter() - t
    floor = {"read_and_pair": (t_bytes, f"the {size / 1e6:.0f} MB of logs read"),
             "fit": (t_eval * (s["iterations"] + 1), f"{s['iterations'] + 1} kernel evaluations of {t_eval:.2f} s")}
    print(f"{'stage':18s} {'time [s]':>9s}  floor")
    for stage, sec in s["timings_s"].items():
        f, what = floor.get(stage, (None, ""))
        print(f"{stage:18s} {sec:9.2f}  " + (f"{f:.2f} s ({what}): {sec / f:.1f}x" if f else ""))
    rest = s["wall_time_s"] - sum(s["timings_s"].values())
    print(f"{'write':18s} {rest:9.2f}")


if __name__ == "__main__":
    main()
