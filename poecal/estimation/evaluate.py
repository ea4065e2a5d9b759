"""Relative-pose errors of a model: on measured pairs, against a known true model, on random configurations.

Errors of a predicted increment ``dg_n`` against a reference ``dg_a``: position ``|p_a - p_n|`` in mm and
orientation ``|log(R_a R_n^T)|`` in mrad (the paper's Fig. 5 measures).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import lie
from ..geometry.chain import Chain
from ..walking.pairs import frame_pairs

__all__ = ["Verdict", "paired_verdict",
           "MISFIT_SCALE", "MAX_CHANGE_M", "MAX_PRIOR_STD_M", "largest_change_m", "pose_errors", "pair_errors",
           "model_errors", "random_configurations", "within_phase_pairs", "walk_errors",
           "random_configuration_errors", "position_covariance", "coverage", "truth_table"]


#: A calibrated fit whose residuals are this many times the stated noise contradicts the model: a wrong input
#: (quaternion order, swapped columns, wrong link, units, clock) is likelier than a bent robot, which the
#: calibration would have explained. The one threshold of calibrate, calibrate-tracker and monitor.
MISFIT_SCALE = 4.0
#: Nor does a calibration that needs joint origins moved farther than this (metre-equivalent: the largest
#: origin change, rotations at a 0.5 m lever), or a prior the data want wider than MAX_PRIOR_STD_M: the
#: calibration would be bending the robot to explain a wrong input.
MAX_CHANGE_M = 0.05
MAX_PRIOR_STD_M = 0.02


def largest_change_m(nominal: np.ndarray, params: np.ndarray) -> float:
    """The largest change of one joint origin between two parameter vectors, metre-equivalent (translation
    norm, rotation norm x 0.5 m).

    >>> largest_change_m(np.zeros(12), np.r_[np.zeros(6), 0.01, 0, 0, 0.002, 0, 0])
    0.005
    """
    d = (np.asarray(params, float) - np.asarray(nominal, float)).reshape(-1, 6)
    return float(np.max(np.maximum(np.linalg.norm(d[:, 3:], axis=1), 0.5 * np.linalg.norm(d[:, :3], axis=1))))


def pose_errors(dg_ref: np.ndarray, dg_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(err_pos_mm, err_rot_mrad) per pair of (N, 4, 4) transforms.

    >>> import numpy as np
    >>> a = np.eye(4)[None].copy(); b = a.copy(); b[0, 0, 3] = 0.002
    >>> pose_errors(a, b)[0]
    array([2.])
    """
    dg_ref, dg_pred = np.asarray(dg_ref).reshape(-1, 4, 4), np.asarray(dg_pred).reshape(-1, 4, 4)
    pos = np.linalg.norm(dg_ref[:, :3, 3] - dg_pred[:, :3, 3], axis=1) * 1e3
    dR = dg_ref[:, :3, :3] @ np.transpose(dg_pred[:, :3, :3], (0, 2, 1))
    rot = np.linalg.norm(np.asarray(lie.log_so3(dR)).reshape(-1, 3), axis=1) * 1e3
    return pos, rot


def pair_errors(chain: Chain, q_a, q_b, dg_meas, params) -> tuple[np.ndarray, np.ndarray]:
    """Errors of the chain's prediction with ``params`` against measured increments."""
    if len(q_a) == 0:
        return np.zeros(0), np.zeros(0)
    return pose_errors(dg_meas, chain.relative_pose(q_a, q_b, params))


def model_errors(chain: Chain, q_a, q_b, params, true_params) -> tuple[np.ndarray, np.ndarray]:
    """Errors of the prediction with ``params`` against the true model's relative poses (noise-free)."""
    return pose_errors(chain.relative_pose(q_a, q_b, true_params), chain.relative_pose(q_a, q_b, params))


