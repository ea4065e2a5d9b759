"""The robot under contact physics (MuJoCo): the model built from the robot setup, and a motion executed on it.

The model is MuJoCo's own import of the *actual* robot's URDF (the deformed joint origins written into it, so
that ``actual.urdf`` is the truth of what was simulated), without visual or collision geometry, on a floor;
each sole a box of the setup's sole size (the only contacts); the URDF root on a free joint; a position servo
per joint (the chains', the frozen ones held at their value, the others at 0) with gains scaled to the robot:
``kp = servo_stiffness m g h`` (``m`` the robot's mass, ``h`` its straight-leg height) and ``kv = servo_damping_s
kp``; a rotor inertia per joint scaled with the mass. A compliant transmission of stiffness ``k`` (N m/rad)
between motor and link makes the servo's stiffness ``kp k / (kp + k)`` as seen from the link, and the encoder,
on the motor side, reads ``q_link + tau / k``. A 6-D force/torque sensor sits at each sole's origin.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Mapping

import numpy as np

from .. import inverse_kinematics
from ..errors import InputError, PoecalError, option
from ..estimation import compiled
from ..geometry import batch, lie, urdf
from ..geometry.robot import Robot
from ..geometry.inertia import GRAVITY_M_S2
from ..walking.motion import Feet

__all__ = ["PhysicsOptions", "FallError", "PhysicsModel", "BalancePlan", "Balance", "IK_DAMPING", "IK_MAX_STEP_RAD",
           "damped_step", "require_mujoco", "build",
           "Trajectory", "wrench_indices", "ground_wrench", "place", "effort_limits", "run"]


@dataclass(frozen=True)
class PhysicsOptions:
    """How the robot is simulated under physics (every value recorded in ``meta.json``)."""

    servo_stiffness: float = 12.0  # kp in units of the robot's weight times its leg length, per radian
    servo_damping_s: float = 0.02  # kv / kp
    armature_kgm2: float = 0.1  # rotor inertia per joint of a 90 kg robot, scaled with the mass
    timestep_s: float = 0.001
    friction: float = 1.0  # sole-floor
    # the friction cone elliptic and this much harder than the normal contact (MuJoCo's impratio): MuJoCo's
    # default soft pyramidal friction lets a loaded sole creep (about 15 mrad of yaw and 2.6 mm per TALOS stance)
    friction_hardness: float = 10.0
    feet: Feet = field(default_factory=Feet)  # the soles' contact boxes
    stiffness: Mapping[str, float] | float | None = None  # transmission stiffness [N m/rad]: one, per joint, None rigid
    settle_s: float = 1.0  # standing still on both feet before the motion starts (not recorded)
    # the balance controller of a position-controlled humanoid: the legs' references shifted, through the nominal
    # inverse kinematics, so that the pelvis moves against the centre of mass's error from its planned path
    # (m of shift per m of error, and per m/s of velocity error); 0: open loop
    balance_gain: float = 2.0
    balance_damping_s: float = 0.4
    balance_integral_s: float = 2.0  # ... and per m of error integrated over this time; 0: no integral action
    balance_filter_s: float = 0.02  # ... the shift low-passed with this time constant; 0: not filtered
    # ... and in double support the legs lengthen or shorten with the error of the force difference between the
    # soles against the share the centre of mass asks of each (m/s per the robot's weight), returning to the
    # reference with a time constant: a deformed robot's legs are not the lengths the nominal model says
    force_difference: float = 0.5
    length_recovery_s: float = 2.0
    # ... and the steps are steered: the swing foot turns by this share of the support sole's heading error from
    # the plan (a deformed robot's steps turn it), while the support leg's own turn relaxes over the planted foot;
    # 0: off
    steering: float = 0.5
    control_dt_s: float = 0.005
    max_tilt_rad: float = 0.5  # a fall: the base tilts beyond this
    min_height_share: float = 0.6  # ... or sinks below this share of its starting height

    def __post_init__(self):
        for name in ("servo_stiffness", "servo_damping_s", "timestep_s", "friction", "friction_hardness",
                     "max_tilt_rad", "min_height_share"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"physics option {name} is {v!r}; give a positive number")
        for name in ("armature_kgm2", "balance_filter_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"physics option {name} is {v!r}; give 0 or more")
        values = self.stiffness.values() if isinstance(self.stiffness, Mapping) else \
            [] if self.stiffness is None else [self.stiffness]
        for v in values:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{option('stiffness')} {v!r}: a transmission's stiffness is a positive number "
                                 "of N m/rad (a harmonic drive: 1e4 to 1e5); leave it out for a rigid one")

    def stiffness_of(self, joint: str) -> float:
        """The transmission stiffness of ``joint`` [N m/rad] (inf: rigid)."""
        if self.stiffness is None:
            return math.inf
        if isinstance(self.stiffness, Mapping):
            return float(self.stiffness.get(joint, math.inf))
        return float(self.stiffness)

    def to_json(self) -> dict:
        d = asdict(self)
        d["stiffness"] = dict(self.stiffness) if isinstance(self.stiffness, Mapping) else self.stiffness
        return d


#: How far inside its joint's range a servo's target stays [rad].
TARGET_MARGIN_RAD = 0.01


#: How fast a swing foot turns to its steered heading [s].
STEER_S = 0.1


#: A fall names the joints whose torque was at its URDF effort within this time before it [s].
SATURATION_BEFORE_FALL_S = 1.0


class FallError(PoecalError):
    """The robot fell: the motion is not one it can execute on its feet."""


def require_mujoco():
    """The ``mujoco`` module, or a one-line error naming the extra that installs it."""
    try:
        import mujoco
    except ImportError:
        raise InputError("the physics engine needs MuJoCo: pip install 'poecal[physics]' (or pip install mujoco)") \
            from None
    return mujoco


@dataclass(frozen=True, eq=False)
class PhysicsModel:
    """A compiled MuJoCo model of the robot and where poecal's names live in it."""

    robot: Robot
    options: PhysicsOptions
    mj: object  # mujoco.MjModel
    joints: tuple[str, ...]  # every actuated joint, in actuator order
    qpos: np.ndarray  # qpos address of each of ``joints``
    dof: np.ndarray  # dof address of each of ``joints``
    hold: np.ndarray  # the servo target of each joint that is not driven by the motion (frozen: its value)
    k_transmission: np.ndarray  # per joint (inf: rigid)
    sole_bodies: tuple[int, int]  # left, right
    camera_body: int
    base_body: int
    sensor_adr: dict  # "left_force", "left_torque", ... -> sensordata address
    mass_kg: float
    leg_height_m: float
    legs: dict = field(default_factory=dict)  # side -> actuator indices of the leg chain's joints (pelvis -> sole)


