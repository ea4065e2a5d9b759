"""Walks and planned motions under physics, measured as a robot measures itself, with the truth known.

A walk's references are those of a position-controlled humanoid: the soles of the kinematic gait
(:func:`poecal.simulate.gait_poses`), a centre-of-mass path from the ZMP by preview control
(:mod:`poecal.physics.preview`), the pelvis moved until the URDF's centre of mass follows it, and the legs' joints
by inverse kinematics of the *nominal* model (as the robot's own controller computes them). A planned motion
(``poecal plan``) is executed as written. The robot (the *actual* one) then runs under MuJoCo
(:mod:`poecal.physics.engine`), and what it records is what poecal reads: encoders (motor side, with the
existing encoder noise), the camera's pose from the simulated link with the existing odometry noise, a 6-D
wrench per foot and the vertical contact forces as joint-log columns (``--contacts``). Per single-support phase
the run also says what physics did: the support sole's slip (mm) and tilt (mrad), each joint's deflection
``tau / k`` (mrad).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .. import simulate as sim_mod
from ..errors import InputError
from ..geometry import inertia
from ..geometry.robot import Robot
from ..walking import motion as motion_mod
from . import engine, preview

__all__ = ["CONTACT_COLUMNS", "WalkReference", "walk_reference", "planned_soles", "motion_reference",
           "planned_clearance", "phase_table", "simulate_physics"]

#: The joint-log columns of the vertical contact force on each sole [N] (``--contacts`` reads them).
CONTACT_COLUMNS = ("left_sole_force_z_n", "right_sole_force_z_n")
#: A swing sole carrying more than this share of the robot's weight touched the floor (a landing foot may touch a
#: few ms before its planned double support).
SWING_TOUCH_SHARE = 0.05
#: How often the references are computed [s]; the servos interpolate between them.
REFERENCE_DT_S = 0.005


@dataclass(frozen=True, eq=False)
class WalkReference:
    """Joint references (N, n) in ``Robot.joint_names`` order at ``time_s``, the planned support per sample, the
    planned left sole's first pose, the gait (None: a planned motion), and a walk's planned centre of mass and
    ZMP (N, 2)."""

    time_s: np.ndarray
    q: np.ndarray
    stance: np.ndarray
    T_left0: np.ndarray
    gait: sim_mod.Gait | None
    com: np.ndarray | None = None
    zmp: np.ndarray | None = None
    T_left: np.ndarray | None = None  # the planned soles (N, 4, 4)
    T_right: np.ndarray | None = None

    def base_pose(self, robot: Robot) -> np.ndarray:
        """(N, 4, 4) the base's planned pose in the world: the planned support sole's pose (the left one in
        double support) times the nominal chain sole -> pelvis. A plan may tilt and lower the base on purpose (an
        excitation turns the support leg's joints); a fall is a tilt or a drop away from this, not from the
        vertical and the starting height."""
        legs = robot.support.chains
        names = robot.joint_names
        T_l, T_r = (self.T_left, self.T_right) if self.T_left is not None else planned_soles(robot, self.q,
                                                                                             self.stance)
        out = np.empty((self.time_s.size, 4, 4))
        for side, T_sole in (("left", T_l), ("right", T_r)):
            on = (self.stance == side) | ((self.stance != "right") & (side == "left"))
            if on.any():
                chain = legs[side]
                out[on] = T_sole[on] @ chain.fk(self.q[on][:, [names.index(j) for j in chain.joint_names]])
        return out

    def balance_plan(self) -> engine.BalancePlan | None:
        """What the balance controller follows (None: a planned motion, executed as written)."""
        if self.com is None:
            return None
        return engine.BalancePlan(self.com, preview.support_share(self.stance), self.T_left, self.T_right,
                                  correct_swing=self.gait is not None)


def _legs_ik(robot: Robot, T_pelvis, T_left, T_right) -> np.ndarray:
    names = robot.joint_names
    inv = np.linalg.inv(T_pelvis)
    q = np.zeros((T_pelvis.shape[0], len(names)))
    for chain, T in ((robot.legs.chains["left"], T_left), (robot.legs.chains["right"], T_right)):
        qc = sim_mod.ik_walk(chain, robot.description, inv @ T)
        for k, j in enumerate(chain.joint_names):
            q[:, names.index(j)] = qc[:, k]
    return q


def walk_reference(robot: Robot, gait: sim_mod.Gait, seed: int, iterations: int = 3) -> WalkReference:
    """The references of a walk of ``gait`` (module docstring), the centre of mass at its standing height."""
    legs = robot.legs.chains
    T0l, T0r = (legs[s].fk(np.zeros(legs[s].n_joints)) for s in ("left", "right"))
    leg_height = float(-(T0l[2, 3] + T0r[2, 3]) / 2)
    gait = gait.for_leg(leg_height)
    spacing = gait.foot_spacing_m if gait.foot_spacing_m is not None else float(T0l[1, 3] - T0r[1, 3])
    t = np.arange(0.0, gait.duration_s + 1e-12, REFERENCE_DT_S)
    factors = sim_mod.step_factors(gait, seed)
    crouches = [gait.pelvis_height_m] if gait.pelvis_height_m is not None else \
        [c * leg_height for c in (0.90, 0.92, 0.94, 0.96)]
    for k, height in enumerate(crouches):
        Tp, Tl, Tr, stance, _, _ = sim_mod.gait_poses(gait, t, height, spacing, factors)
        try:
            q = _legs_ik(robot, Tp, Tl, Tr)
            break
        except InputError:
            if k == len(crouches) - 1:
                raise
    zmp_ref = preview.zmp_reference(stance, Tl[:, :2, 3], Tr[:, :2, 3])

    def com_world(q):  # the URDF's centre of mass, from the planned left sole
        m = motion_mod.Motion(t, robot.joint_names, q, np.full(t.size, "double"))
        c = motion_mod.centre_of_mass(robot, m, robot.spec.left_foot)
        return np.einsum("nij,nj->ni", Tl[:, :3, :3], c) + Tl[:, :3, 3]

    c0 = com_world(q)
    com, zmp = preview.com_path(zmp_ref, REFERENCE_DT_S, float(np.median(c0[:, 2])), start=c0[0, :2])
    Tp = Tp.copy()
    Tp[:, :2, 3] += com - c0[:, :2]
    for _ in range(iterations):  # the pelvis moved until the centre of mass follows the path
        q = _legs_ik(robot, Tp, Tl, Tr)
        Tp[:, :2, 3] -= com_world(q)[:, :2] - com
    q = _legs_ik(robot, Tp, Tl, Tr)
    return WalkReference(t, q, stance, Tl[0], replace(gait, pelvis_height_m=height), com, zmp, Tl, Tr)


def planned_soles(robot: Robot, q: np.ndarray, stance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The soles' world poses (N, 4, 4) of the joint angles ``q`` (``Robot.joint_names`` order) by the nominal
    model, the supporting sole fixed (the left one at the origin; in double support the last supporting one)."""
    legs = robot.legs.chains
    names = robot.joint_names
    T_pelvis = {s: legs[s].fk(q[:, [names.index(j) for j in legs[s].joint_names]]) for s in ("left", "right")}
    out = {s: np.empty_like(T_pelvis[s]) for s in ("left", "right")}
    anchor, T_anchor = "left", np.eye(4)
    for i, label in enumerate(stance):
        if label in ("left", "right") and label != anchor:  # the other sole takes over where it is
            T_anchor, anchor = out[label][i - 1] if i else np.eye(4), label
        other = "right" if anchor == "left" else "left"
        out[anchor][i] = T_anchor
        out[other][i] = T_anchor @ np.linalg.solve(T_pelvis[anchor][i], T_pelvis[other][i])
    return out["left"], out["right"]


def motion_reference(robot: Robot, motion: motion_mod.Motion) -> WalkReference:
    """A planned motion as references: its joints as written, its support labels, the left sole at the world's
    origin; the balance controller follows the plan's centre of mass over the soles the plan stands on."""
    t = np.asarray(motion.time_s, float) - motion.time_s[0]
    q = motion.select(robot.joint_names)
    stance = np.asarray(motion.support)
    Tl, Tr = planned_soles(robot, q, stance)
    c = motion_mod.centre_of_mass(robot, motion_mod.Motion(t, robot.joint_names, q, stance), robot.spec.left_foot)
    com = (np.einsum("nij,nj->ni", Tl[:, :3, :3], c) + Tl[:, :3, 3])[:, :2]
    return WalkReference(t, q, stance, np.eye(4), None, com, com, Tl, Tr)


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))


