"""The compiled fast path: per-pair kernels as generated C, compiled once per chain structure and cached on
disk, with CasADi's virtual machine as the fallback when no C compiler exists.

The hoisted kernel keeps all parameter-only work out of the per-pair loop. Each link factor
``E_f = e^(s_f [xi_b])`` is computed once per evaluation; the kernel takes the factors as inputs and returns
the residual and its derivative with respect to a right perturbation of each factor,
``E_f -> E_f e^[delta_f]``. The parameter Jacobian is then ``J = J_delta B`` with
``B[f, b] = s_f J_r(s_f xi_b)`` (since ``e^(s(xi + dxi)) = e^(s xi) e^(J_r(s xi) s dxi)``), one BLAS product.

Anchored frames (:func:`poecal.estimation.residual.anchored_residual`) have a kernel of the same kind, with the
derivative with respect to the anchor's right perturbation as a third output.

The kernels are compiled and cached by :mod:`poecal.estimation.kernel_cache`, keyed by
:func:`structure_key`: the chain structure (joint screws, factor layout), the code that writes the kernels,
CasADi's version, the compiler and its flags.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
from pathlib import Path
from typing import Callable

import casadi as cs
import numpy as np

from ..geometry import lie
from ..geometry.batch import run_mapped
from ..geometry.chain import Chain
from . import kernel_cache

__all__ = ["factors", "structure_key", "hoisted_kernel", "anchored_kernel", "joint_kernel",
           "anchored_joint_kernel", "residual_kernel", "factor_function", "kernel", "residual_only", "anchored", "joints", "anchored_joints", "factors_at",
           "poses_column_major", "evaluate_kernel", "evaluate_residuals", "evaluate_anchored", "evaluate_joints",
           "evaluate_anchored_joints", "residuals"]

def factors(chain: Chain) -> list[tuple[int, int]]:
    """The (block, sign) factors of a chain in chain order."""
    return [f for link in chain.links for f in link]


@functools.lru_cache(maxsize=None)
def _code_version() -> bytes:
    """The source of the modules that write the kernels' code: a change to them is a new kernel."""
    here = Path(__file__).resolve()
    geometry = here.parent.parent / "geometry"
    return b"".join(p.read_bytes() for p in (here, here.with_name("kernel_cache.py"), geometry / "lie.py",
                                             geometry / "chain.py"))


def structure_key(chain: Chain, kind: str, sources: tuple[str | os.PathLike, ...] = (),
                  cflags: tuple[str, ...] = kernel_cache.CFLAGS) -> str:
    """The cache key of a kernel: what it computes (the chain structure, the code that writes it, CasADi's
    version) and how it is built (compiler, ``cflags``, machine). ``sources``: the files of the code that builds
    a kernel outside this module (a change to them is a new kernel, as to this module's)."""
    h = hashlib.sha256()
    h.update(kind.encode())
    for source in sources:
        h.update(Path(source).read_bytes())
    h.update(np.asarray(chain.screws, float).round(15).tobytes())
    h.update(repr([[(int(b), int(s)) for b, s in link] for link in chain.links]).encode())  # blocks index p
    h.update(cs.__version__.encode())
    h.update(_code_version())
    h.update(platform.machine().encode())
    h.update(kernel_cache.cpu_identity().encode())
    h.update(" ".join((kernel_cache.compiler() or "",) + tuple(cflags)).encode())
    return h.hexdigest()[:24]


# ----------------------------------------------------------------------------------------------------------------
# the hoisted per-pair kernel (symbolic)


def _elements(chain: Chain, q, E):
    """The chain as a list of 4x4 SX factors in order, and the index of each link factor in that list."""
    out, where, f = [], [], 0
    for i in range(chain.n_joints + 1):
        for _ in chain.links[i]:
            where.append(len(out))
            out.append(E[:, 4 * f: 4 * f + 4])
            f += 1
        if i < chain.n_joints:
            out.append(chain.joint_sym(i, q[i]))
    return out, where


def _suffixes(elements):
    """S[k] = product of elements after k (S[-1] = I)."""
    S = [None] * len(elements)
    acc = cs.SX.eye(4)
    for k in range(len(elements) - 1, -1, -1):
        S[k] = acc
        acc = elements[k] @ acc
    return S, acc  # acc: the whole product g(q)


