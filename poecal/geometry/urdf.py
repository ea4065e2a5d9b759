"""URDF in and out: local-POE chains between any two links of a URDF tree, and calibrated URDF export.

The only module that reads or writes XML. Files are screened with defusedxml first (no DTD, no entities, no
network, bounded size): yourdfpy, on an XML error, silently "recovers" a partial robot, and poecal must never
calibrate a partial robot.

Parameters are named after URDF joints. A *block* is the twist ``xi`` of one joint origin in the URDF's
parent -> child direction, ``origin = e^[xi]`` (for zero rotation, ``xi.v`` is the origin's ``xyz``). Fixed
joints (and moving joints frozen at a value) fold into the block of the nearest moving joint below them on the
same branch; fixed joints below the last moving joint of a branch (sole, camera mount) form an end block
named after the joint that attaches the end link. A joint traversed upward (sole -> pelvis) enters the chain as
``e^-[s] q`` and ``e^-[xi]``.
"""

from __future__ import annotations

import collections
import difflib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .. import files
from ..errors import InputError, option
from . import lie
from .chain import Chain, Mimic, Model, resolve_mimic

__all__ = ["MAX_URDF_BYTES", "MOVING", "KNOWN_TYPES", "Joint", "Description", "BlockSource", "UrdfSource",
           "rpy_matrix", "rpy_from_matrix", "origin_matrix", "with_links", "load", "path_joints", "common_ancestor",
           "build_model", "build_chain", "joint_limits", "joint_velocity_limits", "format_number",
           "calibrated_origins", "joint_origin_spans", "export_text", "export", "physics_text"]

MAX_URDF_BYTES = 64 * 1024 * 1024
MOVING = ("revolute", "continuous", "prismatic")
KNOWN_TYPES = MOVING + ("fixed", "floating", "planar")


@dataclass(frozen=True)
class Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray  # 4x4, parent link -> joint frame
    axis: np.ndarray  # unit 3-vector in the joint frame
    lower: float
    upper: float
    mimic: Mimic | None  # <mimic joint multiplier offset>: this joint follows another
    velocity: float = math.nan  # <limit velocity> (rad/s, m/s prismatic); NaN where the URDF gives none
    effort: float = math.nan  # <limit effort> (N m, N prismatic); NaN where the URDF gives none

    @property
    def screw(self) -> np.ndarray:
        """Unit screw of the motion in the joint (child) frame, (omega, v)."""
        zero = np.zeros(3)
        return np.r_[zero, self.axis] if self.type == "prismatic" else np.r_[self.axis, zero]

    def motion(self, q: float) -> np.ndarray:
        return np.asarray(lie.exp(self.screw * q)) if self.type in MOVING else np.eye(4)


@dataclass(frozen=True, eq=False)
class Description:
    """A URDF's kinematic tree as parsed (safely) by poecal, with the original text kept for export."""

    path: Path
    name: str
    text: str
    joints: Mapping[str, Joint]
    links: tuple[str, ...]
    parent_joint: Mapping[str, str] = field(repr=False)  # child link -> joint
    link_set: frozenset = field(default=frozenset(), repr=False)
    inertials: Mapping[str, tuple[float, np.ndarray]] = field(default_factory=dict, repr=False)  # link -> (kg, com)

    def __post_init__(self):
        if not self.link_set:
            object.__setattr__(self, "link_set", frozenset(self.links))

    @property
    def root(self) -> str:
        return next(link for link in self.links if link not in self.parent_joint)


@dataclass(frozen=True)
class BlockSource:
    """How a parameter block maps back to one URDF joint origin: ``e^[xi] = prefix @ origin @ suffix``."""

    block: str
    owner: str  # the URDF joint whose <origin> carries the calibration
    prefix: np.ndarray
    suffix: np.ndarray
    joints: tuple[str, ...]  # all URDF joints folded into the block, top to bottom


