"""The local product-of-exponentials chain (paper eq. 5) and its named parameter vector.

``g(q) = L_1 e^[s_1]q_1 L_2 e^[s_2]q_2 ... L_n e^[s_n]q_n L_tcp``

Each link transform ``L_i`` is a product of parameter-twist exponentials ``e^(+-[xi_b])``. In the paper's pure
form every link is one ``e^[xi_i]``; chains read from a URDF may need two (an upward traversal uses
``e^-[xi]``, the inverse of the joint origin, and a link that joins two branches, e.g. left hip -> pelvis ->
camera, is the product of two origins). Parameters are grouped in *blocks* of six, ordered
``(wx, wy, wz, vx, vy, vz)`` like the twists; several chains of one robot share one parameter vector, so a
block used by two chains (the camera mount of both legs) is one set of unknowns.

>>> import numpy as np
>>> c = Chain.local_poe(["j1"], [[0, 0, 1, 0, 0, 0]], [[0, 0, 0, 0, 0, 0]], [0, 0, 0, 1.0, 0, 0])
>>> c.param_names[:3]
('j1.wx', 'j1.wy', 'j1.wz')
>>> np.round(c.fk([np.pi / 2])[:3, 3], 12)
array([0., 1., 0.])
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import casadi as cs
import numpy as np

from . import lie

__all__ = ["COMPONENTS", "COMPONENT_UNITS", "block_param_names", "is_rotation", "Chain", "Mimic", "Expansion",
           "resolve_mimic", "mimic_expansion", "Model", "rigid_inverse", "screw_motion"]

COMPONENTS = ("wx", "wy", "wz", "vx", "vy", "vz")
COMPONENT_UNITS = ("rad", "rad", "rad", "m", "m", "m")


def block_param_names(blocks: Sequence[str]) -> tuple[str, ...]:
    return tuple(f"{b}.{c}" for b in blocks for c in COMPONENTS)


def is_rotation(param_names: Sequence[str]) -> np.ndarray:
    """True for the rotation components (``wx wy wz``) of parameter names ``block.component``.

    >>> is_rotation(["hip.wx", "hip.vz"])
    array([ True, False])
    """
    return np.array([n.rsplit(".", 1)[-1].startswith("w") for n in param_names], dtype=bool)


@dataclass(frozen=True, eq=False)
class Chain:
    """A frozen serial chain in local-POE form.

    Attributes:
        name: label of the chain (e.g. ``"left"``).
        joint_names: the n moving joints in chain order (base first).
        screws: (n, 6) unit screws ``s_i`` in their link frames, ``(omega, v)``; revolute ``|omega| = 1``,
            prismatic ``omega = 0, |v| = 1``.
        links: n + 1 links, each a tuple of ``(block, sign)`` factors ``e^(sign [xi_block])``;
            ``links[i]`` precedes joint i, ``links[n]`` is the tool (camera) link.
        blocks: parameter block names (all chains of a model share them).
        nominal: (6 * len(blocks),) nominal parameter vector.
    """

    name: str
    joint_names: tuple[str, ...]
    screws: np.ndarray
    links: tuple[tuple[tuple[int, int], ...], ...]
    blocks: tuple[str, ...]
    nominal: np.ndarray

    def __post_init__(self):
        screws = np.asarray(self.screws, float).reshape(-1, 6)
        nominal = np.asarray(self.nominal, float).reshape(-1)
        object.__setattr__(self, "screws", screws)
        object.__setattr__(self, "nominal", nominal)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "blocks", tuple(self.blocks))
        object.__setattr__(self, "links", tuple(tuple((int(b), int(s)) for b, s in link) for link in self.links))
        n = len(self.joint_names)
        if screws.shape[0] != n:
            raise ValueError(f"chain {self.name!r}: {n} joints but {screws.shape[0]} screws")
        if len(self.links) != n + 1:
            raise ValueError(f"chain {self.name!r}: needs {n + 1} links (one before each joint and the tool)")
        if nominal.shape[0] != 6 * len(self.blocks):
            raise ValueError(f"chain {self.name!r}: nominal has {nominal.shape[0]} values, need 6 per block")
        for link in self.links:
            for b, s in link:
                if not 0 <= b < len(self.blocks) or s not in (1, -1):
                    raise ValueError(f"chain {self.name!r}: bad link factor {(b, s)}")
        for name, s in zip(self.joint_names, screws):
            w, v = np.linalg.norm(s[:3]), np.linalg.norm(s[3:])
            if not (abs(w - 1) < 1e-9 or (w < 1e-12 and abs(v - 1) < 1e-9)):
                raise ValueError(f"chain {self.name!r}: screw of joint {name!r} is not a unit screw: {s}")
        screws.setflags(write=False)
        nominal.setflags(write=False)

    # ----------------------------------------------------------------------------------------------------------
    @classmethod
    def local_poe(
        cls,
        joint_names: Sequence[str],
        screws,
        xi_links,
        xi_tcp,
        name: str = "chain",
        block_names: Sequence[str] | None = None,
    ) -> "Chain":
        """The paper's chain ``e^[xi_1] e^[s_1]q_1 ... e^[xi_n] e^[s_n]q_n e^[xi_tcp]``, one block per link;
        blocks are named ``block_names`` (n + 1 names), by default after the joint that follows each link
        (``L_KneePitch.wx``) and ``tcp`` for the last."""
        n = len(joint_names)
        names = tuple(block_names) if block_names is not None else tuple(joint_names) + ("tcp",)
        if len(names) != n + 1 or len(set(names)) != n + 1:
            raise ValueError(f"need {n + 1} distinct block names, got {names}")
        xi = np.vstack([np.asarray(xi_links, float).reshape(n, 6), np.asarray(xi_tcp, float).reshape(1, 6)])
        return cls(
            name=name,
            joint_names=tuple(joint_names),
            screws=np.asarray(screws, float),
            links=tuple(((i, 1),) for i in range(n + 1)),
            blocks=names,
            nominal=xi.reshape(-1),
        )

    # ----------------------------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_params(self) -> int:
        return self.nominal.shape[0]

    @property
    def param_names(self) -> tuple[str, ...]:
        return block_param_names(self.blocks)

    def is_prismatic(self) -> np.ndarray:
        return np.linalg.norm(self.screws[:, :3], axis=1) < 1e-12

    def pack(self, twists: Mapping[str, Sequence[float]] | np.ndarray) -> np.ndarray:
        """Flat parameter vector from a (n_blocks, 6) array or a ``{block: twist}`` mapping (others nominal)."""
        if isinstance(twists, Mapping):
            p = self.nominal.copy().reshape(-1, 6)
            for k, v in twists.items():
                if k not in self.blocks:
                    raise KeyError(f"unknown parameter block {k!r}; blocks are {', '.join(self.blocks)}")
                p[self.blocks.index(k)] = np.asarray(v, float)
            return p.reshape(-1)
        arr = np.asarray(twists, float)
        if arr.size != self.n_params:
            raise ValueError(f"need {self.n_params} parameters, got {arr.size}")
        return arr.reshape(-1).copy()

    def unpack(self, params) -> dict[str, np.ndarray]:
        """``{block: twist}`` of a flat parameter vector."""
        p = np.asarray(params, float).reshape(-1, 6)
        return {b: p[i].copy() for i, b in enumerate(self.blocks)}

    # ----------------------------------------------------------------------------------------------------------
    # symbolic

    def link_sym(self, i: int, p):
        """Symbolic 4x4 link transform ``L_i`` for parameter vector ``p`` (SX or MX)."""
        T = None
        for b, s in self.links[i]:
            E = lie.exp(s * p[6 * b : 6 * b + 6])
            T = E if T is None else T @ E
        return T if T is not None else cs.DM.eye(4)

    def joint_sym(self, i: int, qi):
        """Symbolic joint motion ``e^[s_i] q_i``."""
        return lie.exp(cs.DM(self.screws[i]) * qi)

    def fk_sym(self, q, p):
        """Symbolic ``g(q)`` (paper eq. 5): pose of the tool frame in the base frame."""
        T = self.link_sym(0, p)
        for i in range(self.n_joints):
            T = T @ self.joint_sym(i, q[i]) @ self.link_sym(i + 1, p)
        return T

    def relative_pose_sym(self, q_a, q_b, p):
        """Symbolic ``dg = g(q_a)^-1 g(q_b)`` (paper eq. 11)."""
        return lie.inverse(self.fk_sym(q_a, p)) @ self.fk_sym(q_b, p)

    # ----------------------------------------------------------------------------------------------------------
    # numeric (cached casadi Functions, mapped over batches)

    @functools.cached_property
    def fk_function(self) -> cs.Function:
        """``fk(q[n], p[P]) -> T[4x4]``, built once per chain."""
        q = cs.SX.sym("q", self.n_joints)
        p = cs.SX.sym("p", self.n_params)
        return cs.Function(f"fk_{_c_name(self.name)}", [q, p], [self.fk_sym(q, p)], ["q", "p"], ["T"])

    @functools.cached_property
    def relative_pose_function(self) -> cs.Function:
        """``dg(q_a[n], q_b[n], p[P]) -> dg[4x4]``, built once per chain."""
        qa, qb = cs.SX.sym("q_a", self.n_joints), cs.SX.sym("q_b", self.n_joints)
        p = cs.SX.sym("p", self.n_params)
        return cs.Function(
            f"dg_{_c_name(self.name)}", [qa, qb, p], [self.relative_pose_sym(qa, qb, p)], ["q_a", "q_b", "p"], ["dg"]
        )

    def _params(self, params) -> np.ndarray:
        return self.nominal if params is None else self.pack(params)

    def fk(self, q, params=None) -> np.ndarray:
        """Tool pose(s): q of shape (n,) gives (4, 4); (N, n) gives (N, 4, 4), by batched numpy products (the
        link factors once, every joint's motion in closed form); equal to :meth:`fk_sym` to rounding."""
        qq = _as_q(q, self.n_joints)
        links = self.link_factors(params)
        Q = np.atleast_2d(qq)
        T = np.broadcast_to(links[0], (Q.shape[0], 4, 4))
        for i in range(self.n_joints):
            T = T @ screw_motion(self.screws[i], Q[:, i]) @ links[i + 1]
        return T[0].copy() if qq.ndim == 1 else np.ascontiguousarray(T)

    def link_factors(self, params=None) -> list[np.ndarray]:
        """The link transforms ``L_0 .. L_n`` (4x4 each) of a parameter vector."""
        p = self._params(params).reshape(-1, 6)
        out = []
        for link in self.links:
            T = np.eye(4)
            for b, s in link:
                T = T @ np.asarray(lie.exp(s * p[b]))
            out.append(T)
        return out

    def relative_pose(self, q_a, q_b, params=None) -> np.ndarray:
        """``g(q_a)^-1 g(q_b)``; batched like :meth:`fk`."""
        qa, qb = _as_q(q_a, self.n_joints), _as_q(q_b, self.n_joints)
        if qa.shape != qb.shape:
            raise ValueError(f"q_a and q_b differ in shape: {qa.shape} vs {qb.shape}")
        return rigid_inverse(self.fk(qa, params)) @ self.fk(qb, params)

    def with_nominal(self, params) -> "Chain":
        """The same chain with another nominal parameter vector."""
        return replace(self, nominal=self.pack(params))


@dataclass(frozen=True)
class Mimic:
    """A joint that follows another (URDF ``<mimic>``): ``q = multiplier * q_leader + offset``."""

    leader: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True, eq=False)
