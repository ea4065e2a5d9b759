"""Inverse kinematics: joint angles that put a chain's end at given poses, batched Newton steps on the nominal
model through a compiled kernel (the pose error and its Jacobian in the joints).

>>> import numpy as np
>>> from poecal import datasets
>>> chain = datasets.paper_left_chain()
>>> q = np.full((1, chain.n_joints), 0.1)
>>> q_found = solve_ik(chain, chain.fk(q).reshape(-1, 4, 4), np.zeros(chain.n_joints))
>>> bool(np.allclose(chain.fk(q_found), chain.fk(q), atol=1e-9))
True
"""

from __future__ import annotations

import casadi as cs
import numpy as np

from .errors import InputError
from .estimation import compiled, kernel_cache
from .geometry import batch, lie
from .geometry.chain import Chain

__all__ = ["ik_kernel", "ik_function", "solve_ik"]


def _ik_symbolic(chain: Chain) -> cs.Function:
    q = cs.SX.sym("q", chain.n_joints)
    p = cs.SX.sym("p", chain.n_params)
    Tgoal = cs.SX.sym("T", 4, 4)
    T = chain.fk_sym(q, p)
    e = lie.log(lie.inverse(T) @ Tgoal)  # body-frame pose error
    return cs.Function("poecal_ik", [q, Tgoal, p], [e, cs.jacobian(e, q)])


def ik_kernel(chain: Chain) -> kernel_cache.Kernel:
    """:func:`ik_function`'s kernel (keyed by the chain's structure and this module's code)."""
    return kernel_cache.Kernel(lambda: _ik_symbolic(chain), "poecal_ik", compiled.structure_key(chain, "ik", (__file__,)))


def ik_function(chain: Chain) -> cs.Function:
    """The pose error of ``chain`` and its Jacobian in the joints, compiled (the kernel cache) when a compiler
    works: a walk's inverse kinematics evaluates it some ten times per sample."""
    return ik_kernel(chain).load()[0]


def solve_ik(chain: Chain, T_goal: np.ndarray, q0: np.ndarray, limits: np.ndarray | None = None,
             iterations: int = 30, tol: float = 1e-12) -> np.ndarray:
    """Joint angles (N, n) with ``chain.fk(q) == T_goal`` (N, 4, 4), Newton steps for all N at once."""
    n, nj = T_goal.shape[0], chain.n_joints
    f = ik_function(chain)
    q = np.tile(np.asarray(q0, float), (n, 1)) if np.ndim(q0) == 1 else np.array(q0, float)
    Tg = compiled.poses_column_major(T_goal)
    p = np.ascontiguousarray(chain.nominal, dtype=float)
    e, Jt = np.empty((n, 6)), np.empty((n, nj, 6))  # column-major 6 x n per sample == (n, 6) C order

    def evaluate(q):  # pose errors (N, 6) and their Jacobians (N, 6, n), straight into numpy memory
        batch.run_mapped(f, n, (np.ascontiguousarray(q), Tg, p), (e, Jt), shared=(2,))
        return e, np.transpose(Jt, (0, 2, 1))

    for _ in range(iterations):
        e, J = evaluate(q)
        if np.abs(e).max() < tol:
            break
        # damped Newton: e(q + dq) ~ e + J dq = 0
        JT = np.transpose(J, (0, 2, 1))
        H = JT @ J + 1e-12 * np.eye(chain.n_joints)
        dq = -np.linalg.solve(H, (JT @ e[:, :, None]))[:, :, 0]
        q = q + np.clip(dq, -0.5, 0.5)
    err = np.abs(evaluate(q)[0]).max()
    if err > 1e-9:
        raise InputError(f"inverse kinematics of chain {chain.name!r} did not converge (pose error {err:.2g}); "
                         "the gait asks for an unreachable foot placement (lower the pelvis or shorten steps)")
    if limits is not None:
        lo, hi = limits[:, 0], limits[:, 1]
        bad = np.argwhere((q < lo - 1e-9) | (q > hi + 1e-9))
        if bad.size:
            i, j = bad[0]
            raise InputError(f"the gait drives joint {chain.joint_names[j]!r} to {q[i, j]:.3f} rad, outside its "
                             f"limits [{lo[j]:.3f}, {hi[j]:.3f}]; change the gait (step length, height, radius)")
    return q
