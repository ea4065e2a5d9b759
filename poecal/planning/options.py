"""The options of a calibration motion plan and the bounds of what one plan may ask of the machine.
"""

from __future__ import annotations

import numpy as np
from dataclasses import dataclass, field

from ..errors import InputError
from ..options import DEFAULT_EPSILON_M, PAPER_NOISE_STD_ROT_RAD, PAPER_NOISE_STD_TRANS_M
from ..walking.motion import Feet

__all__ = ['PAPER_NOISE', 'DESIGN_PRIOR', 'SAMPLED_MARGIN', 'MIN_EXCITE_S', 'MAX_PLAN_S', 'MAX_RATE_HZ', 'MAX_DESIGN_RATE_HZ', 'MAX_SEGMENT_S', 'MAX_LIMIT_MARGIN_RAD', 'PlanOptions']


#: The paper's increment noise as the design's per-component std (rad, m).
PAPER_NOISE = (PAPER_NOISE_STD_ROT_RAD, PAPER_NOISE_STD_TRANS_M)
#: The design prior: uniform +-5 mm / +-10 mrad deviations, as std.
DESIGN_PRIOR = (5e-3 / np.sqrt(3), 1e-2 / np.sqrt(3))


#: The nonlinear excite constraints (balance, clearance) hold at samples; their margins are widened by this factor
#: so that they also hold between samples (the checks measure the written motion at its own rate against the
#: options' margins); a phase whose joint values, speeds or accelerations break a bound between its samples is
#: planned again with theirs widened too.
SAMPLED_MARGIN = 1.25


#: The shortest excitation phase a plan schedules (s).
MIN_EXCITE_S = 2.0


#: The longest motion one plan makes [s]: a 600 s plan takes over an hour to design on a laptop core.
MAX_PLAN_S = 600.0


#: The rates a plan samples at most [Hz] (motion.csv, the camera).
MAX_RATE_HZ = 1000.0


MAX_DESIGN_RATE_HZ = 100.0


#: A transfer or lift slowed beyond this (or the plan's duration) means speed bounds in the wrong unit.
MAX_SEGMENT_S = 60.0


#: A limit margin this large leaves no range on common joints (a knee's range is about 2.5 rad).
MAX_LIMIT_MARGIN_RAD = 0.5


