"""poecal against FIGAROH (PyPI ``figaroh``, a Python calibration toolbox on Pinocchio with finite-difference
Jacobians) on a problem both can state: a fixed-base serial chain measured by an external tracker.

FIGAROH calibrates absolute poses in one measurement frame; it has no notion of support phases, so the walking
problem itself is not expressible in it. The comparable problem here: DYROS-JET's left leg hung from the pelvis,
base frame ``Camera`` (rigid on the pelvis), tool ``L_Sole``; N random postures within the joint limits; a tracker
measures the sole pose in its own frame W (unknown to both tools): ``M_k = W g_actual(q_k) e^[n_k]``, with
independent Gaussian noise per pose (0.2 mm, 0.1 mrad per axis). The actual robot is the paper's Table I
(``datasets/dyros_jet/actual.urdf``).

- FIGAROH 1.0.2: ``BaseCalibration`` with the documented ``cost_function`` (SE(3) log residuals weighted by the
  noise std), full_params model, unknown base and tip frames (W and the marker mount), its structural parameter
  selection, ``solve()`` with scipy's Levenberg-Marquardt; timed from ``initialize()`` through ``solve()``.
- poecal, two ways: the same postures in sequence as relative-pose pairs ``M_k^-1 M_k+1`` (W cancels; the pair
  noise is sqrt(2) times the pose noise, and neighbouring pairs share a pose), Gauss-Newton on the compiled
  kernel; and anchored: every pose against one unknown anchor (W composed with the first link) eliminated by
  variable projection, the exact model of independent pose noise (its own compiled kernel). Kernels are
  built and cached before timing.

Both models are scored on the same held-out quantity, which neither the unknown W nor the first link affects:
the relative pose of the sole between two held-out random postures, against the actual model.

The second part is the real TIAGo file (``../shared/datasets/tiago_qualisys``: 34 postures, Qualisys, three
distinct marker points on the wrist): poecal's tracker calibration and FIGAROH's (positions of 3 markers,
full_params, unknown base and tip frames from its config's guesses, its outlier threshold 0.05 m) on the same
5-fold split of the postures (``poecal.estimation.tracking.Split``, seed 0), both scored on the held-out postures' marker
points and on the tracker-frame-free pair check (``poecal.estimation.tracker_fit.relative_point_errors``), with the nominal
chain (tracker frame and marker fitted on the same folds) as the baseline.

Run by hand, in an environment with figaroh (it pins Pinocchio; a separate venv keeps it apart)::

    python3 -m venv --system-site-packages /tmp/figaroh-env
    /tmp/figaroh-env/bin/pip install figaroh==1.0.2
    /tmp/figaroh-env/bin/python benchmarks/vs_figaroh.py

Prints a table; asserts nothing. Without figaroh it prints the poecal rows only.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import contextlib  # noqa: E402
import io  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from poecal.estimation import evaluate, solve  # noqa: E402
from poecal.geometry import lie, urdf
from poecal.estimation import tracking  # noqa: E402
from poecal.estimation import tracker_fit

REPO = Path(__file__).resolve().parent.parent
DATASET = REPO / "datasets" / "dyros_jet"
BASE, TOOL = "Camera", "L_Sole"
SIGMA_T_M, SIGMA_R_RAD = 2e-4, 1e-4
SIZES = (100, 1000)
N_HELD_OUT = 400

try:
    import pinocchio as pin
    from figaroh.calibration.base_calibration import BaseCalibration
    from figaroh.calibration.calibration_tools import calc_updated_fkm
    from figaroh.tools.robot import Robot as FigarohRobot
except ImportError:  # the poecal rows still run
    BaseCalibration = None

FIGAROH_CONFIG = """\
meta:
  schema_version: "2.0"
robot:
  name: dyros_jet
tasks:
  calibration:
    type: kinematic_calibration
    kinematics:
      base_frame: {base}
      tool_frame: {tool}
    measurements:
      markers:
        - measurable_dof: [true, true, true, true, true, true]
    parameters:
      calibration_level: full_params
    data:
      source_file: {data}
      number_of_samples: {n}
