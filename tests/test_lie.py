"""SE(3)/SO(3) math against independent references: scipy, finite differences, algebraic identities."""

import casadi as cs
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from poecal.estimation import residual
from poecal.geometry import lie

RNG = np.random.default_rng(12345)
SWITCH = np.sqrt(lie.SMALL)


def twist_with_angle(theta, rng=RNG, v_scale=0.5):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return np.r_[theta * axis, v_scale * rng.normal(size=3)]


# Angles that stress every branch: zero, tiny, both sides of the series switch, ordinary, near and at pi.
ANGLES = [0.0, 1e-8, SWITCH - 1e-9, SWITCH + 1e-9, 0.5, 1.3, np.pi - 1e-6]
ANGLE_IDS = ["zero", "1e-8", "switch-", "switch+", "0.5", "1.3", "pi-1e-6"]


def expm_ref(xi):
    return scipy.linalg.expm(np.asarray(lie.hat(xi)))


# ------------------------------------------------------------------------------------------------------------
# values


def test_hat_vee_and_cross_product():
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(lie.hat3(a) @ b, np.cross(a, b), atol=1e-15)
    xi = RNG.normal(size=6)
    np.testing.assert_array_equal(lie.vee(lie.hat(xi)), xi)
    np.testing.assert_array_equal(lie.vee3(lie.hat3(a)), a)


@pytest.mark.parametrize("theta", ANGLES, ids=ANGLE_IDS)
def test_exp_matches_scipy_expm(theta):
    for _ in range(5):
        xi = twist_with_angle(theta)
        np.testing.assert_allclose(lie.exp(xi), expm_ref(xi), atol=2e-15 * max(1, theta), rtol=0)


@pytest.mark.parametrize("theta", ANGLES, ids=ANGLE_IDS)
def test_so3_exp_log_match_scipy_rotation(theta):
    for _ in range(5):
        w = twist_with_angle(theta)[:3]
        R = Rotation.from_rotvec(w).as_matrix()
        np.testing.assert_allclose(lie.exp_so3(w), R, atol=1e-15)
        np.testing.assert_allclose(lie.log_so3(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-12)
        np.testing.assert_allclose(lie.log_so3(R), w, atol=3e-14 if theta < 3 else 1e-9)


def test_log_near_pi_is_machine_precise():
    # an acos(trace)-based log loses ~1e-10 here; Shepperd keeps ~1e-15
    for _ in range(20):
        xi = twist_with_angle(np.pi - 1e-6)
        np.testing.assert_allclose(lie.log(lie.exp(xi)), xi, atol=1e-13)


def test_log_exactly_pi_axis_choice():
    # An exact half turn R = 2 a a^T - I has no skew part: w = 0 and the documented axis sign applies
    # (the component Shepperd divides by, the largest, comes out positive).
    for a in (np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], np.array([1.0, -2.0, 0.5]) / np.sqrt(5.25)):
        R = 2 * np.outer(a, a) - np.eye(3)
        w = lie.log_so3(R)
        np.testing.assert_allclose(np.linalg.norm(w), np.pi, atol=1e-14)
        expected = np.pi * a * np.sign(a[np.argmax(np.abs(a))])
        np.testing.assert_allclose(w, expected, atol=1e-14)
        np.testing.assert_allclose(lie.exp_so3(w), R, atol=1e-15)
    # A numerically computed half turn (tiny skew part of either sign) still round-trips.
    for sign in (1.0, -1.0):
        axis = sign * np.array([1.0, -2.0, 0.5]) / np.sqrt(5.25)
        T = lie.exp(np.r_[np.pi * axis, 0.3, 0.1, -0.2])
        xi = lie.log(T)
        assert np.all(np.isfinite(xi))
        np.testing.assert_allclose(lie.exp(xi), T, atol=1e-14)
        np.testing.assert_allclose(np.abs(xi[:3] @ axis), np.pi, atol=1e-14)


def test_quaternion_matches_scipy():
    for _ in range(20):
        R = Rotation.random(random_state=int(RNG.integers(1 << 30)))
        x, y, z, w = R.as_quat()
        q = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        np.testing.assert_allclose(lie.quat_from_matrix(R.as_matrix()), q, atol=1e-15)


def test_se3_log_matches_scipy_logm():
    for _ in range(10):
        xi = twist_with_angle(RNG.uniform(0.1, 2.5))
        T = lie.exp(xi)
        np.testing.assert_allclose(lie.hat(lie.log(T)), np.real(scipy.linalg.logm(T)), atol=1e-11)


