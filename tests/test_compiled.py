"""The compiled fast path: the hoisted closed-form kernel against AD, the disk cache, the VM fallback."""

import subprocess
import sys

import numpy as np
import pytest

from poecal import datasets
from poecal.estimation import compiled, kernel_cache, residual
from poecal.geometry import urdf
from poecal.geometry.chain import Chain

pytestmark = pytest.mark.skipif(kernel_cache.compiler() is None, reason="no C compiler")  # gcc ships here


def dyros_model():
    return urdf.build_model(urdf.load(datasets.path("dyros_jet", "nominal.urdf")),
                            {"left": ("L_Sole", "Camera"), "right": ("R_Sole", "Camera")})


def pairs(chain, n=50, seed=0):
    rng = np.random.default_rng(seed)
    qa = rng.uniform(-0.8, 0.8, (n, chain.n_joints))
    qb = qa + rng.uniform(-0.1, 0.1, qa.shape)
    p = chain.nominal + rng.uniform(-0.02, 0.02, chain.n_params)
    dg = chain.relative_pose(qa, qb, chain.nominal + rng.uniform(-0.02, 0.02, chain.n_params))
    return qa, qb, dg, p


@pytest.mark.parametrize("which", ["left", "right", "paper"])
def test_hoisted_kernel_equals_ad(which):
    chain = datasets.paper_left_chain() if which == "paper" else dyros_model().chains[which]
    qa, qb, dg, p = pairs(chain)
    r0, J0 = residual.relative_residuals(chain, qa, qb, dg, p)
    r1, J1 = compiled.residuals(chain, qa, qb, dg, p)
    np.testing.assert_allclose(r1, r0, atol=1e-14)
    np.testing.assert_allclose(J1, J0, atol=1e-12)
    # at nominal (omega = 0 on most links) too: no NaN
    r2, J2 = compiled.residuals(chain, qa, qb, dg, chain.nominal)
    assert np.isfinite(J2).all()
    np.testing.assert_allclose(J2, residual.relative_residuals(chain, qa, qb, dg, chain.nominal)[1], atol=1e-12)


@pytest.mark.parametrize("which", ["left", "right"])
def test_anchored_kernel_equals_ad(which):
    from poecal.geometry import lie

    chain = dyros_model().chains[which]
    rng = np.random.default_rng(4)
    q = rng.uniform(-0.8, 0.8, (40, chain.n_joints))
    A = np.asarray(lie.exp(rng.normal(0, 0.5, (40, 6)))).reshape(-1, 4, 4)
    T = A @ chain.fk(q, chain.nominal + rng.uniform(-0.02, 0.02, chain.n_params))
    for p in (chain.nominal + rng.uniform(-0.02, 0.02, chain.n_params), chain.nominal):
        r0, JA0, Jp0 = residual.anchored_residuals(chain, q, T, A, p)
        E, B = compiled.factor_function(chain)(p)
        r1, JA1, Jd = compiled.evaluate_anchored(chain, q, T, A, np.asarray(E))
        np.testing.assert_allclose(r1, r0, atol=1e-14)
        np.testing.assert_allclose(JA1, JA0, atol=1e-12)
        np.testing.assert_allclose((Jd.reshape(-1, Jd.shape[2]) @ np.asarray(B)).reshape(Jp0.shape), Jp0, atol=1e-12)


def test_anchored_fit_is_the_same_compiled_or_not(dyros):
    from helpers import observations

    from poecal import simulate as S
    from poecal.estimation import solve

    sim = S.simulate(dyros, S.Gait(duration_s=6.0), S.Noise.preset("keyframe"), seed=2)
    obs = observations(sim, "anchored", "pose")
    assert obs.groups is not None
    fits = [solve.fit(dyros.model, obs, solve.Settings(sigma_rot_rad=2e-4, sigma_trans_m=5e-4, compiled=c))
            for c in (True, False)]
    # the same iterates up to rounding; the stopping tolerance leaves ~1e-9 in weakly determined directions
    np.testing.assert_allclose(fits[0].params, fits[1].params, atol=1e-8)
    assert fits[0].identifiability.rank == fits[1].identifiability.rank


