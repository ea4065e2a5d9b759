"""The odometry's own frame on the camera link, found in closed form before the local fit.

An odometry reports the motion of its own frame, which need not be the URDF's camera link: an optical frame is
turned 90 degrees from the camera body's link, a motion-capture body is wherever its markers define it. The local
fit linearises about the URDF, so it can absorb a mount bent by a few degrees but not another frame. Within each
single-support phase the camera link's motion is the chain's prediction ``B`` and the odometry's is ``A`` (every
frame against the phase's first); their fixed offset ``X = T_camera_odometry`` solves ``B X = X A``
(:func:`poecal.geometry.hand_eye.solve`).

When the rotation found exceeds :data:`ALIGN_MIN_RAD` and the walk determines it (turns about several axes),
the frame is added to the robot as the link ``<camera>_odometry`` (a fixed child of the camera link) and the
calibration runs on it: the nominal model then is the URDF with the odometry's frame, the mount that the fit
refines is that frame's, and the result folder's URDFs, validation, monitor and generated C all predict the
odometry's frame. A smaller rotation is left to the local fit (the paper's cases are unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import hand_eye, lie, urdf
from ..geometry.robot import FixedLink, RobotSpec
from .pipeline import Prepared, phase_motions

__all__ = ["ALIGN_MIN_RAD", "MIN_EXPLAINS", "MAX_ROT_STD_RAD", "OdometryFrame", "estimate", "mount_blocks",
           "refine", "link_name", "apply"]

#: A rotation between the odometry's frame and the camera link beyond this (5.7 degrees) is another frame, not a
#: bent mount: it is aligned before the local fit, whose linearisation holds for a few degrees.
ALIGN_MIN_RAD = 0.1
#: A frame found is applied only if it explains the motions this many times better than the URDF's (its rotation
#: or translation residual): a support sole that rolls biases the closed form by several degrees, which explain
#: little (MuJoCo's soft contact under TALOS: 13 degrees found, residuals 1.3x lower; a real 90-degree optical
#: frame: 60x).
MIN_EXPLAINS = 3.0
#: About an axis the walk determines the frame's rotation worse than this (std), the URDF's frame is kept.
MAX_ROT_STD_RAD = 0.02


@dataclass(frozen=True)
class OdometryFrame:
    """Where the odometry's frame sits on the camera link, as the walk shows it."""

    camera: str  # the URDF's camera link
    T_camera_odometry: np.ndarray  # (4, 4) the rotation found, the origin the camera link's (see estimate)
    rot_std_rad: np.ndarray  # (3,) about the camera link's axes (inf: not determined, the URDF's kept about it)
    rank: int
    rot_rms_urdf_mrad: float  # the anchored motions' rotation mismatch with the URDF's frame (per component)
    rot_rms_found_mrad: float  # ... with the frame found
    trans_rms_urdf_mm: float  # the translation equations' residual with the URDF's frame (its best offset)
    trans_rms_found_mm: float  # ... with the frame found
    motions: int
    applied: bool
    link: str | None  # the link added to the robot (None: the URDF's camera link is used)

    @property
    def angle_rad(self) -> float:
        return float(np.linalg.norm(np.asarray(lie.log_so3(self.T_camera_odometry[:3, :3])).reshape(3)))

    @property
    def rpy(self) -> tuple[float, float, float]:
        """URDF roll, pitch, yaw of the rotation (R = Rz(yaw) Ry(pitch) Rx(roll))."""
        return tuple(float(v) for v in urdf.rpy_from_matrix(self.T_camera_odometry[:3, :3]))

    def describe(self) -> str:
        axis = np.asarray(lie.log_so3(self.T_camera_odometry[:3, :3])).reshape(3)
        axis = axis / (np.linalg.norm(axis) or 1.0)
        std = self.rot_std_rad[np.isfinite(self.rot_std_rad)]
        found = (f"the odometry's frame is turned {np.degrees(self.angle_rad):.1f} deg about "
                 f"({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f}) from {self.camera!r} (std "
                 f"{std.max() * 1e3 if std.size else 0:.2g} mrad; the "
                 f"phases' rotations agree to {self.rot_rms_found_mrad:.3g} mrad against "
                 f"{self.rot_rms_urdf_mrad:.3g} with the URDF's frame)")
        if self.rank < 3:
            found += (f"; the walk turns the camera about {'one axis' if self.rank == 2 else 'no axis'} only, "
                      "about which the URDF's frame is kept")
        if self.applied:
            return f"{found}: calibrating on it as the link {self.link!r}"
        if self.angle_rad > ALIGN_MIN_RAD:
            return (f"{found}, but it explains the motions only {self.explains:.2g}x better than the URDF's frame "
                    f"(a rolling or slipping sole biases it): the URDF's frame is kept")
        return f"{found}: within a bent mount's reach, left to the calibration"

    def to_json(self) -> dict:
        return {"camera": self.camera, "applied": self.applied, "link": self.link,
                "angle_mrad": self.angle_rad * 1e3, "rpy_rad": list(self.rpy),
                "rot_std_mrad": [v * 1e3 if np.isfinite(v) else None for v in self.rot_std_rad],
                "rank": self.rank, "motions": self.motions, "rot_rms_urdf_mrad": self.rot_rms_urdf_mrad,
                "rot_rms_found_mrad": self.rot_rms_found_mrad, "trans_rms_urdf_mm": self.trans_rms_urdf_mm,
                "trans_rms_found_mm": self.trans_rms_found_mm, "explains": self.explains}

    @property
    def explains(self) -> float:
        """How much better the frame found explains the motions than the URDF's: the larger of the rotation and
        translation residuals' ratios."""
        return max(self.rot_rms_urdf_mrad / max(self.rot_rms_found_mrad, 1e-12),
                   self.trans_rms_urdf_mm / max(self.trans_rms_found_mm, 1e-12))


