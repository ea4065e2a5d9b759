"""Calibration against the simulator's truth: exact recovery, noise, outliers, bounds, priors, solvers,
anchored frames (variable projection)."""

from dataclasses import replace

import numpy as np
import pytest
from helpers import PAPER_SIGMA, held_out_errors, observations

from poecal.estimation import evaluate, residual, solve
from poecal import simulate as S
from poecal.errors import InputError, SolveError
from poecal.estimation.problem import Problem


@pytest.fixture(scope="module")
def robot(dyros):
    return dyros


def random_config_errors(robot, params, actual, n=400):
    return evaluate.random_configuration_errors(robot, params, actual, n=n, seed=10)


@pytest.fixture(scope="module")
def paper_fit(robot):
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("paper"), seed=1)
    obs = observations(sim)
    return sim, obs, solve.fit(robot.model, obs, solve.Settings(**PAPER_SIGMA))


# ------------------------------------------------------------------------------------------------------------


TRUNCATE = dict(max_std=3e-3)  # the former default: directions with std above 3 mm stay at nominal


@pytest.mark.parametrize("estimator", [{}, TRUNCATE], ids=["evidence", "truncate"])
def test_noise_free_walk_is_recovered_exactly(robot, estimator):
    """Camera frames on encoder samples (210 Hz = 7 x 30 Hz) make the logged data exact; the fit then
    reproduces every within-phase relative pose of an independent walk to 1e-6 mm."""
    sim = S.simulate(robot, S.Gait(joint_rate_hz=210.0), S.Noise(), seed=1)
    res = solve.fit(robot.model, observations(sim), solve.Settings(**estimator))
    err = held_out_errors(robot, res.params)
    nominal = held_out_errors(robot, robot.model.nominal)
    print(f"noise-free ({res.extra['estimator']}): held-out max error {err.max():.3g} mm (nominal {nominal.max():.3g} mm)")
    assert err.max() <= 1e-6
    ident = res.identifiability
    # structural analysis: 2 x 18 per leg plus 6 for the camera mount shared with both hips
    assert ident.structural_rank == 48 and ident.rank == 48  # noise-free: the data determine every visible one
    structural = [d for d in ident.null_directions if d["kind"] == "structural"]
    assert len(structural) == 42
    pivots = {d["pivot"] for d in structural}
    assert {f"{s}_Sole_joint.{c}" for s in "LR" for c in ("wx", "wy", "wz", "vx", "vy", "vz")} <= pivots
    # the first link never moves (its columns are exactly zero), and it is reported as not identifiable
    p, nom = res.params.reshape(-1, 6), robot.model.nominal.reshape(-1, 6)
    for b in ("L_Sole_joint", "R_Sole_joint"):
        i = robot.model.blocks.index(b)
        np.testing.assert_array_equal(p[i], nom[i])
    names = robot.model.param_names
    assert not res.identifiability.identifiable[names.index("L_Sole_joint.vz")]
    assert res.status == "converged"


def test_paper_noise_beats_nominal_on_held_out_and_random_configurations(robot, paper_fit):
    sim, obs, res = paper_fit
    held, held_nom = held_out_errors(robot, res.params), held_out_errors(robot, robot.model.nominal)
    print(f"paper noise: held-out mean {held.mean():.3f} mm vs nominal {held_nom.mean():.3f} mm")
    assert held.mean() <= 0.5 * held_nom.mean()
    rnd = random_config_errors(robot, res.params, sim.actual)
    rnd_nom = random_config_errors(robot, robot.model.nominal, sim.actual)
    print(f"random configurations: mean {rnd.mean():.2f} mm vs nominal {rnd_nom.mean():.2f} mm")
    assert rnd.mean() <= rnd_nom.mean() and np.percentile(rnd, 90) <= np.percentile(rnd_nom, 90)
    # the posterior: a std for every parameter, the prior's own where the data see nothing (the soles), far
    # below it where the data determine the parameter; the noise scale is about 1
    tau = res.extra["prior_std"]["metre_equivalent"]
    prior_std = np.where([n.rsplit(".", 1)[1][0] == "w" for n in robot.model.param_names], 2 * tau, tau)
    assert np.isfinite(res.std).all() and np.all(res.std <= prior_std * (1 + 1e-9))
    sole = [k for k, n in enumerate(robot.model.param_names) if n.startswith("L_Sole_joint.")]
    np.testing.assert_allclose(res.std[sole], prior_std[sole], rtol=1e-12)
    assert np.all(res.std[res.identifiability.identifiable] < 0.5 * prior_std[res.identifiability.identifiable])
    assert 0.8 < res.sigma_scale < 1.25 and 1e-3 < tau < 1e-2 and res.status == "converged"
    # the history decreases
    assert res.history["cost"][-1] < res.history["cost"][0]


