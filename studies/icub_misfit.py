"""What the paper's model leaves on the real iCub walk (datasets/icub_walking), and what explains it.

Through the nominal chain, every frame of a single-support phase gives the support sole's pose relative to the
phase's first frame, ``S_k = FK(q_0) dg_k FK(q_k)^-1`` (identity if the sole stays put and the model is right).
This script measures, on the 9 single-support phases of the walk:

1. the noise the data themselves show: the Vicon pose's per-pose noise from the second differences of ``S_k``
   (smooth motion of the sole cancels there; white per-pose noise of std s gives 6 s^2);
2. the sole's apparent motion (``log S_k``, sole frame): its size per component, its time profile within the
   stance, and its relation to the support leg's joint motion and to the measured foot wrench;
3. 5-fold cross-validation over whole phases of what models explain of it: the nominal chain; the rigid
   calibration (``poecal calibrate --pairs anchored --odometry pose``, the data-chosen prior); a compliance per
   support-leg joint driven by the measured wrench (deflection ``tau_j / k_j``, ``tau_j`` the wrench's torque
   about the joint); a "motion gain" per joint (a share of the joint's motion that does not reach the link, as
   backlash, a twisting foot or a stretched transmission would); both; and a sole whose motion is linear in the
   change of its measured wrench (a compliant contact: its turn by the moment alone, or its whole twist by the
   whole wrench, a free matrix per foot so that the sensor's frame need not be known).

    python studies/icub_misfit.py [--out results/icub_misfit]

writes ``phases.parquet`` (per phase), ``models.parquet`` (the cross-validated models), ``position_bounds.parquet``
(held-out position errors against the best any rigid model can do) and prints the tables quoted in the README.
"""

from __future__ import annotations

import argparse
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from poecal import datasets, options
from poecal.estimation import evaluate, noise_shape, solve
from poecal.estimation import sole_motion as sole_motion_mod
from poecal.estimation.pipeline import Inputs, phase_motions, prepare
from poecal.estimation.problem import Observations
from poecal.geometry import lie

ICUB = datasets.root() / "icub_walking"
COMPONENTS = ("rot_x", "rot_y", "rot_z", "x", "y", "z")
FOLDS = 5


def prepared(strategy="anchored", odometry="pose", sole_drift=0):
    inputs = Inputs(robot=datasets.robot_spec("icub"), joints=ICUB / "joints.csv", poses=ICUB / "base.tum",
                    pairs=options.PairOptions(strategy=strategy, odometry=odometry, sole_drift=sole_drift,
                                              contacts=("l_foot_force_z_n", "r_foot_force_z_n"),
                                              contact_threshold=30))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return prepare(inputs)


def spatial_jacobian(chain, q, params=None, h=1e-6):
    """(N, 6, n) columns ``log(FK(q + h e_j) FK(q)^-1) / h``: each joint's twist in the sole frame."""
    T_inv = np.linalg.inv(chain.fk(q, params).reshape(-1, 4, 4))
    out = np.zeros((len(q), 6, chain.n_joints))
    for j in range(chain.n_joints):
        dq = q.copy()
        dq[:, j] += h
        out[:, :, j] = np.asarray(lie.log(chain.fk(dq, params).reshape(-1, 4, 4) @ T_inv)).reshape(-1, 6) / h
    return out


def sole_motion(prep, params=None):
    """Per anchored pair: phase, foot, time in phase, the sole's apparent motion (N, 6) (w, v) in its frame,
    and the regressors of the joint models."""
    wrench = pd.read_csv(ICUB / "foot_wrenches.csv")
    joint_t = prep.joints.time_s
    rows = []
    for ph, foot, sel, S in sole_motion_mod.sole_poses(prep.walking.pairs, prep.model, params):
        chain = prep.model.chains[foot]
        qa, qb, _ = sel.arrays(chain.joint_names)
        y = np.asarray(lie.log(S)).reshape(-1, 6)
        i = np.clip(np.searchsorted(joint_t, sel.t_b_s), 0, len(wrench) - 1)
        side = "l_foot" if foot == "left" else "r_foot"
        m = wrench[[f"{side}_m{a}_nm" for a in "xyz"]].to_numpy()[i]
        f = wrench[[f"{side}_f{a}_n" for a in "xyz"]].to_numpy()[i]
        J = spatial_jacobian(chain, qb, params)
        tau = np.einsum("nkj,nk->nj", J, np.c_[m, f])
        compliance = J * tau[:, None, :]
        compliance -= compliance[:1]  # anchored: relative to the phase's first frame
        gain = J * (qb - qa)[:, None, :]
        rows.append(dict(phase=int(ph), foot=foot, t_s=sel.t_b_s - sel.t_b_s[0], y=y, compliance=compliance,
                         gain=gain, sole_moment=sole_regressors(m - m[:1], rows=3),
                         sole_wrench=sole_regressors(np.c_[m, f] - np.c_[m, f][:1], rows=6),
                         fz_n=f[:, 2], cop_x_mm=-m[:, 1] / f[:, 2] * 1e3, dq=qb - qa, joints=chain.joint_names))
    return rows


