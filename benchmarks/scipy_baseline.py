"""A plain calibrator for the end-to-end comparison: pandas, scipy and an analytic numpy Jacobian, no poecal.

What a competent engineer writes in an afternoon for the same job as ``poecal calibrate``: parse the URDF
(xml.etree), build the sole -> camera chains, read the logs (pandas, numpy), synchronise (scipy's cubic
spline), detect single support (paper eq. 1), pair consecutive frames, and fit a right perturbation of every
joint origin on the chains with ``scipy.optimize.least_squares`` (trust-region reflective, an analytic
Jacobian through the adjoints of the chain's suffixes, a Gaussian prior of 5 mm / 10 mrad as extra rows);
writes the fitted origins as JSON.

    python benchmarks/scipy_baseline.py URDF JOINTS.csv CAMERA.tum LEFT_SOLE RIGHT_SOLE CAMERA OUT.json
"""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

NOISE = np.r_[np.full(3, 0.058e-3), np.full(3, 0.115e-3)]  # rad, m per residual component
PRIOR = np.r_[np.full(3, 10e-3), np.full(3, 5e-3)]


def hat(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)


def se3_exp(xi):  # (..., 6) (omega, v) -> (..., 4, 4)
    w, v = xi[..., :3], xi[..., 3:]
    R = Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    V = np.eye(3) + np.where(small, 0.5, (1 - np.cos(ths)) / ths**2) * W + \
        np.where(small, 1 / 6, (ths - np.sin(ths)) / ths**3) * (W @ W)
    T = np.zeros(w.shape[:-1] + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, (V @ v[..., None])[..., 0], 1.0
    return T


def inv(T):
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = Rt, -(Rt @ T[..., :3, 3:])[..., 0], 1.0
    return out


def adjoint(T):
    R, p = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3], A[..., 3:, 3:], A[..., 3:, :3] = R, R, hat(p) @ R
    return A