def test_robust_losses_resist_outliers(robot, paper_fit):
    _, _, clean = paper_fit
    clean_err = held_out_errors(robot, clean.params).mean()
    sim = S.simulate(robot, S.Gait(), replace(S.Noise.preset("paper"), outlier_fraction=0.02), seed=1)
    obs = observations(sim)
    errs = {loss: held_out_errors(robot, solve.fit(robot.model, obs, solve.Settings(loss=loss, **PAPER_SIGMA))
                                  .params).mean() for loss in ("huber", "cauchy")}
    print(f"2 % outliers: held-out mean error {errs} (clean {clean_err:.3f} mm)")
    assert errs["huber"] <= 1.5 * clean_err and errs["cauchy"] <= 1.5 * clean_err
    # least squares: the outliers inflate the noise until the data determine nothing, and it says why
    with pytest.raises(SolveError, match=r"heavy-tailed .* outliers\? use loss='huber'"):
        solve.fit(robot.model, obs, solve.Settings(**PAPER_SIGMA))
    truncated = solve.fit(robot.model, obs, solve.Settings(**TRUNCATE, **PAPER_SIGMA))  # truncation fits them
    assert held_out_errors(robot, truncated.params).mean() > 1.5 * clean_err


def mahalanobis(res, other_params):
    """The distance of ``other_params`` from a fit's estimate in its posterior covariance."""
    d = other_params - res.params
    return float(np.sqrt(d @ np.linalg.pinv(res.covariance, rcond=1e-10, hermitian=True) @ d))


def test_solvers_agree_and_ipopt_respects_bounds(robot, paper_fit):
    _, obs, gn = paper_fit
    for solver in ("lm", "ipopt"):
        other = solve.fit(robot.model, obs, solve.Settings(solver=solver, **PAPER_SIGMA))
        assert other.status == "converged"
        assert mahalanobis(gn, other.params) < 0.05  # within 5 % of one posterior standard deviation
        np.testing.assert_allclose(other.cost_final, gn.cost_final, rtol=1e-4)
        np.testing.assert_allclose(held_out_errors(robot, other.params), held_out_errors(robot, gn.params), atol=1e-3)
    bounds = (1e-3, 2e-3)  # 1 mm, 2 mrad
    bounded = solve.fit(robot.model, obs, solve.Settings(solver="ipopt", bounds=bounds, **PAPER_SIGMA))
    lb, ub = bounded.bounds
    assert np.all(bounded.params >= lb - 1e-9) and np.all(bounded.params <= ub + 1e-9)
    dev = np.abs(gn.params - robot.model.nominal)
    half = np.where([n.rsplit(".", 1)[1][0] == "w" for n in robot.model.param_names], bounds[1], bounds[0])
    assert np.any(dev > half)  # the unbounded fit would leave the box: the bounds are active
    assert np.any(np.isclose(np.abs(bounded.params - robot.model.nominal), half, atol=1e-7))
    # truncation keeps working with every solver too
    t_gn = solve.fit(robot.model, obs, solve.Settings(**TRUNCATE, **PAPER_SIGMA))
    t_ip = solve.fit(robot.model, obs, solve.Settings(solver="ipopt", **TRUNCATE, **PAPER_SIGMA))
    assert t_gn.extra["estimator"] == "truncate" and mahalanobis(t_gn, t_ip.params) < 0.05


