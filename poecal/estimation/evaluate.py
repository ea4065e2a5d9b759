"""Relative-pose errors of a model: on measured pairs, against a known true model, on random configurations.

Errors of a predicted increment ``dg_n`` against a reference ``dg_a``: position ``|p_a - p_n|`` in mm and
orientation ``|log(R_a R_n^T)|`` in mrad (the paper's Fig. 5 measures).
"""

from __future__ import annotations

import numpy as np

from ..geometry import lie
from ..geometry.chain import Chain
from ..walking.pairs import frame_pairs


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
    joint limits, for each foot's chain of a :class:`poecal.robot.Robot`."""
    out = []
    for k, foot in enumerate(("left", "right")):
        chain = robot.model.chains[foot]
        lim = robot.limits(chain.joint_names)
        qa = random_configurations(lim, n, seed + 2 * k)
        qb = random_configurations(lim, n, seed + 2 * k + 1)
        out.append(model_errors(chain, qa, qb, params, actual)[0])
    return np.concatenate(out)