def sole_regressors(dw: np.ndarray, rows: int) -> np.ndarray:
    """(N, 6, rows k) the regressors of a sole whose motion is linear in the change ``dw`` (N, k) of its measured
    wrench since the phase's first frame: each of the sole motion's first ``rows`` components (the turn: 3; the
    whole twist: 6) its own k coefficients. A compliant contact (a soft sole, a rubber pad) turns the sole by its
    moment; the matrix is free, so the sensor's frame need not be known."""
    n, k = dw.shape
    out = np.zeros((n, 6, rows * k))
    for i in range(rows):
        out[:, i, i * k:(i + 1) * k] = dw
    return out


def noise_floor(rows) -> np.ndarray:
    """Per-pose noise std per component from second differences within each phase (6 s^2 for white noise)."""
    d2 = np.concatenate([np.diff(r["y"], 2, axis=0) for r in rows])
    return np.sqrt((d2 ** 2).mean(axis=0) / 6)


def folds_of(phases):
    return [phases[k::FOLDS] for k in range(FOLDS)]


def regression_cv(rows, kind, weights):
    """Held-out rms per component of the sole motion after a per-joint linear model (``kind``: compliance,
    gain, or both), fitted on the other folds' phases; and the coefficients fitted on all phases."""
    phases = np.array([r["phase"] for r in rows])

    def design(r):
        blocks = {"compliance": [r["compliance"]], "gain": [r["gain"]], "both": [r["compliance"], r["gain"]],
                  "sole_moment": [r["sole_moment"]], "sole_wrench": [r["sole_wrench"]],
                  "compliance_sole_wrench": [r["compliance"], r["sole_wrench"]]}[kind]
        X = np.concatenate(blocks, axis=2)
        side = 0 if r["foot"] == "left" else 1
        full = np.zeros((X.shape[0], 6, 2 * X.shape[2]))
        full[:, :, side * X.shape[2]:(side + 1) * X.shape[2]] = X
        return full

    def fit(sel):
        A = np.concatenate([(design(r) * weights[None, :, None]).reshape(-1, design(r).shape[2]) for r in sel])
        b = np.concatenate([(r["y"] * weights).reshape(-1) for r in sel])
        return np.linalg.lstsq(A, b, rcond=None)[0]

    resid = []
    for fold in folds_of(phases):
        c = fit([r for r in rows if r["phase"] not in fold])
        resid += [r["y"] - np.einsum("nkj,j->nk", design(r), c) for r in rows if r["phase"] in fold]
    return np.sqrt((np.concatenate(resid) ** 2).mean(axis=0)), fit(rows)


def rigid_cv(prep, settings):
    """Held-out rms per component of the sole motion after the rigid calibration on the other folds."""
    t = prep.walking.pairs
    phases = np.unique(t.phase)
    resid, pos = [], []
    for fold in folds_of(phases):
        test = np.isin(t.phase, fold)
        obs = Observations.from_walking(replace(prep.walking, pairs=t.select(~test)), prep.model)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = solve.fit(prep.model, obs, settings)
        sub = replace(prep, walking=replace(prep.walking, pairs=t.select(test)))
        resid += [r["y"] for r in sole_motion(sub, res.params)]
        for foot, chain in prep.model.chains.items():
            s = t.select(test & (t.foot == foot))
            pos.append(evaluate.pair_errors(chain, *s.arrays(chain.joint_names), res.params)[0])
    return np.sqrt((np.concatenate(resid) ** 2).mean(axis=0)), float(np.concatenate(pos).mean())