def test_inverse_and_adjoint_identity():
    for _ in range(10):
        T = lie.exp(RNG.normal(size=6))
        np.testing.assert_allclose(lie.inverse(T) @ T, np.eye(4), atol=1e-14)
        xi = RNG.normal(size=6)
        np.testing.assert_allclose(T @ lie.exp(xi) @ lie.inverse(T), lie.exp(lie.adjoint(T) @ xi), atol=1e-12)
        np.testing.assert_allclose(lie.hat(lie.adjoint(T) @ xi), T @ lie.hat(xi) @ lie.inverse(T), atol=1e-13)


def test_small_adjoint_is_the_lie_bracket():
    a, b = RNG.normal(size=6), RNG.normal(size=6)
    A, B = lie.hat(a), lie.hat(b)
    np.testing.assert_allclose(lie.hat(lie.ad(a) @ b), A @ B - B @ A, atol=1e-14)


def test_batched_evaluation_equals_single_calls():
    xis = RNG.normal(size=(7, 6))
    Ts = lie.exp(xis)
    assert Ts.shape == (7, 4, 4)
    for xi, T in zip(xis, Ts):
        np.testing.assert_array_equal(T, lie.exp(xi))
    np.testing.assert_allclose(lie.log(Ts), xis * 0 + np.array([lie.log(T) for T in Ts]), atol=0)
    with pytest.raises(ValueError, match="expected shape"):
        lie.exp(np.zeros(5))


# ------------------------------------------------------------------------------------------------------------
# round trips (hypothesis)

finite = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def twists(draw):
    axis = np.array([draw(finite) for _ in range(3)])
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis)
    kind = draw(st.sampled_from(["tiny", "small", "any", "near_pi"]))
    theta = {
        "tiny": draw(st.floats(0, 1e-6)),
        "small": draw(st.floats(0, 0.3)),
        "any": draw(st.floats(0, np.pi - 1e-3)),
        "near_pi": np.pi - draw(st.floats(1e-9, 1e-3)),
    }[kind]
    v = np.array([draw(st.floats(-2, 2)) for _ in range(3)])
    return np.r_[theta * axis, v]


@settings(max_examples=300, deadline=None)
@given(twists())
def test_log_of_exp_is_identity(xi):
    np.testing.assert_allclose(lie.log(lie.exp(xi)), xi, atol=1e-9, rtol=0)


@settings(max_examples=200, deadline=None)
@given(twists())
def test_exp_of_log_is_identity(xi):
    T = expm_ref(xi)
    np.testing.assert_allclose(lie.exp(lie.log(T)), T, atol=1e-13)


# ------------------------------------------------------------------------------------------------------------
# Jacobians of exp against finite differences and the paper's form


def vee_of(M):
    return np.asarray(lie.vee(M))


@pytest.mark.parametrize("theta", ANGLES, ids=ANGLE_IDS)
def test_left_and_right_jacobians_against_finite_differences(theta):
    xi = twist_with_angle(theta)
    h = 1e-6
    Jl_fd, Jr_fd = np.zeros((6, 6)), np.zeros((6, 6))
    E_inv = lie.inverse(lie.exp(xi))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        dE = (lie.exp(xi + e) - lie.exp(xi - e)) / (2 * h)
        Jl_fd[:, k] = vee_of(dE @ E_inv)
        Jr_fd[:, k] = vee_of(E_inv @ dE)
    np.testing.assert_allclose(lie.jac_left(xi), Jl_fd, atol=2e-9)
    np.testing.assert_allclose(lie.jac_right(xi), Jr_fd, atol=2e-9)
    np.testing.assert_allclose(lie.jac_left_inv(xi) @ lie.jac_left(xi), np.eye(6), atol=1e-9)
    np.testing.assert_allclose(lie.jac_right_inv(xi) @ lie.jac_right(xi), np.eye(6), atol=1e-9)
    np.testing.assert_allclose(lie.jac_left_so3(xi[:3]), lie.jac_left(xi)[:3, :3], atol=0)
    np.testing.assert_allclose(lie.jac_left_so3_inv(xi[:3]) @ lie.jac_left_so3(xi[:3]), np.eye(3), atol=1e-9)


@pytest.mark.parametrize("theta", ANGLES, ids=ANGLE_IDS)
def test_paper_A_B_are_the_left_jacobian_family(theta):
    x = cs.SX.sym("x", 6)
    f = cs.Function("ab", [x], [residual.paper_A(x), residual.paper_B(x)])
    xi = twist_with_angle(theta)
    A, B = (np.asarray(m) for m in f(xi))
    np.testing.assert_allclose(A, lie.jac_left(xi), atol=1e-12)
    np.testing.assert_allclose(B, -lie.jac_right(xi), atol=1e-12)


