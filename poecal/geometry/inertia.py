"""Masses from a URDF's ``<inertial>`` elements: every link's pose in one link's frame (the tree walked both
ways), the centre of mass, and the gravity torque about each joint.

A planned motion keeps the centre of mass over the support sole (quasi-static balance); a tracker calibration
may model joint compliance, which needs the torque gravity exerts about each joint, and a walking one the torque
each joint's actuator holds while the robot stands on one sole (:func:`support_torques`). Both are computed at the
nominal kinematics, numerically (numpy) or symbolically (CasADi, for an optimiser's constraints).
"""

from __future__ import annotations

import functools
from typing import Callable, Mapping, Sequence

import casadi as cs
import numpy as np

from ..errors import InputError
from . import lie

__all__ = ["GRAVITY_M_S2", "total_mass", "link_poses", "centre_of_mass", "rigid_bodies", "centre_of_mass_function", "body_positions_function", "joint_torques_function",
           "subtrees", "gravity_torques", "link_poses_batch", "support_torques"]

#: Gravity (m/s^2) for every model of poecal: its planner's torques and balance, the soles' loads and the
#: joints' gravity torques of a fit, and the MuJoCo model (which it sets; MuJoCo's own default too).
GRAVITY_M_S2 = 9.81


def total_mass(robot) -> float:
    """The sum of the URDF's link masses (kg)."""
    return float(sum(m for m, _ in robot.inertials.values()))


def _children(robot) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for j in robot.joints.values():
        out.setdefault(j.parent, []).append(j.name)
    return out


def _walk_tree(robot, base: str, eye, step: Callable, invert: Callable) -> dict:
    """Every link's pose in link ``base``'s frame, ``eye`` its own: down a joint ``T step(j)``, up one
    ``T invert(step(j))``, so any link can be the base (a sole, a camera)."""
    if base not in robot.link_set:
        raise InputError(f"{robot.path}: no link {base!r}")
    children = _children(robot)
    frames = {base: eye}
    stack = [base]
    while stack:
        link = stack.pop()
        T = frames[link]
        for jn in children.get(link, []):
            j = robot.joints[jn]
            if j.child not in frames:
                frames[j.child] = T @ step(j)
                stack.append(j.child)
        jn = robot.parent_joint.get(link)
        if jn is not None:
            j = robot.joints[jn]
            if j.parent not in frames:
                frames[j.parent] = T @ invert(step(j))
                stack.append(j.parent)
    return frames


def link_poses(robot, base: str, values: Mapping[str, object], symbolic: bool = False) -> dict:
    """Every link's pose (4x4) in the frame of link ``base``: joints at ``values`` (name -> number, or CasADi
    SX when ``symbolic``), the others at 0. The tree is walked down (parent -> child) and up (child ->
    parent), so any link can be the base (a sole, a camera)."""
    def step(j):
        q = values.get(j.name, 0.0)
        if symbolic:
            moving = j.type in ("revolute", "continuous", "prismatic")
            return cs.DM(j.origin) @ (lie.exp(cs.DM(j.screw) * q) if moving else cs.DM.eye(4))
        return j.origin @ j.motion(float(q))

    if symbolic:
        return _walk_tree(robot, base, cs.DM.eye(4), step, lie.inverse)
    return _walk_tree(robot, base, np.eye(4), step, np.linalg.inv)


def centre_of_mass(robot, base: str, values: Mapping[str, object], symbolic: bool = False):
    """The whole robot's centre of mass in link ``base``'s frame (3,) (see :func:`link_poses`)."""
    masses = {k: (m, c) for k, (m, c) in robot.inertials.items() if m > 0}
    if not masses:
        raise InputError(f"{robot.path}: the URDF has no <inertial> masses")
    frames = link_poses(robot, base, values, symbolic)
    total = sum(m for m, _ in masses.values())
    acc = cs.DM.zeros(3) if symbolic else np.zeros(3)
    for link, (m, c) in masses.items():
        T = frames[link]
        acc = acc + m * (T[0:3, 0:3] @ (cs.DM(c) if symbolic else c) + T[0:3, 3])
    return acc / total


