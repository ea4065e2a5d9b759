"""Watching a calibrated robot walk: a streaming estimator with change detection, one support phase at a time.

A calibrated model ``p_ref`` (with its covariance ``C``) and the odometry's noise are the constant
:class:`Monitor`; a fixed-size :class:`MonitorState` is the working data (Pinocchio's model / data split). For
each single-support phase, its pairs ``(q_a, q_b, dg)`` (the same pairs as ``poecal calibrate``) give, about the
model the monitor currently trusts, the whitened residuals ``r`` and Jacobian ``J``:

- **the score test** (Rao's test for a change of the parameters): over the last ``n`` phases, for each ``n``
  of ``windows`` (a short window reacts to a large change, a long one sees a small one; the false-alarm rate
  is shared among them),
  ``g = -J^T r`` and ``F = J^T J`` summed; in prior-scaled coordinates the directions the window determines
  (an eigenvalue of ``T F T`` above ``min_information``, ``T`` the prior's std) carry ``z = V^T T g``, whose
  covariance without a change is ``L + L V^T T^-1 C T^-1 V L`` (the noise, and the calibration's own
  uncertainty); ``statistic = z^T cov^-1 z`` is chi-square with ``dof`` = their number, and an alarm is raised
  when it exceeds the ``1 - false_alarm`` quantile. On an alarm the window's own least-squares change
  ``delta = T V L^-1 z`` names the joints whose origins moved (a block whose change is significant, at least
  ``name_sigma`` of its std);
- **the re-estimation** after an alarm: Gauss-Newton in information form on the phases since the alarm, the
  model before the alarm as the prior mean with the prior's std (``H = sum J^T J``, ``h = sum J^T (J p_k -
  r_k)`` at each phase's linearisation point ``p_k``, ``p = (H + D^-1)^-1 (h + D^-1 p_prior)``), optionally
  forgetting old phases by ``forgetting``. While it re-estimates, the test compares the phases against the
  latest estimate.

Memory is ``O(max(windows) P^2)`` and each phase costs one residual evaluation of its pairs and a few P x P solves,
whatever the length of the walk.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..geometry.chain import Model, is_rotation
from . import residual

__all__ = ["NAME_SIGMA", "Monitor", "MonitorState", "PhaseReport", "chi2_threshold", "change_parts", "phase_terms",
           "score_test",
           "joint_blocks", "noise_scale", "update"]

#: Joint-origin blocks whose estimated change is at least this many std are named on an alarm.
NAME_SIGMA = 3.0


@dataclass(frozen=True, eq=False)
class Monitor:
    """What does not change while the robot walks: the calibrated model and the test's settings."""

    model: Model
    p_ref: np.ndarray  # the calibrated parameters (the model's layout)
    covariance: np.ndarray  # (P, P) of p_ref
    w: np.ndarray  # (6,) whitening 1/std per residual component (rotation, translation)
    prior_std: np.ndarray  # (P,) the re-estimation's prior std about the model before a change
    false_alarm: float = 1e-4  # per phase, shared by the windows (Bonferroni)
    windows: tuple[int, ...] = (5, 20, 80)  # phases in each test: quick for large changes, long for small ones
    min_information: float = 3.0  # a direction enters the test when the window determines it this well
    forgetting: float = 1.0  # per phase, in the re-estimation
    min_phases_between_alarms: int = 5
    # the odometry's translations over the real ones, as calibrated: the pairs the Python monitor is given are
    # already divided by it (the walking pipeline); the generated C divides the raw dg it is given
    odometry_scale: float = 1.0

    def __post_init__(self):
        if not (0 < self.false_alarm < 1):
            raise ValueError(f"false_alarm {self.false_alarm} is not a probability")
        if not self.windows or min(self.windows) < 1:
            raise ValueError("every window holds at least one phase")

    @property
    def n_params(self) -> int:
        return self.model.n_params

    @property
    def ring(self) -> int:
        return max(self.windows)