class Expansion:
    """The chain's joint values from the values that are logged: ``q = matrix @ q_inputs + offset``, with
    ``inputs`` the leading joints and the joints no one leads (each mimic joint replaced by its leader)."""

    inputs: tuple[str, ...]
    matrix: np.ndarray  # (n, len(inputs))
    offset: np.ndarray  # (n,)

    @property
    def trivial(self) -> bool:
        return self.matrix.shape[0] == self.matrix.shape[1] and not self.offset.any() and \
            np.array_equal(self.matrix, np.eye(self.matrix.shape[0]))

    def apply(self, q_inputs) -> np.ndarray:
        """The joint values (..., n) of input values (..., len(inputs)); SX/MX column vectors too."""
        if isinstance(q_inputs, (cs.SX, cs.MX)):
            return cs.DM(self.matrix) @ q_inputs + cs.DM(self.offset)
        return np.asarray(q_inputs, float) @ self.matrix.T + self.offset


def resolve_mimic(follows: Mapping[str, Mimic], name: str, frozen: Mapping[str, float]
                  ) -> tuple[Mimic | None, float | None, set[str]]:
    """Mimic joint ``name`` as a function of the joint that finally leads it (one that follows no other, or a
    frozen one), given every mimic joint's own ``follows``: ``(Mimic, None, joints followed)``, or ``(None,
    value, joints followed)`` when that leader is frozen (then so is ``name``).

    >>> follows = {"lower": Mimic("middle", 2.0, -0.005), "middle": Mimic("top", 0.5, 0.01)}
    >>> m, _, seen = resolve_mimic(follows, "lower", {})
    >>> m.leader, m.multiplier, round(m.offset, 12), sorted(seen)
    ('top', 1.0, 0.015, ['middle', 'top'])
    >>> _, value, _ = resolve_mimic(follows, "lower", {"top": 0.2})
    >>> round(value, 12)
    0.215
    """
    mult, off, cur, seen = 1.0, 0.0, name, set()
    while cur in follows and (cur == name or cur not in frozen):
        m = follows[cur]
        mult, off, cur = mult * m.multiplier, mult * m.offset + off, m.leader
        seen.add(cur)
    if cur in frozen:
        return None, mult * frozen[cur] + off, seen
    return Mimic(cur, mult, off), None, seen


