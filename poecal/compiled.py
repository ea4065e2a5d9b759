"""The compiled fast path: per-pair kernels as generated C, compiled once per chain structure and cached on
disk, with CasADi's virtual machine as the fallback when no C compiler exists.

The hoisted kernel keeps all parameter-only work out of the per-pair loop. Each link factor
``E_f = e^(s_f [xi_b])`` is computed once per evaluation; the kernel takes the factors as inputs and returns
the residual and its derivative with respect to a right perturbation of each factor,
``E_f -> E_f e^[delta_f]``. The parameter Jacobian is then ``J = J_delta B`` with
``B[f, b] = s_f J_r(s_f xi_b)`` (since ``e^(s(xi + dxi)) = e^(s xi) e^(J_r(s xi) s dxi)``), one BLAS product.

Anchored frames (:func:`poecal.residual.anchored_residual`) have a kernel of the same kind, with the
derivative with respect to the anchor's right perturbation as a third output.

Cache: ``$POECAL_CACHE`` or ``~/.cache/poecal``, keyed by a hash of the chain structure (joint screws,
factor layout), CasADi's version, the compiler and its flags.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as cs
import numpy as np

from . import lie
from .chain import Chain

CFLAGS = ("-O2", "-march=native", "-fPIC", "-shared", "-std=c99")  # -O3 compiles 10x slower, runs no faster


def cache_dir() -> Path:
    return Path(os.environ.get("POECAL_CACHE", Path.home() / ".cache" / "poecal"))


def compiler() -> str | None:
    """The C compiler to use (``$CC``, else cc/gcc/clang on PATH), or None: then the VM is used."""
    if os.environ.get("POECAL_NO_COMPILE"):
        return None
    cc = os.environ.get("CC")
    if cc and shutil.which(cc):
        return cc
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return name
    return None


def factors(chain: Chain) -> list[tuple[int, int]]:
    """The (block, sign) factors of a chain in chain order."""
    return [f for link in chain.links for f in link]


def structure_key(chain: Chain, kind: str) -> str:
    h = hashlib.sha256()
    h.update(kind.encode())
    h.update(np.asarray(chain.screws, float).round(15).tobytes())
    h.update(repr([[(int(s)) for _, s in link] for link in chain.links]).encode())
    h.update(cs.__version__.encode())
    h.update(platform.machine().encode())
    h.update(" ".join((compiler() or "",) + CFLAGS).encode())
    return h.hexdigest()[:20]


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


def anchored_kernel(chain: Chain) -> cs.Function:
    """``(q, T, A, E[4 x 4F]) -> (r[6], J_A[6x6], J_delta[6 x 6F])`` for anchored frames,
    ``r = log((A g(q))^-1 T)`` (:func:`poecal.residual.anchored_residual`).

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


def _compile(f: cs.Function, key: str) -> Path | None:
    """Compile ``f`` to a shared library in the cache (once), or None when no compiler works."""
    cc = compiler()
    if cc is None:
        return None
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        src = Path(tmp) / f"{f.name()}.c"
        cg = cs.CodeGenerator(src.name, {"casadi_real": "double"})
        cg.add(f)
        cg.generate(tmp + os.sep)
        code = src.read_bytes()
        # the key covers the chain structure and the exact code: a changed kernel never loads a stale library
        digest = hashlib.sha256(key.encode() + code).hexdigest()[:20]
        so = d / f"{f.name()}_{digest}.so"
        if so.exists():
            return so
        out = Path(tmp) / so.name
        try:
            subprocess.run([cc, *CFLAGS, str(src), "-o", str(out), "-lm"], check=True, capture_output=True,
                           timeout=600)
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError):
            return None  # no usable compiler: the caller falls back to the virtual machine
        os.replace(out, so)  # atomic: concurrent processes never load half a library
    return so


def _load(f: cs.Function, key: str) -> tuple[cs.Function, bool]:
    so = _compile(f, key)
    if so is None:
        return f, False
    return cs.external(f.name(), str(so)), True


@functools.lru_cache(maxsize=64)
def kernel(chain: Chain) -> tuple[cs.Function, bool]:
    """The hoisted kernel for ``chain``, compiled if possible: (function, is_compiled)."""
    return _load(hoisted_kernel(chain), structure_key(chain, "hoisted"))


