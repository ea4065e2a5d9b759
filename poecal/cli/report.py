"""``poecal report``: (re)generate report.html and the PNG figures of a result folder."""

from __future__ import annotations

from ..outputs import report

__all__ = ["register", "run"]



def register(parser) -> None:
    parser.add_argument("dir")


def run(args) -> int:
    print(f"wrote {report.render(args.dir)}")
    return 0