def test_a_fixed_prior_and_gn_matches_ipopt(robot, paper_fit):
    """A prior tighter than the data-chosen one keeps the fit nearer nominal; GN and IPOPT reach one MAP."""
    _, obs, chosen = paper_fit
    prior = (1e-3, 2e-3)
    a = solve.fit(robot.model, obs, solve.Settings(prior=prior, **PAPER_SIGMA))
    b = solve.fit(robot.model, obs, solve.Settings(solver="ipopt", prior=prior, **PAPER_SIGMA))
    assert a.extra["estimator"] == "prior" and a.extra["prior_std"] == {"translation": 1e-3, "rotation": 2e-3}
    assert np.linalg.norm(a.params - robot.model.nominal) < np.linalg.norm(chosen.params - robot.model.nominal)
    assert mahalanobis(a, b.params) < 0.05
    np.testing.assert_allclose(a.cost_final, b.cost_final, rtol=1e-4)


def test_span_pairs_identify_more_under_pose_noise(robot):
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("keyframe"), seed=1)
    sig = dict(sigma_rot_rad=2e-4 * np.sqrt(2), sigma_trans_m=5e-4 * np.sqrt(2))  # a pair sees two poses' noise
    # consecutive frames 1/30 s apart: the joints barely move, per-pose noise swamps almost every direction
    cons = solve.fit(robot.model, observations(sim, "consecutive", "pose"), solve.Settings(**sig))
    span = solve.fit(robot.model, observations(sim, "span", "pose"), solve.Settings(**sig))
    e_c, e_s = held_out_errors(robot, cons.params).mean(), held_out_errors(robot, span.params).mean()
    e_n = held_out_errors(robot, robot.model.nominal).mean()
    print(f"keyframe noise: determined {cons.identifiability.rank} consecutive vs {span.identifiability.rank} span; "
          f"held-out {e_c:.3f} vs {e_s:.3f} mm (nominal {e_n:.3f} mm)")
    assert span.identifiability.rank > 2 * cons.identifiability.rank and e_s < 0.5 * e_c


def chi2_per_direction(res, actual):
    """The error of the calibrated parameters in the directions the data determine, in units of the reported
    covariance: about 1 when the reported std is right, larger when it is optimistic."""
    B = res.identifiability.basis * res.identifiability.scale[:, None]  # orthonormal in scaled units
    sc = res.identifiability.scale
    e = B.T @ ((res.params - actual) * sc)
    C = B.T @ (res.covariance * sc[:, None] * sc[None, :]) @ B
    return float(e @ np.linalg.solve(C, e)) / B.shape[1]


def test_anchored_pairs_are_the_exact_model_of_pose_noise(robot):
    """Per-pose noise: span pairs share frames, and their reported std is optimistic; anchored frames (one
    unknown sole pose per phase) carry independent noise, and their reported std is right."""
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("keyframe"), seed=1)
    pose_sig = dict(sigma_rot_rad=2e-4, sigma_trans_m=5e-4)
    pair_sig = {k: v * np.sqrt(2) for k, v in pose_sig.items()}
    span = solve.fit(robot.model, observations(sim, "span", "pose"), solve.Settings(**pair_sig))
    anch = solve.fit(robot.model, observations(sim, "anchored", "pose"), solve.Settings(**pose_sig))
    e_s, e_a = held_out_errors(robot, span.params).mean(), held_out_errors(robot, anch.params).mean()
    e_n = held_out_errors(robot, robot.model.nominal).mean()
    c_s, c_a = chi2_per_direction(span, sim.actual), chi2_per_direction(anch, sim.actual)
    print(f"keyframe noise: held-out span {e_s:.3f} / anchored {e_a:.3f} mm (nominal {e_n:.3f}); "
          f"chi2 per determined direction {c_s:.2f} / {c_a:.2f}; determined {span.identifiability.rank} / "
          f"{anch.identifiability.rank}; noise scale {anch.sigma_scale:.3f}")
    assert e_a < 0.5 * e_n and e_a < 1.2 * e_s
    assert 0.25 < c_a < 2.0 < c_s
    assert 0.8 < anch.sigma_scale < 1.25 and anch.status == "converged"
    # the training-pair errors in the history are the pairs' own (the anchor's self-pair left out)
    assert anch.history["mean_err_pos_mm"][-1] < anch.history["mean_err_pos_mm"][0]