@pytest.mark.parametrize("name", ["left", "right"])
def test_factors_at_computes_what_the_factor_function_does(name):
    """The link factors and their chain rule, batched in numpy, are the symbolic factor function's numbers
    (bit for bit: the same operations), at the nominal, at random parameters and at a zero twist (a link with
    no rotation: the series branch)."""
    chain = dyros_model().chains[name]
    rng = np.random.default_rng(8)
    p_zero = chain.nominal.copy()
    p_zero[:6] = 0.0
    for p in (chain.nominal, chain.nominal + rng.normal(0, 0.05, chain.n_params), p_zero):
        E, B = compiled.factors_at(chain, p)
        E_ref, B_ref = (np.asarray(x) for x in compiled.factor_function(chain)(p))
        assert E.shape == E_ref.shape and B.shape == B_ref.shape
        np.testing.assert_array_equal(E, E_ref)
        np.testing.assert_array_equal(B, B_ref)


def test_closed_form_and_ad_kernels_agree():
    import casadi as cs

    chain = dyros_model().chains["left"]
    qa, qb, dg, p = pairs(chain, n=5)
    E, _ = compiled.factor_function(chain)(p)
    a, b = compiled.hoisted_kernel(chain, True), compiled.hoisted_kernel(chain, False)
    for k in range(5):
        ra, Ja = a(qa[k], qb[k], dg[k], E)
        rb, Jb = b(qa[k], qb[k], dg[k], E)
        np.testing.assert_allclose(np.asarray(Ja), np.asarray(Jb), atol=1e-12)
        np.testing.assert_allclose(np.asarray(ra), np.asarray(rb), atol=1e-15)
    assert isinstance(a, cs.Function)


def test_a_prismatic_chain():
    chain = Chain.local_poe(["s", "r"], [[0, 0, 0, 0, 1, 0], [1, 0, 0, 0, 0, 0]],
                            [[0.1, 0, 0, 0, 0, 0.2], [0, 0.2, 0, 0.1, 0, 0]], [0, 0, 0.3, 0.1, 0.2, 0.3], name="pr")
    qa, qb, dg, p = pairs(chain, n=20, seed=4)
    np.testing.assert_allclose(compiled.residuals(chain, qa, qb, dg, p)[1],
                               residual.relative_residuals(chain, qa, qb, dg, p)[1], atol=1e-12)


def test_cache_on_disk_and_fallback(tmp_path):
    """A fresh process reuses the cached library (no recompile); without a compiler the VM serves."""
    code = (
        "import time, numpy as np\n"
        "from poecal import datasets\nfrom poecal.estimation import compiled, kernel_cache\n"
        "c = datasets.paper_left_chain()\n"
        "t = time.perf_counter(); f, ok = compiled.kernel(c); dt = time.perf_counter() - t\n"
        "print(ok, type(f).__name__, round(dt, 3), len(list(kernel_cache.cache_dir().glob('*.so'))))\n"
    )
    env = {"POECAL_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin:/usr/local/bin"}
    import os

    env = {**os.environ, **env}
    first = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    second = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    ok1, _, t1, n1 = first.stdout.split()
    ok2, _, t2, n2 = second.stdout.split()
    assert ok1 == ok2 == "True" and n1 == n2 == "1"
    assert float(t2) < float(t1)  # loaded, not compiled again
    off = subprocess.run([sys.executable, "-c", code], env={**env, "POECAL_NO_COMPILE": "1"}, capture_output=True,
                         text=True, check=True)
    assert off.stdout.split()[0] == "False"
    # and the fallback computes the same numbers
    run = ("import numpy as np\nfrom poecal import datasets\nfrom poecal.estimation import compiled, kernel_cache\nc = datasets.paper_left_chain()\n"
           "rng = np.random.default_rng(0); qa = rng.uniform(-1, 1, (3, 6)); qb = qa + 0.05\n"
           "dg = c.relative_pose(qa, qb); r, J = compiled.residuals(c, qa, qb, dg, c.nominal + 0.01)\n"
           "print(repr(float(np.abs(J).sum())))\n")
    a = subprocess.run([sys.executable, "-c", run], env=env, capture_output=True, text=True, check=True).stdout
    b = subprocess.run([sys.executable, "-c", run], env={**env, "POECAL_NO_COMPILE": "1"}, capture_output=True,
                       text=True, check=True).stdout
    np.testing.assert_allclose(float(a), float(b), rtol=1e-12)


