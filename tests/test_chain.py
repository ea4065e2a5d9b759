"""The local-POE chain against plain matrix products and the paper's closed-form Jacobian against AD."""

import casadi as cs
import numpy as np
import pytest
import scipy.linalg

from poecal import datasets
from poecal.estimation import residual
from poecal.geometry import lie
from poecal.geometry.chain import Chain

RNG = np.random.default_rng(2024)


def expm(xi):
    return scipy.linalg.expm(np.asarray(lie.hat(xi)))


def fk_reference(chain, q, p):
    """g(q) = prod e^[xi_i] e^[s_i]q_i ... e^[xi_tcp] with scipy.linalg.expm, factor by factor."""
    T = np.eye(4)
    P = np.asarray(p).reshape(-1, 6)
    for i in range(chain.n_joints + 1):
        for b, s in chain.links[i]:
            T = T @ expm(s * P[b])
        if i < chain.n_joints:
            T = T @ expm(chain.screws[i] * q[i])
    return T


@pytest.fixture(scope="module")
def left():
    return datasets.paper_left_chain()


@pytest.fixture(scope="module")
def actual():
    return datasets.paper_left_params(actual=True)


def test_table1_chain_layout(left, actual):
    assert left.n_joints == 6 and left.n_params == 42
    assert left.param_names[:3] == ("L_Sole_joint.wx", "L_Sole_joint.wy", "L_Sole_joint.wz")
    assert left.joint_names[0] == "L_AnkleRoll" and left.param_names[18:21] == (
        "L_KneePitch.wx", "L_KneePitch.wy", "L_KneePitch.wz")
    assert left.param_names[-1] == "tcp.vz"
    np.testing.assert_array_equal(left.unpack(left.nominal)["L_Sole_joint"], [0, 0, 0, 0, 0, 0.075])
    np.testing.assert_array_equal(left.unpack(actual)["tcp"], [0.0052, -0.0195, 0.5336, 0.0378, -0.1130, 0.7078])
    # pack/unpack round trip and the mapping form
    np.testing.assert_array_equal(left.pack(left.unpack(actual)), actual)
    p = left.pack({"L_KneePitch": np.ones(6)})
    assert p[18:24].tolist() == [1.0] * 6
    assert p[:18].tolist() == left.nominal[:18].tolist() and p[24:].tolist() == left.nominal[24:].tolist()
    with pytest.raises(KeyError, match="unknown parameter block 'L_Knee'"):
        left.pack({"L_Knee": np.ones(6)})


@pytest.mark.parametrize("which", ["nominal", "actual"])
def test_fk_matches_product_of_scipy_expm(left, actual, which):
    p = left.nominal if which == "nominal" else actual
    qs = np.vstack([np.zeros(6), RNG.uniform(-1.5, 1.5, (20, 6))])
    Ts = left.fk(qs, p)
    for q, T in zip(qs, Ts):
        np.testing.assert_allclose(T, fk_reference(left, q, p), atol=1e-14)
    np.testing.assert_allclose(left.fk(qs[3], p), Ts[3], atol=0)


def test_nominal_zero_pose_is_sum_of_translations(left):
    # all nominal rotations but the camera yaw are zero: g(0) = translation sum, then the camera twist
    T = left.fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.075] + np.array([-0.06, 0, 0.368]) + [-0.152, 0, 0.339]
                               + lie.exp([0, 0, 0.524, 0.021, -0.116, 0.698])[:3, 3], atol=1e-15)


def test_relative_pose_is_independent_of_the_first_link(left, actual):
    qa, qb = RNG.uniform(-1, 1, (10, 6)), RNG.uniform(-1, 1, (10, 6))
    dg = left.relative_pose(qa, qb, actual)
    for a, b, d in zip(qa, qb, dg):
        np.testing.assert_allclose(d, np.linalg.inv(fk_reference(left, a, actual)) @ fk_reference(left, b, actual),
                                   atol=1e-13)
    p2 = actual.copy()
    p2[:6] += RNG.normal(size=6) * 0.1  # the first link: relative poses cannot see it (paper, after eq. 11)
    np.testing.assert_allclose(left.relative_pose(qa, qb, p2), dg, atol=1e-13)