"""


def problem(n: int, seed: int):
    """Postures (n, 6), measured tool poses (n, 4, 4) in the tracker frame, the nominal and actual chains."""
    nominal = urdf.build_model(urdf.load(DATASET / "nominal.urdf"), {"leg": (BASE, TOOL)})
    actual = urdf.build_model(urdf.load(DATASET / "actual.urdf"), {"leg": (BASE, TOOL)})
    chain = nominal.chains["leg"]
    lim = urdf.joint_limits(urdf.load(DATASET / "nominal.urdf"), chain.joint_names)
    q = evaluate.random_configurations(lim, n, seed)
    rng = np.random.default_rng(seed + 100)
    W = np.eye(4)
    W[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    W[:3, 3] = [1.0, 2.0, 0.5]
    noise = np.c_[rng.normal(0, SIGMA_R_RAD, (n, 3)), rng.normal(0, SIGMA_T_M, (n, 3))]
    M = W[None] @ chain.fk(q, actual.nominal) @ np.asarray(lie.exp(noise)).reshape(-1, 4, 4)
    return q, M, nominal, actual, lim


def held_out(lim, seed):
    return (evaluate.random_configurations(lim, N_HELD_OUT, seed + 7),
            evaluate.random_configurations(lim, N_HELD_OUT, seed + 8))


def run_poecal(q, M, nominal, actual, qa_h, qb_h, anchored: bool):
    """Consecutive relative pairs, or (anchored) every pose in the tracker frame, one unknown anchor W."""
    chain = nominal.chains["leg"]
    if anchored:
        obs = solve.Observations.from_poses({"leg": (q, M)})  # one tracker frame, unknown
        settings = solve.Settings(sigma_rot_rad=SIGMA_R_RAD, sigma_trans_m=SIGMA_T_M)
    else:
        dg = np.linalg.inv(M[:-1]) @ M[1:]
        obs = solve.Observations({"leg": (q[:-1], q[1:], dg)})
        settings = solve.Settings(sigma_rot_rad=SIGMA_R_RAD * np.sqrt(2), sigma_trans_m=SIGMA_T_M * np.sqrt(2))
    solve.fit(nominal, obs, settings)  # builds (or loads) the compiled kernel
    times = []
    for _ in range(3):
        t = time.perf_counter()
        res = solve.fit(nominal, obs, settings)
        times.append(time.perf_counter() - t)
    pos, rot = evaluate.model_errors(chain, qa_h, qb_h, res.params, actual.nominal)
    return min(times), res.identifiability.rank, pos, rot


def run_figaroh(q, M, nominal, actual, qa_h, qb_h, workdir: Path):
    chain = nominal.chains["leg"]
    n = q.shape[0]
    cols = {"x1": M[:, 0, 3], "y1": M[:, 1, 3], "z1": M[:, 2, 3]}
    rpy = np.array([pin.rpy.matrixToRpy(m[:3, :3]) for m in M])
    cols.update({"phix1": rpy[:, 0], "phiy1": rpy[:, 1], "phiz1": rpy[:, 2]})
    cols.update({name: q[:, j] for j, name in enumerate(chain.joint_names)})
    data_csv = workdir / f"poses_{n}.csv"
    pd.DataFrame(cols).to_csv(data_csv, index=False)
    config = workdir / f"figaroh_{n}.yaml"
    config.write_text(FIGAROH_CONFIG.format(base=BASE, tool=TOOL, data=data_csv, n=n))

    class LegCalibration(BaseCalibration):
        def cost_function(self, var):
            PEEe = calc_updated_fkm(self.model, self.data, var, self.q_measured, self.calib_config)
            return self.apply_measurement_weighting(self._compute_logmap_residuals(self.PEE_measured, PEEe))

    robot = FigarohRobot(str(DATASET / "nominal.urdf"), package_dirs="")
    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        cal = LegCalibration(robot, str(config))
        cfg = cal.calib_config
        cfg["known_baseframe"], cfg["known_tipframe"] = False, False  # W and the marker mount are unknown
        cfg["measurement_std"] = {"position": SIGMA_T_M, "orientation": SIGMA_R_RAD}
        cal.initialize()
        t_solve = time.perf_counter()
        result = cal.solve(enable_logging=False)
    dt, dt_solve = time.perf_counter() - t, time.perf_counter() - t_solve

    def predicted(qs):
        q_full = np.tile(pin.neutral(cal.model), (qs.shape[0], 1))
        for j, name in enumerate(chain.joint_names):
            q_full[:, cal.model.joints[cal.model.getJointId(name)].idx_q] = qs[:, j]
        flat = calc_updated_fkm(cal.model, cal.data, result.x, q_full, dict(cfg, NbSample=qs.shape[0]))
        pee = flat.reshape(6, -1).T
        T = np.tile(np.eye(4), (qs.shape[0], 1, 1))
        T[:, :3, 3] = pee[:, :3]
        T[:, :3, :3] = np.array([pin.rpy.rpyToMatrix(r) for r in pee[:, 3:]])
        return T

    Ta, Tb = predicted(qa_h), predicted(qb_h)
    truth = chain.relative_pose(qa_h, qb_h, actual.nominal)
    pos, rot = evaluate.pose_errors(truth, np.linalg.inv(Ta) @ Tb)
    return dt, dt_solve, len(cfg["param_name"]), bool(result.success), pos, rot


TIAGO = REPO.parent / "shared" / "datasets" / "tiago_qualisys"
TIAGO_CONFIG = """\
meta:
  schema_version: "2.0"
