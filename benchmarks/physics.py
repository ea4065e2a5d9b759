"""What the physics engine does today and what it costs: TALOS standing (the soles' load against the weight),
walking slowly and at the default gait, nominal and deformed, each walk's wall time against the simulated time
(the issue's budget: 60 s of physics in at most 60 s), the median phase's sole slip and tilt, and where it falls.

Run by hand: ``python benchmarks/physics.py [--duration 60]`` (needs the ``[physics]`` extra). Prints a table;
asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from poecal import datasets  # noqa: E402
from poecal import simulate as S  # noqa: E402
from poecal.geometry.robot import Robot  # noqa: E402
from poecal.physics import engine, walk  # noqa: E402

SLOW = dict(pattern="straight", single_support_s=0.8, double_support_s=0.4, step_length_m=0.10, jitter=0.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    robot = Robot.load(datasets.robot_spec("talos"))
    pm = engine.build(robot, robot.model.nominal)
    ref = walk.walk_reference(robot, S.Gait(duration_s=1.0, **SLOW), 1)
    q0 = np.array([ref.q[0, robot.joint_names.index(j)] if j in robot.joint_names else pm.hold[i]
                   for i, j in enumerate(pm.joints)])
    traj = engine.run(pm, np.array([0.0, 2.0]), np.vstack([q0, q0]), ref.T_left0, 0.01)
    load = (traj.wrench["left"][-1, 2] + traj.wrench["right"][-1, 2]) / (pm.mass_kg * 9.81)
    print(f"standing 2 s: the soles carry {load:.4f} x the weight")
    print(f"{'walk':44s} {'simulated':>10s} {'wall':>8s} {'slip mm':>8s} {'tilt mrad':>9s}  outcome")
    cases = [("slow straight, nominal, 10 s", dict(SLOW), None),
             ("slow straight, nominal", dict(SLOW), None),
             ("default gait (circle, 0.6/0.2 s), nominal", {}, None),
             ("slow straight, deformed 1 mm / 2 mrad", dict(SLOW), (0.001, 0.002)),
             ("slow straight, deformed 5 mm / 10 mrad", dict(SLOW), (0.005, 0.010))]
    for label, gait, deform in cases:
        duration = 10.0 if label.endswith("10 s") else args.duration
        actual = robot.model.nominal if deform is None else S.random_actual(robot.model, 1, *deform)
        t0 = time.perf_counter()
        try:
            sim = walk.simulate_physics(robot, S.Gait(duration_s=duration, **gait), S.Noise(), 1, actual)
            p = sim.physics
            print(f"{label:44s} {duration:9.1f}s {time.perf_counter() - t0:7.1f}s {p['slip_mm_median']:8.2f} "
                  f"{p['tilt_mrad_median']:9.1f}  kept its feet")
        except engine.FallError as e:
            fell = str(e).split("t = ")[1].split(" s")[0]
            print(f"{label:44s} {float(fell):9.1f}s {time.perf_counter() - t0:7.1f}s {'':>8s} {'':>9s}  fell at "
                  f"{fell} s")


if __name__ == "__main__":
    main()