#: Where the planned swing sole is this far above the support sole's plane [m], a load on it or a joint at its
#: effort is the motion's, not its lift-off or landing; below the planner's 2 cm clearance, since a deformed
#: robot's swing sole is a centimetre or two lower than planned (TALOS's struck the floor where its plan kept it
#: 2 cm up, and still carried 263 N where its plan had lifted it 1.5-3 cm).
PLANNED_CLEAR_M = 0.015


def planned_clearance(ref: WalkReference, feet) -> np.ndarray:
    """(N,) the planned swing sole's lowest corner over the planned support sole's plane [m] at each reference
    sample (inf in double support)."""
    T_l, T_r = ref.T_left, ref.T_right
    out = np.full(ref.time_s.size, np.inf)
    corners = np.c_[feet.corners(), np.ones(4)]
    for side, T_s, T_o in (("left", T_l, T_r), ("right", T_r, T_l)):
        on = ref.stance == side
        if on.any():
            rel = np.linalg.solve(T_s[on], T_o[on])  # the swing sole in the support sole's frame
            out[on] = np.einsum("nij,kj->nki", rel, corners)[:, :, 2].min(axis=1)
    return out


def phase_table(pm: engine.PhysicsModel, traj: engine.Trajectory, stance: np.ndarray, names,
                clear: np.ndarray | None = None) -> dict:
    """Per single-support phase of the planned ``stance`` (at the trajectory's samples): its foot and times, the
    support sole's largest slip [mm] and tilt [mrad] from its pose at the phase's start (and the part of that
    turn about the floor's normal, its creep in yaw [mrad]), the centre of pressure's smallest distance inside
    the sole's rectangle [mm] (the sensor's, negative: the sole carried on an edge, or unloaded), the largest
    vertical force on the other sole [N] (above 0: the swing foot struck the floor) and the largest torque of a
    joint of ``names`` as a share of its URDF effort, these three where ``clear`` (the samples whose planned swing
    sole is off the floor, not its lift-off or landing; default all); each joint of ``names``'s largest
    deflection ``tau / k`` [mrad] (0 for a rigid transmission)."""
    rows = {"phase": [], "foot": [], "t_start_s": [], "t_end_s": [], "slip_mm": [], "tilt_mrad": [], "yaw_mrad": [],
            "cop_margin_min_mm": [], "swing_load_max_n": [], "effort_share_max": []}
    idx_names = [pm.joints.index(j) for j in names]
    share = (np.abs(traj.torque) / engine.effort_limits(pm))[:, idx_names]
    clear = np.ones(traj.time_s.size, bool) if clear is None else np.asarray(clear, bool)
    half = np.array([pm.options.feet.length_m, pm.options.feet.width_m]) / 2
    k = pm.k_transmission
    idx = [pm.joints.index(j) for j in names]
    deflection = np.where(np.isfinite(k), traj.torque / np.where(np.isfinite(k), k, 1.0), 0.0)[:, idx] * 1e3
    defl = {f"deflection_mrad_{j}": [] for j in names}
    edges = np.flatnonzero(np.r_[True, stance[1:] != stance[:-1], True])
    for n, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        foot = stance[a]
        if foot not in ("left", "right") or b - a < 2:
            continue
        T = traj.T_sole[foot][a:b]
        rel = np.linalg.inv(T[0]) @ T
        rows["phase"].append(n)
        rows["foot"].append(foot)
        rows["t_start_s"].append(float(traj.time_s[a]))
        rows["t_end_s"].append(float(traj.time_s[b - 1]))
        rows["slip_mm"].append(float(np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1).max() * 1e3))
        rows["tilt_mrad"].append(float(_rotation_angle(rel[:, :3, :3]).max() * 1e3))
        yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
        rows["yaw_mrad"].append(float(np.abs(yaw - yaw[0]).max() * 1e3))
        up = clear[a:b]
        w = traj.wrench[foot][a:b][up]
        cop = np.c_[-w[:, 4], w[:, 3]] / np.maximum(w[:, 2:3], 1e-9)  # (x, y) in the sole's frame
        inside = np.where(w[:, 2] > 0, np.min(half - np.abs(cop), axis=1), -np.inf)
        rows["cop_margin_min_mm"].append(float(max(inside.min(initial=np.inf), -1.0) * 1e3))
        swing_fz = traj.wrench["right" if foot == "left" else "left"][a:b, 2]
        rows["swing_load_max_n"].append(float(swing_fz[up].max(initial=0.0)))
        rows["effort_share_max"].append(float(share[a:b][up].max(initial=0.0)))
        for c, j in enumerate(names):
            defl[f"deflection_mrad_{j}"].append(float(np.abs(deflection[a:b, c]).max()))
    out = {k: np.array(v) for k, v in rows.items()}
    out.update({k: np.array(v, float) for k, v in defl.items()})
    return out