def test_two_processes_needing_one_new_kernel_build_it_once(tmp_path):
    """Two processes that need the same kernel from an empty cache (parallel test workers, two jobs on a robot
    cell): the second waits for the first's build and loads it; neither sees half a build (the second used to
    find the library before its record and rebuild it, warning of a digest mismatch)."""
    import os

    code = (
        "import os, time\nfrom poecal import datasets\nfrom poecal.estimation import compiled, kernel_cache\n"
        "calls = []\nreal = kernel_cache._build\n"
        "kernel_cache._build = lambda *a: calls.append(1) or real(*a)\n"
        "f, ok = compiled.kernel(datasets.paper_left_chain())\nprint(ok, len(calls))\n"
    )
    env = {**os.environ, "POECAL_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert sorted(o.split()[1] for o, _ in outs) == ["0", "1"], outs  # one built it, the other loaded it
    assert all(o.split()[0] == "True" and "does not match" not in e for o, e in outs), outs


def test_a_compiled_function_equals_the_virtual_machine_and_its_reverse_derivative(tmp_path, monkeypatch):
    """compiled_function: any CasADi function as C through the cache, keyed by what it computes (a changed
    function is a new library, the same one is loaded), its reverse derivative built in on request (CasADi
    differentiates the loaded library once: the gradient of an MX expression through it equals the VM's)."""
    import casadi as cs

    monkeypatch.setenv("POECAL_CACHE", str(tmp_path))
    x, y = cs.SX.sym("x", 3), cs.SX.sym("y", 2)
    f = cs.Function("fn_test", [x, y], [cs.vertcat(cs.sin(x[0]) * y[1], x[1] * x[2] / (1 + y[0] ** 2)),
                                        cs.exp(x[2]) * y])
    g = kernel_cache.compiled_function(f, reverse=True)
    assert g.class_name() == "External" and len(list(tmp_path.glob("fn_test_*.so"))) == 1
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=3), rng.normal(size=2)
    for u, v in zip(f(a, b), g(a, b)):
        np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=1e-14, atol=1e-15)
    X = cs.MX.sym("X", 3)
    grads = [np.asarray(cs.Function("d", [X], [cs.gradient(cs.sumsqr(h(X, b)[0]) + cs.sum1(h(X, b)[1]), X)])(a))
             for h in (f, g)]
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-13)
    assert kernel_cache.compiled_function(f, reverse=True).class_name() == "External"
    assert len(list(tmp_path.glob("fn_test_*.so"))) == 1  # loaded, not built again
    f2 = cs.Function("fn_test", [x, y], [2 * x, y])  # the same name, another function: another library
    np.testing.assert_allclose(np.asarray(kernel_cache.compiled_function(f2)(a, b)[0]).ravel(), 2 * a)
    assert len(list(tmp_path.glob("fn_test_*.so"))) == 2
    monkeypatch.setenv("POECAL_NO_COMPILE", "1")
    assert kernel_cache.compiled_function(f) is f  # no compiler: the VM