@dataclass(frozen=True)
class Verdict:
    """Did the calibrated model predict new data better than the nominal one, beyond the noise?"""

    kind: str  # better, worse, no change beyond the noise, too few groups
    mean_mm: float  # calibrated minus nominal error, mean over groups (negative: calibrated better)
    low_mm: float  # its 95 % interval
    high_mm: float
    groups: int  # independent groups (support phases, postures) the interval is over

    def describe(self, what: str = "phases") -> str:
        if self.kind == "too few groups":
            return f"too few independent {what} ({self.groups}) to tell a change from the noise"
        change = (f"the calibrated model's errors are {abs(self.mean_mm):.3g} mm "
                  f"{'lower' if self.mean_mm < 0 else 'higher'} than nominal's (95 % interval "
                  f"{self.low_mm:+.3g} to {self.high_mm:+.3g} mm over {self.groups} {what})")
        return f"{self.kind}: {change}"

    def to_json(self) -> dict:
        return {"kind": self.kind, "mean_mm": self.mean_mm, "low_mm": self.low_mm, "high_mm": self.high_mm,
                "groups": self.groups}


def paired_verdict(nominal_mm, calibrated_mm, groups) -> Verdict:
    """The verdict of calibrated against nominal errors on the same items, ``groups`` the independent units they
    come in (pairs of one support phase share its sole and its frames): the mean over groups of each group's mean
    difference, with a Student-t 95 % interval; ``better`` / ``worse`` when the interval excludes zero.

    >>> paired_verdict([1.0, 1.1, 0.9, 1.0, 1.2, 1.0], [0.5, 0.6, 0.4, 0.5, 0.7, 0.5], [0, 0, 1, 1, 2, 2]).kind
    'better'
    >>> paired_verdict([1.0, 1.0, 1.0], [1.1, 0.9, 1.0], [0, 1, 2]).kind
    'no change beyond the noise'
    """
    from scipy import stats as st

    d = np.asarray(calibrated_mm, float) - np.asarray(nominal_mm, float)
    g = np.asarray(groups)
    ids, inv = np.unique(g, return_inverse=True)
    per = np.bincount(inv, weights=d) / np.bincount(inv)
    G = ids.size
    if G < 3:
        m = float(per.mean()) if G else float("nan")
        return Verdict("too few groups", m, float("nan"), float("nan"), int(G))
    m, se = float(per.mean()), float(per.std(ddof=1) / np.sqrt(G))
    half = float(st.t.ppf(0.975, G - 1)) * se
    kind = "better" if m + half < 0 else "worse" if m - half > 0 else "no change beyond the noise"
    return Verdict(kind, m, m - half, m + half, int(G))


def random_configurations(limits: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, joints) uniform within ``limits`` (NaN limits: +-pi)."""
    lim = np.where(np.isfinite(limits), limits, [-np.pi, np.pi])
    return np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], (n, lim.shape[0]))


def within_phase_pairs(stance: np.ndarray, time_s: np.ndarray, foot: str) -> np.ndarray:
    """(P, 2) indices of every pair of frames within each single-support phase of ``foot``."""
    st = np.asarray(stance) == foot
    phase = np.where(st, np.cumsum(np.r_[1, np.diff(st.astype(int)) != 0]), -1)
    return frame_pairs(phase, np.arange(st.size), np.asarray(time_s), "span", max_span_s=np.inf)


def walk_errors(sim, params) -> tuple[np.ndarray, np.ndarray]:
    """(position mm, orientation mrad) errors of ``params`` on every within-phase frame pair of a simulated
    walk, with its true joint angles, against its actual model (both feet)."""
    robot = sim.robot
    pos, rot = [], []
    for foot in ("left", "right"):
        chain = robot.model.chains[foot]
        cols = [robot.joint_names.index(j) for j in chain.joint_names]
        idx = within_phase_pairs(sim.stance, sim.camera_time_s, foot)
        e = model_errors(chain, sim.truth_q[idx[:, 0]][:, cols], sim.truth_q[idx[:, 1]][:, cols], params, sim.actual)
        pos.append(e[0])
        rot.append(e[1])
    return np.concatenate(pos), np.concatenate(rot)


def random_configuration_errors(robot, params, actual, n: int = 400, seed: int = 0) -> np.ndarray:
    """Position errors (mm) of ``params`` against ``actual`` on n random pairs of configurations within the
    joint limits, for each foot's chain of a :class:`poecal.geometry.robot.Robot`."""
    out = []
    for k, foot in enumerate(("left", "right")):
        chain = robot.model.chains[foot]
        lim = robot.limits(chain.joint_names)
        qa = random_configurations(lim, n, seed + 2 * k)
        qb = random_configurations(lim, n, seed + 2 * k + 1)
        out.append(model_errors(chain, qa, qb, params, actual)[0])
    return np.concatenate(out)