def test_anchored_noise_free_walk_is_recovered_exactly(robot):
    sim = S.simulate(robot, S.Gait(joint_rate_hz=210.0), S.Noise(), seed=1)
    res = solve.fit(robot.model, observations(sim, "anchored", "pose"), solve.Settings())
    err = held_out_errors(robot, res.params)
    assert err.max() <= 1e-6 and res.identifiability.rank == 48 and res.status == "converged"


def test_variable_projection_is_the_schur_complement(robot):
    """At any parameter vector the anchors minimise the cost (their gradient vanishes), and the projected
    Jacobian's information equals the joint problem's information with the anchors eliminated, computed
    densely here from the joint Jacobian."""
    sim = S.simulate(robot, S.Gait(duration_s=4.0), S.Noise.preset("keyframe"), seed=3)
    obs = observations(sim, "anchored", "pose")
    prob = Problem.build(robot.model, obs, sigma_rot_rad=2e-4, sigma_trans_m=5e-4)
    ws = prob.workspace()
    p = robot.model.nominal + np.random.default_rng(0).normal(0, 1e-3, robot.model.n_params)
    lin = prob.linearise(p, ws)  # settles the anchors at p (written to the workspace)
    res = prob.residuals(p, ws)
    info = np.zeros((robot.model.n_params,) * 2)
    for name, (qa, qb, dg) in obs.pairs.items():
        n = qa.shape[0]
        index, sizes = prob.anchored[name].index, prob.anchored[name].sizes
        A = ws.anchors[name]
        rr, J_A, J_p = residual.anchored_residuals(robot.model.chains[name], qb, dg, A[index], p)
        w = prob.w
        G = sizes.size
        J_full = np.zeros((6 * n, robot.model.n_params + 6 * G))
        for k in range(n):
            J_full[6 * k: 6 * k + 6, : robot.model.n_params] = J_p[k] * w[:, None]
            J_full[6 * k: 6 * k + 6, robot.model.n_params + 6 * index[k]:][:, :6] = J_A[k] * w[:, None]
        rw = (rr * w).ravel()
        np.testing.assert_allclose(rr, res[name], atol=1e-15)
        grad_A = J_full[:, robot.model.n_params:].T @ rw
        assert np.abs(grad_A).max() <= 1e-8 * np.abs(J_full.T @ rw).max()
        Pn = robot.model.n_params
        H = J_full.T @ J_full
        info += H[:Pn, :Pn] - H[:Pn, Pn:] @ np.linalg.solve(H[Pn:, Pn:], H[Pn:, :Pn])  # the Schur complement
    # the square-root form carries exactly that information (both chains), in a few rows
    np.testing.assert_allclose(lin.A.T @ lin.A, info, atol=1e-8 * np.abs(info).max())
    assert lin.A.shape[0] <= 2 * 6 * 8 and lin.anchors == 6 * sum(a.sizes.size for a in prob.anchored.values())


