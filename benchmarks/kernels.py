"""Per-pair cost of each residual + Jacobian path, and one Gauss-Newton iteration from 150 to 150,000 pairs.

Run by hand: ``python benchmarks/kernels.py``. Prints tables; asserts nothing. Single-threaded BLAS.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from poecal import datasets  # noqa: E402
from poecal.estimation import compiled, kernel_cache, residual
from poecal.geometry import urdf
from poecal.geometry.batch import run_block
from poecal.estimation.problem import Observations, Problem  # noqa: E402


def per_pair_us(fn, n, repeat=5):
    fn()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat / n * 1e6


def main():
    model = urdf.build_model(urdf.load(datasets.path("dyros_jet", "nominal.urdf")),
                             {"left": ("L_Sole", "Camera"), "right": ("R_Sole", "Camera")})
    chain = model.chains["left"]
    P, F6 = chain.n_params, 6 * len(compiled.factors(chain))
    rng = np.random.default_rng(0)
    n = 2000
    qa = rng.uniform(-0.5, 0.5, (n, 6))
    qb = qa + rng.uniform(-0.05, 0.05, (n, 6))
    p = model.nominal + rng.uniform(-0.01, 0.01, P)
    dg = chain.relative_pose(qa, qb, p)
    dgc = np.ascontiguousarray(dg.transpose(0, 2, 1))
    print(f"DYROS-JET left chain: {chain.n_joints} joints, {P} parameters, {F6 // 6} link factors; {n} pairs")

    t = time.perf_counter()
    ad_ext, ad_ok = kernel_cache.load_kernel(lambda: residual.relative_function(chain), "relative_residual",
                                         compiled.structure_key(chain, "ad"))
    t_ad = time.perf_counter() - t
    t = time.perf_counter()
    had_ext, had_ok = kernel_cache.load_kernel(lambda: compiled.hoisted_kernel(chain, False), "poecal_hoisted_ad",
                                           compiled.structure_key(chain, "had"))
    t_had = time.perf_counter() - t
    t = time.perf_counter()
    compiled.kernel(chain)
    t_h = time.perf_counter() - t
    E, B = (np.asarray(x) for x in compiled.factor_function(chain)(p))
    Ec = np.ascontiguousarray(E.T)

    rows = []
    rows.append(("CasADi VM, AD, Function.map (DM in/out)", per_pair_us(
        lambda: residual.relative_residuals(chain, qa, qb, dg, p), n), "-"))
    if ad_ok:
        br = (ad_ext, n)
        r, J = np.empty((n, 6)), np.empty((n, P, 6))
        rows.append(("generated C, AD, external + map", per_pair_us(
            lambda: run_block(*br, (qa, qb, dgc, p), (r, J), (3,)), n), f"{t_ad:.1f} s"))
    if had_ok:
        br = (had_ext, n)
        r, Jd = np.empty((n, 6)), np.empty((n, F6, 6))
        rows.append(("generated C, hoisted, AD in delta", per_pair_us(
            lambda: run_block(*br, (qa, qb, dgc, Ec), (r, Jd), (3,)), n), f"{t_had:.1f} s"))
    rows.append(("generated C, hoisted closed form (kernel)", per_pair_us(
        lambda: compiled.evaluate_kernel(chain, qa, qb, dg, E), n), f"{t_h:.1f} s"))
    rows.append(("  + J = J_delta B (BLAS), the full 6 x 90 J", per_pair_us(
        lambda: compiled.residuals(chain, qa, qb, dg, p), n), ""))
    # anchored frames (per-pose odometry): residual, anchor Jacobian and J_delta in one kernel
    A = np.tile(np.eye(4), (n, 1, 1))
    T = chain.fk(qb, p)
    rows.append(("CasADi VM, anchored frame, AD, Function.map", per_pair_us(
        lambda: residual.anchored_residuals(chain, qb, T, A, p), n), "-"))
    t = time.perf_counter()
    compiled.anchored(chain)
    t_a = time.perf_counter() - t
    rows.append(("generated C, anchored frame closed form", per_pair_us(
        lambda: compiled.evaluate_anchored(chain, qb, T, A, E), n), f"{t_a:.1f} s (cached)"))
    vm = compiled.hoisted_kernel(chain)
    bv = (vm, n)
    r, Jd = np.empty((n, 6)), np.empty((n, F6, 6))
    rows.append(("CasADi VM, hoisted closed form (no compiler)", per_pair_us(
        lambda: run_block(*bv, (qa, qb, dgc, Ec), (r, Jd), (3,)), n), "-"))
    print()
    print(f"{'residual + Jacobian per pair':48s} {'us/pair':>9s} {'build':>18s}")
    for name, us, build in rows:
        print(f"{name:48s} {us:9.2f} {build:>18s}")

    # one Gauss-Newton iteration as poecal runs it: the kernel in chunks folded into the square-root form
    # (never the 6N x 90 Jacobian), then a damped step on the few rows left
    print()
    print(f"{'pairs':>8s} {'GN iteration [s]':>17s} {'per pair [us]':>14s}")
    for m in (150, 1500, 15000, 150000):
        idx = rng.integers(0, n, m)
        obs = Observations({"left": (qa[idx], qb[idx], dg[idx])})
        prob = Problem.build(model, obs, 1e-4, 2e-4)
        ws = prob.workspace()

        def iteration():
            lin = prob.linearise(p, ws)
            H, g = lin.information, lin.gradient
            ev = np.linalg.eigvalsh(H)
            sigma = 0.01 * ev[ev > 1e-9 * ev[-1]].min()  # paper eq. 28
            return np.linalg.solve(H + sigma * np.eye(P), -g)

        iteration()
        t = time.perf_counter()
        reps = 3 if m < 100000 else 1
        for _ in range(reps):
            iteration()
        dt = (time.perf_counter() - t) / reps
        print(f"{m:8d} {dt:17.4f} {dt / m * 1e6:14.2f}")
    print("\nagainst FIGAROH on a fixed-base calibration: benchmarks/vs_figaroh.py")

if __name__ == "__main__":
    main()
