"""poecal's command line: argument parsing only; the work is done by the library."""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads: threaded BLAS is far slower on these small matrices

import argparse  # noqa: E402
import sys  # noqa: E402

from . import __version__  # noqa: E402
from .errors import PoecalError  # noqa: E402


def _parse_freeze(items):
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name] = float(value)
        except ValueError:
            raise PoecalError(f"--freeze {item!r}: expected JOINT=VALUE (radians or metres)") from None
    return out


def cmd_chain(args) -> int:
    """Print the local-POE chain between two URDF links and its nominal parameters."""
    import numpy as np

    from . import urdf

    robot = urdf.load(args.urdf)
    chain = urdf.build_chain(robot, args.start, args.end, _parse_freeze(args.freeze), name="chain")
    print(f"{robot.name}: {args.start} -> {args.end}, {chain.n_joints} joints, {chain.n_params} parameters")
    for i, name in enumerate(chain.joint_names):
        print(f"  joint {i + 1:2d} {name:24s} screw {np.array2string(chain.screws[i] + 0.0, precision=3)}")
    for b, xi in chain.unpack(chain.nominal).items():
        print(f"  block {b:28s} xi = {np.array2string(xi, precision=5, suppress_small=True)}")
    T = chain.fk(np.zeros(chain.n_joints))
    print(f"  g(0) translation [m]: {np.array2string(T[:3, 3], precision=5)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poecal", description="Humanoid kinematic calibration from walking logs.")
    p.add_argument("--version", action="version", version=f"poecal {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("chain", help="show the local-POE chain between two links of a URDF")
    c.add_argument("--urdf", required=True)
    c.add_argument("--from", dest="start", required=True, help="start link (e.g. the sole)")
    c.add_argument("--to", dest="end", required=True, help="end link (e.g. the camera)")
    c.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="hold joints at a value")
    c.set_defaults(func=cmd_chain)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PoecalError as e:
        print(f"poecal: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("poecal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
