"""Did the support sole stay put? A per-phase test of the paper's fixed-sole hypothesis (eq. 1).

Through a chain, every frame of a single-support phase gives the support sole's pose relative to the phase's first
frame, ``S_k = g(q_0) dg_k g(q_k)^-1`` (``g`` sole -> camera, ``dg_k`` the odometry's motion from the first frame):
the identity while the sole stays put and the chain is right. A phase whose sole turns by more than
:data:`TURN_RAD` or shifts by more than :data:`SHIFT_M` (and by more than the odometry's own noise could make it)
rolled or slipped: it is named, with its size, in the summary and in a warning. Through the nominal chain of a
robot bent by millimetres the sole seems to move by a fraction of a millimetre; rolling feet move it by
tens of mrad (the real iCub walk: 20-57 mrad per stance; a deformed TALOS under MuJoCo: 16-26 mrad, its foot
landing tilted on an edge and settling flat under the load).

>>> import numpy as np
>>> from poecal.geometry import lie
>>> S = np.stack([np.asarray(lie.exp([0.0, 0.02 * k, 0.0, 0.0, 0.0, 0.0])) for k in range(6)])
>>> turn, shift = sole_excursion(S)
>>> round(turn * 1e3, 1), round(shift * 1e3, 1)
(100.0, 0.0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import lie
from ..geometry.chain import rigid_inverse
from ..walking import pairs as pairs_mod
from .pipeline import Prepared, anchored_pairs, first_frame_poses

__all__ = ["TURN_RAD", "SHIFT_M", "SHIFT_NOMINAL_M", "NOISE_FACTOR", "PhaseMotion", "sole_excursion", "sole_poses",
           "shift_limit_m", "phases", "moved_phases", "describe"]

#: A support sole that turns more than this within a phase rolled or slipped (the fixed-sole model fails). A
#: still sole seems to turn by up to 2 mrad through the nominal chain of a robot bent by +-5 mm / +-10 mrad
#: (DYROS-JET, TALOS, G1, three patterns, two robots each), 0.6 mrad through the calibrated one.
TURN_RAD = 0.005
#: ... or shifts more than this, through a calibrated chain (a still sole: up to 1.5 mm, the sole link being
#: invisible to relative poses) ...
SHIFT_M = 0.002
#: ... or through the nominal chain (a still sole: up to 3 mm on those robots).
SHIFT_NOMINAL_M = 0.005
#: The excursion must also exceed this many times what the odometry's noise makes of a still sole.
NOISE_FACTOR = 4.0


@dataclass(frozen=True)
class PhaseMotion:
    """The support sole's excursion in one single-support phase."""

    phase: int
    foot: str
    t_start_s: float  # camera clock, from the log's first pose
    t_end_s: float
    frames: int
    turn_mrad: float  # largest turn from its pose at the phase's first frame
    shift_mm: float  # largest shift of its origin
    moved: bool  # beyond TURN_RAD / the shift limit and beyond the noise

    def to_json(self) -> dict:
        return {"phase": self.phase, "foot": self.foot, "t_start_s": self.t_start_s, "t_end_s": self.t_end_s,
                "frames": self.frames, "turn_mrad": self.turn_mrad, "shift_mm": self.shift_mm, "moved": self.moved}


def sole_excursion(S: np.ndarray) -> tuple[float, float]:
    """``(turn_rad, shift_m)``: the largest rotation angle and origin shift of (N, 4, 4) sole poses ``S`` relative
    to the first."""
    S = np.asarray(S).reshape(-1, 4, 4)
    rel = np.linalg.inv(S[0]) @ S
    turn = np.linalg.norm(np.asarray(lie.log_so3(rel[:, :3, :3])).reshape(-1, 3), axis=1)
    return float(turn.max()), float(np.linalg.norm(rel[:, :3, 3], axis=1).max())


def sole_poses(table: pairs_mod.PairTable, model, params: np.ndarray | None = None):
    """Per single-support phase of anchored pairs ``table``: ``(phase, foot, pairs, S)``, ``S`` (N, 4, 4) the
    support sole's pose at each frame relative to the phase's first, ``g(q_0) dg_k g(q_k)^-1`` through the
    ``model``'s chain at ``params`` (default nominal)."""
    S_all = np.empty((len(table.foot), 4, 4))
    for foot in np.unique(table.foot):  # one batched FK per foot: the link factors once, not per phase
        rows = np.flatnonzero(table.foot == foot)
        chain = model.chains[str(foot)]
        qa, qb, dg = table.select(rows).arrays(chain.joint_names)
        Ga = first_frame_poses(chain, table.frame_a[rows], qa, params)
        S_all[rows] = Ga @ dg @ rigid_inverse(chain.fk(qb, params).reshape(-1, 4, 4))
    order = np.argsort(table.phase, kind="stable")  # each phase's rows in their order, found once (not per phase)
    phases, starts = np.unique(table.phase[order], return_index=True)
    for ph, rows in zip(phases, np.split(order, starts[1:])):
        sel = table.select(rows)
        yield int(ph), str(sel.foot[0]), sel, S_all[rows]