def position_covariance(chain: Chain, q_a, q_b, params, covariance: np.ndarray) -> np.ndarray:
    """(N, 3, 3) covariance of the predicted relative position ``p(dg_n)`` (in frame a) given the parameters'
    covariance: with the residual ``r = log(dg dg_n^-1) = J dp`` to first order, the position error of
    ``dg = e^[r] dg_n`` is ``v + w x p_n = [-[p_n], I] r``."""
    from .residual import relative_residuals

    q_a, q_b = np.atleast_2d(q_a), np.atleast_2d(q_b)
    pred = chain.relative_pose(q_a, q_b, params).reshape(-1, 4, 4)
    _, J = relative_residuals(chain, q_a, q_b, pred, params)
    p = pred[:, :3, 3]
    M = np.zeros((p.shape[0], 3, 6))
    M[:, :, 3:] = np.eye(3)
    M[:, 0, 1], M[:, 0, 2] = p[:, 2], -p[:, 1]  # -[p] (rows of -hat(p))
    M[:, 1, 0], M[:, 1, 2] = -p[:, 2], p[:, 0]
    M[:, 2, 0], M[:, 2, 1] = p[:, 1], -p[:, 0]
    MJ = M @ J
    return np.einsum("nip,pq,njq->nij", MJ, covariance, MJ)


def coverage(chain: Chain, q_a, q_b, params, covariance: np.ndarray, true_params) -> tuple[float, np.ndarray]:
    """Share of the position-error components of the predictions ``params`` (against ``true_params``) within
    2 predicted std (about 95 % when the std is right), and the predicted std of each prediction's position
    (the square root of the covariance's trace, mm)."""
    C = position_covariance(chain, q_a, q_b, params, covariance)
    e = chain.relative_pose(q_a, q_b, true_params)[..., :3, 3] - chain.relative_pose(q_a, q_b, params)[..., :3, 3]
    sd = np.sqrt(np.clip(np.einsum("nii->ni", C), 1e-300, None))
    return float(np.mean(np.abs(e.reshape(-1, 3)) <= 2 * sd)), np.sqrt(np.clip(np.einsum("nii->n", C), 0, None)) * 1e3


def truth_table(robot, params, covariance, held, actual, n_random: int = 400, seed: int = 0,
                pairs_per_foot: int | None = None) -> dict:
    """Per-pair errors against the truth, nominal and calibrated, with the calibrated prediction's std: every
    within-phase pair of the held-out walk ``held`` (or an even subsample of ``pairs_per_foot`` per foot)
    and ``n_random`` random pairs of configurations per foot. Columns: kind, foot, err_pos_mm_nominal,
    err_pos_mm_calibrated, pred_std_pos_mm."""
    cols = {k: [] for k in ("kind", "foot", "err_pos_mm_nominal", "err_pos_mm_calibrated", "pred_std_pos_mm")}

    def add(kind, foot, chain, qa, qb):
        cols["kind"].append(np.full(len(qa), kind))
        cols["foot"].append(np.full(len(qa), foot))
        for label, p in (("nominal", robot.model.nominal), ("calibrated", params)):
            cols[f"err_pos_mm_{label}"].append(model_errors(chain, qa, qb, p, actual)[0])
        cov = position_covariance(chain, qa, qb, params, covariance)
        cols["pred_std_pos_mm"].append(np.sqrt(np.clip(np.einsum("nii->n", cov), 0, None)) * 1e3)

    for k, foot in enumerate(("left", "right")):
        chain = robot.model.chains[foot]
        c = [robot.joint_names.index(j) for j in chain.joint_names]
        idx = within_phase_pairs(held.stance, held.camera_time_s, foot)
        if pairs_per_foot is not None and len(idx) > pairs_per_foot:
            idx = idx[np.linspace(0, len(idx) - 1, pairs_per_foot).astype(int)]
        add("held-out walk", foot, chain, held.truth_q[idx[:, 0]][:, c], held.truth_q[idx[:, 1]][:, c])
        lim = robot.limits(chain.joint_names)
        add("random configurations", foot, chain, random_configurations(lim, n_random, seed + 2 * k),
            random_configurations(lim, n_random, seed + 2 * k + 1))
    return {k: np.concatenate(v) for k, v in cols.items()}
