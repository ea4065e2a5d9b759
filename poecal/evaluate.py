"""Relative-pose errors of a model: on measured pairs, against a known true model, on random configurations.

Errors of a predicted increment ``dg_n`` against a reference ``dg_a``: position ``|p_a - p_n|`` in mm and
orientation ``|log(R_a R_n^T)|`` in mrad (the paper's Fig. 5 measures).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .chain import Chain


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
    rot = Rotation.from_matrix(dR).magnitude() * 1e3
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


def summarise(pos_mm: np.ndarray, rot_mrad: np.ndarray) -> dict:
    if pos_mm.size == 0:
        return {"pairs": 0}
    return {
        "pairs": int(pos_mm.size),
        "mean_err_pos_mm": float(pos_mm.mean()),
        "max_err_pos_mm": float(pos_mm.max()),
        "rms_err_pos_mm": float(np.sqrt(np.mean(pos_mm**2))),
        "mean_err_rot_mrad": float(rot_mrad.mean()),
        "max_err_rot_mrad": float(rot_mrad.max()),
        "rms_err_rot_mrad": float(np.sqrt(np.mean(rot_mrad**2))),
    }