def origin(el):
    o = el.find("origin")
    xyz = [float(x) for x in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
    rpy = [float(x) for x in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_euler("xyz", rpy).as_matrix(), xyz
    return T


def load(path):
    joints = {}
    for el in ET.parse(path).getroot().iter("joint"):
        a = el.find("axis")
        axis = np.array([float(x) for x in (a.get("xyz") if a is not None else "1 0 0").split()])
        joints[el.find("child").get("link")] = (el.get("name"), el.get("type"), el.find("parent").get("link"),
                                                origin(el), axis / np.linalg.norm(axis))
    return joints


def path_up(joints, link):
    out = []
    while link in joints:
        out.append(joints[link])
        link = joints[link][2]
    return out


def chain(joints, start, end):
    """The joints from link ``start`` up to the common ancestor (sign -1) and down to link ``end`` (+1)."""
    up, down = path_up(joints, start), path_up(joints, end)
    above_end = [end] + [d[2] for d in down]
    k = next(i for i, j in enumerate(up) if j[2] in above_end)
    top = up[k][2]
    down = list(reversed(down[: above_end.index(top)]))
    return [(j, -1) for j in up[: k + 1]] + [(j, +1) for j in down]


def fk(factors, names, q, delta, index):
    """g(q) (N, 4, 4) and, per factor, the transform T_k with which a perturbation e^[delta] of its origin
    moves g on the right by sign_k Ad(T_k^-1) delta."""
    n = q.shape[0]
    parts = []  # (O e^delta, joint motion Q, sign)
    for (name, jtype, _, T0, axis), sign in factors:
        O = T0 @ se3_exp(delta[index[name]])
        if jtype in ("revolute", "continuous"):
            Q = se3_exp(np.c_[q[:, names.index(name)][:, None] * axis, np.zeros((n, 3))])
        else:
            Q = np.tile(np.eye(4), (n, 1, 1))
        parts.append((O, Q, sign))
    mats = [(O @ Q) if sign > 0 else inv(O @ Q) for O, Q, sign in parts]
    g = np.tile(np.eye(4), (n, 1, 1))
    for m in mats:
        g = g @ m
    T, suffix = [None] * len(mats), np.tile(np.eye(4), (n, 1, 1))
    for k in range(len(mats) - 1, -1, -1):
        O, Q, sign = parts[k]
        T[k] = (Q @ suffix) if sign > 0 else (inv(O) @ suffix)  # down: O e^d | Q S; up: Q^-1 e^-d | O^-1 S
        suffix = mats[k] @ suffix
    return g, T


def main(urdf, joints_csv, camera_tum, left, right, camera, out):
    joints = load(urdf)
    ends = {"left": left, "right": right}
    chains = {s: chain(joints, f, camera) for s, f in ends.items()}
    names = sorted({j[0] for c in chains.values() for j, _ in c})
    index = {n: i for i, n in enumerate(names)}
    log = pd.read_csv(joints_csv)
    cam = np.loadtxt(camera_tum, comments="#")
    t_cam = cam[:, 0]
    T_cam = np.tile(np.eye(4), (len(cam), 1, 1))
    T_cam[:, :3, :3], T_cam[:, :3, 3] = Rotation.from_quat(cam[:, 4:8]).as_matrix(), cam[:, 1:4]
    moving = [n for n in names if n in log.columns]
    spline = CubicSpline(log["time"].to_numpy(), log[moving].to_numpy())
    inside = (t_cam >= log["time"].iloc[0]) & (t_cam <= log["time"].iloc[-1])
    q = np.zeros((len(cam), len(names)))
    q[np.ix_(inside, [names.index(m) for m in moving])] = spline(t_cam[inside])
    zero = np.zeros((len(names), 6))
    heights = {}
    pelvis_link = common_link(joints, left, right)
    for s, f in ends.items():  # pelvis height above each sole, nominal (paper eq. 1)
        g, _ = fk(chain(joints, f, pelvis_link), names, q, zero, index)
        heights[s] = g[:, 2, 3]
    dz = heights["left"] - heights["right"]
    foot = np.where(dz > 0.05, "left", np.where(dz < -0.05, "right", ""))
    pairs = {s: np.flatnonzero(inside[:-1] & inside[1:] & (foot[:-1] == s) & (foot[1:] == s)) for s in ends}
    meas = {s: inv(T_cam[k]) @ T_cam[k + 1] for s, k in pairs.items()}

    def residuals(x, want_jac=False):
        delta = x.reshape(-1, 6)
        rs, Js = [], []
        for s, k in pairs.items():
            ga, Ta = fk(chains[s], names, q[k], delta, index)
            gb, Tb = fk(chains[s], names, q[k + 1], delta, index)
            dg = inv(ga) @ gb
            E = inv(meas[s]) @ dg
            r = np.c_[Rotation.from_matrix(E[:, :3, :3]).as_rotvec(), E[:, :3, 3]]
            rs.append((r / NOISE).ravel())
            if want_jac:
                J = np.zeros((len(k), 6, x.size))
                for f, ((name, *_), sign) in enumerate(chains[s]):
                    col = slice(6 * index[name], 6 * index[name] + 6)
                    J[:, :, col] += sign * (adjoint(inv(Tb[f])) - adjoint(inv(dg) @ inv(Ta[f])))
                Js.append((J / NOISE[None, :, None]).reshape(-1, x.size))
        r = np.concatenate(rs + [x / np.tile(PRIOR, len(names))])
        if not want_jac:
            return r
        return np.vstack(Js + [np.diag(1 / np.tile(PRIOR, len(names)))])

    fit = least_squares(lambda x: residuals(x), np.zeros(6 * len(names)),
                        jac=lambda x: residuals(x, True), method="trf", x_scale="jac")
    delta = fit.x.reshape(-1, 6)
    result = {n: (joints_origin(joints, n) @ se3_exp(delta[index[n]])).tolist() for n in names}
    with open(out, "w") as f:
        json.dump({"origins": result, "cost": float(fit.cost), "nfev": int(fit.nfev)}, f)


def common_link(joints, a, b):
    up_b = {j[2] for j in path_up(joints, b)}
    return next(j[2] for j in path_up(joints, a) if j[2] in up_b)


def joints_origin(joints, name):
    return next(j[3] for j in joints.values() if j[0] == name)


if __name__ == "__main__":
    main(*sys.argv[1:8])
