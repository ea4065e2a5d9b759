"""``poecal chain``: the local-POE chain between two links of a URDF and its nominal parameters."""

from __future__ import annotations

import numpy as np

from ..geometry import urdf
from . import common

__all__ = ["register", "run"]



def register(parser) -> None:
    parser.add_argument("--urdf", required=True, help="the robot's URDF")
    parser.add_argument("--from", dest="start", required=True, help="start link (e.g. the sole)")
    parser.add_argument("--to", dest="end", required=True, help="end link (e.g. the camera)")
    parser.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="hold joints at a value")


def run(args) -> int:
    robot = urdf.load(args.urdf)
    chain = urdf.build_chain(robot, args.start, args.end, common.parse_freeze(args.freeze), name="chain")
    print(f"{robot.name}: {args.start} -> {args.end}, {chain.n_joints} joints, {chain.n_params} parameters")
    for i, name in enumerate(chain.joint_names):
        print(f"  joint {i + 1:2d} {name:24s} screw {np.array2string(chain.screws[i] + 0.0, precision=3)}")
    for b, xi in chain.unpack(chain.nominal).items():
        print(f"  block {b:28s} xi = {np.array2string(xi, precision=5, suppress_small=True)}")
    T = chain.fk(np.zeros(chain.n_joints))
    print(f"  g(0) translation [m]: {np.array2string(T[:3, 3], precision=5)}")
    return 0