@dataclass(eq=False)
class MonitorState:
    """The fixed-size working data of a :class:`Monitor`."""

    p: np.ndarray  # the model the test trusts now
    p_prior: np.ndarray  # the re-estimation's prior mean (the model before the last alarm)
    H: np.ndarray  # (P, P) re-estimation information since the last alarm
    h: np.ndarray  # (P,)
    scores: np.ndarray  # (ring, P) the last phases' g
    information: np.ndarray  # (ring, P, P) the last phases' F
    sum_g: np.ndarray = None  # (len(windows), P) running sums over each window
    sum_F: np.ndarray = None  # (len(windows), P, P)
    filled: int = 0  # phases in the ring
    slot: int = 0
    phases: int = 0
    alarms: int = 0
    since_alarm: int = -1  # phases since the last alarm (-1: none yet)

    @classmethod
    def start(cls, monitor: Monitor) -> "MonitorState":
        P = monitor.n_params
        W = len(monitor.windows)
        return cls(monitor.p_ref.copy(), monitor.p_ref.copy(), np.zeros((P, P)), np.zeros(P),
                   np.zeros((monitor.ring, P)), np.zeros((monitor.ring, P, P)), np.zeros((W, P)),
                   np.zeros((W, P, P)))

    def push(self, windows: tuple[int, ...], g: np.ndarray, F: np.ndarray) -> None:
        """A new phase into the ring and every window's running sums (the phase leaving each window out)."""
        ring = self.scores.shape[0]
        for i, n in enumerate(windows):
            old = (self.slot - n) % ring  # n phases ago: it leaves the window now (zeros while not yet filled)
            self.sum_g[i] -= self.scores[old]
            self.sum_F[i] -= self.information[old]
        self.scores[self.slot], self.information[self.slot] = g, F
        self.sum_g += g
        self.sum_F += F
        self.slot = (self.slot + 1) % ring
        self.filled = min(self.filled + 1, ring)
        self.phases += 1

    def clear(self) -> None:
        for a in (self.scores, self.information, self.sum_g, self.sum_F):
            a[:] = 0.0
        self.filled = 0

    @property
    def recalibrating(self) -> bool:
        return self.since_alarm >= 0


@dataclass(frozen=True)
class PhaseReport:
    """The test of one phase: its statistic against the threshold, and on an alarm what changed."""

    statistic: float
    threshold: float
    dof: int
    alarm: bool
    changed_joints: tuple[str, ...] = ()
    change: dict = field(default_factory=dict)  # joint -> estimated change (mm-equivalent norm of its block)
    window: int = 0  # phases of the test reported
    change_parts: dict = field(default_factory=dict)  # joint -> (rotation mrad, translation mm) of its change


def chi2_threshold(dof: int, false_alarm: float) -> float:
    """The ``1 - false_alarm`` quantile of the chi-square distribution with ``dof`` degrees of freedom.

    >>> round(chi2_threshold(1, 0.05), 3)
    3.841
    """
    from scipy.stats import chi2

    return float(chi2.isf(false_alarm, dof)) if dof > 0 else np.inf