@functools.lru_cache(maxsize=64)
def anchored(chain: Chain) -> tuple[cs.Function, bool]:
    """The anchored-frame kernel for ``chain``, compiled if possible: (function, is_compiled)."""
    return _load(anchored_kernel(chain), structure_key(chain, "anchored"))


@functools.lru_cache(maxsize=256)
def _buffered(f: cs.Function, n: int, threads: int):
    """``f`` mapped over n pairs with a raw buffer: arguments and results are numpy memory, no DM copies
    (a DM -> numpy conversion costs ~120 ns per element, more than the kernel)."""
    # input 3 (the link factors) is shared by all pairs, not repeated
    if threads > 1:
        fm = f.map(f"{f.name()}_map", "thread", n, [3], [], {"max_num_threads": threads})
    else:
        fm = f.map(f"{f.name()}_map", "serial", n, [3], [])
    return fm.buffer()


def _run(f: cs.Function, n: int, threads: int, args, results) -> None:
    """Evaluate ``f`` over n items straight from and into numpy arrays (column-major layouts)."""
    buf, run = _buffered(f, n, threads)
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a))
    for i, a in enumerate(results):
        buf.set_res(i, memoryview(a))
    run()


def evaluate_kernel(chain: Chain, q_a, q_b, dg, E: np.ndarray, threads: int = 1):
    """(r (N, 6), J_delta (N, 6, 6F)) of N pairs for the link factors E (4, 4F)."""
    f, _ = kernel(chain)
    q_a = np.ascontiguousarray(np.atleast_2d(q_a), dtype=float)  # (N, n) C order == n x N column-major
    q_b = np.ascontiguousarray(np.atleast_2d(q_b), dtype=float)
    n = q_a.shape[0]
    F6 = E.shape[1] // 4 * 6
    # column-major 4 x 4N: per pair the transposed 4x4 in C order
    dgc = np.ascontiguousarray(np.asarray(dg, float).reshape(-1, 4, 4).transpose(0, 2, 1))
    Ec = np.ascontiguousarray(np.asarray(E, float).T)  # 4 x 4F column-major == (4F, 4) C order
    r = np.empty((n, 6))
    Jt = np.empty((n, F6, 6))  # column-major 6 x 6F per pair == (6F, 6) C order
    _run(f, n, threads, (q_a, q_b, dgc, Ec), (r, Jt))
    return r, Jt.transpose(0, 2, 1)


def evaluate_anchored(chain: Chain, q, T, A, E: np.ndarray):
    """(r (N, 6), J_A (N, 6, 6), J_delta (N, 6, 6F)) of N anchored frames (poses T, anchors A, both (N, 4, 4))
    for the link factors E (4, 4F)."""
    f, _ = anchored(chain)
    q = np.ascontiguousarray(np.atleast_2d(q), dtype=float)
    n = q.shape[0]
    F6 = E.shape[1] // 4 * 6
    Tc = np.ascontiguousarray(np.asarray(T, float).reshape(-1, 4, 4).transpose(0, 2, 1))
    Ac = np.ascontiguousarray(np.asarray(A, float).reshape(-1, 4, 4).transpose(0, 2, 1))
    Ec = np.ascontiguousarray(np.asarray(E, float).T)
    r = np.empty((n, 6))
    JA = np.empty((n, 6, 6))
    Jt = np.empty((n, F6, 6))
    _run(f, n, 1, (q, Tc, Ac, Ec), (r, JA, Jt))
    return r, JA.transpose(0, 2, 1), Jt.transpose(0, 2, 1)


def residuals(chain: Chain, q_a, q_b, dg, p, threads: int = 1):
    """Residuals (N, 6) and Jacobians (N, 6, P) through the hoisted kernel (compiled when possible)."""
    E, B = factor_function(chain)(np.asarray(p, float))
    B = np.asarray(B)
    r, Jd = evaluate_kernel(chain, q_a, q_b, dg, np.asarray(E), threads)
    n, F6 = Jd.shape[0], B.shape[0]
    return r, (Jd.reshape(-1, F6) @ B).reshape(n, 6, -1)


def residuals_and_delta(chain: Chain, q_a, q_b, dg, p, threads: int = 1):
    """Residuals (N, 6), J_delta stacked (6N, 6F) and B (6F, P): normal equations without forming J."""
    E, B = factor_function(chain)(np.asarray(p, float))
    B = np.asarray(B)
    r, Jd = evaluate_kernel(chain, q_a, q_b, dg, np.asarray(E), threads)
    return r, Jd.reshape(-1, B.shape[0]), B