robot:
  name: tiago
tasks:
  calibration:
    type: kinematic_calibration
    kinematics:
      base_frame: universe
      tool_frame: wrist_ft_tool_link
    measurements:
      markers:
{markers}
      poses:
        base_pose: [0.0908, 0.08, 0.0, -1.57, 0, 0]
        tool_pose: [0.2163, 0.03484, 0.004, 0, -1.57, -1.57]
    parameters:
      calibration_level: full_params
      outlier_threshold: 0.05
    data:
      source_file: {data}
      number_of_samples: {n}
"""


def kinematic_urdf(src: Path, out: Path) -> Path:
    """The URDF without its visual and collision elements (Pinocchio would load their meshes)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(src).getroot()
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
    ET.ElementTree(root).write(out)
    return out


def tiago_poecal(setup, label, settings, compliant=()):
    t = time.perf_counter()
    cv = tracker_fit.cross_validate(setup, settings, compliant)
    return (label, time.perf_counter() - t, cv["heldout_mm_calibrated"].ravel(), cv["pairs_mm_calibrated"],
            cv["heldout_mm_nominal"].ravel(), cv["pairs_mm_nominal"])


def tiago_figaroh(setup, workdir: Path):
    """FIGAROH on the same folds: held-out marker errors per posture, the pair check, the time of the 5 fits."""
    meas = setup.measurements
    M = meas.points.shape[1]
    robot = FigarohRobot(str(kinematic_urdf(TIAGO / "tiago_48_schunk.urdf", workdir / "tiago_kin.urdf")),
                         package_dirs="")
    cols = {f"{a}{k + 1}": meas.points[:, k, i] for k in range(M) for i, a in enumerate("xyz")}
    cols.update({j: meas.q[:, i] for i, j in enumerate(meas.joint_names)})
    df = pd.DataFrame(cols)
    held = np.zeros((meas.count, M))
    pairs, total, n_par = [], 0.0, 0
    for test in tracking.Split.make(meas.count, 5, 0).folds:
        train = np.setdiff1d(np.arange(meas.count), test)
        csv = workdir / "train.csv"
        df.iloc[train].to_csv(csv, index=False)
        config = workdir / "tiago.yaml"
        config.write_text(TIAGO_CONFIG.format(
            markers="\n".join(["        - measurable_dof: [true, true, true, false, false, false]"] * M), data=csv,
            n=train.size))
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its default cost function warns that it is the default
            cal = BaseCalibration(robot, str(config))
            cfg = cal.calib_config
            cfg["known_baseframe"], cfg["known_tipframe"] = False, False
            cal.initialize()
            result = cal.solve(enable_logging=False)
        total += time.perf_counter() - t
        n_par = len(cfg["param_name"])
        q_full = np.tile(robot.q0, (test.size, 1))
        q_full[:, cfg["config_idx"]] = meas.q[test]
        flat = calc_updated_fkm(cal.model, cal.data, result.x, q_full, dict(cfg, NbSample=test.size))
        pred = flat.reshape(M, 3, test.size).transpose(2, 0, 1)  # marker, component, sample
        held[test] = np.linalg.norm(pred - meas.points[test], axis=2) * 1e3
        pairs.append(tracker_fit.relative_point_errors(pred, meas.points[test]))
    return (f"figaroh lm, {n_par} parameters", total, held.ravel(), np.concatenate(pairs))