def phases(prep: Prepared, params: np.ndarray | None = None, noise_rot_rad: float = 0.0,
           noise_trans_m: float = 0.0) -> list[PhaseMotion]:
    """Each single-support phase's sole excursion through the chains at ``params`` (default nominal, judged
    against :data:`SHIFT_NOMINAL_M`, else :data:`SHIFT_M`); ``noise_*``: the odometry's per-pose noise std per
    component (what a still sole's excursion can reach)."""
    shift_limit = shift_limit_m("nominal" if params is None else "calibrated")
    out, t0 = [], float(prep.poses.time_s[0])
    stances = list(sole_poses(anchored_pairs(prep), prep.model, params))
    # the lever from the camera to the sole at each stance's first frame, one batched FK per foot
    lever = {}
    for foot in {f for _, f, _, _ in stances}:
        chain = prep.model.chains[foot]
        mine = [(ph, sel) for ph, f, sel, _ in stances if f == foot]
        q0 = np.stack([sel.arrays(chain.joint_names)[0][0] for _, sel in mine])
        reach = np.linalg.norm(chain.fk(q0, params).reshape(-1, 4, 4)[:, :3, 3], axis=1)
        lever.update({ph: float(r) for (ph, _), r in zip(mine, reach)})
    # every frame's pose relative to its stance's first, turned and shifted, in one batch (as sole_excursion)
    rel = np.concatenate([np.linalg.inv(S[0]) @ S for *_, S in stances]) if stances else np.zeros((0, 4, 4))
    turns = np.linalg.norm(np.asarray(lie.log_so3(rel[:, :3, :3])).reshape(-1, 3), axis=1)
    shifts = np.linalg.norm(rel[:, :3, 3], axis=1)
    ends = np.cumsum([len(S) for *_, S in stances])
    for (ph, foot, sel, S), end in zip(stances, ends):
        turn, shift = float(turns[end - len(S): end].max()), float(shifts[end - len(S): end].max())
        # a still sole's excursion from two poses' noise (sqrt 2 x sqrt 3 components), at NOISE_FACTOR std (the
        # largest of tens of frames'): the camera's rotation noise reaches the sole through the chain's lever
        noise_turn = NOISE_FACTOR * np.sqrt(6.0) * noise_rot_rad
        noise_shift = NOISE_FACTOR * np.sqrt(6.0) * (noise_trans_m + noise_rot_rad * lever[ph])
        moved = (turn > max(TURN_RAD, noise_turn)) or (shift > max(shift_limit, noise_shift))
        out.append(PhaseMotion(ph, foot, float(sel.t_a_s[0]) - t0, float(sel.t_b_s.max()) - t0, len(sel),
                               turn * 1e3, shift * 1e3, bool(moved)))
    return out


def shift_limit_m(through: str) -> float:
    """The shift limit through the ``nominal`` or the ``calibrated`` chain."""
    return SHIFT_NOMINAL_M if through == "nominal" else SHIFT_M


def moved_phases(motions: list[PhaseMotion]) -> list[PhaseMotion]:
    return [m for m in motions if m.moved]


def describe(motions: list[PhaseMotion]) -> str | None:
    """One line naming the phases whose sole moved, or None when it stayed put in all."""
    moved = moved_phases(motions)
    if not moved:
        return None
    worst = max(moved, key=lambda m: m.turn_mrad)
    times = ", ".join(f"{m.t_start_s:.2f}-{m.t_end_s:.2f} s" for m in moved[:4]) + (", ..." if len(moved) > 4 else "")
    return (f"the support sole moved within {len(moved)} of {len(motions)} single-support phases (turned up to "
            f"{worst.turn_mrad:.0f} mrad, shifted up to {max(m.shift_mm for m in moved):.1f} mm; {times}): it "
            "rolled or slipped there, which the fixed-sole model does not describe (summary.json sole_motion)")