def rigid_bodies(robot, base: str, moving: Sequence[str], values: Mapping[str, float]) -> dict[str, tuple]:
    """The masses lumped per rigid body, a body being the links joined by fixed joints or by joints not in
    ``moving`` (held at ``values``, else 0): ``{the body's first link from base: (kg, centre of mass in that
    link's frame)}``. A centre of mass over a few bodies is much cheaper to differentiate than over every link.
    """
    moving = set(moving)
    children = _children(robot)
    rep = {base: (base, np.eye(4))}  # link -> (its body's first link, pose in that link's frame)
    stack = [base]
    while stack:
        link = stack.pop()
        r, T = rep[link]
        steps = [(robot.joints[jn], robot.joints[jn].child, False) for jn in children.get(link, [])]
        jn = robot.parent_joint.get(link)
        if jn is not None:
            steps.append((robot.joints[jn], robot.joints[jn].parent, True))
        for j, other, up in steps:
            if other in rep:
                continue
            rigid = j.type not in ("revolute", "continuous", "prismatic") or j.name not in moving
            if rigid:
                M = j.origin @ j.motion(float(values.get(j.name, 0.0)))
                rep[other] = (r, T @ (np.linalg.inv(M) if up else M))
            else:
                rep[other] = (other, np.eye(4))
            stack.append(other)
    bodies: dict[str, list] = {}
    for link, (m, c) in robot.inertials.items():
        if m > 0 and link in rep:
            r, T = rep[link]
            acc = bodies.setdefault(r, [0.0, np.zeros(3)])
            acc[0] += m
            acc[1] = acc[1] + m * (T[:3, :3] @ c + T[:3, 3])
    return {r: (float(m), mc / m) for r, (m, mc) in bodies.items()}


@functools.lru_cache(maxsize=32)
def centre_of_mass_function(robot, base: str, joint_names: tuple[str, ...],
                            frozen: tuple[tuple[str, float], ...] = ()) -> cs.Function:
    """``q -> c``: the centre of mass (3,) in link ``base``'s frame as a CasADi function of the joints
    ``joint_names`` (the others held at ``frozen``, else 0), built once per robot (by identity) and joints: the
    bodies' centres of :func:`body_positions_function`, weighted by their masses."""
    f, masses = body_positions_function(robot, base, joint_names, frozen)
    q = cs.SX.sym("q", len(joint_names))
    return cs.Function("centre_of_mass", [q], [cs.mtimes(f(q), cs.DM(masses)) / float(masses.sum())], ["q"],
                       ["c"])


@functools.lru_cache(maxsize=32)
def body_positions_function(robot, base: str, joint_names: tuple[str, ...],
                            frozen: tuple[tuple[str, float], ...] = ()) -> tuple[cs.Function, np.ndarray]:
    """``(q -> P (3, B), masses (B,))``: the centre of mass of each rigid body (:func:`rigid_bodies`) in link
    ``base``'s frame as a CasADi function of the joints ``joint_names`` (the others held at ``frozen``, else 0),
    and the bodies' masses; built once per robot (by identity) and joints. What the multi-body zero-moment point
    (:func:`poecal.walking.motion.bodies_zero_moment_point`) is computed from."""
    if not any(m > 0 for m, _ in robot.inertials.values()):
        raise InputError(f"{robot.path}: the URDF has no <inertial> masses")
    q = cs.SX.sym("q", len(joint_names))
    values = {**dict(frozen), **{j: q[k] for k, j in enumerate(joint_names)}}
    bodies = rigid_bodies(robot, base, joint_names, dict(frozen))
    frames = link_poses(robot, base, values, symbolic=True)
    cols = [frames[link][0:3, 0:3] @ cs.DM(com) + frames[link][0:3, 3] for link, (_, com) in bodies.items()]
    return (cs.Function("body_positions", [q], [cs.horzcat(*cols)], ["q"], ["P"]),
            np.array([m for m, _ in bodies.values()]))


