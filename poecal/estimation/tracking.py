"""Fixed-base calibration from a tracker: a chain from a base link to a tool link, its tool's marker body
measured by a motion-capture system in the tracker's own frame (or, on a humanoid, by the head camera watching a
marker on the hand: base = camera, tool = hand).

Unknowns: the chain's joint origins (as in walking; the same prior whose scale the data choose), the tracker
frame ``X`` in the base link, and the marker body in the tool link: each measured point's offset ``m_k``
(points) or the body's pose ``Y`` (poses); optionally a compliance per joint (``delta q_j = c_j tau_j(q)``,
with ``tau`` the joints' gravity torques from the URDF's inertials at the nominal kinematics: an arm bends
under its own weight). The frames get a prior so wide it is flat; their starting values are fitted with the
nominal chain first (alternating closed-form steps), which is also the nominal baseline validation compares
with.

:class:`TrackerProblem` speaks the same interface as :class:`poecal.estimation.problem.Problem` (square-root
linearisation, robust weights, a prior), so that :func:`poecal.estimation.solve.fit_problem` solves both.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Mapping

import casadi as cs
import numpy as np

from ..errors import InputError
from ..geometry import batch, lie
from ..geometry.chain import COMPONENTS, Model
from ..walking.data import Measurements
from . import compiled, kernel_cache, residual
from .problem import Linearisation, Workspace

__all__ = ["FLAT_STD", "Layout", "kabsch", "initial_frames", "frames_dict", "fitted_frames", "TrackerProblem",
           "CHUNK", "tracker_kernel", "residual_function", "predict", "Split"]

#: The frames' prior std (m or rad): flat for any tracker or marker placement.
FLAT_STD = 10.0


@dataclass(frozen=True)
class Layout:
    """Where each unknown sits in the parameter vector."""

    names: tuple[str, ...]
    chain: slice
    tracker: slice
    marker: slice
    compliance: slice
    kind: str  # points | pose
    markers: int  # points measured per posture (points), 0 (pose)

    @classmethod
    def make(cls, model: Model, kind: str, markers: int, compliant: tuple[str, ...] = ()) -> "Layout":
        names = list(model.param_names)
        P = len(names)
        names += [f"tracker.{c}" for c in COMPONENTS]
        if kind == "points":
            names += [f"marker_{k + 1}.v{a}" for k in range(markers) for a in "xyz"]
        else:
            names += [f"marker.{c}" for c in COMPONENTS]
        m_end = len(names)
        names += [f"{j}.compliance" for j in compliant]
        return cls(tuple(names), slice(0, P), slice(P, P + 6), slice(P + 6, m_end), slice(m_end, len(names)), kind,
                   markers if kind == "points" else 0)


def kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rigid transform T (4x4) minimising sum |T a_k - b_k|^2 over point sets (K, 3).

    >>> T = kabsch(np.eye(3), np.eye(3) + [1.0, 0, 0])
    >>> np.round(T[:3, 3], 12) + 0.0
    array([1., 0., 0.])
    """
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cb - R @ ca
    return T


