"""Why no calibration from one walk can promise "never worse than nominal" on the next motion: a measured proof.

Every estimator is a function of the data. If two bent robots produce training walks that no test can tell apart,
an estimator returns (in distribution) the same model for both. This script builds such a pair for the case where
the circle calibration hurts the turn (DYROS-JET, its Table I deformation, ``studies/generalisation.py``):

1. ``J_turn``: how the turn's relative poses (positions, mm) move with each parameter; ``A_circle``: how the
   circle's camera increments move, whitened by the odometry's noise (0.1 mrad, 0.2 mm per axis, Gaussian).
2. Calibrate on the circle of robot A (Table I) -> the move ``d_hat`` from nominal.
3. Twins of A, ``A + D``: ``D`` by least squares so that the twin's turn error at nominal is ``-J_turn d_hat``
   (bad twin: the calibration doubles it) or ``+J_turn d_hat`` (good twin: the calibration removes it), while
   ``A_circle D`` stays small (weight ``W``) and ``D`` stays a bend no larger than A's (ridge ``RIDGE``).
4. Checked exactly, without linearising: the twins' noise-free circle odometry differs by a whitened distance
   ``d`` (over every increment, ``|log(dg_bad^-1 dg_good)|^2 / sigma^2`` summed); both robots' joint logs are the
   same, so by the Neyman-Pearson lemma the most powerful test between them at a 5 % false alarm detects the
   difference with probability at most ``Phi(d - 1.645)`` (Gaussian increment noise). Each twin's circle is
   simulated with the same noise draw and calibrated as A's was, and the turn's error measured against its own
   truth, as a ratio to nominal; then one model for both, nominal moved by ``alpha d_hat``.

Measured (seeds 1-3): the twins' calibrations agree with A's to ~0.1 mm / 0.25 mrad; the bad twin's turn gets worse
by 1.56-1.65x, the good twin's better (0.30-0.35x), the circles 0.82-0.88 sigma apart (power <= 0.21-0.22); any
alpha from 0.1 to 1 makes the bad twin worse and the good one better. An estimator that improves the turn on these
data moves its prediction; a move along the data's direction is paid by the bad twin, and the same construction
with any other move builds its own bad twin (the turn's prediction reaches directions the circle does not
determine). So "never above nominal on another pattern, and below nominal on average" cannot be promised for
motions the training walk does not determine; ``poecal validate`` says which case a new motion is, and
``poecal plan`` designs a motion that determines them.

    python studies/generalisation_bound.py [SEED ...]
"""

from __future__ import annotations

import math
import sys
import warnings

import numpy as np

from poecal import datasets
from poecal import simulate as S
from poecal.errors import PoecalWarning
from poecal.estimation import evaluate, pipeline, solve
from poecal.geometry import lie
from poecal.geometry.robot import Robot

SIGMA_ROT_RAD, SIGMA_TRANS_M = 1e-4, 2e-4  # the Gaussian preset's per-axis increment noise
BEND_ROT_RAD, BEND_TRANS_M = 0.010, 0.005  # the random deformations' half range
W = 30.0  # weight of the circle's data change against the turn's target
RIDGE = 3.0  # ... and of the twin's size, per bend unit
SHRINK = (0.1, 0.25, 0.5, 1.0)  # models tried on both twins: nominal + alpha * A's calibration move
Z_ALPHA = 1.6448536269514722  # the 95 % quantile of the standard normal


def relative_positions_mm(robot: Robot, pairs: dict, params: np.ndarray) -> np.ndarray:
    """The positions (mm) of ``g(q_a)^-1 g(q_b)`` for each foot's pairs (``pairs[foot] = (q_a, q_b)``)."""
    out = []
    for foot, (qa, qb) in pairs.items():
        chain = robot.model.chains[foot]
        out.append((np.linalg.inv(chain.fk(qa, params)) @ chain.fk(qb, params))[:, :3, 3].ravel() * 1e3)
    return np.concatenate(out)


def circle_increments(robot: Robot, pairs: dict, params: np.ndarray) -> np.ndarray:
    """The consecutive within-phase increments ``log(g(q_a)^-1 g(q_b))``, whitened by the noise."""
    out = []
    for foot, (qa, qb) in pairs.items():
        chain = robot.model.chains[foot]
        xi = np.asarray(lie.log(np.linalg.inv(chain.fk(qa, params)) @ chain.fk(qb, params)))
        out.append((xi / np.r_[[SIGMA_ROT_RAD] * 3, [SIGMA_TRANS_M] * 3]).ravel())
    return np.concatenate(out)