@functools.lru_cache(maxsize=32)
def joint_torques_function(robot, sole: str, joint_names: tuple[str, ...], torque_joints: tuple[str, ...],
                           frozen: tuple[tuple[str, float], ...] = ()) -> cs.Function:
    """``(q, q', q'') -> tau``: the torque (N m; prismatic: force, N) each actuator of ``torque_joints`` applies to
    its child link while the robot stands on link ``sole`` (flat, gravity along its -z) and moves its joints
    ``joint_names`` at speeds ``q'`` and accelerations ``q''`` (the others held at ``frozen``, else 0), as a
    CasADi function built once per robot (by identity) and joints.

    Each joint moves the side of the robot away from the sole: the moment about its axis of the rates of momentum
    of that side's rigid bodies (:func:`rigid_bodies`, point masses at their centres: their rotational inertia is
    neglected, as in the planner's zero-moment point) less gravity's, ``M = sum m (p - o) x (p'' - g)``, signed
    as :func:`support_torques` signs it (``+a . M`` when the side away from the sole is the child's). At rest it
    is :func:`support_torques` without a measured wrench."""
    f, masses = body_positions_function(robot, sole, joint_names, frozen)
    reps = list(rigid_bodies(robot, sole, joint_names, dict(frozen)))
    q, qd, qdd = (cs.SX.sym(n, len(joint_names)) for n in ("q", "qd", "qdd"))
    P = f(q)  # (3, B)
    P_vel = cs.jtimes(cs.vec(P), q, qd)
    P_acc = cs.reshape(cs.jtimes(cs.vec(P), q, qdd) + cs.jtimes(P_vel, q, qd), 3, masses.size)
    load = (P_acc + cs.repmat(cs.DM([0.0, 0.0, GRAVITY_M_S2]), 1, masses.size)) * cs.repmat(cs.DM(masses).T, 3, 1)
    values = {**dict(frozen), **{j: q[k] for k, j in enumerate(joint_names)}}
    frames = link_poses(robot, sole, values, symbolic=True)
    below = subtrees(robot)
    out = []
    for jn in torque_joints:
        j = robot.joints[jn]
        F = frames[j.parent] @ cs.DM(j.origin)
        axis, o = F[0:3, 0:3] @ cs.DM(j.axis), F[0:3, 3]
        child_side = set(below[j.child])
        sole_is_child = sole in child_side
        far = [b for b, r in enumerate(reps) if (r in child_side) != sole_is_child]
        if not far:
            out.append(cs.SX(0.0))
            continue
        force = cs.sum2(load[:, far])
        moment = cs.sum2(cs.cross(P[:, far] - cs.repmat(o, 1, len(far)), load[:, far]))
        held = cs.dot(axis, force if j.type == "prismatic" else moment)
        out.append(-held if sole_is_child else held)
    return cs.Function("joint_torques", [q, qd, qdd], [cs.vertcat(*out)], ["q", "qd", "qdd"], ["tau"])


def subtrees(robot) -> dict[str, list[str]]:
    """For each link, the links the URDF hangs below it (itself included)."""
    children = _children(robot)
    below: dict[str, list[str]] = {}

    def walk(link):
        if link not in below:
            below[link] = [link] + [x for jn in children.get(link, []) for x in walk(robot.joints[jn].child)]
        return below[link]

    for link in robot.links:
        walk(link)
    return below


def gravity_torques(robot, joint_names: Sequence[str], q: np.ndarray, base: str, gravity=(0.0, 0.0, -1.0),
                    frozen: Mapping[str, float] | None = None) -> np.ndarray:
    """(N, n) the torque (N m; prismatic: force, N) gravity exerts about each of ``joint_names`` at each row of
    ``q``: every link placed in the ``base`` link's frame (:func:`link_poses`; frozen joints at their value), the
    load on a joint the mass the URDF hangs below it (its child's subtree, whatever a chain's direction), gravity
    along ``gravity`` in the base frame. It is the generalised gravity force ``d/dq_j`` of ``sum_links m g . c``
    with gravity fixed in the world."""
    if not robot.inertials:
        raise InputError(f"{robot.path}: the URDF has no <inertial> masses; compliance needs them")
    gdir = np.asarray(gravity, float)
    if not (gdir.shape == (3,) and np.all(np.isfinite(gdir)) and np.linalg.norm(gdir) > 0):
        raise InputError(f"gravity {tuple(gravity)} is not a direction; give three numbers, not all 0")
    force_dir = GRAVITY_M_S2 * gdir / np.linalg.norm(gdir)
    below = subtrees(robot)
    masses = {link: (m, c) for link, (m, c) in robot.inertials.items() if m > 0}
    q = np.atleast_2d(np.asarray(q, float))
    out = np.zeros((q.shape[0], len(joint_names)))
    for n in range(q.shape[0]):
        values = dict(frozen or {})
        values.update(zip(joint_names, q[n]))
        frames = link_poses(robot, base, values)
        for k, jn in enumerate(joint_names):
            j = robot.joints[jn]
            F = frames[j.parent] @ j.origin
            axis, o = F[:3, :3] @ j.axis, F[:3, 3]
            tau = 0.0
            for link in below[j.child]:
                if link in masses:
                    m, c = masses[link]
                    f = m * force_dir
                    p = frames[link][:3, :3] @ c + frames[link][:3, 3]
                    tau += float(axis @ f) if j.type == "prismatic" else float(axis @ np.cross(p - o, f))
            out[n, k] = tau
    return out


