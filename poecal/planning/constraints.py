"""The constraints of single support as CasADi functions of a posture (and of an excitation phase's
coefficients): paper eq. 1, the swing sole's clearance and side, the centre of mass and the zero-moment point
over the support sole, the joints' torques within a share of their URDF efforts, the joint limits, speeds and
accelerations.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as cs
import numpy as np
from scipy import sparse

from ..errors import InputError
from ..estimation import kernel_cache
from ..geometry import inertia, lie
from ..geometry.robot import Robot
from ..walking import motion as motion_mod
from ..walking.motion import minimum_jerk_move
from .options import SAMPLED_MARGIN, PlanOptions
from .postures import footprints
from .trajectory import basis, sampled_rate_margin, speed_bounds

__all__ = ['Constraints', 'constraint_functions', 'compiled_constraints', 'kernel_functions', 'phase_variables', 'phase_constraints']


@dataclass(frozen=True, eq=False)
class Constraints:
    """The nonlinear constraints of single support on one side, over the full joint vector ``q``
    (``Robot.joint_names`` order), with their bounds and their Jacobians in ``q`` (and ``q'``, ``q''``), so that an
    excitation phase's Jacobian in its coefficients is a product with the basis (:func:`excite`)."""

    static: cs.Function  # q -> g (paper eq. 1, the swing sole's corners and side, the centre of mass)
    lo: np.ndarray
    hi: np.ndarray
    # q, q', q'' -> the zero-moment point (x, y) in the support sole's frame, then each joint's torque as a share
    # of its URDF effort (the joints that have one, where the URDF has inertials)
    dynamic: cs.Function
    dynamic_lo: np.ndarray
    dynamic_hi: np.ndarray
    static_jac: cs.Function  # q -> dg/dq
    dynamic_jac: cs.Function  # q, q', q'' -> dz/dq, dz/dq', dz/dq''


def constraint_functions(robot: Robot, side: str, options: PlanOptions, compile: bool = True) -> Constraints:
    """The constraints of a posture in single support on ``side`` (:class:`Constraints`), compiled through the
    kernel cache (a TALOS balance Jacobian runs 17x faster as C than on CasADi's virtual machine;
    ``compile=False``: the symbolic functions, which CasADi can differentiate)."""
    names = robot.joint_names
    other = "right" if side == "left" else "left"
    q = cs.SX.sym("q", len(names))
    sup = robot.support.chains

    def part(chain):
        return cs.vertcat(*[q[names.index(j)] for j in chain.joint_names])

    T_s = sup[side].fk_sym(part(sup[side]), cs.DM(sup[side].nominal))  # support sole -> pelvis
    T_o = sup[other].fk_sym(part(sup[other]), cs.DM(sup[other].nominal))  # swing sole -> pelvis
    T_so = T_s @ lie.inverse(T_o)  # swing sole in the support sole's frame
    g, lo, hi = [], [], []
    # eq. 1: the support detected with a 2 cm margin
    g.append(T_s[2, 3] - T_o[2, 3])
    lo.append(options.epsilon_m + 0.02)
    hi.append(np.inf)
    _, leg_height, spacing = footprints(robot)
    top = options.swing_height * leg_height
    if top <= options.lift + options.clearance_m:
        raise InputError(f"plan option --swing-height {options.swing_height:g} ({top:.3g} m of this robot's "
                         f"{leg_height:.3g} m legs) is not above the lifted sole's {options.lift:g} m plus the "
                         f"clearance {options.clearance_m:g} m (--clearance); give a larger share or a smaller "
                         "clearance")
    for c in options.feet.corners():  # the swing sole's corners above the ground, and not kicked high
        g.append((T_so @ cs.DM(np.r_[c, 1.0]))[2])
        lo.append(options.clearance_m)
        hi.append(top)
    sign = -1.0 if side == "left" else 1.0  # the swing foot stays on its own side
    g.append(sign * T_so[1, 3])
    lo.append(0.6 * spacing)
    hi.append(np.inf)
    # the centre of mass over the support sole
    desc = robot.description
    base = robot.spec.left_foot if side == "left" else robot.spec.right_foot
    if motion_mod.has_inertials(desc):
        com = inertia.centre_of_mass_function(desc, base, tuple(names), tuple(sorted(robot.spec.freeze.items())))(q)
    else:
        com = T_s[0:3, 3]
    f = options.feet
    m = SAMPLED_MARGIN * f.com_margin_m
    g += [com[0], com[1]]
    lo += [-f.length_m / 2 + m, -f.width_m / 2 + m]
    hi += [f.length_m / 2 - m, f.width_m / 2 - m]
    g = cs.vertcat(*g)
    static = cs.Function(f"plan_constraints_{side}", [q], [g])
    # the zero-moment point over the sole, of the rigid bodies' masses where the URDF has them
    # (motion.bodies_zero_moment_point: a point mass at the centre of mass missed a fast swinging leg's share,
    # 4-5 cm on a TALOS plan, which fell under physics), else of the point-mass model,
    # z = c_xy - c_z c''_xy / (g + c''_z); p'' = J_p q'' + (dJ_p/dt) q' as directional derivatives (forward
    # mode: a few evaluations of p, not n)
    qd, qdd = cs.SX.sym("qd", len(names)), cs.SX.sym("qdd", len(names))
    g0 = inertia.GRAVITY_M_S2
    if motion_mod.has_inertials(desc):
        body_fn, masses = inertia.body_positions_function(desc, base, tuple(names),
                                                          tuple(sorted(robot.spec.freeze.items())))
        P = body_fn(q)  # (3, B)
        P_vel = cs.jtimes(cs.vec(P), q, qd)
        P_acc = cs.reshape(cs.jtimes(cs.vec(P), q, qdd) + cs.jtimes(P_vel, q, qd), 3, masses.size)
        w = cs.DM(masses).T * (g0 + P_acc[2, :])  # (1, B)
        zmp = (cs.mtimes(P[0:2, :], w.T) - cs.mtimes(P_acc[0:2, :] * cs.repmat(P[2, :], 2, 1), cs.DM(masses))) \
            / cs.sum2(w)
    else:
        c_vel = cs.jtimes(com, q, qd)
        c_acc = cs.jtimes(com, q, qdd) + cs.jtimes(c_vel, q, qd)
        zmp = com[0:2] - com[2] * c_acc[0:2] / (g0 + c_acc[2])
    # the joints' torques within a share of their URDF efforts (as MuJoCo's import enforces them): a plan's deep
    # crouch on one leg asked TALOS's knee for 1.15x its 300 N m and G1's ankle for its whole 35 N m, and both fell
    effort = robot.effort_limits(names)
    held = [k for k in range(len(names)) if np.isfinite(effort[k])]
    dyn_lo, dyn_hi = [-f.length_m / 2 + m, -f.width_m / 2 + m], [f.length_m / 2 - m, f.width_m / 2 - m]
    dynamic = zmp
    if held and motion_mod.has_inertials(desc):
        tau = inertia.joint_torques_function(desc, base, tuple(names), tuple(names[k] for k in held),
                                             tuple(sorted(robot.spec.freeze.items())))(q, qd, qdd)
        dynamic = cs.vertcat(zmp, tau / cs.DM(effort[held]))
        dyn_lo += [-options.effort_share] * len(held)
        dyn_hi += [options.effort_share] * len(held)
    cse = {"cse": True}  # the torques and the ZMP share the bodies' accelerations
    fs = [static, cs.Function(f"plan_dynamic_{side}", [q, qd, qdd], [dynamic], cse),
          cs.Function(f"plan_constraints_jac_{side}", [q], [cs.jacobian(g, q)]),
          cs.Function(f"plan_dynamic_jac_{side}", [q, qd, qdd], [cs.jacobian(dynamic, v) for v in (q, qd, qdd)],
                      cse)]
    symbolic = Constraints(fs[0], np.array(lo), np.array(hi), fs[1], np.array(dyn_lo), np.array(dyn_hi), fs[2],
                           fs[3])
    return compiled_constraints(symbolic) if compile else symbolic


def compiled_constraints(c: Constraints) -> Constraints:
    """``c`` (symbolic) with its four functions compiled through the kernel cache (loaded when cached)."""
    static, dynamic, static_jac, dynamic_jac = kernel_cache.compiled_functions(kernel_functions(c))
    return replace(c, static=static, dynamic=dynamic, static_jac=static_jac, dynamic_jac=dynamic_jac)


def kernel_functions(c: Constraints) -> tuple[cs.Function, ...]:
    """The functions of ``c`` that are compiled, in :func:`compiled_constraints`' order."""
    return c.static, c.dynamic, c.static_jac, c.dynamic_jac


def phase_variables(robot: Robot, side: str) -> list[str]:
    """The joints an excitation phase on ``side`` moves: the support chain's (to the camera) and the swing leg's."""
    other = "right" if side == "left" else "left"
    return list(dict.fromkeys(list(robot.model.chains[side].joint_names) +
                              list(robot.legs.chains[other].joint_names)))


def phase_constraints(robot: Robot, side: str, options: PlanOptions, constraints: Constraints, q_from: np.ndarray,
                      q_to: np.ndarray, wide: bool = False, chain_rule: bool = True
                      ) -> tuple[cs.Function, np.ndarray, np.ndarray]:
    """The constraints of an excitation phase of ``excite_s`` from ``q_from`` to ``q_to`` on ``side`` as a function
    of its coefficients ``vec(C)`` (:func:`excite`; ``C`` is (``bases``, :func:`phase_variables`)), with their
    lower and upper bounds: the joint values, speeds and accelerations (linear in ``C``) and the
    :class:`Constraints` (nonlinear) at ``samples_per_s``. The nonlinear part's Jacobian is the chain rule of
    its samples' Jacobians (``chain_rule=False``: CasADi's own AD, the reference of tests and benchmarks)."""
    names = robot.joint_names
    var = phase_variables(robot, side)
    iv = [names.index(j) for j in var]
    K, nv, T = options.bases, len(var), options.excite_s
    xs = cs.MX.sym("x", K * nv)  # vec(C), column-major: joint by joint
    # the linear constraints (joint values, speeds, accelerations) at the samples: between samples h apart a
    # value exceeds its largest sample by at most h^2/8 times its second derivative's bound, so the joint values
    # keep ``limit_margin_rad`` plus that (the accelerations are bounded), and the speeds and accelerations lose
    # only :func:`sampled_rate_margin` of their bounds; :func:`linear_excess` checks the written motion, and a
    # phase that breaks a bound anyway is planned again with the margins widened by SAMPLED_MARGIN
    lim = robot.limits(var)
    M = max(8, int(round(T * options.samples_per_s)))
    s = (np.arange(M) + 0.5) / M
    h = T / M
    margin = SAMPLED_MARGIN * options.limit_margin_rad if wide else \
        options.limit_margin_rad + options.acceleration_rad_s2 * h**2 / 8
    lo_q = np.where(np.isfinite(lim[:, 0]), lim[:, 0] + margin, -1e3)
    hi_q = np.where(np.isfinite(lim[:, 1]), lim[:, 1] - margin, 1e3)
    bases = [basis(s, K, d) / T**d for d in range(3)]
    path = minimum_jerk_move(q_from, q_to, T, s * T)
    rate_margin = SAMPLED_MARGIN if wide else sampled_rate_margin(T, h, K)
    J_lin, off, lbg, ubg = [], [], [], []
    for d, bound in ((0, None), (1, speed_bounds(robot, var, options) / rate_margin),
                     (2, np.full(nv, options.acceleration_rad_s2 / rate_margin))):
        J_lin.append(np.kron(np.eye(nv), bases[d]))  # rows joint by joint, then sample
        off.append(path[d][:, iv].T.ravel())
        lbg.append(np.repeat(lo_q, M) if bound is None else np.repeat(-bound, M))
        ubg.append(np.repeat(hi_q, M) if bound is None else np.repeat(bound, M))
    g_lin = cs.DM(sparse.csc_matrix(np.vstack(J_lin))) @ xs + cs.DM(np.concatenate(off))
    # the nonlinear constraints at the same samples (their margins widened by SAMPLED_MARGIN), with their
    # Jacobian by the chain rule: each sample's Jacobian in (q, q', q'') times the basis there (CasADi's own AD
    # would sweep every coefficient through every sample)
    Cm = cs.reshape(xs, K, nv)
    full = [cs.MX(cs.DM(x)) for x in path]
    for Q_d, B in zip(full, bases):  # the phase's joint values, speeds, accelerations at the samples
        Qv = Q_d[:, iv] + cs.DM(B) @ Cm
        for k, col in enumerate(iv):
            Q_d[:, col] = Qv[:, k]
    args = [Q_d.T for Q_d in full]
    g_nl = cs.vertcat(cs.vec(constraints.static.map(M)(args[0])), cs.vec(constraints.dynamic.map(M)(*args)))
    J_static = constraints.static_jac.map(M)(args[0])  # (rows, n M): sample by sample
    J_dyn = constraints.dynamic_jac.map(M)(*args)
    n = len(names)
    cols = np.add.outer(np.arange(M) * n, iv).ravel()  # each sample's chain and swing joints

    def by_sample(Js):  # [(rows, n M) per input] -> (M rows, K nv): sample i's rows J_i[:, iv] kron basis_i
        blocks = [sum(cs.mtimes(J[:, cols[i * nv:(i + 1) * nv]], cs.DM(np.kron(np.eye(nv), B[i:i + 1])))
                      for J, B in zip(Js, bases)) for i in range(M)]
        return cs.vertcat(*blocks)

    jac_nl = cs.vertcat(by_sample([J_static]), by_sample(list(J_dyn)))
    out = cs.MX.sym("out", g_nl.sparsity())
    f_nl = cs.Function("plan_excite_nl", [xs], [g_nl],
                       {"custom_jacobian": cs.Function("jac_plan_excite_nl", [xs, out], [jac_nl]),
                        "jac_penalty": 0, "never_inline": True} if chain_rule else {})
    lbg += [np.tile(constraints.lo, M), np.tile(constraints.dynamic_lo, M)]
    ubg += [np.tile(constraints.hi, M), np.tile(constraints.dynamic_hi, M)]
    return (cs.Function("plan_excite_g", [xs], [cs.vertcat(g_lin, f_nl(xs))]), np.concatenate(lbg),
            np.concatenate(ubg))