def mimic_expansion(joint_names: Sequence[str], mimic: Mapping[str, Mimic]) -> Expansion:
    """How the joints ``joint_names`` follow from the joints that are logged (:class:`Expansion`).

    >>> e = mimic_expansion(["top", "middle", "elbow"], {"middle": Mimic("top", 0.5, 0.01)})
    >>> e.inputs, e.apply([0.2, 1.0]).round(12).tolist()
    (('top', 'elbow'), [0.2, 0.11, 1.0])
    """
    inputs = tuple(dict.fromkeys(mimic[j].leader if j in mimic else j for j in joint_names))
    matrix = np.zeros((len(joint_names), len(inputs)))
    offset = np.zeros(len(joint_names))
    for k, j in enumerate(joint_names):
        m = mimic.get(j)
        if m is None:
            matrix[k, inputs.index(j)] = 1.0
        else:
            matrix[k, inputs.index(m.leader)] = m.multiplier
            offset[k] = m.offset
    return Expansion(inputs, matrix, offset)


@dataclass(frozen=True, eq=False)
class Model:
    """Chains of one robot over one shared parameter vector (e.g. ``{"left": ..., "right": ...}``).

    ``source`` carries what an importer needs to write the parameters back (see :mod:`poecal.geometry.urdf`).
    ``mimic``: the chains' joints that follow another joint (URDF ``<mimic>``, resolved to a leader no one
    leads); their values come from their leader's (:meth:`expansion`), never from a log of their own.
    """

    blocks: tuple[str, ...]
    nominal: np.ndarray
    chains: Mapping[str, Chain]
    source: object = field(default=None, repr=False)
    mimic: Mapping[str, Mimic] = field(default_factory=dict)

    def expansion(self, joint_names: Sequence[str]) -> Expansion:
        """:func:`mimic_expansion` of ``joint_names`` with the model's mimic joints."""
        return mimic_expansion(joint_names, self.mimic)

    def __post_init__(self):
        nominal = np.asarray(self.nominal, float).reshape(-1)
        nominal.setflags(write=False)
        object.__setattr__(self, "nominal", nominal)
        object.__setattr__(self, "blocks", tuple(self.blocks))
        object.__setattr__(self, "chains", dict(self.chains))
        for c in self.chains.values():
            if c.blocks != self.blocks or not np.array_equal(c.nominal, nominal):
                raise ValueError(f"chain {c.name!r} does not share the model's parameter blocks")

    @property
    def param_names(self) -> tuple[str, ...]:
        return block_param_names(self.blocks)

    @property
    def n_params(self) -> int:
        return self.nominal.shape[0]

    def with_nominal(self, params) -> "Model":
        p = next(iter(self.chains.values())).pack(params)
        return replace(self, nominal=p, chains={k: c.with_nominal(p) for k, c in self.chains.items()})