def test_anchored_frames_with_outliers_and_a_lone_frame(robot):
    """Gross pose outliers (2 % of the frames off by ~2 cm) are down-weighted by a robust loss as with pairs;
    a phase of a single frame (which only fixes its own anchor) is harmless."""
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("keyframe"), seed=1)
    rng = np.random.default_rng(5)
    T = sim.T_world_camera.copy()
    bad = rng.choice(T.shape[0], T.shape[0] // 50, replace=False)
    T[bad, :3, 3] += rng.normal(0, 0.02, (bad.size, 3))
    sig = dict(sigma_rot_rad=2e-4, sigma_trans_m=5e-4)
    clean = observations(sim, "anchored", "pose")
    dirty = observations(replace(sim, T_world_camera=T), "anchored", "pose")
    e = {}
    for name, obs, loss in (("clean", clean, "l2"), ("l2", dirty, "l2"), ("huber", dirty, "huber")):
        res = solve.fit(robot.model, obs, solve.Settings(loss=loss, **sig))
        e[name] = held_out_errors(robot, res.params).mean()
    print(f"anchored frames with outliers: held-out {e} mm")
    assert e["huber"] < 0.5 * e["l2"] and e["huber"] < 1.2 * e["clean"]
    groups = dict(clean.groups)
    groups["left"] = groups["left"].copy()
    groups["left"][-1] = 10**6  # the last left frame alone in its phase
    res = solve.fit(robot.model, solve.Observations(clean.pairs, clean.weights, groups), solve.Settings(**sig))
    assert res.status == "converged" and np.isfinite(res.params).all()


def test_anchored_observations_reject_bad_input(robot):
    q, T = np.zeros((4, 6)), np.tile(np.eye(4), (4, 1, 1))
    with pytest.raises(InputError, match="4 postures but 3 poses"):
        solve.Observations.from_poses({"left": (q, T[:3])})
    with pytest.raises(InputError, match="one group id per pose"):
        solve.Observations.from_poses({"left": (q, T)}, groups={"left": np.zeros(3)})
    T_nan = T.copy()
    T_nan[2, 0, 3] = np.nan
    with pytest.raises(InputError, match="NaN or inf in pose/posture 2"):
        solve.Observations.from_poses({"left": (q, T_nan)})
    obs = solve.Observations.from_poses({"left": (q, T)})
    with pytest.raises(InputError, match="groups for chain 'arm', which has no pairs"):
        solve.fit(robot.model, solve.Observations(obs.pairs, None, {"arm": np.zeros(4)}))
    with pytest.raises(InputError, match="one id per pair expected"):
        solve.fit(robot.model, solve.Observations(obs.pairs, None, {"left": np.zeros(2)}))


def test_anchored_pairs_need_pose_noise_and_take_every_solver(robot):
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("keyframe"), seed=1)
    with pytest.raises(InputError, match="set odometry='pose'"):
        observations(sim, "anchored", "increment")
    obs = observations(sim, "anchored", "pose")
    sig = dict(sigma_rot_rad=2e-4, sigma_trans_m=5e-4)
    fits = {s: solve.fit(robot.model, obs, solve.Settings(solver=s, **sig)) for s in ("gn", "lm", "ipopt")}
    for s in ("lm", "ipopt"):  # the same fit, well within its own uncertainty
        assert mahalanobis(fits["gn"], fits[s].params) < 0.05, s
    bounded = solve.fit(robot.model, obs, solve.Settings(solver="ipopt", bounds=(1e-3, 2e-3), **sig))
    lb, ub = bounded.bounds
    assert np.all(bounded.params >= lb - 1e-12) and np.all(bounded.params <= ub + 1e-12)
    assert np.any(np.isclose(bounded.params, lb, atol=1e-9) | np.isclose(bounded.params, ub, atol=1e-9))


def test_ipopt_failures_inside_its_callback_stay_one_line_errors(robot, paper_fit, monkeypatch):
    """A residual evaluation that fails inside IPOPT (anchors that do not settle) is an evaluation error to
    IPOPT, never an exception escaping through CasADi; the fit then ends in poecal's own SolveError."""
    _, obs, _ = paper_fit
    def fragile(self, p, ws):  # every cost-only evaluation fails
        raise SolveError("the anchor poses of chain 'left' became non-finite")

    monkeypatch.setattr(Problem, "cost", fragile)
    with pytest.raises(SolveError, match="became non-finite"):
        solve.fit(robot.model, obs, solve.Settings(solver="ipopt", **PAPER_SIGMA))


def test_span_pairs_of_increment_noise_are_weighted_by_their_length(robot):
    """A span pair of k frame-to-frame increments carries k increments' noise. Weighted as if it carried one,
    the fit is overconfident and random configurations end up worse than nominal; weighted 1/k they do not."""
    actual = S.random_actual(robot.model, 1000)
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("paper"), seed=1000, actual=actual)
    nominal = evaluate.random_configuration_errors(robot, robot.model.nominal, actual, seed=100).mean()
    out = {}
    for odometry in ("increment", "pose"):
        res = solve.fit(robot.model, observations(sim, "span", odometry), solve.Settings(**PAPER_SIGMA))
        out[odometry] = evaluate.random_configuration_errors(robot, res.params, actual, seed=100).mean()
    print(f"span pairs, increment noise: random configurations {out} mm (nominal {nominal:.2f} mm)")
    assert out["increment"] < nominal < out["pose"]


