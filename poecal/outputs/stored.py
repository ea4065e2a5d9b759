"""What a result folder's files become again: the models of a tracker result, the pair options a walking result
was calibrated with, and the on-board monitor of a walking result (the same constants in ``poecal monitor`` and
the generated C).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..estimation import monitoring, pipeline, streaming
from ..estimation.prior import Groups
from ..estimation.residual import weights
from ..geometry import urdf
from ..geometry.robot import Robot
from ..walking import pairs as pairs_mod
from . import results
from .summary import WalkingSummary

__all__ = ["tracker_models", "recorded_pair_options", "read_walk", "monitor_of"]

def tracker_models(res: results.ResultFolder):
    """(nominal model, calibrated model, robot record) of a tracker result, from the folder's two URDFs."""
    robot = res.summary["robot"]
    chains = {"arm": (robot["base"], robot["tool"])}
    freeze = robot.get("freeze") or {}
    nom_desc = urdf.load(res.folder / results.NOMINAL_URDF)
    cal_desc = urdf.load(res.folder / results.CALIBRATED_URDF)
    return urdf.build_model(nom_desc, chains, freeze), urdf.build_model(cal_desc, chains, freeze), robot, nom_desc


def recorded_pair_options(res: results.ResultFolder) -> pairs_mod.PairOptions:
    """The calibration's pair options, its clock offset (given or estimated) included."""
    return WalkingSummary.from_json(res.summary, str(res.folder / results.SUMMARY)).pair_options


def read_walk(res: results.ResultFolder, walk: pipeline.WalkSource, robot: Robot, which: str,
              say=lambda _m: None) -> tuple[pipeline.Prepared, dict]:
    """A new walk through the walking pipeline with the result's pair options, on the result's ``which``
    (``nominal`` or ``calibrated``) URDF (loaded as ``robot``): ``(prepared, source)``."""
    return pipeline.read_walk(res.robot_spec(which), walk, robot, recorded_pair_options(res), say)


def monitor_of(res: results.ResultFolder, robot: Robot, options: monitoring.MonitorOptions) -> streaming.Monitor:
    """The constant model of the monitor from a calibration result: its calibrated parameters, the noise it was
    calibrated at, and their posterior covariance from the result's own pairs and prior
    (:func:`poecal.estimation.monitoring.posterior_monitor`)."""
    summ = WalkingSummary.from_json(res.summary, str(res.folder / results.SUMMARY))
    if summ.fit.settings is None:
        raise InputError(f"{res.folder / results.SUMMARY}: no noise settings; run the calibration again")
    names = robot.model.param_names
    w = weights(summ.fit.settings.sigma_rot_rad, summ.fit.settings.sigma_trans_m) / (summ.fit.sigma_scale or 1.0)
    component = Groups.make("component", names)
    change_std = component.expand(component.of(*options.change_std))
    estimator = summ.fit.estimator
    if estimator.prior_std:
        groups = Groups.make(estimator.prior_groups or "tied", names)
        prior = groups.expand([estimator.prior_std[g] for g in groups.names])
    else:  # a truncated fit: no prior of its own
        prior = change_std
    pair_cols = res.columns("pairs")
    table = pairs_mod.PairTable.from_columns(pair_cols, str(res.folder / "pairs.parquet"))
    pair_w = table.weights(summ.pair_options.odometry)
    if pair_cols.get("robust_weight") is not None:
        pair_w = pair_w * np.asarray(pair_cols["robust_weight"], float)
    odometry_scale = summ.pair_options.odometry_scale
    return monitoring.posterior_monitor(robot.model, table, pair_w, w, prior, change_std, options, odometry_scale)