def test_chain_rejects_malformed_input():
    with pytest.raises(ValueError, match="not a unit screw"):
        Chain.local_poe(["j"], [[0, 0, 2, 0, 0, 0]], np.zeros((1, 6)), np.zeros(6))
    with pytest.raises(ValueError, match="must have 1 entries"):
        Chain.local_poe(["j"], [[0, 0, 1, 0, 0, 0]], np.zeros((1, 6)), np.zeros(6)).fk([0.0, 1.0])


def test_prismatic_joint():
    c = Chain.local_poe(["slide", "turn"], [[0, 0, 0, 1, 0, 0], [0, 0, 1, 0, 0, 0]], np.zeros((2, 6)),
                        [0, 0, 0, 0, 1.0, 0])
    assert c.is_prismatic().tolist() == [True, False]
    np.testing.assert_allclose(c.fk([0.3, np.pi / 2])[:3, 3], [0.3 - 1.0, 0, 0], atol=1e-15)


# ------------------------------------------------------------------------------------------------------------
# the paper's closed-form Jacobian


def _pairs(chain, p, n=8, step=0.05, seed=0):
    rng = np.random.default_rng(seed)
    qa = rng.uniform(-0.8, 0.8, (n, 6))
    qb = qa + rng.uniform(-step, step, (n, 6))
    return qa, qb


@pytest.mark.parametrize("at", ["nominal", "actual"])
def test_closed_form_jacobian_equals_ad(left, actual, at):
    """Eq. 16-20 (with the corrected B and prefix indices) equals CasADi AD to 1e-9 at Table I."""
    p = left.nominal if at == "nominal" else actual
    qa, qb = _pairs(left, p)
    dg_meas = left.relative_pose(qa, qb, actual)  # what the camera of the actual robot measures
    r, J_ad = residual.relative_residuals(left, qa, qb, dg_meas, p)
    J_dg, J_r = residual.evaluate(residual.paper_function(left), qa, qb, dg_meas, p)
    assert np.all(np.isfinite(J_ad)) and np.all(np.isfinite(J_r))
    np.testing.assert_allclose(J_r, J_ad, atol=1e-9)
    if at == "actual":
        np.testing.assert_allclose(r, 0, atol=1e-14)
        np.testing.assert_allclose(J_dg, -J_ad, atol=1e-9)  # J_r^-1(0) = I
    # J_dg against AD of the predicted increment's right-trivialised derivative log(dg(p + d) dg(p)^-1)
    qs, ps, ds = cs.SX.sym("qa", 6), cs.SX.sym("p", 42), cs.SX.sym("d", 42)
    qt = cs.SX.sym("qb", 6)
    e = lie.log(left.relative_pose_sym(qs, qt, ps + ds) @ lie.inverse(left.relative_pose_sym(qs, qt, ps)))
    f = cs.Function("f", [qs, qt, ps, ds], [cs.jacobian(e, ds)])
    for k in range(3):
        np.testing.assert_allclose(np.asarray(f(qa[k], qb[k], p, np.zeros(42))), J_dg[k], atol=1e-9)


def test_closed_form_against_finite_differences(left, actual):
    qa, qb = _pairs(left, actual, n=2)
    dg_meas = left.relative_pose(qa, qb, actual)
    _, J_r = residual.evaluate(residual.paper_function(left), qa, qb, dg_meas, left.nominal)
    h = 1e-6
    fd = np.zeros((6, 42))
    for k in range(42):
        e = np.zeros(42)
        e[k] = h
        rp = residual.relative_residuals(left, qa[:1], qb[:1], dg_meas[:1], left.nominal + e, jacobian=False)
        rm = residual.relative_residuals(left, qa[:1], qb[:1], dg_meas[:1], left.nominal - e, jacobian=False)
        fd[:, k] = (rp - rm)[0] / (2 * h)
    np.testing.assert_allclose(J_r[0], fd, atol=1e-8)


def test_no_nan_in_reverse_mode_at_nominal(left):
    """The nominal has omega = 0 on six of seven links: exactly where a naive build gives NaN."""
    qa, qb = _pairs(left, left.nominal)
    dg = left.relative_pose(qa, qb)
    _, J = residual.relative_residuals(left, qa, qb, dg, left.nominal)
    assert np.isfinite(J).all()
    # the first link is invisible to relative poses: its six columns are zero
    np.testing.assert_allclose(J[:, :, :6], 0, atol=1e-12)