def jacobian(f, p0: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Central differences of ``f`` at ``p0``, per parameter step ``1e-4 scale``."""
    cols = []
    for k in range(p0.size):
        h = np.zeros_like(p0)
        h[k] = 1e-4 * scale[k]
        cols.append((f(p0 + h) - f(p0 - h)) / (2 * h[k]))
    return np.column_stack(cols)


def pairs_of(sim, how: str) -> dict:
    out = {}
    for foot in ("left", "right"):
        chain = sim.robot.model.chains[foot]
        cols = [sim.robot.joint_names.index(j) for j in chain.joint_names]
        if how == "consecutive":
            st = np.asarray(sim.stance) == foot
            idx = np.flatnonzero(st[:-1] & st[1:])
            idx = np.c_[idx, idx + 1]
        else:
            idx = evaluate.within_phase_pairs(sim.stance, sim.camera_time_s, foot)
            idx = idx[:: max(1, len(idx) // 400)]
        out[foot] = (sim.truth_q[idx[:, 0]][:, cols], sim.truth_q[idx[:, 1]][:, cols])
    return out


def whitened_distance(a: "S.Simulation", b: "S.Simulation") -> float:
    """The noise-free camera increments of two walks with the same joint log, their difference whitened."""
    Ta, Tb = a.truth_T_world_camera, b.truth_T_world_camera
    inc_a = np.linalg.inv(Ta[:-1]) @ Ta[1:]
    inc_b = np.linalg.inv(Tb[:-1]) @ Tb[1:]
    xi = np.asarray(lie.log(np.linalg.inv(inc_a) @ inc_b))
    return float(np.linalg.norm(xi / np.r_[[SIGMA_ROT_RAD] * 3, [SIGMA_TRANS_M] * 3]))


def calibrate(robot: Robot, sim) -> np.ndarray:
    prep = pipeline.prepare_logs(robot, sim.joint_log(), sim.pose_log())
    return solve.fit(prep.model, prep.observations, solve.Settings()).params


def turn_ratio(robot: Robot, turn, params) -> float:
    nominal = evaluate.walk_errors(turn, robot.model.nominal)[0].mean()
    return float(evaluate.walk_errors(turn, params)[0].mean() / nominal)


def run(seed: int) -> dict:
    robot = Robot.load(datasets.robot_spec("dyros_jet"))
    nominal, actual = robot.model.nominal, robot.actual_parameters()
    scale = np.tile(np.r_[[BEND_ROT_RAD] * 3, [BEND_TRANS_M] * 3], nominal.size // 6)
    noise = S.Noise.preset("gaussian")
    gait = {p: S.Gait(duration_s=15, pattern=p) for p in ("circle", "turn")}

    def walks(truth):
        return (S.simulate(robot, gait["circle"], noise, seed=seed, actual=truth),
                S.simulate(robot, gait["turn"], S.Noise.preset("none"), seed=50 + seed, actual=truth))

    circle, turn = walks(actual)
    d_hat = calibrate(robot, circle) - nominal
    J_turn = jacobian(lambda p: relative_positions_mm(robot, pairs_of(turn, "within"), p), nominal, scale)
    A_circle = jacobian(lambda p: circle_increments(robot, pairs_of(circle, "consecutive"), p), nominal, scale)
    delta = actual - nominal
    out = {"seed": seed, "A": {"turn_ratio": turn_ratio(robot, turn, nominal + d_hat),
                               "bend_max": float(np.abs(delta / scale).max())}}
    walks_of = {}
    for name, sign in (("bad twin", -1.0), ("good twin", +1.0)):
        M = np.vstack([J_turn, W * A_circle, RIDGE * np.diag(1 / scale)])
        rhs = np.r_[sign * J_turn @ d_hat - J_turn @ delta, np.zeros(A_circle.shape[0] + delta.size)]
        twin = actual + np.linalg.lstsq(M, rhs, rcond=None)[0]
        c2, t2 = walks_of[name] = walks(twin)
        p2 = calibrate(robot, c2)
        moved = (p2 - nominal - d_hat).reshape(-1, 6)
        out[name] = {"turn_ratio": turn_ratio(robot, t2, p2), "bend_max": float(np.abs((twin - nominal) / scale).max()),
                     "estimate_moved_mm": float(np.abs(moved[:, 3:]).max() * 1e3),
                     "estimate_moved_mrad": float(np.abs(moved[:, :3]).max() * 1e3)}
    d = whitened_distance(walks_of["bad twin"][0], walks_of["good twin"][0])
    out["pair"] = {"distance": d, "power_bound": 0.5 * math.erfc(-(d - Z_ALPHA) / math.sqrt(2))}
    # one model for both (the data cannot tell them apart): A's calibration shrunk toward nominal by alpha
    out["pair"]["shrunk"] = {}
    for alpha in SHRINK:
        th = nominal + alpha * d_hat
        out["pair"]["shrunk"][alpha] = tuple(turn_ratio(robot, walks_of[n][1], th) for n in ("bad twin", "good twin"))
    return out


def main(argv: list[str]) -> int:
    warnings.simplefilter("ignore", PoecalWarning)
    if not all(a.isdigit() for a in argv):
        print(f"generalisation_bound: seeds are whole numbers >= 0, got {' '.join(argv)}", file=sys.stderr)
        return 2
    seeds = [int(a) for a in argv] or [1, 2, 3]
    print("DYROS-JET, Table I deformation, calibrated on a 15 s circle (Gaussian noise 0.1 mrad / 0.2 mm), "
          "tested on a 15 s turn; error / nominal")
    for seed in seeds:
        r = run(seed)
        p = r["pair"]
        print(f"seed {seed}: robot A (Table I, bend {r['A']['bend_max']:.2f} of the random range) "
              f"{r['A']['turn_ratio']:.3f}")
        for name in ("bad twin", "good twin"):
            t = r[name]
            print(f"  {name}: {t['turn_ratio']:.3f} (bend {t['bend_max']:.2f}; its calibration within "
                  f"{t['estimate_moved_mm']:.3f} mm / {t['estimate_moved_mrad']:.3f} mrad of A's)")
        print(f"  the twins' circle odometry {p['distance']:.2f} sigma apart: a 5 % test tells them apart with "
              f"probability <= {p['power_bound']:.3f}")
        print("  one model for both, nominal + alpha (A's calibration - nominal): alpha bad / good twin " +
              ", ".join(f"{a:g}: {b:.3f} / {g:.3f}" for a, (b, g) in p["shrunk"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