@dataclass(frozen=True, eq=False)
class UrdfSource:
    robot: Description
    blocks: Mapping[str, BlockSource]
    frozen: Mapping[str, float]
    ends: Mapping[str, tuple[str, str]]  # chain name -> (start link, end link)


# ----------------------------------------------------------------------------------------------------------------
# parsing


def _floats(text: str | None, n: int, where: str, default: Sequence[float]) -> np.ndarray:
    if text is None:
        return np.asarray(default, float)
    try:
        vals = [float(x) for x in text.split()]
    except ValueError:
        raise InputError(f"{where}: expected {n} numbers, got {text!r}; fix the attribute") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{where}: expected {n} finite numbers, got {text!r}; fix the attribute")
    return np.asarray(vals)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF ``rpy``: fixed-axis roll, pitch, yaw, i.e. ``R = Rz(yaw) Ry(pitch) Rx(roll)``; (3,) or (N, 3).

    >>> np.round(rpy_matrix([0, 0, np.pi / 2]), 12) + 0.0
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    a = np.asarray(rpy, float)
    r, p, y = a[..., 0], a[..., 1], a[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(a.shape[:-1] + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -sp, cp * sr, cp * cr
    return R


def rpy_from_matrix(R) -> np.ndarray:
    """The URDF ``rpy`` of a rotation matrix (pitch in [-pi/2, pi/2]), exact up to rounding at and near gimbal lock.

    Yaw and pitch come from the first column; the roll is then read from what remains,
    ``Ry(p)^T Rz(y)^T R = Rx(r)``, so that near pitch = +-pi/2 (where yaw and roll are only defined together)
    an inaccurate yaw is absorbed by the roll and the angles still reproduce ``R``; at gimbal lock exactly the
    yaw is 0. Branch-free.

    >>> np.round(rpy_from_matrix(rpy_matrix([0.1, -0.2, 0.3])), 12)
    array([ 0.1, -0.2,  0.3])
    >>> np.round(rpy_from_matrix(rpy_matrix([0.4, np.pi / 2, 0.0])), 6)  # gimbal lock: the same rotation
    array([0.4     , 1.570796, 0.      ])
    """
    R = np.asarray(R, float)
    cp = np.hypot(R[0, 0], R[1, 0])
    p = np.arctan2(-R[2, 0], cp)
    y = np.arctan2(R[1, 0], R[0, 0])
    M = rpy_matrix([0.0, p, y]).T @ R  # = Rx(roll)
    return np.array([np.arctan2(M[2, 1], M[1, 1]), p, y])


def origin_matrix(xyz, rpy) -> np.ndarray:
    """The 4x4 transform of a URDF ``<origin xyz rpy>``; (3,) or batched (N, 3)."""
    xyz = np.asarray(xyz, float)
    T = np.zeros(xyz.shape[:-1] + (4, 4))
    T[..., :3, :3] = rpy_matrix(rpy)
    T[..., :3, 3] = xyz
    T[..., 3, 3] = 1.0
    return T


def _screen(path: Path) -> tuple[str, object]:
    """Read and parse a URDF with defusedxml; any DTD, entity or malformed XML is refused with one line."""
    import defusedxml
    import defusedxml.ElementTree as DET
    from xml.etree.ElementTree import ParseError

    files.check_regular(path, "URDF")
    try:
        if path.is_dir():
            raise InputError(f"{path}: is a folder; give the URDF file")
        size = path.stat().st_size
    except OSError as e:
        raise InputError(f"{path}: cannot read URDF ({e.strerror}); check the path") from None
    if size > MAX_URDF_BYTES:
        raise InputError(f"{path}: {size} bytes is too large for a URDF (limit {MAX_URDF_BYTES}); check the file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text at byte {e.start}; save the URDF as UTF-8") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read URDF ({e.strerror}); check the path") from None
    try:
        root = DET.fromstring(text.encode("utf-8"), forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except defusedxml.DTDForbidden:
        raise InputError(f"{path}: the URDF has a DOCTYPE/DTD; poecal refuses DTDs and entities (remove it)") from None
    except (defusedxml.EntitiesForbidden, defusedxml.ExternalReferenceForbidden):
        raise InputError(f"{path}: the URDF declares or references XML entities; expand them by hand") from None
    except ParseError as e:
        line, col = getattr(e, "position", (0, 0))
        raise InputError(f"{path}: malformed XML at line {line}, column {col} ({e.msg if hasattr(e, 'msg') else e}); "
                         "fix or regenerate the file (truncated?)") from None
    return text, root


def with_links(robot: Description, xml: str) -> Description:
    """The description with ``xml`` (links and joints) added at the end of its ``<robot>``, parsed again."""
    import tempfile

    end = robot.text.rfind("</robot>")
    if end < 0:
        raise InputError(f"{robot.path}: no </robot> to add links to")
    text = robot.text[:end] + xml + robot.text[end:]
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / robot.path.name
        p.write_text(text, encoding="utf-8")
        new = load(p)
    return Description(robot.path, new.name, text, new.joints, new.links, new.parent_joint, new.link_set, new.inertials)


def load(path: str | os.PathLike) -> Description:
    """Parse a URDF file into a :class:`Description` (kinematics only; meshes are never loaded).

    Linear in the file's size: one pass over the elements, one vectorised pass over the origins, and a tree
    check that visits every link once.
    """
    path = Path(path)
    text, root = _screen(path)
    if root.tag != "robot":
        raise InputError(f"{path}: root element is <{root.tag}>, a URDF needs <robot>; check the file")
    links = []
    inertials: dict[str, tuple[float, np.ndarray]] = {}
    for el in root.iterfind("link"):
        name = el.get("name")
        if not name:
            raise InputError(f"{path}: a <link> has no name attribute; name it")
        links.append(name)
        inertial = el.find("inertial")
        if inertial is not None and inertial.find("mass") is not None:
            where = f"{path}: link {name!r} <inertial>"
            mass = float(_floats(inertial.find("mass").get("value"), 1, f"{where} <mass value>", (0.0,))[0])
            o = inertial.find("origin")
            com = _floats(o.get("xyz") if o is not None else None, 3, f"{where} <origin xyz>", (0, 0, 0))
            if mass < 0:
                raise InputError(f"{where}: negative mass {mass}; fix the URDF")
            inertials[name] = (mass, com)
    link_set = set(links)
    if len(link_set) != len(links):
        dup = sorted(n for n, k in collections.Counter(links).items() if k > 1)
        raise InputError(f"{path}: duplicate link names {dup[:8]}; make them unique")
    rows = []  # (name, type, parent, child, xyz, rpy, axis, lower, upper, mimic)
    parent_joint: dict[str, str] = {}
    names: set[str] = set()
    for el in root.iterfind("joint"):
        name, jtype = el.get("name"), el.get("type")
        if not name:
            raise InputError(f"{path}: a <joint> has no name attribute; name it")
        where = f"{path}: joint {name!r}"
        if name in names:
            raise InputError(f"{where}: duplicate joint name; make joint names unique")
        names.add(name)
        if jtype not in KNOWN_TYPES:
            raise InputError(f"{where}: unknown type {jtype!r}; use one of {', '.join(KNOWN_TYPES)}")
        p, c = el.find("parent"), el.find("child")
        if p is None or c is None or not p.get("link") or not c.get("link"):
            raise InputError(f"{where}: needs <parent link=...> and <child link=...>")
        parent, child = p.get("link"), c.get("link")
        for role, link in (("parent", parent), ("child", child)):
            if link not in link_set:
                raise InputError(f"{where}: {role} link {link!r} is not defined{_suggest(link, links)}")
        if child in parent_joint:
            raise InputError(f"{where}: link {child!r} already has parent joint {parent_joint[child]!r}; "
                             "a URDF must be a tree")
        o = el.find("origin")
        xyz = _floats(o.get("xyz") if o is not None else None, 3, f"{where} <origin xyz>", (0, 0, 0))
        rpy = _floats(o.get("rpy") if o is not None else None, 3, f"{where} <origin rpy>", (0, 0, 0))
        a = el.find("axis")
        axis = _floats(a.get("xyz") if a is not None else None, 3, f"{where} <axis xyz>", (1, 0, 0))
        if jtype in MOVING:
            norm = np.linalg.norm(axis)
            if norm < 1e-9:
                raise InputError(f"{where}: <axis xyz> is zero; give the joint axis")
            axis = axis / norm
        lim = el.find("limit")
        lower = upper = velocity = effort = math.nan
        if lim is not None:
            lower = float(_floats(lim.get("lower"), 1, f"{where} <limit lower>", (math.nan,))[0])
            upper = float(_floats(lim.get("upper"), 1, f"{where} <limit upper>", (math.nan,))[0])
            velocity = _limit_bound(lim, "velocity", where, "the joint's speed limit (rad/s, m/s prismatic)")
            effort = _limit_bound(lim, "effort", where, "the actuator's torque limit (N m, N prismatic)")
        if jtype == "continuous":
            lower, upper = -math.pi, math.pi
        # a <mimic> on a joint that does not move (some URDFs have them on fixed gripper links) says nothing
        mimic = _mimic(el.find("mimic"), where) if jtype in MOVING else None
        rows.append((name, jtype, parent, child, xyz, rpy, axis, lower, upper, mimic, velocity, effort))
        parent_joint[child] = name
    roots = [link for link in links if link not in parent_joint]
    if len(roots) != 1:
        raise InputError(f"{path}: the URDF must have exactly one root link, found {roots[:5]}; connect the tree")
    origins = origin_matrix(np.array([r[4] for r in rows]).reshape(-1, 3), np.array([r[5] for r in rows]).reshape(-1, 3))
    joints = {r[0]: Joint(r[0], r[1], r[2], r[3], origins[k], r[6], r[7], r[8], r[9], r[10], r[11])
              for k, r in enumerate(rows)}
    _check_tree(path, links, parent_joint, joints)
    return Description(path, root.get("name", path.stem), text, joints, tuple(links), parent_joint, frozenset(link_set),
                       inertials)


def _limit_bound(lim, name: str, where: str, what: str) -> float:  # NaN where absent or 0 (exporters' "unset")
    v = float(_floats(lim.get(name), 1, f"{where} <limit {name}>", (math.nan,))[0])
    if v < 0:
        raise InputError(f"{where} <limit {name}>: {v:g} is negative; give {what}, or 0 or nothing for none")
    return math.nan if v == 0 else v


def _mimic(el, where: str) -> Mimic | None:
    if el is None:
        return None
    leader = el.get("joint")
    if not leader:
        raise InputError(f"{where} <mimic>: no joint attribute; name the joint it follows")
    multiplier = float(_floats(el.get("multiplier"), 1, f"{where} <mimic multiplier>", (1.0,))[0])
    offset = float(_floats(el.get("offset"), 1, f"{where} <mimic offset>", (0.0,))[0])
    return Mimic(leader, multiplier, offset)


def _check_mimic(path: Path, joints: Mapping[str, Joint], name: str) -> None:
    """The mimic joint ``name`` (on a chain) follows a moving joint of the URDF, and no joint follows itself."""
    j = joints[name]
    where = f"{path}: joint {name!r} <mimic joint={j.mimic.leader!r}>"
    seen, cur = {name}, j.mimic.leader
    while True:
        if cur not in joints:
            raise InputError(f"{where}: no such joint{_suggest(cur, list(joints))}")
        if joints[cur].type not in MOVING:
            raise InputError(f"{where}: {cur!r} is {joints[cur].type}; a mimic joint follows a moving joint")
        if joints[cur].mimic is None:
            return
        if cur in seen:
            raise InputError(f"{where}: the mimic joints follow each other in a cycle through {cur!r}; let one of "
                             "them lead")
        seen.add(cur)
        cur = joints[cur].mimic.leader


def _check_tree(path: Path, links, parent_joint, joints) -> None:
    """Every link reaches the root: walk up from each link, stopping at links already known to reach it."""
    reaches: set[str] = set()
    for link in links:
        trail, on_trail, cur = [], set(), link
        while cur in parent_joint and cur not in reaches:
            if cur in on_trail:
                raise InputError(f"{path}: joints form a cycle through link {cur!r}; a URDF must be a tree")
            trail.append(cur)
            on_trail.add(cur)
            cur = joints[parent_joint[cur]].parent
        reaches.update(trail)


def _suggest(name: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(candidates), n=5, cutoff=0.4)
    return f"; closest names: {', '.join(close)}" if close else ""


def _ancestors(robot: Description, link: str) -> list[str]:
    """Joints from ``link`` up to the root, nearest first."""
    out, cur = [], link
    while cur in robot.parent_joint:
        j = robot.parent_joint[cur]
        out.append(j)
        cur = robot.joints[j].parent
    return out


def path_joints(robot: Description, start: str, end: str) -> tuple[list[str], list[str]]:
    """(joints going up from ``start`` to the common ancestor, joints going down from it to ``end``)."""
    for link in (start, end):
        if link not in robot.link_set:
            raise InputError(f"{robot.path}: unknown link {link!r}{_suggest(link, robot.links)}")
    if start == end:
        raise InputError(f"{robot.path}: chain from {start!r} to itself; give two different links")
    up_a, up_b = _ancestors(robot, start), _ancestors(robot, end)
    links_a = [start] + [robot.joints[j].parent for j in up_a]
    links_b = [end] + [robot.joints[j].parent for j in up_b]
    on_b = set(links_b)
    common = next(link for link in links_a if link in on_b)
    return up_a[: links_a.index(common)], list(reversed(up_b[: links_b.index(common)]))


def common_ancestor(robot: Description, a: str, b: str) -> str:
    """The link where the paths up from ``a`` and ``b`` meet (the pelvis, for two feet)."""
    up, _ = path_joints(robot, a, b)
    return robot.joints[up[-1]].parent if up else a


# ----------------------------------------------------------------------------------------------------------------
# chains


def _joint_transform(robot: Description, name: str, frozen: Mapping[str, float]) -> np.ndarray:
    j = robot.joints[name]
    return j.origin @ j.motion(frozen.get(name, 0.0)) if name in frozen else j.origin


def _is_moving(robot: Description, name: str, frozen: Mapping[str, float]) -> bool:
    return robot.joints[name].type in MOVING and name not in frozen


def _branch_blocks(robot: Description, joints_top_down: list[str], end_link: str, frozen) -> list:
    """Split one branch (joints from the common ancestor down to an end link) into tokens top -> bottom:
    ``("block", BlockSource)`` and ``("joint", name)``."""
    tokens, pending = [], []
    for name in joints_top_down:
        j = robot.joints[name]
        if j.type in ("floating", "planar"):
            raise InputError(f"{robot.path}: joint {name!r} on the chain is {j.type}; poecal supports revolute, "
                             "continuous, prismatic and fixed joints (freeze it or pick other links)")
        if _is_moving(robot, name, frozen):
            prefix = np.eye(4)
            for f in pending:
                prefix = prefix @ _joint_transform(robot, f, frozen)
            tokens.append(("block", BlockSource(name, name, prefix, np.eye(4), tuple(pending) + (name,))))
            tokens.append(("joint", name))
            pending = []
        else:
            pending.append(name)
    if pending:
        owner = pending[-1]
        prefix = np.eye(4)
        for f in pending[:-1]:
            prefix = prefix @ _joint_transform(robot, f, frozen)
        suffix = robot.joints[owner].motion(frozen[owner]) if owner in frozen else np.eye(4)
        tokens.append(("block", BlockSource(owner, owner, prefix, suffix, tuple(pending))))
    return tokens


def build_model(
    robot: Description,
    chains: Mapping[str, tuple[str, str]],
    freeze: Mapping[str, float] | None = None,
) -> Model:
    """One :class:`Model` over a shared parameter vector for several chains, e.g.
    ``{"left": ("L_Sole", "Camera"), "right": ("R_Sole", "Camera")}``; joints in ``freeze`` are held at the
    given value (radians or metres) and folded into a link."""
    freeze = dict(freeze or {})
    for name in freeze:
        if name not in robot.joints:
            raise InputError(f"{robot.path}: cannot freeze unknown joint {name!r}{_suggest(name, list(robot.joints))}")
        if robot.joints[name].type not in MOVING:
            raise InputError(f"{robot.path}: cannot freeze joint {name!r}: it is {robot.joints[name].type}, not moving")
    given = dict(freeze)
    mimic, leaders = {}, set()
    follows = {n: j.mimic for n, j in robot.joints.items() if j.mimic is not None}
    for cname, (start, end) in chains.items():  # mimic joints on the chains: follow their leader, or are frozen
        for name in sum(path_joints(robot, start, end), []):
            if robot.joints[name].mimic is None or name in given:
                continue
            _check_mimic(robot.path, robot.joints, name)
            m, value, followed = resolve_mimic(follows, name, given)
            leaders |= followed
            if m is None:
                freeze[name] = value
            else:
                mimic[name] = m
    blocks: dict[str, BlockSource] = {}
    layouts = {}
    on_paths = set()
    for cname, (start, end) in chains.items():
        up, down = path_joints(robot, start, end)
        on_paths.update(up + down)
        up_tokens = _branch_blocks(robot, list(reversed(up)), start, freeze)
        down_tokens = _branch_blocks(robot, down, end, freeze)
        seq = []  # chain order: start -> end; up tokens reversed and inverted
        for kind, item in reversed(up_tokens):
            seq.append((kind, item, -1))
        for kind, item in down_tokens:
            seq.append((kind, item, +1))
        for kind, item, _ in seq:
            if kind == "block":
                prev = blocks.get(item.block)
                if prev is not None and (prev.joints != item.joints or not np.allclose(prev.prefix, item.prefix)):
                    raise InputError(f"{robot.path}: block {item.block!r} folds different joints in different "
                                     f"chains ({prev.joints} vs {item.joints}); use chains with the same common link")
                blocks.setdefault(item.block, item)
        layouts[cname] = seq
    unused = sorted(set(given) - on_paths - leaders)
    if unused:
        raise InputError(f"{robot.path}: frozen joints {unused} are on none of the chains; remove them from "
                         f"{option('freeze')}")
    names = tuple(blocks)
    index = {b: i for i, b in enumerate(names)}
    nominal = np.zeros((len(names), 6))
    for b, src in blocks.items():
        owner = robot.joints[src.owner]
        nominal[index[b]] = np.asarray(lie.log(src.prefix @ owner.origin @ src.suffix))
    out = {}
    for cname, seq in layouts.items():
        joint_names, screws, links, current = [], [], [], []
        for kind, item, sign in seq:
            if kind == "block":
                current.append((index[item.block], sign))
            else:
                joint_names.append(item)
                screws.append(sign * robot.joints[item].screw)
                links.append(tuple(current))
                current = []
        links.append(tuple(current))
        out[cname] = Chain(cname, tuple(joint_names), np.asarray(screws).reshape(-1, 6), tuple(links), names,
                           nominal.reshape(-1))
    return Model(names, nominal.reshape(-1), out, source=UrdfSource(robot, blocks, freeze, dict(chains)), mimic=mimic)


def build_chain(robot: Description, start: str, end: str, freeze: Mapping[str, float] | None = None,
                name: str = "chain") -> Chain:
    """The local-POE chain from link ``start`` to link ``end`` (its own parameter vector)."""
    return build_model(robot, {name: (start, end)}, freeze).chains[name]


def joint_limits(robot: Description, names: Sequence[str]) -> np.ndarray:
    """(n, 2) lower/upper limits in URDF convention (NaN where the URDF gives none)."""
    return np.array([[robot.joints[n].lower, robot.joints[n].upper] for n in names])


def joint_velocity_limits(robot: Description, names: Sequence[str]) -> np.ndarray:
    """(n,) ``<limit velocity>`` of the joints (rad/s, m/s prismatic), NaN where the URDF gives none."""
    return np.array([robot.joints[n].velocity for n in names], float)


# ----------------------------------------------------------------------------------------------------------------
# export


def format_number(x: float) -> str:
    """A float as URDF text: the shortest repr that reads back exactly, and 0 as ``0``."""
    return repr(float(x)) if x != 0 else "0"


def calibrated_origins(model: Model, params) -> dict[str, np.ndarray]:
    """New 4x4 ``<origin>`` per URDF joint whose block differs from nominal."""
    src: UrdfSource = model.source
    if not isinstance(src, UrdfSource):
        raise ValueError("model was not built from a URDF; nothing to export")
    p = np.asarray(params, float).reshape(-1, 6)
    nominal = model.nominal.reshape(-1, 6)
    out = {}
    for i, b in enumerate(model.blocks):
        if np.array_equal(p[i], nominal[i]):
            continue
        bs = src.blocks[b]
        out[bs.owner] = np.linalg.inv(bs.prefix) @ np.asarray(lie.exp(p[i])) @ np.linalg.inv(bs.suffix)
    return out


def _set_attr(tag: str, attr: str, value: str) -> str:
    """Set ``attr="value"`` inside one start tag's text, keeping everything else as written."""
    pattern = re.compile(rf"(\s{attr}\s*=\s*)([\"'])(.*?)\2", re.S)
    if pattern.search(tag):
        return pattern.sub(lambda m: f'{m.group(1)}"{value}"', tag, count=1)
    end = len(tag) - (2 if tag.endswith("/>") else 1)
    return f'{tag[:end].rstrip()} {attr}="{value}"{tag[end:]}'


def _tag_end(data: bytes, start: int) -> int:
    """Index just after the ``>`` that closes the start tag beginning at ``data[start]`` (quotes respected)."""
    quote = None
    for i in range(start + 1, len(data)):
        ch = data[i]
        if quote is not None:
            if ch == quote:
                quote = None
        elif ch in (0x22, 0x27):  # " or '
            quote = ch
        elif ch == 0x3E:  # >
            return i + 1
    raise ValueError("unterminated start tag")


def joint_origin_spans(text: str) -> dict[str, tuple[int, int, tuple[int, int] | None]]:
    """Byte spans in the UTF-8 text of each ``<joint>`` that is a child of ``<robot>``: joint name ->
    (start, end of its start tag, (start, end) of its ``<origin>`` start tag or None).

    Found by an XML parser, so that joints inside comments, CDATA or ``<transmission>`` blocks (which also
    contain ``<joint name=...>``) are never taken for the kinematic ones.
    """
    import xml.parsers.expat

    data = text.encode("utf-8")
    depth, current, out = 0, None, {}
    parser = xml.parsers.expat.ParserCreate()

    def start(tag, attrs):
        nonlocal depth, current
        depth += 1
        pos = parser.CurrentByteIndex
        if depth == 2 and tag == "joint":
            current = attrs.get("name")
            out[current] = (pos, _tag_end(data, pos), None)
        elif depth == 3 and tag == "origin" and current is not None and out[current][2] is None:
            s0, e0, _ = out[current]
            out[current] = (s0, e0, (pos, _tag_end(data, pos)))

    def end(tag):
        nonlocal depth, current
        if depth == 2:
            current = None
        depth -= 1

    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.Parse(data, True)
    return out


def export_text(model: Model, params) -> str:
    """The input URDF's text with the calibrated joint origins replaced and every other byte kept.

    The edit is textual (comments, formatting and unrelated elements stay as written); the result is parsed
    again and checked: the calibrated origins as intended, all other joints unchanged."""
    src: UrdfSource = model.source
    origins = calibrated_origins(model, params)
    text = src.robot.text
    if not origins:
        return text
    data = text.encode("utf-8")
    spans = joint_origin_spans(text)
    edits = []  # (start, end, replacement bytes), applied back to front
    for name, T in origins.items():
        if name not in spans:
            raise InputError(f"{src.robot.path}: cannot locate joint {name!r} in the text for export")
        xyz_s = " ".join(format_number(v) for v in T[:3, 3])
        rpy_s = " ".join(format_number(v) for v in rpy_from_matrix(T[:3, :3]))
        j_start, j_end, origin = spans[name]
        if origin is None:
            if data[j_end - 2: j_end] == b"/>":
                raise InputError(f"{src.robot.path}: joint {name!r} is an empty element; cannot add its origin")
            edits.append((j_end, j_end, f'<origin xyz="{xyz_s}" rpy="{rpy_s}"/>'.encode()))
        else:
            tag = data[origin[0]: origin[1]].decode("utf-8")
            edits.append((origin[0], origin[1], _set_attr(_set_attr(tag, "xyz", xyz_s), "rpy", rpy_s).encode()))
    for a, b, rep in sorted(edits, reverse=True):
        data = data[:a] + rep + data[b:]
    out = data.decode("utf-8")
    _check_export(src.robot, out, origins)
    return out


def _check_export(robot: Description, text: str, origins: Mapping[str, np.ndarray]) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "check.urdf"
        p.write_text(text, encoding="utf-8")
        new = load(p)
    for name, j in robot.joints.items():
        want = origins.get(name, j.origin)
        if not np.allclose(new.joints[name].origin, want, atol=1e-10, rtol=0):
            raise InputError(f"{robot.path}: the calibrated URDF did not reproduce joint {name!r} when read back; "
                             "the file's text could not be edited safely (report this file)")


def export(model: Model, params, out_path: str | os.PathLike) -> Path:
    """Write the calibrated URDF atomically to ``out_path`` (never over the model's input file)."""
    out_path = Path(out_path)
    src: UrdfSource = model.source
    if out_path.resolve() == src.robot.path.resolve():
        raise InputError(f"{out_path}: refusing to overwrite the input URDF; write the calibrated one elsewhere")
    files.write_text(out_path, export_text(model, params))
    return out_path


def physics_text(text: str, where: str = "URDF") -> str:
    """The URDF ``text`` for a physics engine's own URDF import (MuJoCo's): every ``<visual>`` and
    ``<collision>`` removed (meshes are never needed: contacts are the soles the caller adds) and a
    ``<mujoco><compiler .../>`` element that keeps the fixed links (soles, camera) as bodies. Parsed with
    defusedxml like every URDF poecal reads.

    >>> t = physics_text('<robot name="r"><link name="a"><visual><geometry><box size="1 1 1"/></geometry>'
    ...                  '</visual><inertial><mass value="1"/></inertial></link></robot>')
    >>> "<visual" in t, 'fusestatic="false"' in t
    (False, True)
    """
    import xml.etree.ElementTree as ET

    import defusedxml
    import defusedxml.ElementTree as DET

    try:
        root = DET.fromstring(text.encode("utf-8"), forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except (defusedxml.DefusedXmlException, ET.ParseError) as e:
        raise InputError(f"{where}: cannot be read for physics ({e}); check the URDF") from None
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
    for old in root.findall("mujoco"):
        root.remove(old)
    mj = ET.Element("mujoco")
    ET.SubElement(mj, "compiler", {"fusestatic": "false", "discardvisual": "true", "balanceinertia": "true",
                                    "strippath": "true"})
    root.insert(0, mj)
    return ET.tostring(root, encoding="unicode")