@dataclass(frozen=True, eq=False)
class BalancePlan:
    """What the balance controller follows, at the reference's times: the planned centre of mass (N, 2, world),
    the left sole's share of the support (N,) and the planned soles (N, 4, 4). The centre of mass is followed
    where the plan puts it relative to the soles the robot actually stands on (a deformed robot's feet land
    elsewhere than planned), blended by the share."""

    com: np.ndarray
    share_left: np.ndarray
    T_left: np.ndarray
    T_right: np.ndarray
    # the swing leg corrected with the pelvis's shift, so that a walk's swing foot lands where planned; a planned
    # motion's swing leg keeps its joints (they are part of its designed balance and excitation)
    correct_swing: bool = True


class Balance:
    """The balance controller of :class:`PhysicsOptions` (working data of one run: the last centre of mass)."""

    def __init__(self, pm: "PhysicsModel", correct_swing: bool = True):
        self.pm = pm
        self.chains = {s: pm.robot.legs.chains[s] for s in ("left", "right")}
        self.ik = {s: inverse_kinematics.ik_function(c) for s, c in self.chains.items()}
        self.fk = {s: c.fk_function for s, c in self.chains.items()}  # one CasADi call per control step
        n = self.chains["left"].n_joints
        self._T, self._e, self._Jt = np.empty((4, 4)), np.empty(6), np.empty((n, 6))  # numpy buffers of the calls
        self.last = None
        self.shift = None  # the filtered shift of the pelvis (x y) [m]
        self.correct_swing = correct_swing  # (BalancePlan.correct_swing)
        self.length = 0.0
        self.integral = np.zeros(2)  # the centre of mass's error, integrated over balance_integral_s [m]
        self.heading_error = 0.0  # the support sole's heading from its planned one [rad]
        self.share_left = 0.5
        self.turn = {s: 0.0 for s in self.chains}  # each leg's turn about the vertical, seen from the pelvis [rad]
        self.weight = pm.mass_kg * GRAVITY_M_S2

    def target(self, d, plan: BalancePlan, k: int) -> np.ndarray:
        """The planned centre of mass at reference sample ``k`` carried onto the soles as they are (x y)."""
        p = np.array([plan.com[k][0], plan.com[k][1], 0.0, 1.0])
        out = np.zeros(2)
        self.share_left = float(plan.share_left[k])
        for side, body, T_plan, w in (("left", self.pm.sole_bodies[0], plan.T_left[k], plan.share_left[k]),
                                      ("right", self.pm.sole_bodies[1], plan.T_right[k], 1 - plan.share_left[k])):
            if w > 0:
                T = _pose(d, body)
                out += w * (T @ np.linalg.solve(T_plan, p))[:2]
                if w == 1:
                    self.heading_error = _wrap(math.atan2(T[1, 0], T[0, 0]) - math.atan2(T_plan[1, 0], T_plan[0, 0]))
        return out

    def command(self, d, q: np.ndarray, com_ref: np.ndarray, vel_ref: np.ndarray, dt: float) -> np.ndarray:
        """The servo targets for the reference ``q`` (``pm.joints`` order) at the centre of mass ``com_ref``
        (world, x y) and its planned velocity."""
        o = self.pm.options
        c = np.array(d.subtree_com[self.pm.base_body][:2])
        v = np.zeros(2) if self.last is None else (c - self.last) / dt
        self.last = c
        shift = np.zeros(3)
        err = com_ref - c
        if o.balance_integral_s > 0:  # a steady error (a deformed robot's centre of mass is not the URDF's) goes
            self.integral = np.clip(self.integral + dt / o.balance_integral_s * err, -0.03, 0.03)
        shift[:2] = np.clip(o.balance_gain * (err + self.integral) + o.balance_damping_s * (vel_ref - v), -0.05, 0.05)
        if o.balance_filter_s > 0:  # low-passed: the servos carry a shift out within one control period, so
            # the loop's gain there (2 x 0.8 of the mass moved) alternated its sign every 5 ms (a 100 Hz chatter of
            # the centre of pressure, 8-15 mm RMS on a TALOS plan; 1.8 mm filtered over 20 ms)
            a = min(1.0, dt / o.balance_filter_s)
            self.shift = shift[:2].copy() if self.shift is None else self.shift + a * (shift[:2] - self.shift)
            shift[:2] = self.shift
        fl, fr = (float(ground_wrench(self.pm, d, s)[2]) for s in ("left", "right"))
        if min(fl, fr) > 0.05 * self.weight:  # double support: the force difference against the share asked
            pl, pr = (np.array(d.xpos[b][:2]) for b in self.pm.sole_bodies)
            a = float(np.clip(np.dot(com_ref - pr, pl - pr) / max(np.dot(pl - pr, pl - pr), 1e-9), 0.0, 1.0))
            err = (fl - fr) - (2 * a - 1) * (fl + fr)
            self.length += dt * o.force_difference * err / self.weight
        self.length -= dt / o.length_recovery_s * self.length
        self.length = float(np.clip(self.length, -0.05, 0.05))
        R = d.xmat[self.pm.base_body].reshape(3, 3)
        if o.steering > 0:
            for s, w in (("left", self.share_left), ("right", 1 - self.share_left)):
                if w == 0:  # swinging: turn toward the steered heading
                    goal_turn = float(np.clip(-o.steering * self.heading_error, -0.1, 0.1))
                    self.turn[s] += dt / STEER_S * (goal_turn - self.turn[s])
                elif w == 1:  # supporting: the pelvis turns back over the planted foot
                    self.turn[s] -= dt / (3 * STEER_S) * self.turn[s]
        move = R.T @ -shift  # the soles, seen from the pelvis, move against the pelvis's shift
        out = q.copy()
        swing = "left" if self.share_left == 0 else "right" if self.share_left == 1 else None
        for s, chain in self.chains.items():
            if not self.correct_swing and s == swing:
                continue  # a plan's swing leg keeps its planned joints: its motion is part of the planned balance
            acts = self.pm.legs[s]
            qs = np.ascontiguousarray(q[acts])
            batch.run_mapped(self.fk[s], 1, (qs, chain.nominal), (self._T,), shared=(1,))
            goal = self._T.T.copy()  # column-major 4 x 4
            # the sole carrying more than its share rises toward the pelvis (its leg shortens)
            goal[:3, 3] += move + R.T @ np.array([0.0, 0.0, (0.5 if s == "left" else -0.5) * self.length])
            if self.turn[s] != 0.0:  # about the vertical through the pelvis
                Rz = R.T @ _yaw_rotation(self.turn[s]) @ R
                goal[:3, :3], goal[:3, 3] = Rz @ goal[:3, :3], Rz @ goal[:3, 3]
            batch.run_mapped(self.ik[s], 1, (qs, compiled.poses_column_major(goal), chain.nominal),
                                (self._e, self._Jt), shared=(2,))
            out[acts] = qs - damped_step(self._Jt.T, self._e)
        return out