def pair_position_errors(prep, rows_mask, params):
    """Position errors (mm) of ``params`` on the pairs at ``rows_mask`` (an anchored phase's first frame with
    itself left out)."""
    t, out = prep.walking.pairs, []
    for foot, chain in prep.model.chains.items():
        s = t.select(rows_mask & (t.foot == foot))
        qa, qb, dg = s.arrays(chain.joint_names)
        moved = s.frame_a != s.frame_b
        out.append(evaluate.pair_errors(chain, qa[moved], qb[moved], dg[moved], params)[0])
    return np.concatenate(out)


def position_bounds(strategy, odometry, settings, sole_drift=0):
    """Held-out position error (mean, mm) over 5 folds of whole phases: nominal, the rigid calibration trained on
    the other folds, and the best of two rigid models fitted on the test fold itself (a prior of 1 m / 1 rad, so
    every direction the fold sees is free; weighted as ``settings``, and to the translations alone): what a rigid
    model could do on that fold if it were trained there (a local optimum, so an estimate of the bound, not a
    proof of it)."""
    prep = prepared(strategy, odometry, sole_drift)
    t = prep.walking.pairs
    free = (replace(settings, prior=(1.0, 1.0)),
            replace(settings, prior=(1.0, 1.0), sigma_rot_rad=1e3 * settings.sigma_trans_m, adaptive_noise=False))
    out = {"nominal": [], "calibrated": [], "bound": []}
    for fold in folds_of(np.unique(t.phase)):
        test = np.isin(t.phase, fold)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            trained = solve.fit(prep.model, Observations.from_walking(replace(prep.walking, pairs=t.select(~test)),
                                                                      prep.model), settings)
            own = Observations.from_walking(replace(prep.walking, pairs=t.select(test)), prep.model)
            oracles = [solve.fit(prep.model, own, f).params for f in free]
        out["nominal"].append(pair_position_errors(prep, test, prep.model.nominal))
        out["calibrated"].append(pair_position_errors(prep, test, trained.params))
        out["bound"].append(min((pair_position_errors(prep, test, p) for p in oracles), key=np.mean))
    return {k: float(np.concatenate(v).mean()) for k, v in out.items()}