# ----------------------------------------------------------------------------------------------------------------


def _c_name(name: str) -> str:
    out = "".join(ch if ch.isalnum() else "_" for ch in name)
    return out if out and not out[0].isdigit() else "c_" + out


def _as_q(q, n: int) -> np.ndarray:
    arr = np.asarray(q, float)
    if arr.ndim == 1 and arr.shape[0] == n:
        return arr
    if arr.ndim == 2 and arr.shape[1] == n:
        return arr
    raise ValueError(f"joint vector(s) must have {n} entries (shape (n,) or (N, n)), got shape {arr.shape}")


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """The inverse of rigid transforms (..., 4, 4): ``[R^T, -R^T p]``.

    >>> T = np.eye(4); T[:3, 3] = [1.0, 2.0, 3.0]
    >>> rigid_inverse(T)[:3, 3]
    array([-1., -2., -3.])
    """
    T = np.asarray(T, float)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def screw_motion(screw: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``e^[S q]`` (N, 4, 4) for a joint screw ``S = (omega, v)`` with unit or zero ``omega`` and the values
    ``q`` (N,): Rodrigues' rotation and ``(I q + (1 - cos q) W + (q - sin q) W^2) v`` (Modern Robotics 3.88).

    >>> np.round(screw_motion(np.array([0, 0, 1.0, 0, 0, 0]), np.array([np.pi / 2]))[0, :2, :2], 12) + 0.0
    array([[ 0., -1.],
           [ 1.,  0.]])
    """
    q = np.asarray(q, float).reshape(-1)
    w, v = np.asarray(screw[:3], float), np.asarray(screw[3:], float)
    n = q.size
    out = np.zeros((n, 4, 4))
    out[:, 3, 3] = 1.0
    if not np.any(w):  # prismatic: a translation
        out[:, :3, :3] = np.eye(3)
        out[:, :3, 3] = q[:, None] * v
        return out
    theta = float(np.linalg.norm(w))
    if abs(theta - 1.0) > 1e-12:  # a screw with a scaled axis: scale the values instead
        w, v, q = w / theta, v / theta, q * theta
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    W2 = W @ W
    s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
    out[:, :3, :3] = np.eye(3) + s * W + (1 - c) * W2
    out[:, :3, 3] = q[:, None] * v + (1 - c[:, :, 0]) * (W @ v) + (q - np.sin(q))[:, None] * (W2 @ v)
    return out