def link_poses_batch(robot, base: str, values: Mapping[str, object], n: int) -> dict[str, np.ndarray]:
    """:func:`link_poses` of ``n`` configurations at once: ``values`` maps joint names to (n,) arrays or numbers
    (others at 0); every link's (n, 4, 4) pose in link ``base``'s frame."""
    def step(j):
        if j.type not in ("revolute", "continuous", "prismatic"):
            return np.broadcast_to(j.origin, (n, 4, 4))
        q = np.broadcast_to(np.asarray(values.get(j.name, 0.0), float), (n,))
        return j.origin @ np.asarray(lie.exp(q[:, None] * j.screw[None, :])).reshape(n, 4, 4)

    return _walk_tree(robot, base, np.broadcast_to(np.eye(4), (n, 4, 4)), step, np.linalg.inv)


def support_torques(robot, joint_names: Sequence[str], values: Mapping[str, object], sole: str, n: int,
                    wrench: np.ndarray | None = None, gravity=(0.0, 0.0, -1.0)) -> np.ndarray:
    """(n, J) the torque (N m; prismatic: force, N) each actuator of ``joint_names`` applies to its child link
    while the robot stands on link ``sole``, at ``n`` configurations (``values``: joint name -> (n,) or a number).

    The joint holds the side of the robot that holds the sole (its sole side) against what acts on that side: the
    floor's wrench on the sole and gravity on the side's links, whose sum's moment ``M`` about the joint's axis it
    cancels: ``tau = -a . M`` when the sole side is the child's, ``+a . M`` when it is the parent's. ``wrench``
    (n, 6): the floor's wrench on the sole measured in the sole's frame at its origin (force N, then torque N m);
    without it, quasi-static: the floor holds the whole robot's weight, so ``M`` is minus the moment of gravity on
    the other side. Gravity along ``gravity`` in the sole's frame (a sole flat on the floor: -z).

    >>> from poecal.geometry import urdf
    >>> import tempfile, os
    >>> xml = ('<robot name="r"><link name="foot"/><link name="body"><inertial><origin xyz="0.1 0 1"/>'
    ...        '<mass value="10"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>'
    ...        '<joint name="ankle" type="revolute"><parent link="body"/><child link="foot"/><origin xyz="0 0 -1"/>'
    ...        '<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>')
    >>> with tempfile.TemporaryDirectory() as d:
    ...     path = os.path.join(d, "r.urdf"); _ = open(path, "w").write(xml); robot = urdf.load(path)
    >>> # 10 kg 2 m up and 0.1 m in front of the ankle: gravity turns the body by +9.8 N m about +y, the ankle
    >>> # holds it with -9.8 N m on the body, so +9.8 on its child, the foot
    >>> round(float(support_torques(robot, ["ankle"], {"ankle": 0.0}, "foot", 1)[0, 0]), 3)
    9.81
    """
    if not robot.inertials:
        raise InputError(f"{robot.path}: the URDF has no <inertial> masses; compliance needs them")
    gdir = np.asarray(gravity, float)
    g = GRAVITY_M_S2 * gdir / np.linalg.norm(gdir)
    below = subtrees(robot)
    links = [link for link, (m, _) in robot.inertials.items() if m > 0]
    mass = np.array([robot.inertials[x][0] for x in links])
    frames = link_poses_batch(robot, sole, values, n)
    # each link's mass times its centre of mass in the sole's frame (n, L, 3)
    mp = np.stack([mass[i] * (frames[x][:, :3, :3] @ robot.inertials[x][1] + frames[x][:, :3, 3])
                   for i, x in enumerate(links)], axis=1)
    out = np.zeros((n, len(joint_names)))
    for k, jn in enumerate(joint_names):
        j = robot.joints[jn]
        F = frames[j.parent] @ j.origin
        axis, o = F[:, :3, :3] @ j.axis, F[:, :3, 3]
        child_side = set(below[j.child])
        in_child = np.array([x in child_side for x in links])
        sole_is_child = sole in below[j.child]
        near = in_child == sole_is_child  # the links on the sole's side
        if wrench is None:  # minus gravity on the side away from the sole
            m_side, mp_side, sign = mass[~near].sum(), mp[:, ~near].sum(1), -1.0
            force, moment = np.zeros((n, 3)), np.zeros((n, 3))
        else:
            w = np.asarray(wrench, float).reshape(n, 6)
            m_side, mp_side, sign = mass[near].sum(), mp[:, near].sum(1), 1.0
            force, moment = w[:, :3], w[:, 3:] + np.cross(-o, w[:, :3])
        force = force + sign * m_side * g
        moment = moment + sign * np.cross(mp_side - m_side * o, g)  # sum m (p - o) x g
        held = np.einsum("ni,ni->n", axis, force if j.type == "prismatic" else moment)
        out[:, k] = -held if sole_is_child else held
    return out