def reanchored(rows, share):
    """rms per component of the sole's apparent motion with each phase re-anchored at ``share`` of its
    duration (the frames before it dropped)."""
    ys = []
    for r in rows:
        k = int(np.searchsorted(r["t_s"], share * r["t_s"][-1]))
        if len(r["y"]) - k >= 5:
            S = np.stack([np.asarray(lie.exp(v)) for v in r["y"][k:]])
            ys.append(np.asarray(lie.log(np.linalg.inv(S[0]) @ S)).reshape(-1, 6))
    return np.sqrt((np.concatenate(ys) ** 2).mean(axis=0))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/icub_misfit")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prep = prepared()
    rows = sole_motion(prep)
    y = np.concatenate([r["y"] for r in rows])
    floor = noise_floor(rows)
    total = np.sqrt((y ** 2).mean(axis=0))
    print(f"{len(y)} anchored frames in {len(rows)} single-support phases")
    print("noise the data show, per pose [mrad, mm]:", np.round(floor * 1e3, 2))
    print("sole's apparent motion, rms       [mrad, mm]:", np.round(total * 1e3, 2),
          f"= {np.sqrt((total ** 2).sum() / (2 * (floor ** 2).sum())):.1f}x the anchored pairs' noise (2 poses)")
    per_phase = []
    for r in rows:
        n = len(r["y"])
        early = r["t_s"] <= 0.3 * r["t_s"][-1]
        yaw = r["y"][:, 2]
        hip_yaw = r["dq"][:, list(r["joints"]).index(("l" if r["foot"] == "left" else "r") + "_hip_yaw")]
        slope = float(np.polyfit(hip_yaw, yaw, 1)[0]) if n > 3 else float("nan")
        per_phase.append(dict(phase=r["phase"], foot=r["foot"], frames=n, duration_s=float(r["t_s"][-1]),
                              **{f"end_{c}_{'mrad' if i < 3 else 'mm'}": float(r["y"][-1, i] * 1e3)
                                 for i, c in enumerate(COMPONENTS)},
                              max_abs_yaw_mrad=float(np.abs(yaw).max() * 1e3),
                              yaw_reached_early=float(np.abs(yaw[early]).max() / max(np.abs(yaw).max(), 1e-12)),
                              yaw_per_hip_yaw=slope, fz_min_n=float(r["fz_n"].min()),
                              cop_x_start_mm=float(r["cop_x_mm"][:3].mean()),
                              cop_x_end_mm=float(r["cop_x_mm"][-3:].mean())))
    ph = pd.DataFrame(per_phase)
    ph.to_parquet(out / "phases.parquet")
    with pd.option_context("display.width", 200, "display.max_columns", 30, "display.precision", 3):
        print(ph)
    print("where in the stance: rms of the sole's apparent motion with the phases' first part dropped [mrad, mm]")
    for share in (0.0, 0.1, 0.3, 0.5):
        print(f"  from {share:.0%} of the stance on: {np.round(reanchored(rows, share) * 1e3, 1)}")
    weights = 1.0 / floor
    models = [dict(model="nominal (rigid legs, fixed flat sole)", params=0,
                   **{f"{c}": float(v) for c, v in zip(COMPONENTS, total * 1e3)})]
    shape = noise_shape.estimate(*phase_motions(prep))
    settings = noise_shape.settle(solve.Settings(), shape)[0]  # as poecal calibrate weights it
    print(f"the walk's noise ratio: {shape.ratio_rad_per_m:.3g} mrad per mm (stated 0.5), lag-1 correlation "
          f"{shape.lag1:+.2f}")
    rig, _ = rigid_cv(prep, settings)
    models.append(dict(model="rigid calibration (data-chosen prior)", params=prep.model.n_params,
                       **{c: float(v) for c, v in zip(COMPONENTS, rig * 1e3)}))
    for kind, label in (("compliance", "compliance per joint, measured wrench"),
                        ("gain", "motion gain per joint"), ("both", "compliance and motion gain"),
                        ("sole_moment", "sole turn linear in its measured moment, per foot"),
                        ("sole_wrench", "sole motion linear in its measured wrench, per foot"),
                        ("compliance_sole_wrench", "compliance per joint and sole motion by the wrench")):
        r, c = regression_cv(rows, kind, weights)
        models.append(dict(model=label, params=int(c.size), **{cc: float(v) for cc, v in zip(COMPONENTS, r * 1e3)}))
        if kind == "compliance":
            names = [f"{j}" for side in ("left", "right") for j in prep.model.chains[side].joint_names]
            print("compliance fitted on all phases [mrad / (N m)]:",
                  ", ".join(f"{n} {v * 1e3:+.2f}" for n, v in zip(names, c)))
        if kind == "gain":
            names = [f"{j}" for side in ("left", "right") for j in prep.model.chains[side].joint_names]
            print("motion gain fitted on all phases (share of the joint's motion the sole sees):",
                  ", ".join(f"{n} {v:+.3f}" for n, v in zip(names, c)))
    table = pd.DataFrame(models)
    table["rms_over_noise"] = [np.sqrt(sum(row[c] ** 2 for c in COMPONENTS) / (2 * (floor ** 2).sum() * 1e6))
                               for row in models]
    table.to_parquet(out / "models.parquet")
    print("5-fold cross-validation over whole phases: held-out rms of the sole's apparent motion [mrad, mm]")
    with pd.option_context("display.width", 200, "display.precision", 2):
        print(table.to_string(index=False))
    cases = [(strategy, odometry, weighting, st, 0)
             for strategy, odometry in (("consecutive", "increment"), ("anchored", "pose"))
             for weighting, st in (("stated 0.2mm,0.1mrad", solve.Settings()), ("the walk's ratio", settings))]
    cases.append(("anchored", "pose", "the walk's ratio", settings, 1))  # the sole turning linearly in each phase
    bounds = []
    for strategy, odometry, weighting, st, drift in cases:
        b = position_bounds(strategy, odometry, st, sole_drift=drift)
        bounds.append(dict(pairs=strategy + (f", sole_drift {drift}" if drift else ""), weighting=weighting,
                           **{f"{k}_mm": v for k, v in b.items()}, calibrated_gain=1 - b["calibrated"] / b["nominal"],
                           bound_gain=1 - b["bound"] / b["nominal"]))
    bt = pd.DataFrame(bounds)
    bt.to_parquet(out / "position_bounds.parquet")
    print("held-out position error (mean over 5 folds of whole phases): nominal, rigid calibration trained on the "
          "other folds, and a rigid model fitted on the fold itself")
    with pd.option_context("display.width", 200, "display.precision", 3):
        print(bt.to_string(index=False))


if __name__ == "__main__":
    main()
