"""Calibrate a walk: a deformed DYROS-JET walks 15 s; its joint encoders and head-camera odometry calibrate it.

Run from anywhere: ``python examples/01_calibrate_a_walk.py [OUT]`` (OUT defaults to ./example-walk).
"""

import sys
from pathlib import Path

import poecal
from poecal import datasets, simulate
from poecal.estimation import evaluate
from poecal.geometry import urdf

out = Path(sys.argv[1] if len(sys.argv) > 1 else "example-walk")

# 1. The robot setup: a URDF, its soles, its camera (the shipped DYROS-JET; yours: poecal.RobotSpec(...)).
robot = poecal.Robot.load(datasets.robot_spec("dyros_jet"))

# 2. The logs a robot records: here a simulated walk of its deformed twin (the paper's Table I), with the
#    paper's odometry noise. On a robot: poecal.Inputs(robot=spec, joints=..., poses=...) and poecal.prepare.
walk = simulate.simulate(robot, poecal.Gait(duration_s=15.0), poecal.Noise.preset("paper"), seed=1)

# 3. The walking pipeline: support phases (paper eq. 1), synchronisation, single-support pairs.
prepared = poecal.prepare_logs(robot, walk.joint_log(), walk.pose_log())
print("pairs:", prepared.walking.summary["pairs"])

# 4. The fit: link twists by Gauss-Newton, the prior's scale chosen by the data (the paper's noise stated).
settings = poecal.Settings(sigma_trans_m=2e-4 / 3**0.5, sigma_rot_rad=1e-4 / 3**0.5)
result = poecal.fit(prepared.model, prepared.observations, settings)
print(f"{result.identifiability.rank} of {len(result.params)} directions determined by the walk")

# 5. Against the truth, on a walk the fit has not seen: the calibrated model's relative-pose error.
held_out = simulate.simulate(robot, poecal.Gait(duration_s=15.0), poecal.Noise(), seed=2)
for label, params in (("nominal", robot.model.nominal), ("calibrated", result.params)):
    print(f"held-out walk, {label}: {evaluate.walk_errors(held_out, params)[0].mean():.3f} mm")

# 6. The calibrated URDF: the input URDF with the calibrated <origin>s.
out.mkdir(parents=True, exist_ok=True)
urdf.export(robot.model, result.params, out / "calibrated.urdf")
print("wrote", out / "calibrated.urdf")