def simulate_physics(robot: Robot, gait: sim_mod.Gait | None, noise: sim_mod.Noise, seed: int,
                     actual: np.ndarray, options: engine.PhysicsOptions = engine.PhysicsOptions(),
                     motion: motion_mod.Motion | None = None, camera_rate_hz: float | None = None,
                     progress: Callable[[str], None] | None = None) -> sim_mod.Simulation:
    """A walk of ``gait`` (or the planned ``motion``) of the actual robot under physics, measured
    (module docstring)."""
    rng = np.random.default_rng(seed)
    pm = engine.build(robot, actual, options)
    ref = motion_reference(robot, motion) if motion is not None else walk_reference(robot, gait, seed)
    names = robot.joint_names
    cols = [names.index(j) if j in names else -1 for j in pm.joints]
    q_pm = np.column_stack([ref.q[:, c] if c >= 0 else np.full(ref.time_s.size, pm.hold[i])
                            for i, c in enumerate(cols)])
    traj = engine.run(pm, ref.time_s, q_pm, ref.T_left0, options.timestep_s, progress, ref.balance_plan(),
                      ref.base_pose(robot))
    joint_rate = gait.joint_rate_hz if gait is not None else motion.rate_hz
    cam_rate = camera_rate_hz or (gait.camera_rate_hz if gait is not None else 30.0)
    step = options.timestep_s

    def at(times):  # the recorded samples nearest to ``times``
        return np.clip(np.rint((times - traj.time_s[0]) / step).astype(int), 0, traj.time_s.size - 1)

    t_end = traj.time_s[-1]
    j_idx = at(np.arange(0.0, t_end + 1e-12, 1.0 / joint_rate))
    c_idx = np.unique(at(np.arange(0.0, t_end + 1e-12, 1.0 / cam_rate)))
    in_names = [pm.joints.index(j) for j in names]
    q_log = sim_mod.encoders(traj.q_encoder[j_idx][:, in_names], noise, rng)
    T_true = traj.T_camera[c_idx]
    T_meas, xi_inc, xi_pose = sim_mod.camera_noise(T_true, noise, rng)
    k_ref = np.clip(np.searchsorted(ref.time_s, traj.time_s, side="right") - 1, 0, ref.time_s.size - 1)
    stance_all = ref.stance[k_ref]
    stance_cam = stance_all[c_idx]
    reference = stance_cam.copy()
    last = "left"
    for i, s in enumerate(stance_cam):  # double support keeps the last single-support sole
        reference[i] = last if s == "double" else s
        last = reference[i]
    wr = {s: traj.wrench[s][j_idx] for s in ("left", "right")}
    signals = {CONTACT_COLUMNS[0]: wr["left"][:, 2], CONTACT_COLUMNS[1]: wr["right"][:, 2]}
    wrench_cols = {"time": traj.time_s[j_idx]}
    for s in ("left", "right"):
        for c, axis in enumerate(("fx_n", "fy_n", "fz_n", "tx_nm", "ty_nm", "tz_nm")):
            wrench_cols[f"{s}_{axis}"] = wr[s][:, c]
    chain_joints = list(dict.fromkeys(j for c in robot.model.chains.values() for j in c.joint_names))
    clear = (planned_clearance(ref, options.feet) > PLANNED_CLEAR_M)[k_ref]
    phases = phase_table(pm, traj, stance_all, chain_joints, clear)
    mujoco = engine.require_mujoco()
    box = mujoco.mj_name2id(pm.mj, mujoco.mjtObj.mjOBJ_GEOM, "poecal_left_sole_box")
    physics = {"engine": "mujoco", "mujoco_version": mujoco.__version__,
               "options": options.to_json(), "mass_kg": pm.mass_kg,
               "contact_solref": [float(v) for v in pm.mj.geom_solref[box]],  # MuJoCo's defaults: a soft contact
               "contact_solimp": [float(v) for v in pm.mj.geom_solimp[box]],
               "servo_kp_nm_per_rad": float(options.servo_stiffness * pm.mass_kg * inertia.GRAVITY_M_S2
                                            * pm.leg_height_m),
               "phases": int(phases["phase"].size),
               "slip_mm_max": float(phases["slip_mm"].max(initial=0.0)),
               "tilt_mrad_max": float(phases["tilt_mrad"].max(initial=0.0)),
               "slip_mm_median": float(np.median(phases["slip_mm"])) if phases["slip_mm"].size else 0.0,
               "tilt_mrad_median": float(np.median(phases["tilt_mrad"])) if phases["tilt_mrad"].size else 0.0,
               "yaw_mrad_median": float(np.median(phases["yaw_mrad"])) if phases["yaw_mrad"].size else 0.0,
               "cop_margin_min_mm": float(phases["cop_margin_min_mm"].min(initial=np.inf))
               if phases["cop_margin_min_mm"].size else 0.0,
               "effort_share_max": float(phases["effort_share_max"].max(initial=0.0)),
               "swing_load_max_n": float(phases["swing_load_max_n"].max(initial=0.0)),
               "swing_touched_phases": int(np.sum(phases["swing_load_max_n"]
                                                  > SWING_TOUCH_SHARE * pm.mass_kg * inertia.GRAVITY_M_S2)),
               "effort_reached_phases": int(np.sum(phases["effort_share_max"] >= 0.999)),
               "contact_friction_cone": "elliptic", "contact_impratio": float(pm.mj.opt.impratio)}
    return sim_mod.Simulation(robot, ref.gait if gait is not None else None, noise, seed, actual,
                              traj.time_s[j_idx], q_log, traj.time_s[c_idx] - noise.clock_offset_s, T_meas,
                              traj.q_link[c_idx][:, in_names], T_true, reference, stance_cam, xi_inc, xi_pose,
                              None, signals, "mujoco", physics,
                              {"foot_wrenches.csv": wrench_cols, "physics_phases.parquet": phases})