@dataclass(frozen=True)
class PlanOptions:
    duration_s: float = 60.0
    rate_hz: float = 100.0  # motion.csv
    camera_rate_hz: float = 30.0  # the odometry the design assumes
    design_rate_hz: float = 10.0  # the pairs of the optimiser's objective (the design adds the camera's own)
    excite_s: float = 6.0  # about; the phases fill each stance
    stance_s: float = 30.0  # about: how long the robot stands on one foot (with its transfer and lifts)
    transfer_s: float = 1.2
    lift_s: float = 0.6
    lift_m: float | None = None  # default: the support threshold + 3 cm
    velocity_rad_s: float = 1.0
    acceleration_rad_s2: float = 4.0
    limit_margin_rad: float = 0.05
    # each joint's torque (the bodies' masses with their accelerations) within this share of its URDF effort: the
    # rest is the balance controller's and the servos' (plans that asked 1.0-1.5x fell under physics)
    effort_share: float = 0.8
    clearance_m: float = 0.02
    # the swing sole's corners at most this share of the straight-leg height over the support sole's plane: a
    # swing leg the optimiser is free to raise kicks (60 s plans lifted the foot 1.2 m on G1, 1.6 m on TALOS)
    swing_height: float = 0.4
    epsilon_m: float = DEFAULT_EPSILON_M  # the support detection the motion must satisfy (paper eq. 1)
    feet: Feet = field(default_factory=Feet)
    crouch: float = 0.92  # pelvis height over the soles, as a share of the straight-leg height
    bases: int = 5
    samples_per_s: float = 12.0  # constraint samples (sampled_rate_margin and SAMPLED_MARGIN cover between them)
    noise: tuple[float, float] = PAPER_NOISE  # rad, m per residual component
    prior: tuple[float, float] = DESIGN_PRIOR  # m, rad
    max_iterations: int = 150
    refine_passes: int = 1  # after the sequential design: passes re-optimising each phase knowing all the others
    # the sequential design's IPOPT iterations for a phase the refinement re-optimises from where it stopped (all
    # but the last, with refine_passes): the first stance's phases are judged while the other leg's unknowns
    # dominate the criterion, and gain their share only when refined knowing the rest
    draft_iterations: int = 50
    candidates: int = 40  # postures tried for each excitation phase's destination
    pool: int = 1000  # feasible postures drawn per foot at most (a plan draws ``candidates`` for each phase)
    walk_weight: float = 1.0  # the criterion: random configurations, plus this much of walking (both vs nominal)
    seed: int = 0

    def __post_init__(self):
        for name in ("swing_height", "limit_margin_rad", "clearance_m", "epsilon_m"):  # numbers before any comparison
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise InputError(f"plan option {name} is {v!r}; give a finite number")
        for name in ("duration_s", "rate_hz", "camera_rate_hz", "design_rate_hz", "excite_s", "stance_s", "transfer_s",
                     "lift_s", "velocity_rad_s", "acceleration_rad_s2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
                    np.isfinite(v) and v > 0):
                raise InputError(f"plan option {name} is {v!r}; give a positive number")
        for name in ("max_iterations", "draft_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise InputError(f"plan option {name} is {v!r}; give a positive number of iterations")
        for name in ("candidates", "pool"):  # a destination needs a posture to choose from
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, np.integer)) and v >= 1):
                raise InputError(f"plan option {name} is {v!r}; give a positive number of postures")
        if isinstance(self.refine_passes, bool) or not (isinstance(self.refine_passes, int)
                                                          and self.refine_passes >= 0):
            raise InputError(f"plan option refine_passes is {self.refine_passes!r}; give 0 or more passes")
        if self.rate_hz < 100:
            raise InputError(f"plan option rate_hz is {self.rate_hz:g}; a motion is written at 100 Hz or more")
        # what the machine can do, checked before any work (the planner's time grows with the duration, its
        # samples with the rates)
        for name, top, why in (("duration_s", MAX_PLAN_S, "plan several shorter motions and walk them in turn"),
                               ("rate_hz", MAX_RATE_HZ, "a motion is executed at a servo rate of at most 1 kHz"),
                               ("camera_rate_hz", MAX_RATE_HZ, "the odometry the design assumes"),
                               ("design_rate_hz", MAX_DESIGN_RATE_HZ, "the objective's pairs; the camera's own "
                                                                      "pairs are added")):
            if getattr(self, name) > top:
                raise InputError(f"plan option {name} is {getattr(self, name):g}; at most {top:g} ({why})")
        room = min(self.feet.length_m, self.feet.width_m) / 2  # the balance margin, widened at the samples, must
        if SAMPLED_MARGIN * self.feet.com_margin_m >= room:  # leave the sole some area (else IPOPT is infeasible)
            raise InputError(f"plan option --balance-margin {self.feet.com_margin_m:g} m ({SAMPLED_MARGIN:g}x at the "
                             f"constraint samples) leaves no room on a sole {self.feet.length_m:g} x "
                             f"{self.feet.width_m:g} m (--sole); give a balance margin below "
                             f"{room / SAMPLED_MARGIN:.3g} m or a larger --sole")
        if not 0 < self.swing_height <= 2:
            raise InputError(f"plan option --swing-height {self.swing_height!r}: give a share of the straight-leg "
                             "height above 0 and at most 2")
        if isinstance(self.effort_share, bool) or not isinstance(self.effort_share, (int, float, np.integer,
                                                                                      np.floating)) \
                or not (np.isfinite(self.effort_share) and 0 < self.effort_share <= 1):
            raise InputError(f"plan option --effort-share {self.effort_share!r}: give a share of each joint's URDF "
                             "effort above 0 and at most 1")
        if not (0 <= self.limit_margin_rad < MAX_LIMIT_MARGIN_RAD):
            raise InputError(f"plan option limit_margin_rad is {self.limit_margin_rad:g} rad; give a margin from 0 "
                             f"to {MAX_LIMIT_MARGIN_RAD:g} rad inside each joint limit")

    @property
    def lift(self) -> float:
        return self.lift_m if self.lift_m is not None else self.epsilon_m + 0.03
