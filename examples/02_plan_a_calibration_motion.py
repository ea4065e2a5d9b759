"""Plan a calibration motion: what DYROS-JET should do on its own feet so that its camera determines what a
walk cannot, and what that motion is predicted to determine against a walk of the same length.

Run from anywhere: ``python examples/02_plan_a_calibration_motion.py [OUT]`` (OUT defaults to ./example-plan).
The default plan is 60 s (minutes to design); this one is 16 s with a small search, for a quick look.
"""

import sys
from pathlib import Path

import poecal
from poecal import datasets
from poecal.outputs import plans
from poecal.planning.schedule import describe

out = Path(sys.argv[1] if len(sys.argv) > 1 else "example-plan")

# 1. The robot setup (the plan keeps its URDF's joint limits, speed limits and, where it has them, inertials).
robot = poecal.Robot.load(datasets.robot_spec("dyros_jet"))

# 2. The options: a short plan, few candidate postures, no refinement pass (poecal.PlanOptions() is the default).
options = poecal.PlanOptions(duration_s=16.0, stance_s=8.0, candidates=4, pool=100, refine_passes=0,
                             max_iterations=25)

# 3. The sequential design: stances on fixed footprints, excitation phases chosen by IPOPT (A-optimal).
plan = poecal.plan(robot, options, progress=print)

# 4. What it is predicted to determine, against a walk of the same duration (both through the pipeline).
summary = describe(robot, plan, options)
for what in ("nominal", "walk", "plan"):
    print(f"predicted random-configuration error, {what}: {summary['predicted'][what]['random_rms_mm']:.2f} mm")

# 5. The plan folder: motion.csv (what the robot executes), plan.json, plan.png, robot.json, nominal.urdf.
print("wrote", out, plans.write_files(out, robot, plan, plans.as_written(summary)))
