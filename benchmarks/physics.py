"""What the physics engine does and what it costs: a robot standing (the soles' load against the weight), then
TALOS and Unitree G1, each deformed as ``--actual random`` deforms them (seed 1, 5 mm / 10 mrad per joint
origin), walking each pattern for 60 s, rigid and with a compliant (harmonic-drive) transmission: each walk's wall
time against the simulated time (the budget: 60 s of physics in at most 60 s, so ``sim/wall >= 1``), the median
phase's sole slip, tilt and (of the tilt) turn about the vertical, and where it falls.

Run by hand: ``python benchmarks/physics.py [--duration 60] [--robots talos g1] [--seeds 1 2 3]`` (needs the
``[physics]`` extra; ``--seeds``: the deformations and walks drawn). Prints a table; asserts nothing.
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

#: A harmonic drive's torsional stiffness [N m/rad] (the compliant case).
HARMONIC_DRIVE = 2.0e4


def standing_load(robot: Robot) -> float:
    """The soles' vertical load over the weight after 2 s standing still."""
    pm = engine.build(robot, robot.model.nominal)
    ref = walk.walk_reference(robot, S.Gait(duration_s=1.0), 1)
    q0 = np.array([ref.q[0, robot.joint_names.index(j)] if j in robot.joint_names else pm.hold[i]
                   for i, j in enumerate(pm.joints)])
    traj = engine.run(pm, np.array([0.0, 2.0]), np.vstack([q0, q0]), ref.T_left0, 0.01)
    return float((traj.wrench["left"][-1, 2] + traj.wrench["right"][-1, 2]) / (pm.mass_kg * 9.81))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--robots", nargs="+", default=["talos", "g1"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1])
    args = ap.parse_args()
    print(f"{'robot':6s} {'walk':34s} {'simulated':>9s} {'wall':>7s} {'sim/wall':>8s} {'slip mm':>8s} "
          f"{'tilt mrad':>9s} {'yaw mrad':>8s}  outcome")
    for name in args.robots:
        robot = Robot.load(datasets.robot_spec(name))
        print(f"{name:6s} standing 2 s: the soles carry {standing_load(robot):.4f} x the weight")
        cases = [(f"{p}, deformed, rigid", p, None) for p in ("circle", "straight", "turn")]
        cases.append((f"circle, deformed, k = {HARMONIC_DRIVE:g} N m/rad", "circle", HARMONIC_DRIVE))
        for seed, (label, pattern, k) in ((s, c) for s in args.seeds for c in cases):
            actual = S.random_actual(robot.model, seed)
            label = label if args.seeds == [1] else f"{label}, seed {seed}"
            t0 = time.perf_counter()
            try:
                sim = walk.simulate_physics(robot, S.Gait(duration_s=args.duration, pattern=pattern), S.Noise(), seed,
                                            actual, engine.PhysicsOptions(stiffness=k))
                wall, p = time.perf_counter() - t0, sim.physics
                print(f"{name:6s} {label:34s} {args.duration:8.1f}s {wall:6.1f}s {args.duration / wall:8.2f} "
                      f"{p['slip_mm_median']:8.2f} {p['tilt_mrad_median']:9.1f} {p['yaw_mrad_median']:8.1f}  kept its "
                      "feet", flush=True)
            except engine.FallError as e:
                fell = float(str(e).split("t = ")[1].split(" s")[0])
                wall = time.perf_counter() - t0
                print(f"{name:6s} {label:34s} {fell:8.1f}s {wall:6.1f}s {fell / wall:8.2f} {'':>8s} {'':>9s} {'':>8s}  "
                      f"fell at {fell:.2f} s", flush=True)


if __name__ == "__main__":
    main()