def hoisted_kernel(chain: Chain, closed_form: bool = True) -> cs.Function:
    """``(q_a, q_b, dg, E[4 x 4F]) -> (r[6], J_delta[6 x 6F])``: residual and its derivative with respect to
    right perturbations ``E_f -> E_f e^[delta_f]`` of the F link factors.

    Closed form (default): with ``S_f(q)`` the product of the chain after ``E_f``,
    ``dr/d delta_f = J_r^-1(r) Ad(S_f(q_a)^-1) - J_l^-1(r) Ad(dg S_f(q_b)^-1)`` (right perturbation of
    ``g(q_a)`` enters ``r = log(dg g(q_b)^-1 g(q_a))`` on the right, of ``g(q_b)`` on the left). The AD form
    (``closed_form=False``) differentiates the same residual; tests check that both agree.
    """
    n, F = chain.n_joints, len(factors(chain))
    qa, qb = cs.SX.sym("q_a", n), cs.SX.sym("q_b", n)
    dg = cs.SX.sym("dg", 4, 4)
    E = cs.SX.sym("E", 4, 4 * F)
    if closed_form:
        el_a, where = _elements(chain, qa, E)
        el_b, _ = _elements(chain, qb, E)
        S_a, g_a = _suffixes(el_a)
        S_b, g_b = _suffixes(el_b)
        r = lie.log(dg @ lie.inverse(g_b) @ g_a)
        Jr_inv, Jl_inv = lie.jac_right_inv(r), lie.jac_left_inv(r)
        blocks = [Jr_inv @ lie.adjoint(lie.inverse(S_a[k])) - Jl_inv @ lie.adjoint(dg @ lie.inverse(S_b[k]))
                  for k in where]
        J = cs.horzcat(*blocks)
    else:
        delta = cs.SX.sym("delta", 6 * F)

        def fk(q):
            T = cs.SX.eye(4)
            f = 0
            for i in range(n + 1):
                for _ in chain.links[i]:
                    # first order in delta is exact for the derivative at delta = 0
                    T = T @ E[:, 4 * f: 4 * f + 4] @ (cs.SX.eye(4) + lie.hat(delta[6 * f: 6 * f + 6]))
                    f += 1
                if i < n:
                    T = T @ chain.joint_sym(i, q[i])
            return T

        r_d = lie.log(dg @ lie.inverse(fk(qb)) @ fk(qa))
        r, J = cs.substitute([r_d, cs.jacobian(r_d, delta)], [delta], [cs.DM.zeros(6 * F)])
    name = "poecal_hoisted" if closed_form else "poecal_hoisted_ad"
    return cs.Function(name, [qa, qb, dg, E], [r, J], ["q_a", "q_b", "dg", "E"], ["r", "J_delta"])