#: The balance controller's inverse kinematics: damped least squares (rad and m: a leg's least singular value,
#: the sole's motion along a straightening leg, is 0.3 m/rad bent and falls to 0 straight) ...
IK_DAMPING = 0.01
#: ... and no joint moved by more than this per control step [rad].
IK_MAX_STEP_RAD = 0.2


def damped_step(J: np.ndarray, e: np.ndarray, damping: float = IK_DAMPING,
                max_step: float = IK_MAX_STEP_RAD) -> np.ndarray:
    """The joint step ``(J^T J + damping^2 I)^-1 J^T e`` (Nakamura and Hanafusa's damped least squares), scaled
    down to ``max_step`` at most per joint: the Newton step ``J^-1 e`` where the leg is well conditioned, and a
    bounded one where a nearly straight knee makes it singular. (A plan's support knee straightened, the Newton
    step of a 5 cm correction reached 3 rad, and the leg kicked Unitree G1 off the floor.)

    A well-conditioned direction takes the Newton step (0.03 / 0.3 = 0.1 rad); a singular one (1e-6 m/rad) 1e-4 rad
    where Newton's would be 1e4:

    >>> J = np.diag([1.0, 1.0, 1.0, 0.3, 0.3, 1e-6])
    >>> np.round(damped_step(J, np.array([0.0, 0.0, 0.0, 0.03, 0.0, 0.01])), 4)
    array([0.    , 0.    , 0.    , 0.0999, 0.    , 0.0001])
    """
    n = J.shape[1]
    dq = np.linalg.solve(J.T @ J + damping ** 2 * np.eye(n), J.T @ e)
    top = float(np.abs(dq).max()) if dq.size else 0.0
    return dq * (max_step / top) if top > max_step else dq


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _yaw_rotation(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _check_inertials(robot: Robot) -> None:
    inert = robot.description.inertials
    mass = sum(m for m, _ in inert.values()) if inert else 0.0
    if not mass > 0:
        raise InputError(f"{robot.spec.urdf}: the URDF has no <inertial> masses; physics needs them (the shipped "
                         "DYROS-JET model has none: simulate it with the kinematic engine, or use talos or g1)")


def weld_frozen(spec, freeze: Mapping[str, float]) -> list[str]:
    """Remove the frozen joints from the MuJoCo spec, their bodies welded at the frozen value: a joint the log does
    not carry (a torso, a neck held at a value) must not bend under the walk's loads, or the simulated camera
    moves where no model of the log can follow (a servo of the legs' gains lets TALOS's torso give about 10 mrad).
    Returns the welded joints."""
    mujoco = require_mujoco()
    welded = []
    for j in list(spec.joints):
        if j.name not in freeze or j.type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            continue
        name, v = str(j.name), float(freeze[j.name])
        body = j.parent
        if v != 0.0:
            axis = np.asarray(j.axis, float) / np.linalg.norm(j.axis)
            pos = np.asarray(j.pos, float)
            if j.type == mujoco.mjtJoint.mjJNT_HINGE:  # T(p) R(axis, v) T(-p) after the body's own frame
                R = np.asarray(lie.exp_so3(axis * v)).reshape(3, 3)
                t = pos - R @ pos
            else:
                R, t = np.eye(3), axis * v
            q_body = np.asarray(body.quat, float)
            R_body = np.empty(9)
            mujoco.mju_quat2Mat(R_body, q_body)
            R_body = R_body.reshape(3, 3)
            body.pos = np.asarray(body.pos, float) + R_body @ t
            q = np.empty(4)
            mujoco.mju_mat2Quat(q, (R_body @ R).reshape(-1))
            body.quat = q
        spec.delete(j)
        welded.append(name)
    return welded


def build(robot: Robot, actual: np.ndarray, options: PhysicsOptions = PhysicsOptions()) -> PhysicsModel:
    """The MuJoCo model of ``robot`` with the joint origins of ``actual`` (module docstring)."""
    mujoco = require_mujoco()
    _check_inertials(robot)
    text = urdf.physics_text(urdf.export_text(robot.model, actual), str(robot.spec.urdf))
    try:
        spec = mujoco.MjSpec.from_string(text)
    except Exception as e:  # noqa: BLE001 - MuJoCo raises its own errors for a URDF it cannot import
        raise InputError(f"{robot.spec.urdf}: MuJoCo cannot import this URDF ({str(e).splitlines()[0]}); "
                         "check its joints and inertials") from None
    root = robot.description.root
    spec.body(root).add_freejoint()
    f = options.friction
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[50, 50, 0.1], friction=[f, 0.005, 0.0001])
    feet = options.feet
    for foot, side in ((robot.spec.left_foot, "left"), (robot.spec.right_foot, "right")):
        b = spec.body(foot)
        if b is None:
            raise InputError(f"{robot.spec.urdf}: the sole link {foot!r} is not a body of the MuJoCo import")
        b.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[feet.length_m / 2, feet.width_m / 2, 0.005],
                   pos=[0, 0, 0.005], friction=[f, 0.005, 0.0001], mass=1e-3, name=f"poecal_{side}_sole_box")
        b.add_site(name=f"poecal_{side}_sole", pos=[0, 0, 0])
        spec.add_sensor(name=f"poecal_{side}_force", type=mujoco.mjtSensor.mjSENS_FORCE,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"poecal_{side}_sole")
        spec.add_sensor(name=f"poecal_{side}_torque", type=mujoco.mjtSensor.mjSENS_TORQUE,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"poecal_{side}_sole")
    legs = robot.legs.chains
    T0l, T0r = (legs[s].fk(np.zeros(legs[s].n_joints)) for s in ("left", "right"))
    leg_height = float(-(T0l[2, 3] + T0r[2, 3]) / 2)
    mass = sum(m for m, _ in robot.description.inertials.values())
    kp = options.servo_stiffness * mass * GRAVITY_M_S2 * leg_height
    kv = options.servo_damping_s * kp
    weld_frozen(spec, robot.spec.freeze)
    names, k_tr = [], []
    for j in spec.joints:
        if j.type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            continue
        j.armature = options.armature_kgm2 * mass / 90.0
        k = options.stiffness_of(j.name)
        scale = 1.0 / (1.0 + kp / k)  # servo and transmission in series, as seen from the link
        a = spec.add_actuator(name=j.name, target=j.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp * scale, kv=kv * scale)
        names.append(j.name)
        k_tr.append(k)
    if isinstance(options.stiffness, Mapping):
        unknown = sorted(set(options.stiffness) - set(names))
        if unknown:
            raise InputError(f"{option('stiffness')} {unknown[0]}=...: no such joint in {robot.spec.urdf}; "
                             f"give joints of the robot ({', '.join(names[:4])}, ...)")
    spec.option.timestep = options.timestep_s
    spec.option.gravity = [0.0, 0.0, -GRAVITY_M_S2]
    # the servos' damping implicit: under MuJoCo's default Euler it is explicit, unstable where a joint's own
    # inertia is small (kv / I dt = 2.3 at a swing foot's ankle roll: it chattered at its 100 N m effort at 500 Hz,
    # shaking the robot; MuJoCo recommends implicitfast for velocity-dependent actuator forces)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = options.friction_hardness
    try:
        m = spec.compile()
    except Exception as e:  # noqa: BLE001
        raise InputError(f"{robot.spec.urdf}: MuJoCo cannot compile the model ({str(e).splitlines()[0]})") from None

    def jid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)

    def bid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)

    # each servo's target kept inside its joint's range, by TARGET_MARGIN_RAD, as a robot's joint controller keeps
    # it: a balance correction added to a plan's swing leg drove its hip 12 mrad into the URDF limit, whose
    # impulsive stop twisted the support sole (TALOS fell); and a joint held at 0 is held inside its range (0 is an
    # end of TALOS's arm_right_2's range: gravity kept it against the limit)
    acts = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names])
    jids = np.array([jid(n) for n in names])
    limited = m.jnt_limited[jids].astype(bool) & (np.diff(m.jnt_range[jids], axis=1)[:, 0] > 2 * TARGET_MARGIN_RAD)
    m.actuator_ctrllimited[acts] = limited
    m.actuator_ctrlrange[acts] = np.where(limited[:, None], m.jnt_range[jids] + [TARGET_MARGIN_RAD, -TARGET_MARGIN_RAD],
                                          m.actuator_ctrlrange[acts])
    hold = np.array([robot.spec.freeze.get(n, 0.0) for n in names])
    hold = np.where(limited, np.clip(hold, *m.actuator_ctrlrange[acts].T), hold)
    adr = {}
    for side in ("left", "right"):
        for what in ("force", "torque"):
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, f"poecal_{side}_{what}")
            adr[f"{side}_{what}"] = int(m.sensor_adr[sid])
    camera = bid(robot.spec.camera)
    if camera < 0:
        raise InputError(f"{robot.spec.urdf}: the camera link {robot.spec.camera!r} is not a body of the MuJoCo import")
    leg_acts = {side: np.array([names.index(j) for j in legs[side].joint_names]) for side in ("left", "right")}
    return PhysicsModel(robot, options, m, tuple(names), np.array([m.jnt_qposadr[jid(n)] for n in names]),
                        np.array([m.jnt_dofadr[jid(n)] for n in names]), hold, np.array(k_tr),
                        (bid(robot.spec.left_foot), bid(robot.spec.right_foot)), camera, bid(robot.description.root),
                        adr, float(mass), leg_height, leg_acts)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """What a physics run recorded at ``time_s``: the links' joint angles (``q_link``, the model's joints in
    ``PhysicsModel.joints`` order), the torques the servos apply (MuJoCo clamps them at the URDF's
    ``<limit effort>``), the encoders (motor side), the floor's wrench on each sole in the sole's frame (force
    then torque, N and N m; :func:`ground_wrench`), the soles', camera's and base's world poses."""

    time_s: np.ndarray
    q_link: np.ndarray
    torque: np.ndarray
    q_encoder: np.ndarray
    wrench: dict  # side -> (N, 6)
    T_sole: dict  # side -> (N, 4, 4)
    T_camera: np.ndarray
    T_base: np.ndarray


