"""The options of poecal's jobs, their choices and defaults, validated on construction: one owner for every
front end (the command line reads its choices and defaults here). Standard library only, so that the command
line starts without loading numpy or CasADi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import InputError, option

__all__ = ["DEFAULT_EPSILON_M", "PAPER_NOISE_HALF_WIDTH_ROT_RAD", "PAPER_NOISE_HALF_WIDTH_TRANS_M",
           "PAPER_NOISE_STD_ROT_RAD", "PAPER_NOISE_STD_TRANS_M", "STRATEGIES", "ODOMETRY", "INTERPOLATIONS",
           "TIME_UNITS", "SOLVERS", "LOSSES", "DAMPING", "DEFAULT_MAX_STD", "PRIOR_GROUPS", "ESTIMATORS", "PATTERNS",
           "NOISE_PRESETS", "ODOMETRY_SCALE_RANGE", "ODOMETRY_FRAMES", "NOISE_RATIOS", "MAX_SOLE_DRIFT", "COMPLIANCE", "CONTACT", "PairOptions", "Settings"]

#: Support threshold of paper eq. 1 [m].
DEFAULT_EPSILON_M = 0.05
#: Rotations are compared with translations at this lever arm (about a leg's length): 1 mrad ~ 0.5 mm, in the
#: identifiability scale, the tied prior and every metre-equivalent poecal reports.
LEVER_M = 0.5
#: The paper's increment noise: uniform within +-0.1 mrad per rotation axis and +-0.2 mm per translation axis.
PAPER_NOISE_HALF_WIDTH_ROT_RAD = 1e-4
PAPER_NOISE_HALF_WIDTH_TRANS_M = 2e-4
#: ... as standard deviations per residual component (a uniform variable's std is its half-width / sqrt 3).
PAPER_NOISE_STD_ROT_RAD = PAPER_NOISE_HALF_WIDTH_ROT_RAD / math.sqrt(3)
PAPER_NOISE_STD_TRANS_M = PAPER_NOISE_HALF_WIDTH_TRANS_M / math.sqrt(3)
STRATEGIES = ("consecutive", "span", "anchored")
ODOMETRY = ("increment", "pose")
INTERPOLATIONS = ("cubic", "kernel")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
SOLVERS = ("gn", "lm", "ipopt")
LOSSES = ("l2", "huber", "cauchy")
DAMPING = ("identity", "link_length")
#: Truncation: a direction is identified when its predicted std is at most this (metre-equivalent). 3 mm
#: balances bias against variance best in seeded studies of random +-5 mm / +-10 mrad deformations.
DEFAULT_MAX_STD = 3e-3
PRIOR_GROUPS = ("tied", "component", "joint")
ESTIMATORS = ("evidence", "prior", "truncate")
PATTERNS = ("circle", "straight", "turn")
NOISE_PRESETS = ("none", "paper", "gaussian", "keyframe")
DEFAULT_NOISE_PRESET = "paper"
#: Joint compliance: off (rigid joints), on (every loaded joint), auto (the joints cross-validation keeps).
COMPLIANCE = ("off", "on", "auto")
#: A support sole moving with its measured wrench (:mod:`poecal.estimation.contact`): off, on, auto.
CONTACT = ("off", "on", "auto")


def _is_positive(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _finite(name: str, value, positive: bool = False, nonnegative: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and positive:
        ok = value > 0
    if ok and nonnegative:
        ok = value >= 0
    if not ok:
        need = "a positive" if positive else "a non-negative" if nonnegative else "a finite"
        raise InputError(f"{option(name)} is {value!r}; give {need} number")


#: The odometry scales a walk may be given or estimated at: beyond, the positions are in another unit.
ODOMETRY_SCALE_RANGE = (0.5, 2.0)


#: Where the odometry's frame comes from: ``auto`` found on the walk (applied when it is another frame), ``urdf``
#: the camera link itself.
ODOMETRY_FRAMES = ("auto", "urdf")
#: The ratio of rotation to translation noise: ``auto`` the walk's where the stated is far off, ``stated``.
NOISE_RATIOS = ("auto", "stated")


#: The highest degree of the support sole's turn within a phase that ``sole_drift`` takes.
MAX_SOLE_DRIFT = 3


@dataclass(frozen=True)
class PairOptions:
    """How a walk's logs become measurement pairs (support detection, synchronisation, pairing, weights)."""

    epsilon_m: float = DEFAULT_EPSILON_M  # support threshold of paper eq. 1
    strategy: str = "consecutive"
    max_span_s: float = 0.5  # span pairs: the longest baseline
    odometry: str = "increment"  # how the odometry's error behaves: per increment, or per pose (keyframes)
    interpolation: str = "cubic"
    bandwidth_s: float | None = None  # kernel smoothing; default two joint periods
    clock_offset_s: float = 0.0  # the camera clock's lag behind the joint clock
    contacts: tuple[str, str] | None = None  # joint-log columns of the left/right contact signals
    contact_threshold: float = 0.5
    min_phase_s: float = 0.0
    margin_s: float = 0.0
    odometry_scale: float = 1.0  # the odometry's translations are this many times the real ones (divided out)
    sole_drift: int = 0  # anchored pairs: the support sole's turn within a phase, a polynomial of this degree in time

    def __post_init__(self):
        _finite("epsilon_m", self.epsilon_m, positive=True)
        _finite("odometry_scale", self.odometry_scale, positive=True)
        if not ODOMETRY_SCALE_RANGE[0] <= self.odometry_scale <= ODOMETRY_SCALE_RANGE[1]:
            raise InputError(f"{option('odometry_scale')} {self.odometry_scale:g} is outside "
                             f"{ODOMETRY_SCALE_RANGE[0]:g}..{ODOMETRY_SCALE_RANGE[1]:g}: a camera whose translations "
                             "are off by more than that is in another unit (check the unit of the positions)")
        _finite("max_span_s", self.max_span_s, positive=True)
        _finite("clock_offset_s", self.clock_offset_s)
        _finite("contact_threshold", self.contact_threshold)
        _finite("min_phase_s", self.min_phase_s, nonnegative=True)
        _finite("margin_s", self.margin_s, nonnegative=True)
        if self.bandwidth_s is not None:
            _finite("bandwidth_s", self.bandwidth_s, positive=True)
        for name, value, choices in (("strategy", self.strategy, STRATEGIES), ("odometry", self.odometry, ODOMETRY),
                                     ("interpolation", self.interpolation, INTERPOLATIONS)):
            if value not in choices:
                raise InputError(f"unknown {option(name)} {value!r}; use one of {', '.join(choices)}")
        if self.strategy == "anchored" and self.odometry != "pose":
            raise InputError(f"anchored pairs model per-pose odometry noise: set {option('odometry', 'pose')} "
                             f"(for noise that accumulates per increment use {option('strategy', 'consecutive')})")
        if not (isinstance(self.sole_drift, int) and 0 <= self.sole_drift <= MAX_SOLE_DRIFT):
            raise InputError(f"{option('sole_drift')} {self.sole_drift!r}: give a degree 0..{MAX_SOLE_DRIFT} (0: the "
                             "sole stays put within a phase)")
        if self.sole_drift and self.strategy != "anchored":
            raise InputError(f"{option('sole_drift')} models the sole's turn against its pose at the phase's "
                             f"start: it needs {option('strategy', 'anchored')} (and {option('odometry', 'pose')})")
        if self.contacts is not None:
            object.__setattr__(self, "contacts", tuple(self.contacts))