def tiago_main():
    csv = TIAGO / "qualysis_base_hand_calibration.csv"
    if not csv.is_file():
        print(f"\nthe real TIAGo file is not here ({TIAGO}): that part is skipped")
        return
    setup = tracker_fit.load(tracker_fit.TrackerInputs(TIAGO / "tiago_48_schunk.urdf", "base_footprint", "wrist_ft_tool_link",
                                               csv, compliance="on"))
    rows = []
    noise = dict(sigma_trans_m=5e-4, sigma_rot_rad=1e-3)  # calibrate-tracker's default
    label, dt, held, pairs, held0, pairs0 = tiago_poecal(setup, "poecal gn, huber (default)", solve.Settings(
        loss="huber", **noise))
    rows.append(("nominal chain, frames fitted", "-", held0, pairs0))
    rows.append((label, dt, held, pairs))
    rows.append(tiago_poecal(setup, "poecal gn, l2", solve.Settings(**noise))[:4])
    chosen, _ = tracker_fit.choose_compliance(setup, solve.Settings(loss="huber", **noise))
    rows.append(tiago_poecal(setup, f"poecal + compliance of {', '.join(c.split('_joint')[0] for c in chosen)}",
                             solve.Settings(loss="huber", **noise), chosen)[:4])
    if BaseCalibration is not None:
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(tiago_figaroh(setup, Path(tmp)))
    print(f"\nreal TIAGo arm (Qualisys, {setup.measurements.count} postures, points {setup.measurements.point_ids}); "
          "5-fold cross-validation over postures, the same folds for every row")
    print(f"{'model':44s} {'time [s]':>9s} {'held-out mean':>14s} {'rms':>7s} {'max':>7s} {'pairs mean':>11s}")
    for label, dt, held, pairs in rows:
        dt_s = f"{dt:9.2f}" if isinstance(dt, float) else f"{dt:>9s}"
        print(f"{label:44s} {dt_s} {held.mean():11.3f} mm {np.sqrt(np.mean(held ** 2)):7.3f} {held.max():7.3f} "
              f"{pairs.mean():8.3f} mm")
    print("(time: the 5 folds' fits; the compliance row's selection is on the same folds, so slightly optimistic;"
          " PROVENANCE.md's scipy fit: 3.84 mm held out, 7.24 mm nominal pair check)")


def main():
    rows, notes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n in SIZES:
            q, M, nominal, actual, lim = problem(n, seed=1)
            qa_h, qb_h = held_out(lim, seed=1)
            if n == SIZES[0]:
                pos0, rot0 = evaluate.model_errors(nominal.chains["leg"], qa_h, qb_h, nominal.nominal,
                                                   actual.nominal)
                rows.append(("nominal model", "-", "-", "-", pos0, rot0))
            dt, rank, pos, rot = run_poecal(q, M, nominal, actual, qa_h, qb_h, anchored=False)
            rows.append(("poecal gn (relative pairs)", n, dt, f"{rank} directions", pos, rot))
            dt_a, rank, pos, rot = run_poecal(q, M, nominal, actual, qa_h, qb_h, anchored=True)
            rows.append(("poecal gn (anchored poses)", n, dt_a, f"{rank} directions", pos, rot))
            if BaseCalibration is not None:
                dt_f, dt_solve, n_par, ok, pos_f, rot_f = run_figaroh(q, M, nominal, actual, qa_h, qb_h, Path(tmp))
                notes.append(f"figaroh, {n} postures: solve() {dt_solve:.3f} s of {dt_f:.3f} s; poecal "
                             f"{dt_f / dt:.0f}x (relative) and {dt_f / dt_a:.0f}x (anchored) faster end to end")
                rows.append(("figaroh lm (absolute poses)", n, dt_f, f"{n_par} parameters{'' if ok else ', FAILED'}",
                             pos_f, rot_f))
    print(f"DYROS-JET left leg, base {BASE}, tool {TOOL}; tracker noise {SIGMA_T_M * 1e3:g} mm, "
          f"{SIGMA_R_RAD * 1e3:g} mrad per axis; held-out: {N_HELD_OUT} random pairs of postures")
    if BaseCalibration is None:
        print("figaroh is not installed here: poecal rows only (see this script's docstring)")
    print(f"{'tool':30s} {'postures':>8s} {'wall time [s]':>13s} {'model':>20s} {'held-out mean [mm]':>19s} "
          f"{'max [mm]':>9s} {'mean [mrad]':>12s}")
    for name, n, dt, size, pos, rot in rows:
        dt_s = f"{dt:13.3f}" if isinstance(dt, float) else f"{dt:>13s}"
        print(f"{name:30s} {str(n):>8s} {dt_s} {size:>20s} {pos.mean():19.3f} {pos.max():9.3f} {rot.mean():12.3f}")
    for line in notes:
        print(line)
    tiago_main()
    return 0


if __name__ == "__main__":
    sys.exit(main())
