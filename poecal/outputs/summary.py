"""The summary of a calibration result, typed: what the fit decided (:class:`FitSummary`, shared by walking and
tracker results) and the whole summary of a walking calibration (:class:`WalkingSummary`).

``to_json()`` is ``summary.json``; ``from_json`` reads it back (a result folder written by an older poecal lacks
some fields: they read as None, and the reader that needs one says so). This module owns the schema: the other
modules take fields by name from these classes, not keys from the dictionary.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from ..errors import InputError
from ..estimation import solve
from ..geometry.chain import Model
from ..options import PairOptions, Settings

__all__ = ["Estimator", "FitSummary", "WalkingSummary"]


@dataclass(frozen=True)
class Estimator:
    """How the fit chose its estimate: ``evidence`` (the prior's scale chosen by the data), ``prior`` (a fixed
    prior) or ``truncate``; the noise scale the residuals showed; the prior's std per group (m, rad, or
    metre-equivalent), their grouping and the log evidence; the truncation's threshold (m-equivalent)."""

    kind: str
    noise_scale: float
    prior_std: dict | None = None
    prior_groups: str | None = None
    log_evidence: float | None = None
    max_std_m_equivalent: float | None = None
    frames_prior_std: float | None = None  # a tracker's frames: a prior so wide it is flat
    noise_std: dict | None = None  # the noise the fit assumed: {"trans_m", "rot_rad"} (stated or the default)

    @classmethod
    def of(cls, result: solve.Result, settings: Settings) -> "Estimator":
        x = result.extra
        kind = x.get("estimator", settings.estimator)
        prior = "prior_std" in x
        return cls(kind, result.sigma_scale, x["prior_std"] if prior else None, x.get("prior_groups") if prior else None,
                   x.get("log_evidence") if prior else None, settings.max_std if kind == "truncate" else None,
                   noise_std={"trans_m": settings.sigma_trans_m, "rot_rad": settings.sigma_rot_rad})

    def to_json(self) -> dict:
        out = {"kind": self.kind, "noise_scale": self.noise_scale}
        if self.prior_std is not None:
            out.update(prior_std=self.prior_std, prior_groups=self.prior_groups, log_evidence=self.log_evidence)
        if self.kind == "truncate":
            out["max_std_m_equivalent"] = self.max_std_m_equivalent
        if self.frames_prior_std is not None:
            out["frames_prior_std"] = self.frames_prior_std
        if self.noise_std is not None:
            out["noise_std"] = self.noise_std
        return out

    def noise_text(self) -> str:
        """The noise scale as a ratio to the noise the fit assumed, with that noise (stated or the default)."""
        n = self.noise_std
        assumed = f" ({n['trans_m'] * 1e3:.3g} mm, {n['rot_rad'] * 1e3:.3g} mrad)" if n else ""
        return f"the residuals {self.noise_scale:.3g}x the noise assumed{assumed}"

    @classmethod
    def from_json(cls, d: dict | None) -> "Estimator":
        d = d or {"kind": "truncate", "noise_scale": 1.0}
        return cls(**{f.name: d.get(f.name) for f in fields(cls)})