@dataclass(frozen=True)
class Settings:
    """How a calibration is solved. The estimator follows from ``prior`` and ``max_std``: by default
    (``evidence``) a Gaussian prior on the joint-origin deviations whose scale the data choose; a given
    ``prior`` fixes its scale (``prior``); a given ``max_std`` truncates instead (``truncate``: directions
    whose std exceeds it stay at nominal, the prior's rows, if any, counting as data)."""

    solver: str = "gn"
    sigma_rot_rad: float = 1e-4  # measurement std per rotation component of a residual
    sigma_trans_m: float = 2e-4  # per translation component
    bounds: tuple[float, float] | None = None  # (trans_m, rot_rad): |p - nominal| box
    prior: tuple[float, float] | None = None  # (trans_m, rot_rad): std of a Gaussian prior at nominal
    loss: str = "l2"
    max_std: float | None = None  # truncation: identify a direction only if its std is at most this (m-eq)
    prior_groups: str = "tied"  # the data-chosen prior's scales: tied (one, metre-equivalent), component, joint
    damping_matrix: str = "identity"  # identity | link_length
    max_iterations: int = 50
    tolerance: float = 1e-12  # relative cost decrease and step size (metre-equivalent) to stop
    irls_iterations: int = 10
    compiled: bool = True  # use the compiled per-pair kernel (poecal.estimation.compiled) when a C compiler exists
    adaptive_noise: bool = True  # re-estimate the noise scale from the residuals and re-choose the rank
    noise_rounds: int = 16

    def __post_init__(self):
        for name, value, choices in (("solver", self.solver, SOLVERS), ("loss", self.loss, LOSSES),
                                     ("damping_matrix", self.damping_matrix, DAMPING)):
            if value not in choices:
                raise InputError(f"unknown {option(name)} {value!r}; use one of {', '.join(choices)}")
        if self.prior_groups not in PRIOR_GROUPS:
            raise InputError(f"unknown {option('prior_groups')} {self.prior_groups!r}; use one of "
                             f"{', '.join(PRIOR_GROUPS)}")
        for name in ("sigma_rot_rad", "sigma_trans_m", "tolerance") + (("max_std",) if self.max_std is not None
                                                                        else ()):
            if not _is_positive(getattr(self, name)):
                raise InputError(f"{option(name)} is {getattr(self, name)!r}; give a positive finite number")
        for name in ("max_iterations", "irls_iterations", "noise_rounds"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise InputError(f"{option(name)} is {v!r}; give a positive whole number")
        if self.bounds is not None and self.solver != "ipopt":
            raise InputError(f"bounds need {option('solver', 'ipopt')} (Gauss-Newton and LM are unconstrained)")
        for name, v in (("bounds", self.bounds), ("prior", self.prior)):
            if v is not None and not (len(v) == 2 and all(_is_positive(x) for x in v)):
                raise InputError(f"{option(name)} must be a positive length and angle, got {v}")

    @property
    def estimator(self) -> str:
        """``evidence`` (the default), ``prior`` (a fixed prior scale) or ``truncate``."""
        if self.max_std is not None:
            return "truncate"
        return "prior" if self.prior is not None else "evidence"