def test_paper_B_as_printed_is_wrong():
    """Eq. 18 prints +I_6; finite differences of e^-[xi] e^[xi] say -I_6."""
    xi = twist_with_angle(0.7)
    h = 1e-6
    fd = np.zeros((6, 6))
    E = lie.exp(xi)
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        fd[:, k] = vee_of((lie.exp(-(xi + e)) - lie.exp(-(xi - e))) / (2 * h) @ E)
    x = cs.SX.sym("x", 6)
    B = np.asarray(cs.Function("b", [x], [residual.paper_B(x)])(xi))
    np.testing.assert_allclose(B, fd, atol=1e-8)
    assert np.abs(B + 2 * np.eye(6) - fd).max() > 1.0  # the printed +I would be off by 2 I


def test_coefficient_series_match_exact_forms_at_the_switch():
    t2 = cs.SX.sym("t2")
    fns = [lie.sinc, lie.cosc, lie.sinc3, lie.jinv_coefficient, lie.q2_coefficient, lie.q3_coefficient]
    f = cs.Function("c", [t2], [cs.vertcat(*[g(t2) for g in fns])])
    df = cs.Function("dc", [t2], [cs.jacobian(cs.vertcat(*[g(t2) for g in fns]), t2)])
    lo, hi = lie.SMALL * (1 - 1e-12), lie.SMALL * (1 + 1e-12)
    # (2t - 3 sin t + t cos t) / (2 t^5) cancels ~eps / t^4 = 4e-14 at the switch; it multiplies t^4-sized terms
    np.testing.assert_allclose(np.asarray(f(lo)), np.asarray(f(hi)), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(np.asarray(df(lo)), np.asarray(df(hi)), rtol=1e-8)
    # and the exact forms, evaluated in extended precision by hand at theta = 0.2
    t = 0.2
    ref = [
        np.sin(t) / t,
        (1 - np.cos(t)) / t**2,
        (t - np.sin(t)) / t**3,
        1 / t**2 - np.sin(t) / (2 * t * (1 - np.cos(t))),
        (t**2 + 2 * np.cos(t) - 2) / (2 * t**4),
        (2 * t - 3 * np.sin(t) + t * np.cos(t)) / (2 * t**5),
    ]
    np.testing.assert_allclose(np.asarray(f(t * t)).ravel(), ref, rtol=1e-11)


# ------------------------------------------------------------------------------------------------------------
# derivatives of every operation: CasADi forward and reverse mode vs central finite differences

OPS = {
    # name: (function of a twist, returns an SX expression)
    "exp": lambda x: lie.exp(x),
    "exp_so3": lambda x: lie.exp_so3(x[:3]),
    "log_of_exp": lambda x: lie.log(lie.exp(x)),
    "log_so3_of_exp": lambda x: lie.log_so3(lie.exp_so3(x[:3])),
    "log_of_product": lambda x: lie.log(lie.exp(x) @ lie.exp(cs.DM([0.1, -0.2, 0.05, 0.3, 0.0, -0.1]))),
    "jac_left": lambda x: lie.jac_left(x),
    "jac_left_inv": lambda x: lie.jac_left_inv(x),
    "jac_right": lambda x: lie.jac_right(x),
    "jac_right_inv": lambda x: lie.jac_right_inv(x),
    "jac_left_so3": lambda x: lie.jac_left_so3(x[:3]),
    "jac_left_so3_inv": lambda x: lie.jac_left_so3_inv(x[:3]),
    "adjoint_of_exp": lambda x: lie.adjoint(lie.exp(x)),
    "inverse_of_exp": lambda x: lie.inverse(lie.exp(x)),
    "ad": lambda x: lie.ad(x),
    "paper_A": lambda x: residual.paper_A(x),
    "paper_B": lambda x: residual.paper_B(x),
}


def _functions(op):
    x = cs.SX.sym("x", 6)
    y = cs.vec(OPS[op](x))
    value = cs.Function("f", [x], [y])
    fwd = cs.Function("fwd", [x], [cs.jtimes(y, x, cs.SX.eye(6), False)])
    rev = cs.Function("rev", [x], [cs.jtimes(y, x, cs.SX.eye(y.shape[0]), True).T])
    return value, fwd, rev


@pytest.mark.parametrize("op", sorted(OPS))
@pytest.mark.parametrize("theta", ANGLES, ids=ANGLE_IDS)
def test_derivatives_forward_and_reverse_against_finite_differences(op, theta):
    value, fwd, rev = _functions(op)
    xi = twist_with_angle(theta, rng=np.random.default_rng(7))
    Jf, Jr = np.asarray(fwd(xi)), np.asarray(rev(xi))
    assert np.all(np.isfinite(Jf)) and np.all(np.isfinite(Jr))
    np.testing.assert_allclose(Jf, Jr, atol=1e-12)
    h = 1e-6
    fd = np.column_stack(
        [(np.asarray(value(xi + h * e)) - np.asarray(value(xi - h * e))).ravel() / (2 * h) for e in np.eye(6)]
    )
    # theta within 1e-6 of pi: a step of 1e-6 would cross pi, where log wraps; shrink it
    if theta > 3:
        h = 1e-8
        fd = np.column_stack(
            [(np.asarray(value(xi + h * e)) - np.asarray(value(xi - h * e))).ravel() / (2 * h) for e in np.eye(6)]
        )
        np.testing.assert_allclose(Jf, fd, atol=5e-6)
    else:
        np.testing.assert_allclose(Jf, fd, atol=3e-8)


def test_log_derivative_is_exact_identity_on_exp_at_zero_and_pi_minus():
    # d log(exp(xi)) / d xi == I exactly where the map is smooth, including xi = 0
    value, fwd, rev = _functions("log_of_exp")
    for theta in (0.0, 1e-8, 1.3, np.pi - 1e-6):
        xi = twist_with_angle(theta)
        np.testing.assert_allclose(np.asarray(rev(xi)), np.eye(6), atol=1e-9)


def test_derivatives_at_exactly_pi_are_finite():
    for op in ("log_of_exp", "log_so3_of_exp", "jac_left_inv", "jac_right_inv"):
        value, fwd, rev = _functions(op)
        xi = np.r_[0, np.pi, 0, 0.1, 0.2, 0.3]
        assert np.all(np.isfinite(np.asarray(value(xi))))
        assert np.all(np.isfinite(np.asarray(fwd(xi)))) and np.all(np.isfinite(np.asarray(rev(xi))))


def test_right_perturbation_of_log_is_inverse_right_jacobian():
    """d/d delta log(T exp(delta)) at 0 = J_r^-1(log T): the identity a residual Jacobian relies on."""
    for theta in (0.0, 0.4, 2.0):
        xi = twist_with_angle(theta)
        T = lie.exp(xi)
        h = 1e-6
        fd = np.column_stack(
            [(lie.log(T @ lie.exp(h * e)) - lie.log(T @ lie.exp(-h * e))) / (2 * h) for e in np.eye(6)]
        )
        np.testing.assert_allclose(lie.jac_right_inv(xi), fd, atol=1e-8)


@pytest.mark.parametrize("n", [0, 1, 7, 512, 513, 1300])
def test_numeric_batches_are_the_symbolic_functions_numbers(n):
    """The group operations on numbers are evaluated straight into numpy memory, in blocks of
    :data:`poecal.geometry.batch.MAP_BLOCK`: each item of a batch of any size (empty, one, a block and one more,
    several with a padded last block) is the symbolic function's value at that item (CasADi's own DM
    evaluation), bit for bit, and an unbatched argument gives that item's shape."""
    rng = np.random.default_rng(n)
    xi = rng.normal(0.0, 1.0, (n, 6))
    xi[: n // 3] *= 1e-5  # some near zero: the series branch
    T = np.asarray(lie.exp(xi)).reshape(n, 4, 4)
    for op, args in ((lie.exp, xi), (lie.log, T), (lie.adjoint, T), (lie.jac_right, xi), (lie.hat, xi)):
        got = np.asarray(op(args))
        assert got.shape[0] == n
        sym = cs.Function("f", [x := cs.SX.sym("x", *((6, 1) if args.ndim == 2 else (4, 4)))], [op(x)])
        for k in range(0, n, max(1, n // 9)):
            ref = np.asarray(sym(args[k].reshape(sym.size_in(0)) if args.ndim == 2 else args[k]))
            ref = ref[:, 0] if ref.shape[1] == 1 else ref
            np.testing.assert_array_equal(got[k], ref)
            np.testing.assert_array_equal(np.asarray(op(args[k])), ref)
    with pytest.raises(ValueError, match="expected shape"):
        lie.exp(np.zeros((3, 5)))