@dataclass(frozen=True)
class FitSummary:
    """What the fit decided, in the names every output uses: ``rank`` directions the data determine (std at
    most half the prior's, or within ``max_std`` when truncating), ``unidentifiable_weak`` the data see but
    do not determine (the prior holds them, or truncation keeps them at nominal), ``unidentifiable_structural``
    that the measurements cannot see."""

    parameters: int
    estimator: Estimator
    rank: int
    structural_rank: int
    condition_number: float
    unidentifiable_directions: list[str]
    unidentifiable_structural: int
    unidentifiable_weak: int
    base_parameters: list[str]
    cost_before: float
    cost_after: float
    sigma_scale: float
    solver: str
    solver_status: str
    iterations: int
    settings: Settings | None
    solve_time_s: float

    @classmethod
    def of(cls, model: Model, result: solve.Result, settings: Settings) -> "FitSummary":
        ident = result.identifiability
        null = ident.null_directions
        return cls(len(model.param_names), Estimator.of(result, settings), ident.rank, ident.structural_rank,
                   ident.condition_number, [d["label"] for d in null], sum(d["kind"] == "structural" for d in null),
                   sum(d["kind"] == "weak" for d in null), list(ident.base_parameters), result.cost_initial,
                   result.cost_final, result.sigma_scale, settings.solver, result.status, result.iterations, settings,
                   result.wall_time_s)

    def to_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["estimator"] = self.estimator.to_json()
        out["settings"] = asdict(self.settings) if self.settings is not None else None
        return out

    @classmethod
    def from_json(cls, d: dict) -> "FitSummary":
        values = {f.name: d.get(f.name) for f in fields(cls)}
        values["estimator"] = Estimator.from_json(d.get("estimator"))
        s = d.get("settings")
        if s is not None:
            s = dict(s)
            for key in ("bounds", "prior"):
                if s.get(key) is not None:
                    s[key] = tuple(s[key])
            s = Settings(**{k: v for k, v in s.items() if k in {f.name for f in fields(Settings)}})
        values["settings"] = s
        return cls(**values)


@dataclass(frozen=True)
class WalkingSummary:
    """The summary of a walking calibration (``summary.json``): the pairs and the data account, the pair
    options (the clock offset and odometry scale used included), the fit, the RMS errors of the training pairs
    before and after, the robot and the inputs, the clock offset, and what the run added (``extra``: the misfit,
    the clock hint, the odometry scale, a demo's evaluation, ...)."""

    pairs: dict
    data: dict
    pair_options: PairOptions
    fit: FitSummary
    rms_err_pos_mm_before: float
    rms_err_pos_mm_after: float
    rms_err_rot_mrad_before: float
    rms_err_rot_mrad_after: float
    robot: dict = field(default_factory=dict)
    inputs: dict | None = None
    clock_offset: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    wall_time_s: float | None = None

    def to_json(self) -> dict:
        out = {"pairs": self.pairs, "data": self.data, "pair_options": asdict(self.pair_options),
               **self.fit.to_json(),
               "rms_err_pos_mm_before": self.rms_err_pos_mm_before, "rms_err_pos_mm_after": self.rms_err_pos_mm_after,
               "rms_err_rot_mrad_before": self.rms_err_rot_mrad_before,
               "rms_err_rot_mrad_after": self.rms_err_rot_mrad_after,
               "robot": self.robot, "inputs": self.inputs, "clock_offset": self.clock_offset, **self.extra}
        if self.wall_time_s is not None:
            out["wall_time_s"] = self.wall_time_s
        return out

    #: The keys of ``summary.json`` that are this class's own fields (the fit's are :class:`FitSummary`'s).
    OWN = ("pairs", "data", "pair_options", "rms_err_pos_mm_before", "rms_err_pos_mm_after", "rms_err_rot_mrad_before",
           "rms_err_rot_mrad_after", "robot", "inputs", "clock_offset", "wall_time_s")

    @classmethod
    def from_json(cls, d: dict, where: str = "summary.json") -> "WalkingSummary":
        """A walking result's summary as written; the pair options of an older result that lacks them are an
        error naming the file."""
        if d.get("pair_options") is None:
            raise InputError(f"{where}: no pair options (a result of an older poecal); run the calibration again")
        opts = dict(d["pair_options"])
        if opts.get("contacts"):
            opts["contacts"] = tuple(opts["contacts"])
        opts = {k: v for k, v in opts.items() if k in {f.name for f in fields(PairOptions)}}
        fit_keys = {f.name for f in fields(FitSummary)}
        extra = {k: v for k, v in d.items() if k not in fit_keys and k not in cls.OWN}
        return cls(d.get("pairs") or {}, d.get("data") or {}, PairOptions(**opts), FitSummary.from_json(d),
                   d.get("rms_err_pos_mm_before"), d.get("rms_err_pos_mm_after"), d.get("rms_err_rot_mrad_before"),
                   d.get("rms_err_rot_mrad_after"), d.get("robot") or {}, d.get("inputs"), d.get("clock_offset") or {},
                   extra, d.get("wall_time_s"))
