"""Monitor a calibrated robot: calibrate a walk, then watch a later walk phase by phase, as the robot would on
board, and see the monitor name the joint a knock moved.

Run from anywhere: ``python examples/03_monitor_a_walk.py``.
"""

import numpy as np

import poecal
from poecal import datasets, simulate
from poecal.estimation import monitoring, streaming
from poecal.estimation.prior import START_STD, Groups
from poecal.estimation.residual import weights

# 1. A calibrated model: a 30 s walk of the deformed robot, calibrated (see 01_calibrate_a_walk.py).
robot = poecal.Robot.load(datasets.robot_spec("dyros_jet"))
noise = poecal.Noise.preset("paper")
settings = poecal.Settings(sigma_trans_m=2e-4 / 3**0.5, sigma_rot_rad=1e-4 / 3**0.5)
train = simulate.simulate(robot, poecal.Gait(duration_s=30.0), noise, seed=1)
prepared = poecal.prepare_logs(robot, train.joint_log(), train.pose_log())
result = poecal.fit(prepared.model, prepared.observations, settings)

# 2. The monitor's constant model: the calibrated parameters with their posterior covariance.
calibrated = robot.model.with_nominal(result.params)
names = calibrated.param_names
component = Groups.make("component", names)
change_std = component.expand(component.of(*START_STD))
options = poecal.MonitorOptions()
table = prepared.walking.pairs
monitor = monitoring.posterior_monitor(calibrated, table, table.weights("increment"),
                                       weights(settings.sigma_rot_rad, settings.sigma_trans_m), result.prior_std,
                                       change_std, options)

# 3. A later walk: at 20 s the right ankle's origin turns by 20 mrad (a knock).
knocked = np.array(train.actual)
knocked[names.index("R_AnklePitch.wz")] += 0.02
later = simulate.simulate(robot, poecal.Gait(duration_s=40.0), noise, seed=2, actual=train.actual,
                          change=(20.0, knocked))
walk = poecal.prepare_logs(robot, later.joint_log(), later.pose_log()).walking.pairs

# 4. The monitor, one single-support phase at a time (a fixed-size state: the same code runs in the generated C).
state = streaming.MonitorState.start(monitor)
for rows, foot, q_a, q_b, dg in monitoring.walk_phases(walk, robot):
    report = streaming.update(monitor, state, {foot: q_a}, {foot: q_b}, {foot: dg})
    if report.alarm:
        print(f"alarm at t = {rows.t_a_s.min():.1f} s: changed {', '.join(report.changed_joints) or 'no single joint'}")
        break
else:
    print("no alarm")