def residual_kernel(chain: Chain) -> cs.Function:
    """``(q_a, q_b, dg, E[4 x 4F]) -> r[6]``: :func:`hoisted_kernel`'s residual alone (CasADi keeps only the
    operations it needs, the same ones in the same order: the same numbers), what a line search evaluates.

    >>> from poecal import datasets
    >>> residual_kernel(datasets.paper_left_chain()).name_out()
    ['r']
    """
    f = hoisted_kernel(chain)
    ins = [cs.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return cs.Function("poecal_residual", ins, [f(*ins)[0]], [f.name_in(i) for i in range(f.n_in())], ["r"])


def anchored_kernel(chain: Chain) -> cs.Function:
    """``(q, T, A, E[4 x 4F]) -> (r[6], J_A[6x6], J_delta[6 x 6F])`` for anchored frames,
    ``r = log((A g(q))^-1 T)`` (:func:`poecal.estimation.residual.anchored_residual`).

    Closed form: a right perturbation of ``E_f`` is ``g -> g e^[Ad(S_f^-1) delta]`` and one of ``A`` is
    ``A g -> A g e^[Ad(g^-1) delta]``; both enter ``r`` on the left, so ``dr/d delta_f = -J_l^-1(r) Ad(S_f^-1)``
    and ``dr/d delta_A = -J_l^-1(r) Ad(g^-1)``.
    """
    n, F = chain.n_joints, len(factors(chain))
    q = cs.SX.sym("q", n)
    T, A = cs.SX.sym("T", 4, 4), cs.SX.sym("A", 4, 4)
    E = cs.SX.sym("E", 4, 4 * F)
    el, where = _elements(chain, q, E)
    S, g = _suffixes(el)
    r = lie.log(lie.inverse(A @ g) @ T)
    Jl_inv = lie.jac_left_inv(r)
    J_A = -Jl_inv @ lie.adjoint(lie.inverse(g))
    J = cs.horzcat(*[-Jl_inv @ lie.adjoint(lie.inverse(S[k])) for k in where])
    return cs.Function("poecal_anchored", [q, T, A, E], [r, J_A, J], ["q", "T", "A", "E"], ["r", "J_A", "J_delta"])


def _joint_elements(chain: Chain) -> list[int]:
    """The index of each joint's motion in :func:`_elements`'s list."""
    out, k = [], 0
    for i in range(chain.n_joints):
        k += len(chain.links[i])
        out.append(k)
        k += 1
    return out


def joint_kernel(chain: Chain) -> cs.Function:
    """``(q_a, q_b, dg, E[4 x 4F]) -> (J_qa[6 x n], J_qb[6 x n])``: the derivative of the pair residual with
    respect to each joint angle of either pose (a compliant joint's angle is the encoder's minus its deflection).

    Closed form: ``e^([s_i] (q_i + dq)) = e^([s_i] q_i) e^([s_i] dq)`` is a right perturbation of joint i's motion,
    so ``g -> g e^[Ad(S_i^-1) s_i dq]`` with ``S_i`` the product after it, and as for a link factor
    (:func:`hoisted_kernel`) ``dr/dq_a,i = J_r^-1(r) Ad(S_i(q_a)^-1) s_i``, ``dr/dq_b,i = -J_l^-1(r) Ad(dg
    S_i(q_b)^-1) s_i``.
    """
    n, F = chain.n_joints, len(factors(chain))
    qa, qb = cs.SX.sym("q_a", n), cs.SX.sym("q_b", n)
    dg = cs.SX.sym("dg", 4, 4)
    E = cs.SX.sym("E", 4, 4 * F)
    el_a, _ = _elements(chain, qa, E)
    el_b, _ = _elements(chain, qb, E)
    S_a, g_a = _suffixes(el_a)
    S_b, g_b = _suffixes(el_b)
    r = lie.log(dg @ lie.inverse(g_b) @ g_a)
    Jr_inv, Jl_inv = lie.jac_right_inv(r), lie.jac_left_inv(r)
    where = _joint_elements(chain)
    s = [cs.DM(chain.screws[i]) for i in range(n)]
    J_a = cs.horzcat(*[Jr_inv @ lie.adjoint(lie.inverse(S_a[k])) @ s[i] for i, k in enumerate(where)])
    J_b = cs.horzcat(*[-Jl_inv @ lie.adjoint(dg @ lie.inverse(S_b[k])) @ s[i] for i, k in enumerate(where)])
    return cs.Function("poecal_joints", [qa, qb, dg, E], [J_a, J_b], ["q_a", "q_b", "dg", "E"], ["J_qa", "J_qb"])


def anchored_joint_kernel(chain: Chain) -> cs.Function:
    """``(q, T, A, E[4 x 4F]) -> J_q[6 x n]``: the anchored residual's (:func:`anchored_kernel`) derivative with
    respect to each joint angle, ``-J_l^-1(r) Ad(S_i^-1) s_i``."""
    n, F = chain.n_joints, len(factors(chain))
    q = cs.SX.sym("q", n)
    T, A = cs.SX.sym("T", 4, 4), cs.SX.sym("A", 4, 4)
    E = cs.SX.sym("E", 4, 4 * F)
    el, _ = _elements(chain, q, E)
    S, g = _suffixes(el)
    r = lie.log(lie.inverse(A @ g) @ T)
    Jl_inv = lie.jac_left_inv(r)
    J = cs.horzcat(*[-Jl_inv @ lie.adjoint(lie.inverse(S[k])) @ cs.DM(chain.screws[i])
                     for i, k in enumerate(_joint_elements(chain))])
    return cs.Function("poecal_anchored_joints", [q, T, A, E], [J], ["q", "T", "A", "E"], ["J_q"])


@functools.lru_cache(maxsize=64)
def factor_function(chain: Chain) -> cs.Function:
    """``p -> (E[4 x 4F], B[6F x P])``: the link factors and the chain rule from right perturbations to twists."""
    p = cs.SX.sym("p", chain.n_params)
    Es, rows = [], []
    for b, s in factors(chain):
        xi = p[6 * b: 6 * b + 6]
        Es.append(lie.exp(s * xi))
        Brow = cs.SX.zeros(6, chain.n_params)
        Brow[:, 6 * b: 6 * b + 6] = s * lie.jac_right(s * xi)
        rows.append(Brow)
    return cs.Function("poecal_factors", [p], [cs.horzcat(*Es), cs.vertcat(*rows)], ["p"], ["E", "B"])


# ----------------------------------------------------------------------------------------------------------------
# compile and cache


def _loaded(build: Callable[[Chain], cs.Function], name: str, kind: str, chain: Chain, compile: bool
            ) -> tuple[cs.Function, bool]:
    """``build(chain)`` compiled and cached as ``name`` (:func:`load_kernel`), or on CasADi's virtual machine
    when ``compile`` is off: (function, is_compiled)."""
    if not compile:
        return build(chain), False
    return kernel_cache.load_kernel(lambda: build(chain), name, structure_key(chain, kind))


@functools.lru_cache(maxsize=128)
def kernel(chain: Chain, compile: bool = True) -> tuple[cs.Function, bool]:
    """The hoisted kernel for ``chain``: (function, is_compiled); the virtual machine when ``compile`` is off
    or no compiler works."""
    return _loaded(hoisted_kernel, "poecal_hoisted", "hoisted", chain, compile)


@functools.lru_cache(maxsize=128)
def residual_only(chain: Chain, compile: bool = True) -> tuple[cs.Function, bool]:
    """The residual-only kernel for ``chain`` (:func:`residual_kernel`): (function, is_compiled)."""
    return _loaded(residual_kernel, "poecal_residual", "residual", chain, compile)


@functools.lru_cache(maxsize=128)
def anchored(chain: Chain, compile: bool = True) -> tuple[cs.Function, bool]:
    """The anchored-frame kernel for ``chain``: (function, is_compiled)."""
    return _loaded(anchored_kernel, "poecal_anchored", "anchored", chain, compile)


@functools.lru_cache(maxsize=128)
def joints(chain: Chain, compile: bool = True) -> tuple[cs.Function, bool]:
    """The joint-angle derivative kernel for ``chain`` (:func:`joint_kernel`): (function, is_compiled)."""
    return _loaded(joint_kernel, "poecal_joints", "joints", chain, compile)


@functools.lru_cache(maxsize=128)
def anchored_joints(chain: Chain, compile: bool = True) -> tuple[cs.Function, bool]:
    """The anchored joint-angle derivative kernel for ``chain`` (:func:`anchored_joint_kernel`)."""
    return _loaded(anchored_joint_kernel, "poecal_anchored_joints", "anchored_joints", chain, compile)


def factors_at(chain: Chain, p) -> tuple[np.ndarray, np.ndarray]:
    """(E (4, 4F), B (6F, P)): the link factors at ``p`` and the chain rule to the twists, as
    :func:`factor_function` computes them (the same numbers: the same operations, batched over the factors), without
    building its symbolic function (50 ms per chain in every process; 0.3 ms to evaluate, not 3)."""
    fs = factors(chain)
    blocks = np.array([b for b, _ in fs], dtype=np.int64)
    signs = np.array([s for _, s in fs], dtype=float)
    xi = signs[:, None] * np.asarray(p, float).reshape(-1, 6)[blocks]
    E = np.asarray(lie.exp(xi)).reshape(-1, 4, 4)
    J = np.asarray(lie.jac_right(xi)).reshape(-1, 6, 6) * signs[:, None, None]
    B = np.zeros((6 * len(fs), chain.n_params))
    for f, b in enumerate(blocks):
        B[6 * f:6 * f + 6, 6 * b:6 * b + 6] = J[f]
    return np.concatenate(list(E), axis=1), B


def poses_column_major(T) -> np.ndarray:
    """(N, 4, 4) -> the memory of a 4 x 4N column-major matrix: per pose the transposed 4x4 in C order."""
    return np.ascontiguousarray(np.asarray(T, float).reshape(-1, 4, 4).transpose(0, 2, 1))


def _rows(q) -> np.ndarray:
    """(N, n) joint values in C order, which is the n x N column-major memory a mapped kernel reads."""
    return np.ascontiguousarray(np.atleast_2d(q), dtype=float)


def _evaluate(f: cs.Function, n: int, args, E: np.ndarray, shapes) -> list[np.ndarray]:
    """``f`` over n items (``args`` laid out for it, the link factors ``E`` shared); its results, of per-item
    ``shapes`` (``(k,)`` a vector, ``(rows, cols)`` a matrix), as (n, k) and (n, rows, cols) arrays."""
    Ec = np.ascontiguousarray(np.asarray(E, float).T)  # 4 x 4F column-major == (4F, 4) C order
    out = [np.empty((n,) + tuple(reversed(sh))) for sh in shapes]  # a column-major matrix is its transpose in C
    if n:
        run_mapped(f, n, (*args, Ec), out)
    return [o if o.ndim == 2 else o.transpose(0, 2, 1) for o in out]


def evaluate_kernel(chain: Chain, q_a, q_b, dg, E: np.ndarray, compile: bool = True):
    """(r (N, 6), J_delta (N, 6, 6F)) of N pairs for the link factors E (4, 4F)."""
    q_a, q_b = _rows(q_a), _rows(q_b)
    F6 = E.shape[1] // 4 * 6
    r, J = _evaluate(kernel(chain, compile)[0], q_a.shape[0], (q_a, q_b, poses_column_major(dg)), E,
                     [(6,), (6, F6)])
    return r, J


def evaluate_residuals(chain: Chain, q_a, q_b, dg, E: np.ndarray, compile: bool = True) -> np.ndarray:
    """r (N, 6) of N pairs for the link factors E (4, 4F): :func:`evaluate_kernel`'s residuals, bit for bit,
    at a third of its cost (no Jacobian)."""
    q_a, q_b = _rows(q_a), _rows(q_b)
    return _evaluate(residual_only(chain, compile)[0], q_a.shape[0], (q_a, q_b, poses_column_major(dg)), E,
                     [(6,)])[0]


def evaluate_anchored(chain: Chain, q, T, A, E: np.ndarray, compile: bool = True):
    """(r (N, 6), J_A (N, 6, 6), J_delta (N, 6, 6F)) of N anchored frames (poses T, anchors A, both (N, 4, 4))
    for the link factors E (4, 4F)."""
    q = _rows(q)
    F6 = E.shape[1] // 4 * 6
    r, J_A, J = _evaluate(anchored(chain, compile)[0], q.shape[0], (q, poses_column_major(T), poses_column_major(A)),
                          E, [(6,), (6, 6), (6, F6)])
    return r, J_A, J


def evaluate_joints(chain: Chain, q_a, q_b, dg, E: np.ndarray, compile: bool = True):
    """(J_qa (N, 6, n), J_qb (N, 6, n)): the pair residuals' derivatives with respect to the joint angles."""
    q_a, q_b = _rows(q_a), _rows(q_b)
    n, nj = q_a.shape
    J_a, J_b = _evaluate(joints(chain, compile)[0], n, (q_a, q_b, poses_column_major(dg)), E, [(6, nj), (6, nj)])
    return J_a, J_b


def evaluate_anchored_joints(chain: Chain, q, T, A, E: np.ndarray, compile: bool = True) -> np.ndarray:
    """J_q (N, 6, n): the anchored residuals' derivatives with respect to the joint angles."""
    q = _rows(q)
    n, nj = q.shape
    return _evaluate(anchored_joints(chain, compile)[0], n, (q, poses_column_major(T), poses_column_major(A)), E,
                     [(6, nj)])[0]


def residuals(chain: Chain, q_a, q_b, dg, p, compile: bool = True):
    """Residuals (N, 6) and Jacobians (N, 6, P) through the hoisted kernel (compiled when possible)."""
    E, B = factors_at(chain, p)
    r, Jd = evaluate_kernel(chain, q_a, q_b, dg, E, compile)
    n, F6 = Jd.shape[0], B.shape[0]
    return r, (Jd.reshape(-1, F6) @ B).reshape(n, 6, -1)
