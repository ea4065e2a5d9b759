"""Planned calibration motions under physics (MuJoCo; TALOS, Unitree G1): does the robot execute them on its
feet, and do the plan's own checks agree with what physics did?

For each robot: one default ``poecal plan`` motion of ``--duration`` seconds (the library's planner, seed 0);
then, for each seed, the robot deformed as ``--actual random --seed S`` executes it under MuJoCo (the balance
controller of a position-controlled humanoid, ``poecal simulate --engine mujoco --motion``). Per run: whether it
fell (and when, with the engine's one-line reason), the plan's predicted random-configuration error, its
``plan.json`` checks (the bodies' ZMP margin, the joints' torque as a share of their URDF efforts) beside what
physics did (the sole sensors' centre-of-pressure margin, the applied torques' share, the support sole's slip and
tilt in a median stance).

    python studies/physics_plans.py [--robots talos g1] [--seeds 1 2 3] [--duration 60] [--out results/physics_plans]

writes ``physics_plans.parquet`` and prints the table quoted in the README (a 60 s plan takes 1-2 minutes, each
physics run 10-20 s).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from poecal import datasets
from poecal import simulate as S
from poecal.geometry.robot import Robot
from poecal.physics import engine
from poecal.physics.walk import simulate_physics
from poecal.planning import options as plan_options, schedule


def one_robot(name: str, seeds: list[int], duration_s: float) -> list[dict]:
    robot = Robot.load(datasets.robot_spec(name))
    opts = plan_options.PlanOptions(duration_s=duration_s)
    p = schedule.plan(robot, opts)
    summary = p.summary.to_json()
    checks = summary["checks"]
    predicted = schedule.predicted(robot, p.motion, opts)["plan"]["random_rms_mm"]
    rows = []
    for seed in seeds:
        row = {"robot": name, "seed": seed, "duration_s": duration_s,
               "predicted_random_mm": predicted,
               "plan_zmp_margin_mm": 1e3 * checks["zmp_margin_min_m"],
               "plan_effort_share_max": checks["effort_share_max"], "plan_time_s": summary["plan_time_s"]}
        try:
            sim = simulate_physics(robot, None, S.Noise.preset("paper"), seed=seed,
                                   actual=S.random_actual(robot.model, seed), motion=p.motion)
        except engine.FallError as e:
            row.update(fell=True, why=str(e))
        else:
            phys = sim.physics
            row.update(fell=False, why="", physics_cop_margin_mm=phys["cop_margin_min_mm"],
                       physics_effort_share_max=phys["effort_share_max"], slip_mm_median=phys["slip_mm_median"],
                       tilt_mrad_median=phys["tilt_mrad_median"], yaw_mrad_median=phys["yaw_mrad_median"],
                       swing_load_max_n=phys["swing_load_max_n"], phases=phys["phases"])
        rows.append(row)
        print(f"{name} seed {seed}: " + ("fell: " + row["why"] if row["fell"] else
              f"kept its feet; CoP {row['physics_cop_margin_mm']:.1f} mm inside (plan's ZMP "
              f"{row['plan_zmp_margin_mm']:.1f}), torque {row['physics_effort_share_max']:.2f} of an effort (plan "
              f"{row['plan_effort_share_max']:.2f}), the swing sole's load at most {row['swing_load_max_n']:.0f} N, "
              f"median stance slip {row['slip_mm_median']:.1f} mm, tilt {row['tilt_mrad_median']:.1f} mrad (yaw "
              f"{row['yaw_mrad_median']:.1f})"), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["talos", "g1"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=Path("results/physics_plans"))
    args = ap.parse_args()
    rows = [r for name in args.robots for r in one_robot(name, args.seeds, args.duration)]
    table = pd.DataFrame(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_parquet(args.out / "physics_plans.parquet")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.drop(columns=["why"]).round(3).to_string(index=False))
    print(f"{int((~table['fell']).sum())} of {len(table)} runs kept their feet to the end")


if __name__ == "__main__":
    main()
