"""Planning a calibration motion: a motion the robot executes on its own feet so that its head camera's odometry
determines what walking cannot.

What moves the information is the support leg's configuration relative to the camera: during single support
the sole is still, and every joint of the chain sole -> pelvis -> camera can sweep its range. The plan stands on
two fixed footprints, a few long stances alternating the support foot (a stance change costs a transfer and
two lifts, time the support chains cannot see):

- double support, **transfer**: the pelvis moves (minimum jerk) from above one sole to above the other, both
  legs by inverse kinematics, both soles flat;
- single support, **lift** / **lower**: the swing sole rises vertically by ``lift_m`` and comes back down;
- single support, **excite**: a chain of phases from the lifted posture through postures drawn from the whole
  feasible set and back, each ``q(t) = m(t) + sum_k phi_k(t/T) c_k`` with ``m`` the minimum-jerk move from the
  phase's start to its destination and ``phi_k(s) = 64 s^3 (1 - s)^3 cos(k pi s)`` (C2: at rest at both ends)
  over the support leg, the swing leg and any upper-body joint of the chains. A phase's destination is the one
  of ``candidates`` random feasible postures (:func:`posture_pool`) whose move alone lowers the criterion most
  (:func:`next_posture`): what a walk's neighbourhood cannot show, postures far apart can. Its coefficients
  ``c`` are chosen by IPOPT (CasADi) to minimise the A-optimal criterion of :mod:`poecal.estimation.design`, the
  predicted RMS position error on random leg configurations after all the phases so far (sequential design,
  the stances in rounds of one per support side, the two sides' found at once on two cores: each phase adds
  what the rounds before and its stance's previous phases left undetermined; a phase is judged by the part of the criterion its own support chain can lower, not by
  the other leg's), then re-optimised knowing all the other phases (``refine_passes``; each side's in turn,
  the other side's as the pass found them, both sides at once), under the constraints of
  :func:`poecal.walking.motion.check` at dense samples: joint limits with a margin, joint speeds and accelerations,
  the zero-moment point of the rigid bodies' masses, each with its own acceleration, over the support sole (so
  that the motion's own accelerations do not tip the robot; of one point mass where the URDF has no inertials), the swing sole above the ground with a clearance, the pelvis height
  difference of paper eq. 1 above its threshold (so that ``poecal calibrate`` detects the support without
  contact signals), the swing foot beside the support foot, and the centre of mass over the support sole with
  a margin (quasi-static balance; the pelvis where the URDF has no inertials).

``plan.json`` says what the plan is predicted to determine against a plain walk of the same duration (both run
through the calibration's own pipeline: support detection, pairs), with the criterion used.
"""

__all__ = []