def _project_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def initial_frames(g: np.ndarray, meas: Measurements, iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """(X (4x4), markers: (M, 3) points in the tool, or Y (4x4)) fitted to the measurements with the tool poses
    ``g`` (N, 4, 4) held: alternating closed-form steps (Kabsch for X; least squares for the points, a rotation
    average for Y)."""
    if meas.points is not None:
        P = meas.points  # (N, M, 3) in the tracker frame
        M = P.shape[1]
        m = np.zeros((M, 3))
        X = np.eye(4)
        for _ in range(iterations):
            # X^-1 g m = p  ->  X: Kabsch of the predicted base-frame points onto the measured ones
            pred = np.einsum("nij,mj->nmi", g[:, :3, :3], m) + g[:, None, :3, 3]  # (N, M, 3) in base
            Xi = kabsch(pred.reshape(-1, 3), P.reshape(-1, 3))  # X^-1
            X_new = np.linalg.inv(Xi)
            # m_k = mean over postures of g^-1 X p
            base = np.einsum("ij,nmj->nmi", X_new[:3, :3], P) + X_new[:3, 3]
            m_new = np.einsum("nji,nmj->nmi", g[:, :3, :3], base - g[:, None, :3, 3]).mean(0)
            done = np.abs(m_new - m).max() < 1e-13 and np.abs(X_new - X).max() < 1e-13
            X, m = X_new, m_new
            if done:
                break
        return X, m
    T = meas.poses
    X, Y = np.eye(4), np.eye(4)
    for _ in range(iterations):
        # T = X^-1 g Y  ->  X^-1 = T Y^-1 g^-1 averaged; Y = g^-1 X T averaged
        Xi = T @ np.linalg.inv(Y) @ np.linalg.inv(g)
        Xi_mean = np.eye(4)
        Xi_mean[:3, :3] = _project_rotation(Xi[:, :3, :3].sum(0))
        Xi_mean[:3, 3] = Xi[:, :3, 3].mean(0)
        X_new = np.linalg.inv(Xi_mean)
        Ys = np.linalg.inv(g) @ X_new @ T
        Y_new = np.eye(4)
        Y_new[:3, :3] = _project_rotation(Ys[:, :3, :3].sum(0))
        Y_new[:3, 3] = Ys[:, :3, 3].mean(0)
        done = np.abs(X_new - X).max() < 1e-13 and np.abs(Y_new - Y).max() < 1e-13
        X, Y = X_new, Y_new
        if done:
            break
    return X, Y


def frames_dict(X: np.ndarray, body: np.ndarray) -> dict:
    """``{"X": tracker frame, "markers": (M, 3)}`` or ``{"X": ..., "Y": marker body}`` (4x4 body)."""
    return {"X": X, "Y": body} if body.shape == (4, 4) else {"X": X, "markers": body}


def fitted_frames(model: Model, meas: Measurements, chain_params=None) -> dict:
    """The tracker frame and marker body that fit ``meas`` best with the chain held (default: nominal)."""
    g = model.chains["arm"].fk(meas.q, chain_params).reshape(-1, 4, 4)
    return frames_dict(*initial_frames(g, meas))


@dataclass(frozen=True, eq=False)
class TrackerProblem:
    """The whitened residuals of a tracker's measurements; see the module docstring."""

    model: Model  # one chain, ``arm``: base -> tool
    meas: Measurements
    layout: Layout
    nominal: np.ndarray  # (P,) nominal chain, frames at their nominal-chain fit, compliance 0
    w: np.ndarray  # per residual component whitening: (3,) points or (6,) pose
    torque: np.ndarray | None = None  # (N, n) gravity torques, for compliance
    robust_w: Mapping[str, np.ndarray] | None = None
    prior_w: np.ndarray | None = None

    unit = "postures"

    @classmethod
    def build(cls, model: Model, meas: Measurements, sigma_point_m: float = 5e-4, sigma_rot_rad: float = 1e-3,
              compliant: tuple[str, ...] = (), torque: np.ndarray | None = None) -> "TrackerProblem":
        chain = model.chains["arm"]
        if tuple(meas.joint_names) != chain.joint_names:
            raise InputError(f"{meas.path}: the postures' joints {meas.joint_names} are not the chain's "
                             f"{chain.joint_names}")
        kind = "points" if meas.points is not None else "pose"
        layout = Layout.make(model, kind, meas.points.shape[1] if meas.points is not None else 0, compliant)
        X, markers = initial_frames(chain.fk(meas.q), meas)
        nominal = np.zeros(len(layout.names))
        nominal[layout.chain] = model.nominal
        nominal[layout.tracker] = np.asarray(lie.log(X))
        nominal[layout.marker] = markers.reshape(-1) if kind == "points" else np.asarray(lie.log(markers))
        w = np.full(3, 1 / sigma_point_m) if kind == "points" else \
            np.r_[np.full(3, 1 / sigma_rot_rad), np.full(3, 1 / sigma_point_m)]
        if compliant and torque is None:
            raise InputError("compliance needs the joints' gravity torques")
        return cls(model, meas, layout, nominal, w, torque)

    # the interface poecal.estimation.solve.fit_problem uses ------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return self.layout.names

    @property
    def count(self) -> int:
        return self.meas.count

    def workspace(self) -> Workspace:
        return Workspace()

    def with_compliant(self, compliant: tuple[str, ...]) -> "TrackerProblem":
        """The same problem (the frames' starting values included) with the compliances of ``compliant``."""
        L = self.layout
        layout = Layout.make(self.model, L.kind, L.markers, compliant)
        if compliant and self.torque is None:
            raise InputError("compliance needs the joints' gravity torques")
        return replace(self, layout=layout, nominal=np.r_[self.nominal[:L.compliance.start], np.zeros(len(compliant))])

    def with_robust_weights(self, w) -> "TrackerProblem":
        return replace(self, robust_w=None if w is None else dict(w))

    def with_prior(self, prior) -> "TrackerProblem":
        return replace(self, prior_w=None if prior is None else 1.0 / np.asarray(prior, float))

    def robust_weights_by_chain(self) -> dict:
        return {"arm": (self.robust_w or {}).get("arm", np.ones(self.count)).copy()}

    # ----------------------------------------------------------------------------------------------------------
    def _data(self) -> np.ndarray:
        if self.layout.kind == "points":
            return self.meas.points.reshape(self.count, -1)
        return self.meas.poses.reshape(self.count, 16)  # row-major

    @property
    def _kernel(self) -> cs.Function:
        """One kernel per chain and marker layout, with a compliance for every joint: the compliance sets that
        ``--compliance auto`` tries all use it (zeros for the joints left rigid), none is compiled again."""
        L = self.layout
        chain = self.model.chains["arm"]
        return tracker_kernel(chain, L.kind, L.markers, tuple(chain.joint_names))[0]

    def _full(self) -> np.ndarray:
        """Where each entry of the kernel's parameter vector (every joint compliant) sits in this layout's (-1:
        a joint this layout keeps rigid)."""
        L = self.layout
        chain = self.model.chains["arm"]
        compliant = [nm.rsplit(".", 1)[0] for nm in L.names[L.compliance]]
        at = {j: L.compliance.start + k for k, j in enumerate(compliant)}
        return np.r_[np.arange(L.compliance.start), [at.get(j, -1) for j in chain.joint_names]].astype(int)

    def raw(self, theta, jacobian: bool = True, rows: slice = slice(None)):
        """Residuals (N, R) and Jacobians (N, R, P), unwhitened, of the postures ``rows``: the compiled kernel
        straight from and into numpy memory (no DM copies: a posture costs microseconds, not the 0.1 ms of
        CasADi's virtual machine and DM conversions)."""
        q = np.ascontiguousarray(self.meas.q[rows], float)
        n = q.shape[0]
        meas = np.ascontiguousarray(self._data()[rows], float)
        tau = np.ascontiguousarray(self.torque[rows] if self.torque is not None else np.zeros_like(q), float)
        f = self._kernel
        full = self._full()
        theta_full = np.where(full >= 0, np.asarray(theta, float)[np.maximum(full, 0)], 0.0)
        R, P_full = f.size1_out(0), full.size
        r = np.empty((n, R))
        Jt = np.empty((n, P_full, R))  # column-major R x P per posture == (P, R) C order
        if n:
            batch.run_mapped(f, n, (q, meas, tau, np.ascontiguousarray(theta_full)), (r, Jt))
        if not jacobian:
            return r, None
        used = np.flatnonzero(full >= 0)
        column = np.empty(len(self.names), int)  # layout parameter -> the kernel's column
        column[full[used]] = used
        return r, Jt[:, column, :].transpose(0, 2, 1)

    def chunks(self):
        """Slices of at most :data:`CHUNK` postures: bounded memory for any number of postures."""
        return [slice(i, min(i + CHUNK, self.count)) for i in range(0, self.count, CHUNK)] or [slice(0, 0)]

    def whitening(self) -> np.ndarray:
        """Per posture and residual row, 1 / std (the stated noise, times the square root of the robust weight)."""
        R = self._kernel.size1_out(0)
        w = np.tile(self.w, R // self.w.size)
        rw = (self.robust_w or {}).get("arm")
        sw = np.ones(self.count) if rw is None else np.sqrt(rw)
        return w[None, :] * sw[:, None]

    def residuals(self, theta, ws=None) -> dict:
        return {"arm": self.raw(theta, jacobian=False)[0]}

    def cost(self, theta, ws=None) -> float:
        r, _ = self.raw(theta, jacobian=False)
        c = float(np.sum((r * self.whitening()) ** 2))
        if self.prior_w is not None:
            c += float(np.sum(((np.asarray(theta) - self.nominal) * self.prior_w) ** 2))
        return 0.5 * c

    def linearise(self, theta, ws=None) -> Linearisation:
        """The square-root form, folded chunk by chunk (``[R; J_chunk r_chunk] -> R'`` by QR): the full
        Jacobian of 100 000 postures (about 1 GB) is never formed."""
        P = len(self.names)
        sw_all = self.whitening()
        Rf = np.zeros((0, P + 1))
        rows = 0
        for sl in self.chunks():
            r, J = self.raw(theta, rows=sl)
            sw = sw_all[sl]
            block = np.c_[(J * sw[:, :, None]).reshape(-1, P), (r * sw).reshape(-1)]
            rows += block.shape[0]
            Rf = np.linalg.qr(np.vstack([Rf, block]), mode="r")
        k = min(Rf.shape[0], P)
        A, z = Rf[:k, :P], Rf[:k, P]
        rho2 = float(Rf[P, P] ** 2) if Rf.shape[0] > P else 0.0
        if self.prior_w is not None:
            A = np.vstack([A, np.diag(self.prior_w)])
            z = np.r_[z, (np.asarray(theta) - self.nominal) * self.prior_w]
        return Linearisation(A, z, rho2, 0.5 * (float(z @ z) + rho2), rows, 0)

    def pair_norms(self, theta, ws=None) -> dict:
        """Per posture, the RMS whitened residual component (noise units)."""
        r, _ = self.raw(theta, jacobian=False)
        return {"arm": np.sqrt(((r * np.tile(self.w, r.shape[1] // self.w.size)) ** 2).mean(1))}

    def errors(self, theta, ws=None) -> tuple[float, float]:
        """Mean marker point error (mm), or the pose's position (mm) and rotation (mrad) errors."""
        r, _ = self.raw(theta, jacobian=False)
        if self.layout.kind == "points":
            return float(np.linalg.norm(r.reshape(self.count, -1, 3), axis=2).mean() * 1e3), 0.0
        return float(np.linalg.norm(r[:, 3:], axis=1).mean() * 1e3), float(np.linalg.norm(r[:, :3], axis=1).mean() * 1e3)

    # predictions ------------------------------------------------------------------------------------------------
    def frames(self, theta) -> dict:
        """The fitted tracker frame X (4x4) and the marker points (M, 3) or body Y (4x4)."""
        L = self.layout
        th = np.asarray(theta, float)
        out = {"X": np.asarray(lie.exp(th[L.tracker]))}
        if L.kind == "points":
            out["markers"] = th[L.marker].reshape(-1, 3)
        else:
            out["Y"] = np.asarray(lie.exp(th[L.marker]))
        return out


#: Postures per kernel call and QR fold: bounded memory (a chunk's Jacobian is ~20 MB) at full kernel speed.
CHUNK = 8192


@functools.lru_cache(maxsize=1)
def _source_version() -> str:
    """The source of the code that writes the tracker kernel: a change to it is a new kernel."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).resolve()
    return hashlib.sha256(b"".join(p.read_bytes() for p in (here, here.with_name("residual.py")))).hexdigest()[:16]


@functools.lru_cache(maxsize=32)
def tracker_kernel(chain, kind: str, markers: int, compliant: tuple[str, ...], compile: bool = True
                   ) -> tuple[cs.Function, bool]:
    """:func:`residual_function` with dense outputs, compiled and cached like the walking kernels (CasADi's
    virtual machine where no compiler works): (function, is_compiled)."""
    def build():
        f = residual_function(chain, kind, markers, compliant)
        ins = [cs.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
        outs = f(*ins)
        return cs.Function("poecal_tracker", ins, [cs.densify(o) for o in outs],
                           [f.name_in(i) for i in range(f.n_in())], ["r", "J"])

    if not compile:
        return build(), False
    # -O1 (kernel_cache.LARGE_CFLAGS): its C code grows with the markers (0.4-1.6 MB), which gcc's -O2 compiles
    # 2-7x slower (a 0.9 MB kernel 22.7 s against 3.3 s) for calls no faster beyond this machine's noise
    key = compiled.structure_key(chain, f"tracker:{kind}:{markers}:{','.join(compliant)}:{_source_version()}",
                                 cflags=kernel_cache.LARGE_CFLAGS)
    return kernel_cache.load_kernel(build, "poecal_tracker", key, kernel_cache.LARGE_CFLAGS)


@functools.lru_cache(maxsize=32)
def residual_function(chain, kind: str, markers: int, compliant: tuple[str, ...]) -> cs.Function:
    """``(q, measured, tau, theta) -> (r, dr/dtheta)`` of one posture, built once per chain (by identity) and
    layout: the chain's parameters, the tracker frame, the marker points (or body) and the compliances, in
    :class:`Layout` order."""
    n = chain.n_joints
    P = chain.n_params
    n_marker = 3 * markers if kind == "points" else 6
    q, tau = cs.SX.sym("q", n), cs.SX.sym("tau", n)
    theta = cs.SX.sym("theta", P + 6 + n_marker + len(compliant))
    p, x, m = theta[:P], theta[P:P + 6], theta[P + 6:P + 6 + n_marker]
    c = cs.SX.zeros(n)
    for k, j in enumerate(compliant):
        c[chain.joint_names.index(j)] = theta[P + 6 + n_marker + k]
    q_eff = q + c * tau
    if kind == "points":
        meas = cs.SX.sym("p", 3 * markers)
        T = residual.tracker_tool(chain, q_eff, x, p)
        r = cs.vertcat(*[residual.point_residual(T, meas[3 * k: 3 * k + 3], m[3 * k: 3 * k + 3])
                         for k in range(markers)])
    else:
        meas = cs.SX.sym("T", 16)
        r = residual.tracked_pose_residual(chain, q_eff, cs.reshape(meas, 4, 4).T, x, m, p)
    return cs.Function("tracker_residual", [q, meas, tau, theta], [r, cs.jacobian(r, theta)])


def predict(model: Model, chain_params, frames: dict, q: np.ndarray, compliance: Mapping[str, float] | None = None,
            torque: np.ndarray | None = None) -> np.ndarray:
    """What the tracker would measure at postures ``q``: points (N, M, 3) or poses (N, 4, 4) in its frame."""
    chain = model.chains["arm"]
    q = np.array(q, float)
    if compliance and torque is not None:
        for j, c in compliance.items():
            q[:, chain.joint_names.index(j)] += c * torque[:, chain.joint_names.index(j)]
    g = chain.fk(q, chain_params).reshape(-1, 4, 4)
    T = np.linalg.inv(frames["X"]) @ g
    if "markers" in frames:
        return np.einsum("nij,mj->nmi", T[:, :3, :3], frames["markers"]) + T[:, None, :3, 3]
    return T @ frames["Y"]


@dataclass(frozen=True)
class Split:
    """K folds of the postures (seeded), for cross-validation."""

    folds: tuple[np.ndarray, ...] = field(default_factory=tuple)

    @classmethod
    def make(cls, n: int, k: int = 5, seed: int = 0) -> "Split":
        if n < 2 * k:
            raise InputError(f"{n} postures are too few for {k}-fold cross-validation; record more")
        order = np.random.default_rng(seed).permutation(n)
        return cls(tuple(np.sort(order[i::k]) for i in range(k)))