def test_too_few_pairs_and_unidentifiable_data(robot):
    with pytest.raises(InputError, match="only 1 measurement pair"):
        q = np.zeros((1, 6))
        solve.fit(robot.model, solve.Observations({"left": (q, q, np.eye(4)[None])}))
    q = np.tile(np.linspace(-0.1, 0.1, 6), (20, 1))
    dg = np.tile(np.eye(4), (20, 1, 1))
    for estimator in ({}, TRUNCATE):  # joints never move: nothing to identify
        with pytest.raises(SolveError, match="rank 0.*try strategy='span'"):
            solve.fit(robot.model, solve.Observations({"left": (q, q, dg)}), solve.Settings(**estimator))
    with pytest.raises(InputError, match="bounds need solver='ipopt'"):
        solve.Settings(bounds=(1e-3, 1e-3))
    with pytest.raises(InputError, match="unknown solver 'newton'"):
        solve.Settings(solver="newton")


def test_another_humanoid_with_waist_and_neck_joints(jvrc):
    """JVRC-1: 12 joints per chain (legs, waist, neck), 126 parameters; the fit beats nominal everywhere."""
    robot = jvrc
    actual = S.random_actual(robot.model, 1)
    gait = S.Gait(duration_s=10.0, step_height_m=0.08, upper_body_rad=0.15)
    sim = S.simulate(robot, gait, S.Noise.preset("paper"), seed=1, actual=actual)
    res = solve.fit(robot.model, observations(sim), solve.Settings(**PAPER_SIGMA))
    assert robot.model.n_params == 126 and res.identifiability.structural_rank == 72
    held = S.simulate(robot, gait, S.Noise(), seed=2, actual=actual)
    cal, nom = evaluate.walk_errors(held, res.params)[0].mean(), evaluate.walk_errors(held, robot.model.nominal)[0].mean()
    print(f"JVRC-1: rank {res.identifiability.rank}; held-out {cal:.3f} mm vs nominal {nom:.3f} mm")
    assert cal < 0.5 * nom
    assert (evaluate.random_configuration_errors(robot, res.params, actual).mean()
            < evaluate.random_configuration_errors(robot, robot.model.nominal, actual).mean())


def test_svd_falls_back_where_lapack_gesdd_does_not_converge():
    """A real square-root information matrix (DYROS-JET turning with pelvis tilt, seed 1001 of the
    identifiability study) on which numpy's gesdd stops with "SVD did not converge"; poecal.linalg.svd falls
    back and reproduces M to rounding."""
    from pathlib import Path

    from poecal import linalg

    M = np.load(Path(__file__).parent / "golden" / "gesdd_nonconvergent.npy")
    U, s, Vt = linalg.svd(M)
    np.testing.assert_allclose((U * s) @ Vt, M, atol=1e-10 * np.abs(M).max())
    # (newer OpenBLAS builds' gesdd converge on it, with U orthogonal to a few 1e-12)
    assert np.all(np.diff(s) <= 0) and np.allclose(U.T @ U, np.eye(U.shape[1]), atol=1e-10)
    np.testing.assert_allclose(linalg.svd(M, compute_uv=False), s, rtol=0, atol=1e-12 * s[0])
    # each fallback, where gesdd does not converge: on M's transpose first, then the QR-iteration driver
    real = np.linalg.svd
    for failing in (1, 2):
        calls = []

        def gesdd(A, *args, **kwargs):
            calls.append(A.shape)
            if len(calls) <= failing:
                raise np.linalg.LinAlgError("SVD did not converge")
            return real(A, *args, **kwargs)

        np.linalg.svd = gesdd
        try:
            U2, s2, Vt2 = linalg.svd(M)
        finally:
            np.linalg.svd = real
        assert calls[:2] == [M.shape, M.T.shape][:len(calls[:2])]
        np.testing.assert_allclose(s2, s, rtol=0, atol=1e-12 * s[0])
        np.testing.assert_allclose((U2 * s2) @ Vt2, M, atol=1e-10 * np.abs(M).max())
        assert np.allclose(U2.T @ U2, np.eye(U2.shape[1]), atol=1e-10)