def test_printed_prefix_index_would_be_wrong(left, actual):
    """Eq. 19-20 as printed (T_i, T'_{i+1}: prefixes that end after link i) disagree with AD."""
    qa, qb = _pairs(left, actual, n=1)
    qs, qt, ps = cs.SX.sym("qa", 6), cs.SX.sym("qb", 6), cs.SX.sym("p", 42)
    g_a_inv = lie.inverse(left.fk_sym(qs, ps))
    n = left.n_joints

    def T(q, k):  # paper eq. 13: T_k = prod_{i<=k} e^[xi_i] e^[s_i]q_i
        out = cs.SX.eye(4)
        for i in range(k):
            out = out @ left.link_sym(i, ps) @ left.joint_sym(i, q[i])
        return out

    J = cs.SX.zeros(6, 42)
    for i in range(n + 1):
        xi = ps[6 * i: 6 * i + 6]
        k = min(i + 1, n)
        X = lie.adjoint(g_a_inv @ T(qt, k))
        Y = lie.adjoint(g_a_inv @ T(qs, k) @ (lie.exp(ps[6 * k + 6: 6 * k + 12]) if k < n else cs.SX.eye(4)))
        J[:, 6 * i: 6 * i + 6] = X @ residual.paper_A(xi) + Y @ residual.paper_B(xi)
    printed = np.asarray(cs.Function("j", [qs, qt, ps], [J])(qa[0], qb[0], actual))
    J_dg, _ = residual.evaluate(residual.paper_function(left), qa, qb, left.relative_pose(qa, qb, actual), actual)
    assert np.abs(printed - J_dg[0]).max() > 1e-2


def test_absolute_residual_for_fixed_base_arms(left, actual):
    """Eq. 10: log(g_a g_n(q)^-1) vanishes at the true parameters; its AD Jacobian matches finite differences."""
    rng = np.random.default_rng(8)
    q = rng.uniform(-1, 1, (6, 6))
    g_meas = left.fk(q, actual)
    r, J = residual.absolute_residuals(left, q, g_meas, actual)
    np.testing.assert_allclose(r, 0, atol=1e-14)
    r, J = residual.absolute_residuals(left, q, g_meas, left.nominal)
    assert np.abs(r).max() > 1e-3
    h = 1e-6
    for k in (3, 17, 40):
        e = np.zeros(42)
        e[k] = h
        fd = (residual.absolute_residuals(left, q, g_meas, left.nominal + e)[0]
              - residual.absolute_residuals(left, q, g_meas, left.nominal - e)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-8)
    # unlike relative poses, absolute poses see the first link
    assert np.abs(J[:, :, :6]).max() > 0.1


def test_anchored_residual_is_the_body_frame_pose_noise(left, actual):
    """log((A g(q))^-1 T) is exactly the body-frame noise e of a measured pose T = A g(q) e^[e]; its anchor
    and parameter Jacobians match finite differences."""
    rng = np.random.default_rng(9)
    q = rng.uniform(-1, 1, (5, 6))
    A = np.asarray(lie.exp(rng.normal(0, 0.5, (5, 6)))).reshape(-1, 4, 4)
    e = rng.normal(0, 1e-2, (5, 6))
    T = A @ left.fk(q, actual) @ np.asarray(lie.exp(e)).reshape(-1, 4, 4)
    r, J_A, J_p = residual.anchored_residuals(left, q, T, A, actual)
    np.testing.assert_allclose(r, e, atol=1e-14)
    h = 1e-6
    for k in (0, 4):
        d = np.zeros(6)
        d[k] = h
        plus = A @ np.asarray(lie.exp(d)).reshape(4, 4)
        minus = A @ np.asarray(lie.exp(-d)).reshape(4, 4)
        fd = (residual.anchored_residuals(left, q, T, plus, actual, jacobian=False)[0]
              - residual.anchored_residuals(left, q, T, minus, actual, jacobian=False)[0]) / (2 * h)
        np.testing.assert_allclose(J_A[:, :, k], fd, atol=1e-8)
    for k in (3, 17, 40):
        d = np.zeros(42)
        d[k] = h
        fd = (residual.anchored_residuals(left, q, T, A, actual + d, jacobian=False)[0]
              - residual.anchored_residuals(left, q, T, A, actual - d, jacobian=False)[0]) / (2 * h)
        np.testing.assert_allclose(J_p[:, :, k], fd, atol=1e-8)
