"""The reference data shipped in the repository's ``datasets/`` folder (the paper's DYROS-JET case)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .chain import COMPONENTS, Chain

#: ``datasets/`` next to the package (an editable install or a source checkout).
ROOT = Path(__file__).resolve().parent.parent / "datasets"


def path(*parts: str) -> Path:
    """Path of a shipped dataset file, with a clear error when the checkout does not have it."""
    p = ROOT.joinpath(*parts)
    if not p.exists():
        raise FileNotFoundError(
            f"{p}: shipped dataset not found; poecal's datasets/ folder comes with a source checkout "
            "(install with `pip install -e .` from the repository)"
        )
    return p


def paper_table1() -> pd.DataFrame:
    """The paper's Table I: local-POE link twists of DYROS-JET's left leg, nominal and "actual".

    One row per paper link (1..6 and ``tcp``); ``screw_joint`` is the joint whose screw follows the link and
    ``origin_joint`` the URDF joint whose origin the link inverts (the chain runs from the sole upward).
    """
    return pd.read_csv(path("dyros_jet", "paper_table1.csv"), dtype={"paper_link": str, "screw_joint": str})


def paper_left_chain(actual: bool = False) -> Chain:
    """DYROS-JET's left leg exactly as in the paper's Table I (sole -> hip yaw -> camera), one block per link,
    named after the URDF joint whose origin the link inverts (``tcp`` for the camera link).

    >>> c = paper_left_chain()
    >>> c.n_params, c.param_names[3:6], c.param_names[-1]
    (42, ('L_Sole_joint.vx', 'L_Sole_joint.vy', 'L_Sole_joint.vz'), 'tcp.vz')
    """
    t = paper_table1()
    legs = t[t.paper_link != "tcp"]
    which = "actual" if actual else "nominal"
    cols = [f"{which}_{c}" for c in COMPONENTS]
    screws = legs[[f"screw_{c}" for c in COMPONENTS]].to_numpy(float)
    return Chain.local_poe(
        list(legs.screw_joint),
        screws,
        legs[cols].to_numpy(float),
        t[t.paper_link == "tcp"][cols].to_numpy(float)[0],
        name="left",
        block_names=list(legs.origin_joint) + ["tcp"],
    )


def paper_left_params(actual: bool = True) -> np.ndarray:
    """Parameter vector (42,) of :func:`paper_left_chain` with the Table I nominal or actual twists."""
    return paper_left_chain(actual=actual).nominal.copy()