def phase_terms(monitor: Monitor, q_a: dict, q_b: dict, dg: dict, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(g = -J^T r, F = J^T J)`` of one phase's pairs ``{chain: arrays}``, whitened, at ``p``."""
    P = monitor.n_params
    g, F = np.zeros(P), np.zeros((P, P))
    for name, qa in q_a.items():
        if qa.shape[0] == 0:
            continue
        r, J = residual.relative_residuals(monitor.model.chains[name], qa, q_b[name], dg[name], p)
        rw = r * monitor.w
        Jw = (J * monitor.w[None, :, None]).reshape(-1, P)
        g -= Jw.T @ rw.ravel()
        F += Jw.T @ Jw
    return g, F


def score_test(monitor: Monitor, g: np.ndarray, F: np.ndarray, C: np.ndarray) -> tuple[float, int, np.ndarray]:
    """``(statistic, dof, delta)`` of the score test of the module docstring for the summed ``g``, ``F`` about
    a model of covariance ``C``; ``delta`` the least-squares change in the tested directions."""
    T = monitor.prior_std
    Ft = T[:, None] * F * T[None, :]
    lam, V = np.linalg.eigh(Ft)
    keep = lam > monitor.min_information
    if not keep.any():
        return 0.0, 0, np.zeros_like(g)
    V, L = V[:, keep], lam[keep]
    z = V.T @ (T * g)
    Ct = C / T[:, None] / T[None, :]
    cov = np.diag(L) + (L[:, None] * (V.T @ Ct @ V)) * L[None, :]
    stat = float(z @ np.linalg.solve(cov, z))
    delta = T * (V @ (z / L))
    return stat, int(keep.sum()), delta


def joint_blocks(names) -> tuple[list[str], np.ndarray]:
    """The joint-origin blocks of parameter names (``JOINT.component``) in order of appearance, and the block
    index of each parameter: what an alarm names.

    >>> joint_blocks(["a.wx", "a.vz", "b.wz"])
    (['a', 'b'], array([0, 0, 1]))
    """
    blocks: list[str] = []
    of = []
    for n in names:
        b = n.rsplit(".", 1)[0]
        if b not in blocks:
            blocks.append(b)
        of.append(blocks.index(b))
    return blocks, np.array(of, dtype=int)


def _named_changes(monitor: Monitor, F: np.ndarray, delta: np.ndarray) -> tuple[tuple[str, ...], dict]:
    """The joints whose origin's estimated change is significant (``NAME_SIGMA``), largest first."""
    from .identify import parameter_scale

    names = monitor.model.param_names
    T = monitor.prior_std
    Ft = T[:, None] * F * T[None, :]
    lam, V = np.linalg.eigh(Ft)
    keep = lam > monitor.min_information
    # the covariance of delta in the tested directions: T V L^-1 V^T T
    cov = (T[:, None] * (V[:, keep] / lam[keep]) @ V[:, keep].T) * T[None, :]
    std = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    scale = parameter_scale(names)
    order, block_of = joint_blocks(names)
    blocks = {b: np.flatnonzero(block_of == i) for i, b in enumerate(order)}
    size, z = {}, {}
    for b, idx in blocks.items():
        size[b] = float(np.linalg.norm(delta[idx] * scale[idx]) * 1e3)
        z[b] = float(np.max(np.abs(delta[idx]) / std[idx]))
    named = tuple(sorted((b for b in blocks if z[b] >= NAME_SIGMA and size[b] > 0), key=lambda b: -size[b]))
    return named[:3], {b: size[b] for b in named[:3]}


def change_parts(monitor: Monitor, delta: np.ndarray, joints) -> dict[str, tuple[float, float]]:
    """Per joint of ``joints``, its origin's estimated change ``delta`` as (rotation mrad, translation mm): a
    knock is a rotation or a shift, which the mm-equivalent size mixes."""
    names = monitor.model.param_names
    rot = is_rotation(names)
    order, block_of = joint_blocks(names)
    out = {}
    for j in joints:
        idx = np.flatnonzero(block_of == order.index(j))
        out[j] = (float(np.linalg.norm(delta[idx][rot[idx]]) * 1e3), float(np.linalg.norm(delta[idx][~rot[idx]]) * 1e3))
    return out


def noise_scale(monitor: Monitor, phases, p: np.ndarray) -> float:
    """The RMS of the whitened residuals of ``phases`` (``(chain, q_a, q_b, dg)`` each) at ``p``, per component:
    about 1 where the model explains them to the calibration's noise, as a calibration's ``sigma_scale``."""
    total, count = 0.0, 0
    for chain, q_a, q_b, dg in phases:
        r, _ = residual.relative_residuals(monitor.model.chains[chain], q_a, q_b, dg, p)
        rw = np.asarray(r) * monitor.w[None, :]
        total += float(np.sum(rw**2))
        count += rw.size
    return float(np.sqrt(total / count)) if count else 0.0


def update(monitor: Monitor, state: MonitorState, q_a: dict, q_b: dict, dg: dict) -> PhaseReport:
    """Consume one single-support phase's pairs (``{chain: (N, n)}`` joint values and ``(N, 4, 4)`` measured
    relative poses): test it with the last phases of each window, and on an alarm or while re-estimating update
    the model. ``state`` is updated in place (its arrays keep their size). The report is the window whose
    statistic is largest relative to its threshold."""
    g, F = phase_terms(monitor, q_a, q_b, dg, state.p)
    state.push(monitor.windows, g, F)
    C = monitor.covariance if not state.recalibrating else np.linalg.inv(
        state.H + np.diag(1.0 / monitor.prior_std**2))
    alpha = monitor.false_alarm / len(monitor.windows)
    best = None
    for i, n in enumerate(monitor.windows):
        if n > state.filled and best is not None:
            break  # a longer window would test the same phases again
        g_w, F_w = state.sum_g[i], state.sum_F[i]
        stat, dof, delta = score_test(monitor, g_w, F_w, C)
        threshold = chi2_threshold(dof, alpha)
        if best is None or stat / threshold > best[0] / best[1]:
            best = (stat, threshold, dof, delta, F_w.copy(), g_w.copy(), n)
    stat, threshold, dof, delta, F_w, g_w, n = best
    quiet = state.recalibrating and state.since_alarm < monitor.min_phases_between_alarms
    alarm = bool(stat > threshold and not quiet)
    report = PhaseReport(stat, threshold, dof, alarm, window=n)
    if alarm:
        joints, change = _named_changes(monitor, F_w, delta)
        report = replace(report, changed_joints=joints, change=change,
                         change_parts=change_parts(monitor, delta, joints))
        state.alarms += 1
        state.since_alarm = 0
        state.p_prior = state.p.copy()
        # restart the re-estimation with the phases of the window that fired (they saw the change)
        state.H[:] = F_w
        state.h[:] = F_w @ state.p + g_w
        state.clear()
    elif state.recalibrating:
        state.since_alarm += 1
        lam = monitor.forgetting
        state.H *= lam
        state.h *= lam
        state.H += F
        state.h += F @ state.p + g
    if state.recalibrating:
        D_inv = np.diag(1.0 / monitor.prior_std**2)
        p_new = np.linalg.solve(state.H + D_inv, state.h + D_inv @ state.p_prior)
        # the ring's scores follow the model they test: g(p_new) = g(p) - F (p_new - p) to first order
        step = p_new - state.p
        state.scores -= state.information @ step
        state.sum_g -= state.sum_F @ step
        state.p = p_new
    return report
