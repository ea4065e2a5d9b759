"""How long must a calibration motion be? ``poecal plan`` motions of 15, 30, 60 and 120 s against plain circle
walks of the same duration, on DYROS-JET and TALOS (torso and head frozen): each executed by robots deformed at
random (+-5 mm / +-10 mrad on every joint origin of the chains, seeds 1-3) with the paper's odometry noise,
calibrated by the default ``poecal calibrate`` estimator and scored against the truth on random leg
configurations within the joint limits and on an independent walk.

    python studies/plan_duration.py [--robots dyros_jet talos] [--durations 15 30 60 120] [--seeds 3] \\
        [--out results/plan_duration]

Writes ``OUT/plan_duration.parquet`` (one row per robot, duration, seed and motion), ``OUT/plan_duration.png``
and prints the table of means the README quotes. Each robot runs in its own process (``--workers``).
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from poecal import datasets
from poecal.estimation import evaluate
from poecal import simulate as S
from poecal.estimation import solve
from poecal.geometry.robot import Robot
from poecal.estimation import pipeline
from poecal.planning import options
from poecal.planning import schedule

SIGMA = dict(sigma_trans_m=2e-4 / np.sqrt(3), sigma_rot_rad=1e-4 / np.sqrt(3))  # the paper's noise as std


def one_robot(name: str, durations: list[float], seeds: int, plan_workers: int | None = None) -> list[dict]:
    robot = Robot.load(datasets.robot_spec(name))
    rows = []
    for duration in durations:
        t0 = time.perf_counter()
        planned = schedule.plan(robot, options.PlanOptions(duration_s=duration), workers=plan_workers)
        plan_s = time.perf_counter() - t0
        print(f"{name} {duration:g} s: planned in {plan_s:.0f} s, predicted "
              f"{planned.history.random_rms_mm[-1]:.2f} mm RMS", flush=True)
        for seed in range(1, seeds + 1):
            actual = S.random_actual(robot.model, seed)
            held = S.simulate(robot, S.Gait(), S.Noise(), seed=seed + 100, actual=actual)
            nominal = evaluate.random_configuration_errors(robot, robot.model.nominal, actual, n=400).mean()
            for motion in ("plan", "walk"):
                if motion == "plan":
                    sim = S.simulate_motion(robot, planned.motion, S.Noise.preset("paper"), seed=seed, actual=actual)
                else:
                    sim = S.simulate(robot, S.Gait(duration_s=duration), S.Noise.preset("paper"), seed=seed,
                                     actual=actual)
                prep = pipeline.prepare_logs(robot, sim.joint_log(), sim.pose_log())
                result = solve.fit(prep.model, prep.observations, solve.Settings(**SIGMA))
                rows.append({
                    "robot": name, "duration_s": duration, "seed": seed, "motion": motion,
                    "random_mm_nominal": nominal,
                    "random_mm": evaluate.random_configuration_errors(robot, result.params, actual, n=400).mean(),
                    "heldout_mm_nominal": evaluate.walk_errors(held, robot.model.nominal)[0].mean(),
                    "heldout_mm": evaluate.walk_errors(held, result.params)[0].mean(),
                    "determined": result.identifiability.rank if result.identifiability is not None else -1,
                    "pairs": len(prep.walking.pairs), "plan_time_s": plan_s if motion == "plan" else 0.0,
                })
            r = rows[-2:]
            print(f"  seed {seed}: random configurations nominal {nominal:.2f} mm, walk {r[1]['random_mm']:.2f}, "
                  f"plan {r[0]['random_mm']:.2f} ({r[0]['random_mm'] / nominal:.3f} x nominal); held-out walk "
                  f"{r[1]['heldout_mm']:.3f} from the walk, {r[0]['heldout_mm']:.3f} from the plan", flush=True)
    return rows


def figure(df: pd.DataFrame, path: Path) -> None:
    from poecal.outputs import report

    plt = report.pyplot()
    robots = list(dict.fromkeys(df.robot))
    fig, axes = plt.subplots(1, len(robots), figsize=(5 * len(robots), 3.8), squeeze=False)
    for ax, name in zip(axes[0], robots):
        d = df[df.robot == name]
        for motion, color in (("walk", report.COLORS["prior"]), ("plan", report.COLORS["calibrated"])):
            g = d[d.motion == motion].groupby("duration_s")
            ax.errorbar(g.random_mm.mean().index, g.random_mm.mean(), yerr=g.random_mm.std(), marker="o",
                        color=color, capsize=3, label=f"calibrated from a {motion}")
        nom = d.groupby("duration_s").random_mm_nominal.mean()
        ax.plot(nom.index, nom, ls="--", color=report.COLORS["nominal"], label="nominal")
        ax.plot(nom.index, 0.05 * nom, ls=":", color="k", lw=1, label="0.05 x nominal")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(sorted(set(d.duration_s)), [f"{x:g}" for x in sorted(set(d.duration_s))])
        ax.xaxis.set_minor_formatter(plt.NullFormatter())
        ax.set_xlabel("duration [s]")
        ax.set_ylabel("mean position error, random configurations [mm]")
        ax.set_title(name)
        ax.legend(fontsize=7)
    report.save_png(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", nargs="+", default=["dyros_jet", "talos"])
    ap.add_argument("--durations", nargs="+", type=float, default=[15.0, 30.0, 60.0, 120.0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="results/plan_duration")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        # robots planned side by side plan their own two feet in one process each (the cores are taken)
        plan_workers = 1 if args.workers > 1 and len(args.robots) > 1 else None
        parts = list(pool.map(one_robot, args.robots, [args.durations] * len(args.robots),
                              [args.seeds] * len(args.robots), [plan_workers] * len(args.robots)))
    df = pd.DataFrame([r for p in parts for r in p])
    df.to_parquet(out / "plan_duration.parquet")
    figure(df, out / "plan_duration.png")
    table = df.groupby(["robot", "duration_s", "motion"]).agg(
        random_mm_nominal=("random_mm_nominal", "mean"), random_mm=("random_mm", "mean"),
        heldout_mm=("heldout_mm", "mean"), determined=("determined", "mean"), plan_time_s=("plan_time_s", "max"))
    table["random_x_nominal"] = table.random_mm / table.random_mm_nominal
    with pd.option_context("display.width", 160, "display.precision", 4):
        print(table.reset_index().to_string(index=False))
    print(f"wrote {out}/plan_duration.parquet and plan_duration.png in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