def test_compiling_ahead_makes_the_code_in_the_calling_thread_and_only_compiles_on_the_worker(tmp_path,
                                                                                             monkeypatch):
    """CasADi's symbolic objects are not thread-safe (and CasADi releases Python's lock while it works), so
    compile_ahead builds the symbolic function and its C code in the calling thread and runs only the compiler on
    the pool; load_kernel waits for it (one library, loaded, not built again); a kernel the cache has is not
    compiled again, and one whose compilation was cancelled is built when it is loaded."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    import casadi as cs

    monkeypatch.setenv("POECAL_CACHE", str(tmp_path))
    main = threading.current_thread()
    where: dict[str, list] = {"build": [], "generate": [], "compile": []}
    real_generate, real_compile = kernel_cache.generate_source, kernel_cache.compile_source

    def generate(*a, **k):
        where["generate"].append(threading.current_thread())
        return real_generate(*a, **k)

    def compile_(*a, **k):
        where["compile"].append(threading.current_thread())
        return real_compile(*a, **k)

    monkeypatch.setattr(kernel_cache, "generate_source", generate)
    monkeypatch.setattr(kernel_cache, "compile_source", compile_)
    x = cs.SX.sym("x", 2)

    def build(scale):
        where["build"].append(threading.current_thread())
        return cs.Function("ahead_test", [x], [scale * cs.sin(x)])

    kernels = [kernel_cache.Kernel(lambda s=s: build(s), "ahead_test", f"k{s}") for s in (1.0, 2.0)]
    with ThreadPoolExecutor(max_workers=1) as pool:
        assert all(kernel_cache.compile_ahead(k, pool) for k in kernels)
        loaded = [k.load() for k in kernels]
    assert all(c and f.class_name() == "External" for f, c in loaded)
    np.testing.assert_allclose(np.asarray(loaded[1][0]([0.3, -1.0])).ravel(), 2 * np.sin([0.3, -1.0]), rtol=1e-15)
    assert where["build"] == [main, main] and where["generate"] == [main, main]
    assert len(where["compile"]) == 2 and all(t is not main for t in where["compile"])
    assert len(list(tmp_path.glob("ahead_test_*.so"))) == 2
    with ThreadPoolExecutor(max_workers=1) as pool:  # cached: nothing to do
        assert not kernel_cache.compile_ahead(kernels[0], pool)
    late = kernel_cache.Kernel(lambda: build(3.0), "ahead_test", "k3")
    pool = ThreadPoolExecutor(max_workers=1)
    pool.submit(threading.Event().wait, 0.5)  # the worker busy: the compilation below waits in the queue
    assert kernel_cache.compile_ahead(late, pool)
    pool.shutdown(wait=False, cancel_futures=True)
    f, c = late.load()
    assert c and np.allclose(np.asarray(f([0.3, -1.0])).ravel(), 3 * np.sin([0.3, -1.0]))
    assert where["compile"][-1] is main  # built by the load, in the calling thread


@pytest.mark.parametrize("compile", [True, False])
def test_the_residual_only_kernel_is_the_hoisted_kernels_residual_bit_for_bit(compile):
    """A line search evaluates residuals alone; the residual-only kernel computes exactly the hoisted kernel's
    (the same operations: every bit), compiled and on CasADi's virtual machine, for 0, 1 and 1300 pairs."""
    chain = datasets.paper_left_chain()
    rng = np.random.default_rng(4)
    for n in (0, 1, 1300):
        qa, qb = rng.uniform(-1, 1, (n, chain.n_joints)), rng.uniform(-1, 1, (n, chain.n_joints))
        dg = chain.relative_pose(qa, qb, chain.nominal + rng.normal(0, 0.01, chain.n_params)).reshape(-1, 4, 4)
        E, _ = compiled.factors_at(chain, chain.nominal + rng.normal(0, 0.01, chain.n_params))
        r_full, _ = compiled.evaluate_kernel(chain, qa, qb, dg, E, compile)
        r = compiled.evaluate_residuals(chain, qa, qb, dg, E, compile)
        assert r.shape == (n, 6) and np.array_equal(r, r_full)
    assert compiled.residual_only(chain, compile)[1] == (compile and kernel_cache.compiler() is not None)
