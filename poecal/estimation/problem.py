"""The stacked least-squares problem: observations of several chains, whitened residuals, and their
linearisation in square-root form.

A :class:`Problem` is immutable (the model, the observations, the noise whitening, the pair weights and the
kernels, chosen once: compiled when a C compiler exists, CasADi's virtual machine otherwise); what changes
during a fit lives in a :class:`Workspace` (the anchors' warm starts), as Pinocchio keeps a constant ``model``
and a separate ``data``.

:meth:`Problem.linearise` never forms the full Jacobian: pairs are evaluated in chunks by the kernels, each
chunk's whitened rows are folded into an upper-triangular factor by QR (``[R; J_chunk] -> R'``), so that
the result, ``A`` (m x P, m <= 6 factors per chain + P) and ``z`` with ``A^T A = J^T W J`` and
``A^T z = J^T W r``, carries all the information of any number of pairs in bounded memory.

Anchored observations (``Observations.groups``; per-pose odometry noise) are fitted against one unknown pose
per group by variable projection: at each parameter vector the anchors are solved for exactly (a small
Gauss-Newton per group), and the Jacobian is projected onto the complement of the anchors' columns, so that
the information is the joint problem's with the anchors eliminated (its Schur complement).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from ..errors import InputError, SolveError
from ..geometry import lie
from ..geometry.chain import Model, is_rotation
from . import compiled, residual

__all__ = ["CHUNK", "CONTACT_OUTPUTS", "CONTACT_INPUTS", "contact_names", "Observations", "Workspace",
           "Linearisation", "Problem", "group_sum", "FOLD_ROWS"]

#: A moving sole's twist components (turn, then shift, in the sole's frame) ...
CONTACT_OUTPUTS = ("wx", "wy", "wz", "vx", "vy", "vz")
#: ... each linear in these components of its load's regressor (force, then torque: a measured wrench's order).
CONTACT_INPUTS = ("fx", "fy", "fz", "tx", "ty", "tz")


def contact_names(chain: str) -> tuple[str, ...]:
    """The names of chain ``chain``'s 36 contact parameters, ``<chain>_sole.<output>_<input>`` row by row.

    >>> contact_names("left")[:2], len(contact_names("left"))
    (('left_sole.wx_fx', 'left_sole.wx_fy'), 36)
    """
    return tuple(f"{chain}_sole.{o}_{i}" for o in CONTACT_OUTPUTS for i in CONTACT_INPUTS)

#: Pairs evaluated per kernel call: bounded memory (a chunk's Jacobian is ~20 MB) at full kernel speed.
CHUNK = 8192


@dataclass(frozen=True, eq=False)
class Observations:
    """Measurement pairs per chain of a model: ``{chain name: (q_a (N, n), q_b (N, n), dg (N, 4, 4))}``, and
    optionally per-pair weights ``{chain name: (N,)}``, the inverse of each pair's noise variance relative to
    the assumed std (a span pair of k frame-to-frame increments carries k increments' noise: weight 1/k)."""

    pairs: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    weights: Mapping[str, np.ndarray] | None = None
    # anchored chains: {chain name: (N,) group ids}; the pairs of a group share frame a (q_a, dg = T_a^-1 T_b)
    # and each is one frame b measured in the group's frame, fitted against one unknown pose of that frame
    groups: Mapping[str, np.ndarray] | None = None
    # anchored chains with a moving group frame: {chain name: (N,) time of each pose since its group's first} [s]
    group_time: Mapping[str, np.ndarray] | None = None
    drift: int = 0  # the group frame's turn: 0 fixed (the paper's), d: a rotation polynomial of degree d in time
    # compliant joints: one compliance c_j (rad per N m) each, appended to the parameters in this order; a joint's
    # angle is then its encoder's minus c_j tau_j, with {chain name: (tau_a (N, n), tau_b (N, n))} the torque its
    # actuator holds at either frame of each pair (chain joint order; 0 for a rigid one)
    compliant: tuple[str, ...] = ()
    torques: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None
    # a support sole that moves with its load (contact compliance): {chain name: (dw (N, 6), M (N, 6, 6))}, the
    # change of its load's regressor between the frames of each pair (:func:`poecal.estimation.contact.regressors`)
    # and the map of a twist of the sole (its frame) to one of the camera at frame b (``Ad(g_b^-1)`` through the
    # nominal chain: the links' small errors change it by ~1 %); the sole moves by ``K dw``, one 6 x 6 K per such
    # chain appended to the parameters after the compliances (:data:`CONTACT_OUTPUTS` x :data:`CONTACT_INPUTS`)
    contact: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None

    def with_contact(self, regressors: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> "Observations":
        """The same observations with each chain of ``regressors`` standing on a sole that moves with its load."""
        for name, (dw, M) in regressors.items():
            if name not in self.pairs:
                raise InputError(f"contact regressors for chain {name!r}, which has no pairs")
            n = self.pairs[name][0].shape[0]
            if np.shape(dw) != (n, 6) or np.shape(M) != (n, 6, 6):
                raise InputError(f"chain {name!r}: contact regressors of shapes {np.shape(dw)}, {np.shape(M)} for "
                                 f"{n} pairs")
            if not (np.isfinite(dw).all() and np.isfinite(M).all()):
                raise InputError(f"chain {name!r}: NaN or inf in the contact regressors")
        return replace(self, contact=dict(regressors))

    @property
    def contact_chains(self) -> tuple[str, ...]:
        """The chains with a moving sole, in ``pairs`` order (their K's order among the parameters)."""
        return tuple(k for k in self.pairs if self.contact and k in self.contact)

    def with_compliance(self, compliant: tuple[str, ...], torques) -> "Observations":
        """The same observations with ``compliant`` joints loaded by ``torques`` (see the fields)."""
        for name, (qa, _, _) in self.pairs.items():
            ta, tb = torques[name]
            if np.shape(ta) != qa.shape or np.shape(tb) != qa.shape:
                raise InputError(f"chain {name!r}: torques of shape {np.shape(ta)} for joint values {qa.shape}")
        return replace(self, compliant=tuple(compliant), torques=dict(torques))

    @classmethod
    def from_walking(cls, walking, model: Model) -> "Observations":
        """Both feet's observations from the walking pipeline (:class:`poecal.walking.pairs.WalkingData`): arrays,
        weights for the odometry's noise model and, for anchored pairs, the groups (support phases)."""
        opts = walking.options
        pairs, weights, groups, times = {}, {}, {}, {}
        for foot in ("left", "right"):
            t = walking.pairs.of_foot(foot)
            pairs[foot] = t.arrays(model.chains[foot].joint_names)
            weights[foot] = t.weights(opts.odometry)
            groups[foot] = t.phase
            times[foot] = t.t_b_s - t.t_a_s  # anchored: frame a is the phase's first
        if opts.strategy != "anchored":
            return cls(pairs, weights)
        return cls(pairs, weights, groups, times, opts.sole_drift)

    @classmethod
    def from_poses(cls, poses: Mapping[str, tuple[np.ndarray, np.ndarray]],
                   groups: Mapping[str, np.ndarray] | None = None) -> "Observations":
        """Anchored observations from measured tool poses: ``{chain: (q (N, n), T (N, 4, 4))}``, each pose in
        the frame of its group (a tracker, one support phase's world), whose pose relative to the chain's base
        is unknown and fitted. Without ``groups`` all poses of a chain share one frame (a fixed-base arm
        measured by one tracker). Pose noise is taken per pose, independent (``T e^[e]``).

        >>> import numpy as np
        >>> q, T = np.zeros((3, 2)), np.tile(np.eye(4), (3, 1, 1))
        >>> Observations.from_poses({"arm": (q, T)}).counts
        {'arm': 3}
        """
        pairs, out_groups = {}, {}
        for name, (q, T) in poses.items():
            q, T = np.atleast_2d(np.asarray(q, float)), np.asarray(T, float).reshape(-1, 4, 4)
            if q.shape[0] != T.shape[0]:
                raise InputError(f"chain {name!r}: {q.shape[0]} postures but {T.shape[0]} poses")
            bad = np.flatnonzero(~(np.isfinite(q).all(1) & np.isfinite(T).all((1, 2))))
            if bad.size:
                raise InputError(f"chain {name!r}: NaN or inf in pose/posture {bad[0]} ({bad.size} in all); "
                                 "drop those samples")
            g = np.zeros(q.shape[0], np.int64) if groups is None or name not in groups else np.asarray(groups[name])
            if g.shape != (q.shape[0],):
                raise InputError(f"chain {name!r}: one group id per pose expected, got shape {g.shape}")
            _, first, index = np.unique(g, return_index=True, return_inverse=True)
            ref = first[index]  # each pose's group's first pose
            pairs[name] = (q[ref], q, np.linalg.inv(T[ref]) @ T)
            out_groups[name] = g
        return cls(pairs, None, out_groups)

    @property
    def counts(self) -> dict[str, int]:
        return {k: int(v[0].shape[0]) for k, v in self.pairs.items()}

    @property
    def total(self) -> int:
        return sum(self.counts.values())


@dataclass
class Workspace:
    """What a fit changes as it goes: the anchor poses of anchored chains (a warm start for the next
    evaluation). One per fit; a :class:`Problem` is shared."""

    anchors: dict = field(default_factory=dict)  # chain name -> (G, 4, 4)
    drifts: dict = field(default_factory=dict)  # chain name -> (G, d, 3): the group frame's turn's coefficients
    #: (observations, p, residuals) of the last evaluation: a fit's history reads the errors at the point its
    #: line search just evaluated (on an hour of walking that second evaluation was a quarter of the fit)
    last: tuple | None = None


@dataclass(frozen=True, eq=False)
class Linearisation:
    """The whitened problem at one parameter vector, in square-root form: ``0.5 |A dp + z|^2 + 0.5 rho2`` is
    the cost's Gauss-Newton model (prior rows included), ``r`` the whitened residuals per pair (unweighted by
    the robust weights)."""

    A: np.ndarray  # (m, P)
    z: np.ndarray  # (m,)
    rho2: float  # the squared residual outside A's range
    cost: float  # 0.5 |r_w|^2 (prior included)
    rows: int  # residual rows (6 per pair), not counting the prior
    anchors: int  # anchor parameters eliminated (6 per group, 3 more per degree of a turning group frame)

    @property
    def gradient(self) -> np.ndarray:
        return self.A.T @ self.z

    @property
    def information(self) -> np.ndarray:
        return self.A.T @ self.A


@dataclass(frozen=True, eq=False)
class _Anchored:
    index: np.ndarray  # group of each frame (N,)
    sizes: np.ndarray  # frames per group (G,)
    first: np.ndarray  # each group's first frame (G,)
    powers: np.ndarray  # (N, d): (t / group duration)^j, j = 1..d, of each frame (d = 0: a fixed group frame)

    @property
    def columns(self) -> int:
        """Unknowns per group: the frame's pose (6) and 3 per degree of its turn."""
        return 6 + 3 * self.powers.shape[1]

    def normal(self, JAw: np.ndarray) -> np.ndarray:
        """Per group, the normal matrix of its unknowns (G, C, C); a group too short to show its frame's turn (a
        single frame) keeps it at rest by a ridge 1e-12 of its pose's information on the turn's unknowns."""
        H = group_sum(JAw, JAw, self.index, self.sizes.size)
        if self.powers.shape[1]:
            scale = np.trace(H[:, :6, :6], axis1=1, axis2=2)[:, None] / 6
            k = np.arange(6, H.shape[1])
            H[:, k, k] += 1e-12 * scale
        return H

    def frame_anchors(self, A: np.ndarray, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A_k, delta_k)``: each frame's anchor ``A_g exp(delta_k)``, ``delta_k = (sum_j tau_k^j nu_gj, 0)``: a
        turn of the group frame about its origin (the sole's), ``nu`` (G, d, 3)."""
        if self.powers.shape[1] == 0:
            return A[self.index], np.zeros((self.index.size, 6))
        delta = np.zeros((self.index.size, 6))
        delta[:, :3] = np.einsum("nj,njk->nk", self.powers, nu[self.index])
        return A[self.index] @ np.asarray(lie.exp(delta)).reshape(-1, 4, 4), delta


@dataclass(frozen=True, eq=False)
class Problem:
    """Whitened residuals of all chains at a parameter vector (plus prior rows); see the module docstring.

    ``prior_w``: per-parameter prior precision square roots (1 / std), or None; ``robust_w``: per-pair robust
    weights (all chains stacked in ``obs.pairs`` order), or None for all 1.
    """

    model: Model
    obs: Observations
    w: np.ndarray  # (6,) whitening per residual component
    base_w: Mapping[str, np.ndarray]  # chain -> (N,) pair weights of the noise model
    prior_w: np.ndarray | None = None
    robust_w: Mapping[str, np.ndarray] | None = None
    compile: bool = True
    anchored: Mapping[str, _Anchored] = field(default_factory=dict)

    @classmethod
    def build(cls, model: Model, obs: Observations, sigma_rot_rad: float, sigma_trans_m: float,
              prior: tuple[float, float] | np.ndarray | None = None, compile: bool = True) -> "Problem":
        """``prior``: (trans_m, rot_rad) std of a Gaussian prior at nominal, or a per-parameter std vector."""
        unknown = [k for k in obs.pairs if k not in model.chains]
        if unknown:
            raise InputError(f"observations for unknown chains {unknown}; the model has {list(model.chains)}")
        base = {}
        for name, (qa, _, _) in obs.pairs.items():
            n = qa.shape[0]
            w = np.ones(n) if obs.weights is None or name not in obs.weights else \
                np.broadcast_to(np.asarray(obs.weights[name], float), (n,)).copy()
            if w.shape != (n,) or not np.all(w > 0):
                raise InputError("pair weights must be positive, one per pair")
            base[name] = w
        if obs.contact and obs.groups:
            raise InputError("a moving sole (contact compliance) is modelled on relative pairs; use consecutive "
                             "or span pairs")
        anchored = {}
        for name, g in (obs.groups or {}).items():
            if name not in obs.pairs:
                raise InputError(f"groups for chain {name!r}, which has no pairs")
            g = np.asarray(g)
            if g.shape != (obs.pairs[name][0].shape[0],):
                raise InputError(f"groups of chain {name!r}: one id per pair expected, got shape {g.shape}")
            if g.size == 0:
                continue
            _, first, index, sizes = np.unique(g, return_index=True, return_inverse=True, return_counts=True)
            d = int(obs.drift)
            powers = np.zeros((g.size, 0))
            if d > 0:
                if obs.group_time is None or name not in obs.group_time:
                    raise InputError(f"a moving group frame (drift {d}) needs the poses' times for chain {name!r}")
                t = np.asarray(obs.group_time[name], float)
                span = np.zeros(sizes.size)
                np.maximum.at(span, index, t)
                tau = t / np.maximum(span[index], 1e-9)
                powers = tau[:, None] ** np.arange(1, d + 1)[None, :]
            anchored[name] = _Anchored(index, sizes, first, powers)
        prob = cls(model, obs, residual.weights(sigma_rot_rad, sigma_trans_m), base, None, None, compile, anchored)
        return prob.with_prior(prior)

    def with_prior(self, prior) -> "Problem":
        """The same problem with another prior: None, (trans_m, rot_rad), or a per-parameter std vector."""
        if prior is None:
            return replace(self, prior_w=None)
        std = np.asarray(prior, float)
        if std.shape == (2,):  # compliances and contact without a prior
            std = np.r_[np.where(is_rotation(self.model.param_names), std[1], std[0]),
                        np.full(len(self.names) - self.model.n_params, np.inf)]
        return replace(self, prior_w=1.0 / std)

    def with_robust_weights(self, w: Mapping[str, np.ndarray] | None) -> "Problem":
        return replace(self, robust_w=None if w is None else dict(w))

    @property
    def chains(self) -> list[str]:
        """Chains with observations, in stacking order."""
        return [k for k, v in self.obs.pairs.items() if v[0].shape[0]]

    # what a solver needs of any problem (a tracker's too): its unknowns, its size, its robust weights
    @property
    def names(self) -> tuple[str, ...]:
        return (self.model.param_names + tuple(f"{j}.compliance" for j in self.obs.compliant)
                + tuple(n for c in self.obs.contact_chains for n in contact_names(c)))

    @property
    def nominal(self) -> np.ndarray:
        return np.r_[self.model.nominal, np.zeros(len(self.obs.compliant) + 36 * len(self.obs.contact_chains))]

    def contact_matrix(self, name: str, p) -> np.ndarray | None:
        """Chain ``name``'s 6 x 6 K at ``p`` (None: its sole stays put)."""
        chains = self.obs.contact_chains
        if name not in chains:
            return None
        at = self.model.n_params + len(self.obs.compliant) + 36 * chains.index(name)
        return np.asarray(p, float)[at:at + 36].reshape(6, 6)

    def sole_twists(self, name: str, p, rows: slice = slice(None)) -> np.ndarray | None:
        """(N, 6) chain ``name``'s moving sole's motion between the frames of its pairs at ``rows``, as a twist of
        the camera at frame b, ``u = M K dw`` (None: its sole stays put)."""
        K = self.contact_matrix(name, p)
        if K is None:
            return None
        dw, M = self.obs.contact[name]
        return np.einsum("nij,nj->ni", M[rows], dw[rows] @ K.T)

    def measured_motions(self, name: str, p, rows: slice = slice(None)) -> np.ndarray:
        """Chain ``name``'s measured motions at ``rows`` with a moving sole's motion taken out, ``dg exp(-u)``
        (:meth:`sole_twists`): the pair's motion is ``g_a^-1 exp(delta) g_b = dg_n exp(u)``, so that the kernels'
        ``log(dg exp(-u) dg_n^-1)`` is the residual of the moving sole, exact in the links' parameters."""
        dg = self.obs.pairs[name][2][rows]
        u = self.sole_twists(name, p, rows)
        return dg if u is None else dg @ np.asarray(lie.exp(-u)).reshape(-1, 4, 4)

    def _contact_columns(self, name: str, p, r: np.ndarray, measured: np.ndarray, rows: slice) -> np.ndarray:
        """(N, 6, 36 S) the residuals' derivatives with respect to every moving sole's K, this chain's block:
        ``dr/dK_ij = -J_r^-1(r) Ad(dg_n) J_r(-u) M[:, i] dw_j``, ``dg_n = exp(-r) dg exp(-u)`` (``measured``:
        :meth:`measured_motions` at ``rows``)."""
        chains = self.obs.contact_chains
        out = np.zeros(r.shape + (36 * len(chains),))
        u = self.sole_twists(name, p, rows)
        if u is None:
            return out
        dw, M = self.obs.contact[name]
        dg_n = np.asarray(lie.exp(-r)).reshape(-1, 4, 4) @ measured
        G = -(np.asarray(lie.jac_right_inv(r)).reshape(-1, 6, 6) @ np.asarray(lie.adjoint(dg_n)).reshape(-1, 6, 6)
              @ np.asarray(lie.jac_right(-u)).reshape(-1, 6, 6) @ M[rows])
        k = chains.index(name)
        out[:, :, 36 * k:36 * (k + 1)] = (G[:, :, :, None] * dw[rows][:, None, None, :]).reshape(r.shape + (36,))
        return out

    def joint_values(self, name: str, p) -> tuple[np.ndarray, np.ndarray]:
        """(q_a, q_b) of chain ``name``'s pairs at ``p``: the encoders', less each compliant joint's deflection."""
        qa, qb, _ = self.obs.pairs[name]
        if not self.obs.compliant:
            return qa, qb
        c = self._compliance_per_joint(name, p)
        ta, tb = self.obs.torques[name]
        return qa - ta * c[None, :], qb - tb * c[None, :]

    def _compliance_per_joint(self, name: str, p) -> np.ndarray:
        P = self.model.n_params
        at = {j: P + k for k, j in enumerate(self.obs.compliant)}
        p = np.asarray(p, float)
        return np.array([p[at[j]] if j in at else 0.0 for j in self.model.chains[name].joint_names])

    def _compliance_columns(self, name: str, J_qa, J_qb) -> np.ndarray:
        """(N, 6, C) the residuals' derivatives with respect to the compliances, from those with respect to the
        joint angles (``dq = -tau dc``); ``J_qa`` None for anchored chains (frame a is the group's)."""
        ta, tb = self.obs.torques[name]
        joints = self.model.chains[name].joint_names
        out = np.zeros(J_qb.shape[:2] + (len(self.obs.compliant),))
        for k, j in enumerate(self.obs.compliant):
            if j in joints:
                i = joints.index(j)
                out[:, :, k] = -J_qb[:, :, i] * tb[:, i, None]
                if J_qa is not None:
                    out[:, :, k] -= J_qa[:, :, i] * ta[:, i, None]
        return out

    @property
    def count(self) -> int:
        return self.obs.total

    unit = "pairs"

    def robust_weights_by_chain(self) -> dict:
        robust = self.robust_w or {}
        return {k: (robust[k].copy() if k in robust else np.ones(v[0].shape[0])) for k, v in self.obs.pairs.items()}

    def pair_weights(self, name: str) -> np.ndarray:
        w = self.base_w[name]
        return w * self.robust_w[name] if self.robust_w is not None else w

    def workspace(self) -> Workspace:
        """A fresh workspace: each group's frame where its first pair puts it at nominal, A = T g(q)^-1."""
        ws = Workspace()
        for name, a in self.anchored.items():
            _, qb, dg = self.obs.pairs[name]
            chain = self.model.chains[name]
            ws.anchors[name] = dg[a.first] @ np.linalg.inv(chain.fk(qb[a.first], self.model.nominal))
            ws.drifts[name] = np.zeros((a.sizes.size, a.powers.shape[1], 3))
        return ws

    # ----------------------------------------------------------------------------------------------------------
    # per chain

    def _kernel(self, name):
        return compiled.kernel(self.model.chains[name], self.compile)[0]

    def _relative_residuals(self, name, p, E) -> np.ndarray:
        """The pairs' residuals (N, 6) alone (a line search's cost): the residual-only kernel."""
        qa, qb = self.joint_values(name, p)
        return compiled.evaluate_residuals(self.model.chains[name], qa, qb, self.measured_motions(name, p), E, self.compile)

    def _factors(self, chain, p):
        return compiled.factors_at(chain, np.asarray(p, float)[:self.model.n_params])

    def _anchored_fit(self, name, E, ws: Workspace, p=None):
        """Residuals (N, 6), anchor Jacobians (N, 6, C) and J_delta (N, 6, 6F) of an anchored chain at the
        anchors (C unknowns per group: its frame's pose and motion) that minimise its cost for the link factors
        E (warm-started from and written to ``ws``); compliant joints at ``p``'s compliances."""
        dg = self.obs.pairs[name][2]
        qb = self.obs.pairs[name][1] if p is None else self.joint_values(name, p)[1]
        a = self.anchored[name]
        G = a.sizes.size
        sw = self.w[None, :] * np.sqrt(self.pair_weights(name))[:, None]  # (N, 6) whitening
        A, nu = ws.anchors[name], ws.drifts.get(name, np.zeros((G, 0, 3)))
        for _ in range(30):
            r, J_A = self._anchored_eval(name, qb, dg, A, nu, E)[:2]
            JAw = J_A * sw[:, :, None]
            d = -np.linalg.solve(a.normal(JAw), group_sum(JAw, (r * sw)[:, :, None], a.index, G))
            d = d[:, :, 0]
            if not np.all(np.isfinite(d)):
                raise SolveError(f"the anchor poses of chain {name!r} became non-finite")
            if np.abs(d).max() < 1e-13:
                break
            A = A @ np.asarray(lie.exp(d[:, :6])).reshape(-1, 4, 4)
            nu = nu + d[:, 6:].reshape(G, -1, 3)
        ws.anchors[name], ws.drifts[name] = A, nu
        return self._anchored_eval(name, qb, dg, A, nu, E)

    def _anchored_eval(self, name, qb, dg, A, nu, E):
        """(r, J wrt the group unknowns (N, 6, C), J_delta) at group frames ``A`` moving by ``nu``."""
        a = self.anchored[name]
        A_k, delta = a.frame_anchors(A, nu)
        r, J_A, J_d = compiled.evaluate_anchored(self.model.chains[name], qb, dg, A_k, E, self.compile)
        if a.powers.shape[1] == 0:
            return r, J_A, J_d
        # A_g exp(e) exp(delta) = A_k exp(Ad(exp(-delta)) e); exp(delta + tau^j e) ~ exp(delta) exp(J_r(delta) tau^j e)
        Jr = np.asarray(lie.jac_right(delta)).reshape(-1, 6, 6)[:, :, :3]  # a turn: the rotation columns
        Ad = np.asarray(lie.adjoint(np.asarray(lie.exp(-delta)).reshape(-1, 4, 4))).reshape(-1, 6, 6)
        J_base = J_A @ Ad
        J_move = (J_A @ Jr)[:, :, None, :] * a.powers[:, None, :, None]
        return r, np.concatenate([J_base, J_move.reshape(r.shape[0], 6, -1)], axis=2), J_d

    def residuals(self, p, ws: Workspace) -> dict[str, np.ndarray]:
        """Unwhitened residuals (N, 6) per chain (anchored chains at their best anchors); read-only arrays, the
        last ones kept in ``ws`` for the same ``p``."""
        p = np.asarray(p, float)
        if ws.last is not None and ws.last[0] is self.obs and ws.last[1].shape == p.shape \
                and np.array_equal(ws.last[1], p):
            return ws.last[2]
        out = {}
        for name in self.chains:
            chain = self.model.chains[name]
            E, _ = self._factors(chain, p)
            if name in self.anchored:
                out[name] = self._anchored_fit(name, E, ws, p)[0]
            else:
                out[name] = self._relative_residuals(name, p, E)
        for r in out.values():
            r.flags.writeable = False
        ws.last = (self.obs, p.copy(), out)
        return out

    def cost(self, p, ws: Workspace) -> float:
        """0.5 |r_w|^2 (robust weights and prior included)."""
        return self._cost(p, self.residuals(p, ws))

    def _cost(self, p, res: Mapping[str, np.ndarray]) -> float:
        c = 0.0
        for name, r in res.items():
            c += float(np.sum(((r * self.w[None, :]) ** 2).sum(1) * self.pair_weights(name)))
        if self.prior_w is not None:
            c += float(np.sum(((p - self.nominal) * self.prior_w) ** 2))
        return 0.5 * c

    def linearise(self, p, ws: Workspace) -> Linearisation:
        """The Gauss-Newton model at ``p`` in square-root form (see :class:`Linearisation`)."""
        blocks, zs = [], []
        rho2, cost, rows, anchors = 0.0, 0.0, 0, 0
        for name in self.chains:
            chain = self.model.chains[name]
            E, B = self._factors(chain, p)
            C = len(self.obs.compliant)
            S = 36 * len(self.obs.contact_chains)
            if C + S:  # the compliances' and soles' columns ride along the link factors' (an identity chain rule)
                B = np.block([[B, np.zeros((B.shape[0], C + S))], [np.zeros((C + S, B.shape[1])), np.eye(C + S)]])
            qa, qb = self.joint_values(name, p)
            dg = self.obs.pairs[name][2]
            n = qa.shape[0]
            pw = np.sqrt(self.pair_weights(name))
            sw = self.w[None, :] * pw[:, None]  # (N, 6)
            F6 = B.shape[0]
            R = np.zeros((0, F6 + 1))
            if name in self.anchored:
                a = self.anchored[name]
                r, J_A, J_d = self._anchored_fit(name, E, ws, p)
                if C:
                    A_k = a.frame_anchors(ws.anchors[name], ws.drifts[name])[0]
                    J_q = compiled.evaluate_anchored_joints(chain, qb, dg, A_k, E, self.compile)
                    J_d = np.concatenate([J_d, self._compliance_columns(name, None, J_q)], axis=2)
                G = a.sizes.size
                JAw, Jdw = J_A * sw[:, :, None], J_d * sw[:, :, None]
                # the anchors' least-squares response to each link factor perturbation: (G, 6, 6F)
                X = np.linalg.solve(a.normal(JAw), group_sum(JAw, Jdw, a.index, G))
                Jd_red = Jdw - np.einsum("nki,nij->nkj", JAw, X[a.index])
                R = _fold(R, Jd_red.reshape(-1, F6), (r * sw).reshape(-1))
                anchors += a.columns * G
            else:
                for i in range(0, n, CHUNK):
                    sl = slice(i, i + CHUNK)
                    dg_sl = self.measured_motions(name, p, sl)  # once per chunk: the kernels' and the soles'
                    r, J_d = compiled.evaluate_kernel(chain, qa[sl], qb[sl], dg_sl, E, self.compile)
                    if C:
                        J_qa, J_qb = compiled.evaluate_joints(chain, qa[sl], qb[sl], dg_sl, E, self.compile)
                        J_d = np.concatenate([J_d, self._compliance_columns(name, J_qa, J_qb)], axis=2)
                    if S:
                        J_d = np.concatenate([J_d, self._contact_columns(name, p, r, dg_sl, sl)], axis=2)
                    R = _fold(R, (J_d * sw[sl, :, None]).reshape(-1, F6), (r * sw[sl]).reshape(-1))
            k = min(R.shape[0], F6)
            blocks.append(R[:k, :F6] @ B)
            zs.append(R[:k, F6])
            rho2 += float(R[F6, F6] ** 2) if R.shape[0] > F6 else 0.0
            rows += 6 * n
        A = np.vstack(blocks) if blocks else np.zeros((0, len(self.names)))
        z = np.concatenate(zs) if zs else np.zeros(0)
        if self.prior_w is not None:
            A = np.vstack([A, np.diag(self.prior_w)])
            z = np.r_[z, (p - self.nominal) * self.prior_w]
        cost = 0.5 * (float(z @ z) + rho2)
        return Linearisation(A, z, rho2, cost, rows, anchors)

    # ----------------------------------------------------------------------------------------------------------
    # diagnostics

    def pair_norms(self, p, ws: Workspace) -> dict[str, np.ndarray]:
        """Per-pair RMS whitened residual component, in units of that pair's expected noise (noise-model
        weights applied, robust weights not)."""
        out = {}
        for name, r in self.residuals(p, ws).items():
            u = np.sqrt(((r * self.w[None, :]) ** 2).mean(1) * self.base_w[name])
            if name in self.anchored:  # a group of n frames spends C of its 6n degrees of freedom on its anchor
                a = self.anchored[name]
                n = a.sizes[a.index].astype(float)
                k = a.columns / 6
                u = u * np.sqrt(n / np.maximum(n - k, 1))
            out[name] = u
        return out

    def errors(self, p, ws: Workspace) -> tuple[float, float]:
        """Mean relative position (mm) and orientation (mrad) errors of the pairs; from the residuals, since
        ``dg_n = exp(-r) dg_a`` and the orientation error is ``|r_omega|``."""
        pos, rot = [], []
        res = self.residuals(p, ws)
        for name, r in res.items():
            qa, qb, dg = self.obs.pairs[name]
            keep = np.ones(r.shape[0], bool)
            if name in self.anchored:  # the pairs' own relative residuals, not the frames' anchored ones
                r = self._relative_residuals(name, p, self._factors(self.model.chains[name], p)[0])
                keep = np.any(qa != qb, axis=1)  # a group's first frame paired with itself says nothing
            dg_n = np.asarray(lie.exp(-r)).reshape(-1, 4, 4) @ dg
            pos.append((np.linalg.norm(dg[:, :3, 3] - dg_n[:, :3, 3], axis=1) * 1e3)[keep])
            rot.append((np.linalg.norm(r[:, :3], axis=1) * 1e3)[keep])
        pos, rot = np.concatenate(pos) if pos else np.zeros(0), np.concatenate(rot) if rot else np.zeros(0)
        if pos.size == 0:
            return 0.0, 0.0
        return float(pos.mean()), float(rot.mean())


def group_sum(X: np.ndarray, Y: np.ndarray, index: np.ndarray, G: int) -> np.ndarray:
    """Per group, the sum over its frames of ``X^T Y`` (6-row blocks): (G, cols X, cols Y)."""
    out = np.zeros((G, X.shape[2], Y.shape[2]))
    np.add.at(out, index, np.einsum("nki,nkj->nij", X, Y))
    return out


#: Rows folded per QR: a block that stays in cache (LAPACK's QR of one tall 6N-row block is ~4x slower; of
#: a chain's 49 columns, 108 000 rows folded 2048 at a time took 0.088 s, 512 at a time 0.112 s).
FOLD_ROWS = 2048


def _fold(R: np.ndarray, J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The triangular factor of ``[R; [J r]]``: information of more rows added to a square-root form, in blocks
    of :data:`FOLD_ROWS` rows."""
    M = np.c_[J, r]
    for i in range(0, M.shape[0], FOLD_ROWS):
        R = np.linalg.qr(np.vstack([R, M[i:i + FOLD_ROWS]]), mode="r")
    return R
