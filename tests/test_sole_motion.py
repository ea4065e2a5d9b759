"""The per-phase test of the fixed sole (poecal.estimation.sole_motion) and the turning sole of anchored pairs
(``PairOptions.sole_drift``): no phase of a kinematic walk (the sole truly still) is named, a sole turned on
purpose is, the moving group frame's Jacobian against finite differences, and what a turning sole costs and buys
against the truth."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from poecal import simulate as S
from poecal.errors import InputError
from poecal.estimation import calibration, compiled, evaluate, solve, sole_motion
from poecal.estimation.pipeline import prepare_logs
from poecal.estimation.problem import Problem
from poecal.geometry import lie
from poecal.options import PairOptions


@pytest.fixture(scope="module")
def bent(dyros):
    return S.random_actual(dyros.model, 1)


def turn_soles(dyros, joints, poses, actual, rot_std=0.01, trans_std=0.001, seed=5):
    """The camera poses of a walk whose support sole turns (and shifts) linearly in time within each phase, by a
    random twist of ``rot_std`` / ``trans_std`` per component over the phase."""
    frames = prepare_logs(dyros, joints, poses, PairOptions(strategy="anchored", odometry="pose")).walking.frames
    T = poses.T_world_camera.copy()
    rng = np.random.default_rng(seed)
    for ph in np.unique(frames["phase"][frames["phase"] >= 0]):
        m = frames["phase"] == ph
        idx, t = frames["frame"][m], frames["t_s"][m]
        tau = (t - t[0]) / max(t[-1] - t[0], 1e-9)
        chain = dyros.model.chains[frames["foot"][m][0]]
        cols = [list(joints.joint_names).index(j) for j in chain.joint_names]
        q0 = np.array([np.interp(t[0], joints.time_s, joints.q[:, c]) for c in cols])
        T_ws = T[idx[0]] @ np.linalg.inv(chain.fk(q0[None], actual).reshape(4, 4))
        nu = np.r_[rng.normal(0, rot_std, 3), rng.normal(0, trans_std, 3)]
        for k, i in enumerate(idx):
            T[i] = T_ws @ np.asarray(lie.exp(tau[k] * nu)) @ np.linalg.inv(T_ws) @ T[i]
    return replace(poses, T_world_camera=T)


@pytest.mark.parametrize("noise", ["paper", "keyframe"])
def test_a_still_sole_is_never_named_and_a_turning_one_is(dyros, bent, noise):
    """Kinematic walks (the sole exactly still) of a robot bent by +-5 mm / +-10 mrad: no phase named, through
    the nominal chain or the calibrated one; the same walk with its soles turned by 10 mrad per component
    over each phase: every phase whose sole turned more than 10 mrad is named."""
    sim = S.simulate(dyros, S.Gait(duration_s=15), S.Noise.preset(noise), seed=1, actual=bent)
    joints, poses = sim.joint_log(), sim.pose_log()
    prep = prepare_logs(dyros, joints, poses)
    result = solve.fit(prep.model, prep.observations, solve.Settings())
    for params in (None, result.params):
        motion = calibration.walk_sole_motion(prep, params)
        assert len(motion) > 10 and not sole_motion.moved_phases(motion), motion
        assert sole_motion.describe(motion) is None
    turned = prepare_logs(dyros, joints, turn_soles(dyros, joints, poses, bent))
    motion = calibration.walk_sole_motion(turned, None)
    truly = [m for m in motion if m.turn_mrad > 12]  # the frames kept of a phase see most of its turn
    assert len(truly) >= 5 and all(m.moved for m in truly), motion
    assert "the support sole moved within" in sole_motion.describe(motion)


def test_the_turning_group_frames_jacobian_matches_finite_differences(dyros, bent):
    """The unknowns of a turning group frame (its pose, 3 per degree of its turn) enter the residual as the
    Jacobian says, at a pose and a turn away from zero (central differences, 1e-6)."""
    sim = S.simulate(dyros, S.Gait(duration_s=6), S.Noise.preset("keyframe"), seed=1, actual=bent)
    prep = prepare_logs(dyros, sim.joint_log(), sim.pose_log(),
                        PairOptions(strategy="anchored", odometry="pose", sole_drift=2))
    prob = Problem.build(prep.model, prep.observations, 1e-4, 2e-4, compile=False)
    name = "left"
    a = prob.anchored[name]
    _, qb, dg = prob.obs.pairs[name]
    E, _ = compiled.factors_at(prob.model.chains[name], prob.model.nominal)
    ws = prob.workspace()
    rng = np.random.default_rng(0)
    A = ws.anchors[name] @ np.asarray(lie.exp(rng.normal(0, 0.01, (a.sizes.size, 6)))).reshape(-1, 4, 4)
    nu = rng.normal(0, 0.02, (a.sizes.size, 2, 3))
    r, J, _ = prob._anchored_eval(name, qb, dg, A, nu, E)
    assert J.shape == (qb.shape[0], 6, a.columns) and a.columns == 12
    h = 1e-6
    for c in range(a.columns):
        e = np.zeros(a.columns)
        e[c] = h
        def at(step):
            d = np.tile(step, (a.sizes.size, 1))
            return prob._anchored_eval(name, qb, dg, A @ np.asarray(lie.exp(d[:, :6])).reshape(-1, 4, 4),
                                       nu + d[:, 6:].reshape(-1, 2, 3), E)[0]
        np.testing.assert_allclose((at(e) - at(-e)) / (2 * h), J[:, :, c], atol=2e-6, rtol=0)


@pytest.mark.slow
def test_what_a_turning_sole_costs_and_buys(dyros, bent):
    """30 s keyframe walks, held out against the truth: a sole that turns by 10 mrad per phase ruins the paper's
    model (held-out 2.4 mm, 3x nominal); ``sole_drift=1`` recovers it (0.47 mm, below nominal's 0.74); on a walk
    whose sole stays put the turning model costs 2x (0.48 against 0.23 mm) but is still better than nominal. A
    turn is all the model allows: a free motion of the sole in time would take all a stance tells (rank 0)."""
    sim = S.simulate(dyros, S.Gait(duration_s=30), S.Noise.preset("keyframe"), seed=1, actual=bent)
    held = S.simulate(dyros, S.Gait(), S.Noise(), seed=2, actual=bent)
    joints, poses = sim.joint_log(), sim.pose_log()
    turned = turn_soles(dyros, joints, poses, bent)
    nominal = evaluate.walk_errors(held, dyros.model.nominal)[0].mean()

    def held_out(p, drift):
        prep = prepare_logs(dyros, joints, p, PairOptions(strategy="anchored", odometry="pose", sole_drift=drift))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = solve.fit(prep.model, prep.observations, solve.Settings(sigma_rot_rad=2e-4, sigma_trans_m=5e-4))
        return evaluate.walk_errors(held, res.params)[0].mean()

    still_0, still_1 = held_out(poses, 0), held_out(poses, 1)
    turned_0, turned_1 = held_out(turned, 0), held_out(turned, 1)
    assert turned_0 > 2 * nominal and turned_1 < 0.8 * nominal, (turned_0, turned_1, nominal)
    assert still_0 < still_1 < nominal and still_1 < 2.5 * still_0, (still_0, still_1, nominal)


def test_sole_drift_options_are_checked():
    with pytest.raises(InputError, match="needs strategy='anchored'"):
        PairOptions(sole_drift=1)
    with pytest.raises(InputError, match="give a degree 0..3"):
        PairOptions(strategy="anchored", odometry="pose", sole_drift=4)