def estimate(prep: Prepared, params: np.ndarray | None = None) -> OdometryFrame:
    """The odometry's frame from ``prep``'s walk, and whether it is to be applied.

    Only the rotation is taken: the closed form's translation absorbs the legs' kinematic errors (on a bent
    simulated DYROS-JET it is 18 mm off where the truth is 0), which the local fit then estimates jointly with the
    mount's offset; the rotation is what the local fit cannot reach."""
    A, B, _ = phase_motions(prep, params)
    camera = prep.robot.spec.camera
    if len(A) < 3:
        nan = float("nan")
        return OdometryFrame(camera, np.eye(4), np.full(3, np.inf), 0, nan, nan, nan, nan, len(A), False, None)
    fit = hand_eye.solve(A, B, MAX_ROT_STD_RAD)
    alpha = np.asarray(lie.log_so3(A[:, :3, :3])).reshape(-1, 3)
    beta = np.asarray(lie.log_so3(B[:, :3, :3])).reshape(-1, 3)
    urdf_rms = float(np.sqrt(np.mean((beta - alpha) ** 2))) * 1e3

    def trans_rms(R):  # the translation equations' residual at their best offset
        M, y = hand_eye.translation_equations(R, A, B)
        t = np.linalg.lstsq(M, y, rcond=None)[0]
        return float(np.sqrt(np.mean((y - M @ t) ** 2))) * 1e3

    T = np.eye(4)
    T[:3, :3] = fit.T_b_a[:3, :3]
    frame = OdometryFrame(camera, T, fit.rot_std_rad, fit.rank, urdf_rms, fit.rot_rms_rad * 1e3,
                          trans_rms(np.eye(3)), trans_rms(T[:3, :3]), len(A), False, None)
    # its undetermined part (a walk turning about one axis) is the URDF's
    applied = fit.angle_rad > ALIGN_MIN_RAD and frame.explains >= MIN_EXPLAINS
    frame = replace(frame, applied=applied,
                    link=link_name(prep.robot.spec, prep.robot.description.link_set) if applied else None)
    return frame


def mount_blocks(model) -> np.ndarray:
    """Parameter indices of the camera's mount: the blocks the last links of all chains share (above the
    pelvis; each leg's own blocks there are not the mount's)."""
    chains = list(model.chains.values())
    shared = set.intersection(*({b for b, _ in c.links[-1]} for c in chains))
    return np.array([6 * b + k for b in sorted(shared) for k in range(6)], int)


def refine(prep: Prepared, params: np.ndarray, frame: OdometryFrame, spec: RobotSpec) -> OdometryFrame:
    """The frame found again through the chain calibrated on it (``params`` on ``prep``'s robot, which has
    ``frame`` applied to ``spec``), its mount back at nominal: the nominal legs' errors bias the closed form's
    turn about an axis the walk does not turn across (fixed by translations) by tens of mrad, the calibrated legs'
    much less. The result is a frame of ``spec``'s camera link."""
    p = np.array(params, float)
    idx = mount_blocks(prep.model)
    p[idx] = prep.model.nominal[idx]
    again = estimate(prep, p)
    T = frame.T_camera_odometry @ again.T_camera_odometry
    return replace(again, camera=spec.camera, T_camera_odometry=T, applied=True, link=frame.link,
                   rot_rms_urdf_mrad=frame.rot_rms_urdf_mrad, trans_rms_urdf_mm=frame.trans_rms_urdf_mm)


def link_name(spec: RobotSpec, links=()) -> str:
    """The name of the odometry's frame as a link: ``<camera>_odometry``, numbered if the URDF (``links``) or the
    setup's added links have that name."""
    taken = {x.name for x in spec.add_links} | set(links)
    name = f"{spec.camera}_odometry"
    k = 1
    while name in taken:
        k += 1
        name = f"{spec.camera}_odometry{k}"
    return name


def apply(spec: RobotSpec, frame: OdometryFrame) -> RobotSpec:
    """``spec`` with the odometry's frame as a fixed link on the camera link, and that link as the camera."""
    if frame.link is None:
        raise ValueError("apply() takes a frame that estimate() chose to apply")
    link = FixedLink(frame.link, spec.camera, tuple(float(v) for v in frame.T_camera_odometry[:3, 3]), frame.rpy)
    return replace(spec, camera=link.name, add_links=(*spec.add_links, link))