def _pose(d, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.xmat[body].reshape(3, 3)
    T[:3, 3] = d.xpos[body]
    return T


def wrench_indices(pm: PhysicsModel) -> np.ndarray:
    """Where ``sensordata`` holds the left sole's force and torque, then the right's (12 indices)."""
    return np.concatenate([np.arange(pm.sensor_adr[f"{side}_{what}"], pm.sensor_adr[f"{side}_{what}"] + 3)
                           for side in ("left", "right") for what in ("force", "torque")])


def ground_wrench(pm: PhysicsModel, d, side: str) -> np.ndarray:
    """The floor's wrench on a sole in the sole's frame at its origin (force N, torque N m): the sole sensor's
    reading turned around (MuJoCo measures what the sole exerts on the foot above it)."""
    at = wrench_indices(pm)
    return -d.sensordata[at[:6] if side == "left" else at[6:]]


def place(pm: PhysicsModel, d, q0: np.ndarray, T_world_left_sole: np.ndarray) -> None:
    """Set the joints to ``q0`` (``pm.joints`` order) and move the free base so that the left sole is at
    ``T_world_left_sole``, at rest."""
    import mujoco

    d.qpos[pm.qpos] = q0
    d.qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
    d.qpos[:3] = 0.0
    d.qvel[:] = 0.0
    mujoco.mj_forward(pm.mj, d)
    T_fix = T_world_left_sole @ np.linalg.inv(_pose(d, pm.sole_bodies[0]))
    Tb = T_fix @ _pose(d, pm.base_body)
    d.qpos[:3] = Tb[:3, 3]
    mujoco.mju_mat2Quat(d.qpos[3:7], Tb[:3, :3].reshape(-1))
    mujoco.mj_forward(pm.mj, d)
    # a deformed robot's other sole may be below the floor where the nominal one is on it: lift the robot so
    # that its lowest sole corner touches the floor
    corners = pm.options.feet.corners()
    low = min(float((d.xmat[b].reshape(3, 3) @ corners.T)[2].min() + d.xpos[b][2]) for b in pm.sole_bodies)
    d.qpos[2] -= low
    mujoco.mj_forward(pm.mj, d)


def effort_limits(pm: PhysicsModel) -> np.ndarray:
    """(len(pm.joints),) the torque each joint's servo can apply [N m] (MuJoCo's import of the URDF's
    ``<limit effort>``; inf where it gives none)."""
    m = pm.mj
    jnt = m.dof_jntid[pm.dof]
    return np.where(m.jnt_actfrclimited[jnt].astype(bool), m.jnt_actfrcrange[jnt, 1], np.inf)


def run(pm: PhysicsModel, time_s: np.ndarray, q_ref: np.ndarray, T_world_left_sole: np.ndarray,
        record_every_s: float, progress: Callable[[str], None] | None = None,
        balance_plan: BalancePlan | None = None, base_plan: np.ndarray | None = None) -> Trajectory:
    """Execute the joint references ``q_ref`` (N, len(pm.joints)) given at ``time_s`` (linear between samples),
    starting at rest at the first one with the left sole at ``T_world_left_sole``; record every
    ``record_every_s``. With a :class:`BalancePlan` the balance controller runs.
    A fall (the base tilting beyond ``max_tilt_rad`` from its planned pose's up axis ``base_plan`` (N, 4, 4;
    default the vertical), or sinking below its planned height (default its starting height) by more than
    ``1 - min_height_share`` of its starting height) is a :class:`FallError` naming the time."""
    import mujoco

    m, o = pm.mj, pm.options
    d = mujoco.MjData(m)
    place(pm, d, q_ref[0], T_world_left_sole)
    dt = m.opt.timestep
    balance = Balance(pm, balance_plan.correct_swing) if balance_plan is not None and o.balance_gain > 0 else None
    control_every = max(1, int(round(o.control_dt_s / dt)))
    ctrl = q_ref[0]
    for i in range(int(round(o.settle_s / dt))):  # at rest on the floor, on both feet, before the motion
        if balance is not None and i % control_every == 0:
            ctrl = balance.command(d, q_ref[0], balance.target(d, balance_plan, 0), np.zeros(2),
                                   control_every * dt)
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
    n_steps = int(round((time_s[-1] - time_s[0]) / dt))
    t_steps = time_s[0] + dt * np.arange(n_steps + 1)
    refs = np.column_stack([np.interp(t_steps, time_s, q_ref[:, k]) for k in range(q_ref.shape[1])])
    if balance is not None:
        k_plan = np.clip(np.searchsorted(time_s, t_steps + 1e-12) - 1, 0, time_s.size - 1)
        vel_plan = np.gradient(balance_plan.com, time_s, axis=0)
    every = max(1, int(round(record_every_s / dt)))
    rec = np.arange(0, n_steps + 1, every)
    z0 = float(d.xpos[pm.base_body][2])
    up_plan = None
    drop = (1.0 - o.min_height_share) * z0  # how far below its plan the base may sink
    z_plan = np.full(t_steps.size, z0)
    if base_plan is not None:  # the planned pose at each step (the reference's sample before it), as placed
        planned = np.asarray(base_plan, float)[np.clip(np.searchsorted(time_s, t_steps + 1e-12) - 1, 0,
                                                       time_s.size - 1)]
        up_plan = planned[:, :3, 2]
        z_plan = planned[:, 2, 3] + (z0 - float(base_plan[0][2, 3]))  # (place() lifts a deformed robot's soles)
    bodies = np.array([pm.sole_bodies[0], pm.sole_bodies[1], pm.camera_body, pm.base_body])
    wrench_at = wrench_indices(pm)
    n_rec = rec.size
    out = {"q": np.empty((n_rec, len(pm.joints))), "tau": np.empty((n_rec, len(pm.joints))),
           "wrench": np.empty((n_rec, 12)), "pos": np.empty((n_rec, 4, 3)), "mat": np.empty((n_rec, 4, 9))}
    say = progress or (lambda _m: None)
    next_say = 10.0
    effort = effort_limits(pm)
    saturated = np.full(len(pm.joints), -np.inf)  # when each joint's torque was last at its effort [s]
    for i in range(n_steps + 1):
        if i % every == 0:  # raw copies here, poses after the run: the loop is the simulation's cost
            r = i // every
            out["q"][r] = d.qpos[pm.qpos]
            out["tau"][r] = d.qfrc_actuator[pm.dof]  # as applied: clamped at the URDF's <limit effort>
            saturated[np.abs(out["tau"][r]) >= 0.999 * effort] = t_steps[i]
            out["wrench"][r] = d.sensordata[wrench_at]
            out["pos"][r] = d.xpos[bodies]
            out["mat"][r] = d.xmat[bodies]
            up = d.xmat[pm.base_body][2::3]  # the base's z axis in the world (xmat is row-major)
            zz = float(up[2]) if up_plan is None else float(np.dot(up, up_plan[i]))
            tilt = math.acos(max(-1.0, min(1.0, zz)))
            z = float(d.xpos[pm.base_body][2])
            if tilt > o.max_tilt_rad or z < z_plan[i] - drop:
                weak = [f"{pm.joints[k]} ({effort[k]:g} N m)" for k in
                        np.flatnonzero(saturated > t_steps[i] - SATURATION_BEFORE_FALL_S)]
                at_effort = f"{', '.join(weak[:3])} at {'their' if len(weak) > 1 else 'its'} URDF effort"
                if i == 0:  # (before the motion: not the motion's fault)
                    raise FallError(f"the robot fell while it stood still on both feet before the motion (base "
                                    f"tilted {tilt:.2f} rad, at {z:.2f} m where the plan has {z_plan[i]:.2f} m): "
                                    f"the physics options or the motors cannot hold it up ("
                                    + (f"{at_effort}; " if weak else "") + f"a time step of {dt:g} s too long for "
                                    "its servos, servo gains too low, or efforts too small?)")
                why = (f"; {at_effort} before it: the motion asks more torque than the motors have" if weak else
                       "; slow it down, or check the sole size and the robot's inertials")
                raise FallError(f"the robot fell at t = {t_steps[i]:.2f} s (base tilted {tilt:.2f} rad from its plan, at "
                                f"{z:.2f} m where the plan has {z_plan[i]:.2f} m): the motion is not one it can "
                                f"execute on its feet{why}")
        if i == n_steps:
            break
        # the reference at every physics step and the balance controller's correction of it held between its
        # updates: a reference held for a control period is a staircase whose steps (5 mrad at 1 rad/s) the stiff
        # servos answer with torque pulses (47 N m on TALOS: the centre of pressure chattered by 15 mm RMS)
        if balance is not None and i % control_every == 0:
            correction = balance.command(d, refs[i], balance.target(d, balance_plan, k_plan[i]), vel_plan[k_plan[i]],
                                         control_every * dt) - refs[i]
        d.ctrl[:] = refs[i] if balance is None else refs[i] + correction
        mujoco.mj_step(m, d)
        if t_steps[i] >= next_say:
            say(f"physics: {t_steps[i]:.0f} of {t_steps[-1]:.0f} s")
            next_say += 10.0
    poses = np.zeros((n_rec, 4, 4, 4))  # (sample, body, 4, 4)
    poses[:, :, :3, :3] = out["mat"].reshape(n_rec, 4, 3, 3)
    poses[:, :, :3, 3] = out["pos"]
    poses[:, :, 3, 3] = 1.0
    q, tau, wrench = out["q"], out["tau"], -out["wrench"]  # the floor's wrench, as ground_wrench turns it
    k = pm.k_transmission
    q_enc = q + np.where(np.isfinite(k), tau / np.where(np.isfinite(k), k, 1.0), 0.0)
    return Trajectory(t_steps[rec], q, tau, q_enc, {"left": wrench[:, :6], "right": wrench[:, 6:]},
                      {"left": poses[:, 0], "right": poses[:, 1]}, poses[:, 2], poses[:, 3])
