"""The calibration report: SVG figures (:mod:`poecal.outputs.charts`) and one self-contained HTML page, from a
result folder's files; the plan's and the monitor's PNG figures (matplotlib).

What a calibration engineer asks, in that order: a verdict in plain words (what the walk determines, what it
cannot, which motions would), the numbers (errors before and after; in simulation or validation against the
truth, as distributions), the combinations of parameters the data determine with their std (and their true
values when known), how uncertain the calibrated model's predictions are, and how the fit got there
(convergence, the information per direction, the support phases, the clock offset). Every figure is embedded;
nothing is fetched; every name from the URDF is escaped (and drawn as plain text, never as math).
"""

from __future__ import annotations

import html
import io
import os
from pathlib import Path

import numpy as np

from .. import files
from ..errors import render as render_message
from . import charts, results
from .summary import Estimator

__all__ = ["COLORS", "pyplot", "plain", "short_label", "save_png", "CDF_POINTS", "cdf_points", "draw_cdf", "fig_errors", "fig_postures",
           "validation_rows",
           "fig_directions", "fig_information", "fig_convergence", "fig_support", "fig_clock_offset", "FIGURES",
           "MOTIONS", "verdict", "plan_figure", "monitor_figure", "labelled", "saved", "render", "CAPTIONS",
           "TRAINING_ONLY_CAPTION", "TRACKER_CAPTIONS", "render_into"]

COLORS = {"left": "#1f77b4", "right": "#d62728", "nominal": "#7f7f7f", "calibrated": "#2ca02c", "actual": "#ff7f0e",
          "prior": "#9467bd"}


def pyplot():
    """matplotlib's pyplot, off-screen, in the report's style."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9,
                         "text.usetex": False})
    return plt


def plain(texts) -> None:
    """Draw these text objects as plain text, never as math: URDF names may hold ``$`` and backslashes."""
    for t in texts:
        t.set_parse_math(False)


class Table(dict):
    """A result table as numpy columns by name (``t.col`` or ``t["col"]``); the report reads its tables this
    way, without pandas (whose import alone cost the report a third of a second)."""

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def __len__(self) -> int:
        return len(next(iter(self.values()))) if dict.__len__(self) else 0

    def where(self, rows) -> "Table":
        """The rows at ``rows`` (a boolean mask or indices)."""
        return Table({k: v[rows] for k, v in self.items()})


def _load(res: results.ResultFolder) -> dict:
    def table(name):
        return Table(res.columns(name)) if res.has(name) else None

    return {
        "summary": res.summary,
        "history": table("history"),
        "parameters": table("parameters"),
        "pairs": table("pairs"),
        "frames": table("frames"),
        "singular_values": table("singular_values"),
        "directions": table("directions"),
        "evaluation": table("evaluation"),
        "clock_offset": table("clock_offset"),
        "measurements": table("measurements"),
        "validation": validation_rows(res),
    }


def validation_rows(res: results.ResultFolder) -> list[tuple[str, str]]:
    """The report's rows of the validation written into the result folder (``poecal validate``), if any: the
    new data's mean errors before and after, and the verdict."""
    if not res.has("validation"):
        return []
    import json

    import pyarrow.parquet as pq

    from ..estimation.evaluate import Verdict

    path = res.folder / results.TABLES["validation"]
    t = res.columns("validation")
    meta = pq.read_schema(path).metadata or {}
    keep = t["frame_a"] != t["frame_b"] if "frame_a" in t else np.ones(len(t["err_pos_mm_nominal"]), bool)
    nom, cal = (float(np.mean(t[f"err_pos_mm_{k}"][keep])) for k in ("nominal", "calibrated"))
    units = "phases" if "frame_a" in t else "postures"
    got = {k.decode()[len("poecal."):]: json.loads(v) for k, v in meta.items() if k.startswith(b"poecal.")}
    source = got.get("measurements") or (got.get("source") or {}).get("joints") or "new data"
    rows = [("validation", f"{source}: mean position error {nom:.4g} -> {cal:.4g} mm (poecal validate, "
                           f"{results.TABLES['validation']})")]
    if "note" in got:
        rows.append(("validation note", got["note"]))
    if "verdict" in got:
        rows.append(("validation verdict", Verdict(**got["verdict"]).describe(units)))
    return rows


def save_png(fig, path: Path) -> bytes:
    """Write a figure as PNG (atomically) and return its bytes."""
    buf = io.BytesIO()
    # laid out once as the figure is drawn (bbox_inches="tight" drew every figure twice: half the report's time)
    if fig.get_layout_engine() is None:
        fig.set_layout_engine("tight")
    fig.savefig(buf, format="png")
    data = buf.getvalue()
    files.write_bytes(path, data)
    return data


#: A cumulative distribution is drawn through this many quantiles at most (a 120 s walk has 3600 pairs; the
#: curve is the same to a pixel, at a fraction of the drawing).
CDF_POINTS = 400


def cdf_points(x) -> tuple[np.ndarray, np.ndarray]:
    """``(x, share)``: the empirical cumulative distribution of ``x`` through at most :data:`CDF_POINTS` of its
    points (always the smallest and the largest), each on the exact distribution."""
    x = np.sort(np.asarray(x, float))
    share = np.arange(1, x.size + 1) / max(x.size, 1)
    if x.size > CDF_POINTS:
        keep = np.unique(np.linspace(0, x.size - 1, CDF_POINTS).round().astype(int))
        x, share = x[keep], share[keep]
    return x, share


def draw_cdf(ax: charts.Axes, x, **kw) -> None:
    if np.asarray(x).size:
        ax.line(*cdf_points(x), **kw)


def fig_errors(d) -> charts.Figure:
    """Error distributions before and after: the training pairs (or postures), and held-out / random
    configurations when the truth is known (simulation, validation), or held-out postures (cross-validation)."""
    ms = d["measurements"]
    if ms is not None:  # a tracker's postures
        unit = "postures"
        panels = [("training postures (measured)", ms, "err_pos_mm_nominal", "err_pos_mm_calibrated"),
                  ("held-out postures (cross-validation)", ms, "heldout_pos_mm_nominal", "heldout_pos_mm_calibrated")]
        xlabel = "marker position error [mm]"
    else:
        unit = "pairs"
        panels = [("training pairs (measured)", d["pairs"], "err_pos_mm_nominal", "err_pos_mm_calibrated")]
        xlabel = "relative position error [mm]"
    ev = d["evaluation"]
    if ev is not None:
        for kind in dict.fromkeys(ev.kind):
            panels.append((str(kind), ev.where(ev.kind == kind), "err_pos_mm_nominal", "err_pos_mm_calibrated"))
    panels = [pn for pn in panels if pn[1] is not None and len(pn[1])]
    # one panel is narrower than the title: the figure's width decides its wording
    title = ("Errors before and after calibration (cumulative distributions)" if len(panels) > 1
             else "Errors before and after calibration\n(cumulative distributions)")
    fig = charts.Figure(max(360 * len(panels), 470), 360, ncols=len(panels), title=title)
    for ax, (name, df, nom, cal) in zip(fig.axes, panels):
        if "frame_a" in df:
            df = df.where(df.frame_a != df.frame_b)  # not an anchored phase's first frame with itself
        draw_cdf(ax, df[nom], color=COLORS["nominal"], width=2, label=f"nominal (mean {df[nom].mean():.3g} mm)")
        draw_cdf(ax, df[cal], color=COLORS["calibrated"], width=2, label=f"calibrated (mean {df[cal].mean():.3g} mm)")
        if "pred_std_pos_mm" in df:
            draw_cdf(ax, 2 * df["pred_std_pos_mm"], color=COLORS["prior"], dash="--", width=1.2,
                     label="2 x predicted std")
        ax.set(log_x=True, ylim=(0.0, 1.03), xlabel=xlabel, ylabel=f"share of {unit}", title=name,
               legend_loc="lower right")
    return fig


def fig_postures(d) -> charts.Figure:
    """Per posture (file row), the held-out error of the nominal and the calibrated chain, and the robust
    weight the fit gave it: the postures that disagree with the rest stand out."""
    ms = d["measurements"]
    x = np.arange(len(ms))
    fig = charts.Figure(1000, 460, nrows=2, height_ratios=[3, 1.4])
    ax, wax = fig.axes
    ax.vbars(x - 0.2, ms.heldout_pos_mm_nominal, 0.4, color=COLORS["nominal"])
    ax.vbars(x + 0.2, ms.heldout_pos_mm_calibrated, 0.4, color=COLORS["calibrated"])
    ax.patch_label("nominal", COLORS["nominal"])
    ax.patch_label("calibrated", COLORS["calibrated"])
    xlim = (-0.7, len(ms) - 0.3)
    ax.set(xlim=xlim, ylabel="held-out error [mm]", legend_loc="upper right", xticks=(x, [""] * len(x)),
           title="Each posture predicted by a calibration that did not see it (cross-validation)")
    wax.markers(x, ms.robust_weight, color="black", size_px=4)
    wax.set(xlim=xlim, ylim=(0.0, 1.05), ylabel="robust weight", xlabel="posture (row of the measurement file)",
            xticks=(x, [str(r) for r in ms.row]), rotate_xticks=True, tick_font_px=8)
    return fig


def short_label(label: str, width: int = 60) -> str:
    """A direction's label cut to whole terms within ``width`` characters, ``...`` where terms were left out
    (the full label is in directions.parquet).

    >>> short_label("+0.58*R_KneePitch.wz +0.49*R_AnklePitch.wz -0.40*R_AnklePitch.wx", 45)
    '+0.58*R_KneePitch.wz +0.49*R_AnklePitch.wz ...'
    """
    terms, out = label.split(), []
    for t in terms:
        if out and len(" ".join(out + [t])) > width:
            return " ".join(out) + " ..."
        out.append(t)
    return " ".join(out)


def fig_directions(d) -> charts.Figure:
    """The combinations the data determine: estimate +- 2 std, the prior's 2 std, and the truth when known."""
    dr = d["directions"]
    n = len(dr)
    fig = charts.Figure(1000, max(260, 26 * n + 110))
    ax = fig.axes[0]
    y = np.arange(n)[::-1].astype(float)
    est, sd = np.asarray(dr.estimate_mm, float), np.asarray(dr.std_mm, float)
    prior = np.asarray(dr.prior_std_mm, float)
    if np.isfinite(prior).any():
        ax.hbars(y, -2 * prior, 4 * prior, height=0.6, color=COLORS["prior"], opacity=0.15, label="prior, 2 std")
    ax.xerrorbars(est, y, 2 * sd, color=COLORS["calibrated"], label="calibrated, 2 std")
    if np.isfinite(np.asarray(dr.actual_mm, float)).any():
        ax.markers(dr.actual_mm, y, color=COLORS["actual"], marker="x", size_px=7, label="actual (simulation)")
    ax.vline(0.0, color="black", width=0.6)
    ax.set(yticks=(y, [f"{k + 1}: {short_label(lbl)}" for k, lbl in enumerate(dr.label)]), ylim=(-0.7, n - 0.3),
           tick_font_px=9, xlabel="deviation from nominal [mm-equivalent; rotations at 0.5 m]",
           title=f"The {n} combinations the data determine, best determined first", legend_loc="lower right")
    return fig


def fig_information(d) -> charts.Figure:
    """Per direction, the data's information relative to the prior's (or the std, when truncating)."""
    s = np.asarray(d["singular_values"].singular_value, float)
    summ = d["summary"]
    rank, structural = summ["rank"], summ["structural_rank"]
    truncate = (summ.get("estimator") or {}).get("kind") == "truncate"
    fig = charts.Figure(900, 350)
    ax = fig.axes[0]
    idx = np.arange(1, s.size + 1)
    v = np.maximum(s / (s.max() if truncate and s.size else 1.0), 1e-18)
    ax.markers(idx[:rank], v[:rank], color=COLORS["calibrated"], size_px=6, label=f"determined by the data ({rank})")
    ax.markers(idx[rank:structural], v[rank:structural], color=COLORS["prior"], size_px=6,
               label=f"seen weakly, {'kept at nominal' if truncate else 'held by the prior'} ({structural - rank})")
    ax.markers(idx[structural:], v[structural:], color=COLORS["nominal"], size_px=6,
               label=f"invisible to {'the tracker' if summ.get('kind') == 'tracker' else 'relative poses'} "
                     f"({s.size - structural})")
    if not truncate:
        ax.hline(np.sqrt(3.0), color="black", dash="--")
        ax.text(s.size * 0.55, np.sqrt(3.0) * 1.6, "posterior std = prior std / 2", size_px=10)
        ylabel = "data / prior information (sigma / s)"
    else:
        ax.vline(rank + 0.5, color="black", dash="--")
        ylabel = "singular value / largest"
    ax.set(log_y=True, ylabel=ylabel, xlabel="direction", integer_x=True, legend_loc="lower left",
           title=f"What the {'postures' if summ.get('kind') == 'tracker' else 'walk'} can tell apart")
    return fig


def fig_convergence(d) -> charts.Figure:
    h = d["history"]
    tracker = d["measurements"] is not None
    what = "" if tracker else "relative "
    panels = [("mean_err_pos_mm", f"mean {what}position error [mm]")]
    if not tracker or np.any(h["mean_err_rot_mrad"] > 0):
        panels.append(("mean_err_rot_mrad", f"mean {what}orientation error [mrad]"))
    fig = charts.Figure(460 * len(panels), 330, ncols=len(panels),
                        title=f"Convergence on the training {'postures' if tracker else 'pairs (paper Fig. 5)'}")
    for ax, (col, label) in zip(fig.axes, panels):
        ax.line(h.iteration, h[col], color=COLORS["calibrated"], marker="o")
        ax.set(xlabel="iteration", ylabel=label, ylim=(0.0, None), integer_x=True)
    return fig


def fig_support(d) -> charts.Figure:
    fr = d["frames"]
    eps = d["summary"]["pair_options"]["epsilon_m"]
    fig = charts.Figure(1000, 330)
    ax = fig.axes[0]
    dz = np.asarray(fr.z_left_m - fr.z_right_m, float)
    t = np.asarray(fr.t_s, float)
    ax.line(t, dz, color="black", width=1, label="Z_left - Z_right")
    for foot in ("left", "right"):
        used = (fr.foot == foot) & (fr.phase >= 0)
        ax.markers(t[used], dz[used], color=COLORS[foot], size_px=3.5, label=f"{foot} support, used")
    ax.hline(eps, color="grey", dash="--")
    ax.hline(-eps, color="grey", dash="--", label=f"+-eps = {eps:g} m")
    ax.set(xlabel="time [s]", ylabel="[m]", title="Support foot detection (paper eq. 1, Fig. 1c)",
           legend_loc="upper right", legend_cols=4)
    return fig


def fig_clock_offset(d) -> charts.Figure:
    """The calibrated cost over the camera clock offsets tried, with the estimate and its std."""
    prof, clock = d["clock_offset"], d["summary"]["clock_offset"]
    fig = charts.Figure(1000, 330, ncols=2)
    ms, best, std = np.asarray(prof.offset_s, float) * 1e3, clock["offset_s"] * 1e3, clock["std_s"] * 1e3
    cost = np.asarray(prof.cost, float)
    near = np.abs(ms - best) <= max(10 * std, 5.0)
    for a, m in ((fig.axes[0], slice(None)), (fig.axes[1], near)):
        a.line(ms[m], cost[m], color="black", width=1, marker="o", marker_px=4)
        a.vspan(best - std, best + std, color=COLORS["calibrated"], opacity=0.25, label="estimate +- std")
        a.vline(best, color=COLORS["calibrated"], width=1.5)
        a.set(xlabel="camera clock lag behind the joints [ms]")
    fig.axes[0].set(ylabel="calibrated cost", title="Clock offset: the calibration's cost at each offset")
    fig.axes[1].set(title=f"near the estimate: {best:.2f} +- {std:.2f} ms", legend_loc="upper right")
    return fig


def fig_sole_motion(d) -> charts.Figure:
    """Per single-support phase, how far the support sole turned and shifted within it, against the limits."""
    motion = d["summary"]["sole_motion"]
    per = motion["per_phase"]
    fig = charts.Figure(1000, 350, ncols=2)
    x = np.arange(len(per))
    through = motion.get("through", "calibrated")
    for a, key, limit, unit, title in (
            (fig.axes[0], "turn_mrad", motion["turn_rad_limit"] * 1e3, "mrad",
             f"Support sole's largest turn in the phase ({through} chain)"),
            (fig.axes[1], "shift_mm", motion["shift_m_limit"] * 1e3, "mm", "... and its origin's largest shift")):
        vals = np.array([p[key] for p in per], float)
        a.vbars(x, vals, colors=[COLORS[p["foot"]] for p in per],
                outlines=["black" if p["moved"] else None for p in per])
        a.patch_label("left support", COLORS["left"])
        a.patch_label("right support", COLORS["right"])
        a.hline(limit, color="grey", dash="--", label=f"limit {limit:g} {unit}")
        a.set(ylim=(0.0, 1.3 * max(float(np.nanmax(vals)) if vals.size else 0.0, limit)), integer_x=True,
              xlabel="single-support phase (outlined: named as rolled or slipped)", ylabel=f"[{unit}]",
              title=title, legend_loc="upper left", legend_cols=3)
    return fig


#: The report's figures, in page order: name -> function(data) -> chart.
FIGURES = {
    "errors": fig_errors,
    "directions": fig_directions,
    "information": fig_information,
    "convergence": fig_convergence,
    "support": fig_support,
}


def _cell(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "-" if np.isnan(v) else f"{v:.6g}"
    return "-" if v is None else html.escape(str(v))


def _table(t: Table, columns=None) -> str:
    """An HTML table of ``t``'s ``columns`` (default all): numbers to 6 digits, missing ones as ``-``."""
    cols = list(t) if columns is None else list(columns)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_cell(t[c][i])}</td>" for c in cols) + "</tr>" for i in range(len(t)))
    return f'<table class="t"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _rows(summ: dict) -> list[tuple[str, str]]:
    est = summ.get("estimator") or {}
    if summ.get("kind") == "tracker":
        rows = [("postures", f"{summ['postures']}, {summ['measured']} measured"
                             + (f" (marker points {', '.join(map(str, summ['points']))})" if summ['points'] else ""))]
        rows += [("note", n) for n in summ.get("notes", [])]
    else:
        rows = [("pairs (left / right)", f"{summ['pairs']['left']} / {summ['pairs']['right']}")]
    if est.get("kind") == "truncate":
        rows.append(("estimator", f"truncation: directions whose std exceeds "
                                  f"{est.get('max_std_m_equivalent', 0) * 1e3:g} mm stay at nominal"))
    elif est:
        std = est.get("prior_std") or {}
        scale = (f"{std['metre_equivalent'] * 1e3:.3g} mm, rotations {2 * std['metre_equivalent'] * 1e3:.3g} mrad"
                 if "metre_equivalent" in std else ", ".join(f"{k} {v * 1e3:.3g}" for k, v in std.items()))
        rows.append(("estimator", f"Gaussian prior on the origins' deviations, {scale} "
                                  f"({'chosen by the data' if est['kind'] == 'evidence' else 'fixed'}); "
                                  f"{Estimator.from_json(est).noise_text()}"))
    rot = [("rms orientation error, training",
            f"{summ['rms_err_rot_mrad_before']:.4g} -> {summ['rms_err_rot_mrad_after']:.4g} mrad")] \
        if "rms_err_rot_mrad_after" in summ else []
    rows += [("directions", f"{summ['rank']} determined by the data, {summ['unidentifiable_weak']} seen weakly, "
                            f"{summ['unidentifiable_structural']} invisible (of {summ['parameters']})"),
             ("rms position error, training", f"{summ['rms_err_pos_mm_before']:.4g} -> {summ['rms_err_pos_mm_after']:.4g} mm"),
             *rot,
             ("solver", f"{summ['solver']}: {summ['solver_status']} after {summ['iterations']} iterations; "
                        f"solve {summ['solve_time_s']:.2f} s, the whole job {summ['wall_time_s']:.2f} s")]
    for k, v in (summ.get("evaluation") or {}).items():
        rows.append((f"mean position error, {k}", f"{v['nominal_mm']:.4g} -> {v['calibrated_mm']:.4g} mm"
                     + (f" (calibrated from a poecal plan of the same duration: {v['calibrated_from_plan_mm']:.4g} mm)"
                        if "calibrated_from_plan_mm" in v else "")))
    for w in summ.get("worst_postures", [])[:3]:
        rows.append((f"worst posture, row {w['row']}", f"{w['heldout_mm']:.3g} mm held out, {w['train_mm']:.3g} mm "
                                                       f"in training, robust weight {w['robust_weight']:.2g}"))
    comp = summ.get("compliance") or {}
    if comp.get("joints") and "stiffness_nm_per_rad" not in comp:  # a tracker's (a walk's: its stiffness row)
        rows.append(("compliance", ", ".join(f"{j} {v:.3g} rad/(N m)" for j, v in comp["values_rad_per_Nm"].items())))
    rows += _walk_rows(summ)
    if summ.get("misfit"):
        rows.append(("warning", summ["misfit"]))
    return rows


def _walk_rows(summ: dict) -> list[tuple[str, str]]:
    """What a walking calibration found about its inputs: the odometry's frame, its noise, the soles."""
    rows = []
    frame = summ.get("odometry_frame") or {}
    if "angle_mrad" in frame:
        rows.append(("odometry's frame", f"{frame['angle_mrad'] / 1e3 * 180 / np.pi:.1f} deg from {frame['camera']!r}; "
                     + (f"calibrated on it as {frame['link']!r}" if frame["applied"]
                        else "left to the calibration (within a bent mount's reach, or not explained better)")))
    noise = summ.get("noise_shape") or {}
    if "ratio_mrad_per_mm" in noise:
        rows.append(("the walk's noise", f"{noise['ratio_mrad_per_mm']:.3g} mrad per mm of rotation to translation "
                     f"(looks per {noise['looks']}); "
                     + ("the fit weighted with it" if noise["changed"] else "the stated ratio kept")))
    comp = summ.get("compliance") or {}
    if comp.get("joints") and "stiffness_nm_per_rad" in comp:
        rows.append(("joint stiffness", f"from the {comp['source']} torques: " + ", ".join(
            f"{j} {comp['stiffness_nm_per_rad'][j]:.3g} +- {comp['stiffness_std_nm_per_rad'][j]:.2g} N m/rad"
            for j in comp["joints"])))
    elif comp.get("note") and comp.get("mode") != "off":
        rows.append(("joint compliance", f"none kept: {comp['note']}"))
    left = summ.get("remaining") or {}
    if left.get("by_cause"):
        rows.append(("what is left", f"residuals {left['over_noise']:.3g}x the noise the walk shows "
                     f"({left['noise_trans_mm']:.3g} mm, {left['noise_rot_mrad']:.3g} mrad per {left['looks']}); "
                     + "; ".join(f"{c['cause']} ({c['pairs']} pairs): {c['share']:.0%} of it, {c['over_noise']:.2g}x "
                                 "the noise there" for c in left["by_cause"] if c["pairs"])
                     + f"; {left['steady_share']:.0%} of it steady within a phase (white noise alone: "
                       f"{left['noise_steady_share']:.0%}; the rest is what the model misses)"))
    contact = summ.get("contact") or {}
    if contact.get("kept"):
        cv = contact.get("cross_validated_mm") or {}
        rows.append(("moving soles", "each sole moves with its measured wrench (a 6 x 6 matrix per foot, summary.json "
                     "contact)" + (f"; held out {cv['fixed']:.4g} mm on fixed soles, {cv['moving']:.4g} mm moving"
                                   if cv else "")))
    elif contact.get("cross_validated_mm"):  # looked for, not kept
        rows.append(("moving soles", f"not kept: {contact['note']}"))
    sole = summ.get("sole_motion") or {}
    if sole.get("phases"):
        worst = max(sole["per_phase"], key=lambda p: p["turn_mrad"])
        rows.append(("support sole", f"moved in {sole['moved']} of {sole['phases']} phases (largest turn "
                     f"{worst['turn_mrad']:.3g} mrad, at {worst['t_start_s']:.2f} s)"
                     + ("" if sole["moved"] else ": the fixed-sole model holds")))
    return rows


#: Which motion excites which kind of joint, for the verdict's advice.
MOTIONS = (("Yaw", "turning (the hip yaw joints)"), ("Roll", "side sway and pelvis roll"),
           ("Pitch", "deeper knee bends and pelvis pitch"), ("Knee", "deeper knee bends"))


def verdict(d) -> str:
    """What the walk determines, what it cannot, and which motions would determine more, in plain words."""
    summ = d["summary"]
    if summ.get("verdict"):
        return summ["verdict"] + (" Warning: " + summ["misfit"] if summ.get("misfit") else "")
    dr = d["directions"]
    joints: dict[str, int] = {}
    if dr is not None:
        for lead in dr.lead:
            j = str(lead).rsplit(".", 1)[0]
            joints[j] = joints.get(j, 0) + 1
    top = ", ".join(sorted(joints, key=lambda j: -joints[j])[:4]) or "no joint"
    weak = [s for s in summ.get("unidentifiable_directions", [])][: summ.get("unidentifiable_weak", 0)]
    weak_joints: dict[str, int] = {}
    for label in weak:
        for term in label.split():
            if "*" in term:
                j = term.split("*", 1)[1].rsplit(".", 1)[0]
                weak_joints[j] = weak_joints.get(j, 0) + 1
    advice = []
    for key, motion in MOTIONS:
        if any(key in j for j in weak_joints) and motion not in advice:
            advice.append(motion)
    held = "held by the prior" if (summ.get("estimator") or {}).get("kind") != "truncate" else "kept at nominal"
    text = (f"This motion determines {summ['rank']} of the {summ['parameters']} parameter directions, led by "
            f"{top}. It sees {summ['unidentifiable_weak']} more too weakly to determine them ({held}), and "
            f"{summ['unidentifiable_structural']} are invisible to relative poses (the soles, rotation about and "
            "translation along each joint axis).")
    if advice:
        text += (f" The weak directions involve {', '.join(sorted(weak_joints, key=lambda j: -weak_joints[j])[:4])}: "
                 f"motions with more {', '.join(advice[:3])} would determine them; poecal plan designs such a "
                 "motion (if this one was planned already, plan a longer one: the same duration found no more).")
    if summ.get("misfit"):
        text += " Warning: " + summ["misfit"]
    return text


def plan_figure(folder: str | os.PathLike, motion, summary: dict, chains: dict[str, list[str]]) -> list[str]:
    """``plan.png`` of a plan folder: the joint trajectories of each foot's chain over the support (single
    support shaded in the foot's colour), and the predicted random-configuration error after each excitation
    phase against the nominal model and a plain walk of the same duration. Returns the names written."""
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(10, 8.4), sharex=True, gridspec_kw={"height_ratios": [2, 2, 1.6]})
    t = np.asarray(motion.time_s)
    support = np.asarray(motion.support)
    for ax, side in zip(axes[:2], ("left", "right")):
        for foot in ("left", "right"):
            on = np.r_[False, support == foot, False].astype(int)
            starts, ends = np.flatnonzero(np.diff(on) == 1), np.flatnonzero(np.diff(on) == -1) - 1
            for a, b in zip(starts, ends):
                ax.axvspan(t[a], t[b], color=COLORS[foot], alpha=0.08, lw=0)
        cmap = plt.get_cmap("tab20")
        for k, j in enumerate(chains[side]):
            ax.plot(t, motion.column(j), lw=1, color=cmap(k % 20), label=j)
        ax.set_ylabel("[rad]")
        ax.set_title(f"Joints of the {side} sole -> camera chain (shaded: left / right single support)")
        leg = ax.legend(fontsize=6, ncol=6, loc="upper right")
        plain(leg.get_texts())
    ax = axes[2]
    hist = summary["history"]
    pred = summary["predicted"]
    ax.step(hist["time_s"], hist["random_rms_mm"], where="post", color=COLORS["calibrated"],
            label="plan, after each phase (design, as refined)")
    ax.axhline(pred["nominal"]["random_rms_mm"], color=COLORS["nominal"], ls="--", lw=1, label="nominal model")
    ax.axhline(pred["walk"]["random_rms_mm"], color=COLORS["prior"], ls=":", lw=1.5,
               label=f"a {motion.duration_s:.0f} s walk, calibrated")
    ax.axhline(pred["plan"]["random_rms_mm"], color=COLORS["calibrated"], ls=":", lw=1.5,
               label="the plan, calibrated (its detected pairs)")
    ax.set_yscale("log")
    from matplotlib.ticker import LogLocator, ScalarFormatter

    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(plt.NullFormatter())
    labelled(ax, "time [s]", "RMS error [mm]", "Predicted random-configuration position error", "upper right")
    return saved(plt, fig, folder, "plan.png")


def monitor_figure(folder: str | os.PathLike, columns: dict, alarms: list[dict]) -> list[str]:
    """``monitor.png``: the test statistic of each single-support phase over its threshold (1: the alarm
    level), alarms marked with the joints they named, phases above the level inside an alarm's hold-off ringed.
    Returns the names written."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(12, 3.6))
    t = np.asarray(columns["t_start_s"], float)
    ratio = np.asarray(columns["statistic"], float) / np.asarray(columns["threshold"], float)
    for foot in ("left", "right"):
        m = np.asarray(columns["foot"]) == foot
        ax.plot(t[m], ratio[m], ".", ms=3, color=COLORS[foot], label=f"{foot} support phases")
    ax.axhline(1.0, color="k", lw=1, ls="--", label="alarm threshold")
    if "alarm" in columns:  # above the threshold but no alarm: the hold-off while the re-estimate settles
        quiet = (ratio > 1.0) & ~np.asarray(columns["alarm"], bool)
        if quiet.any():
            ax.plot(t[quiet], ratio[quiet], "o", ms=6, mfc="none", color=COLORS["actual"],
                    label="above, in the hold-off after an alarm (no new alarm)")
    for a in alarms:
        ax.axvline(a["t_s"], color=COLORS["actual"], lw=1.5)
        txt = ax.text(a["t_s"], ax.get_ylim()[1] * 0.95, " " + (", ".join(a["joints"]) or "alarm"), fontsize=7,
                      va="top", color=COLORS["actual"])
        plain([txt])
    labelled(ax, "time [s]", "statistic / threshold",
             "Kinematic consistency per single-support phase (score test against the current model)", "upper left")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the axes: clear of the alarms' names
    return saved(plt, fig, folder, "monitor.png")


def labelled(ax, xlabel: str, ylabel: str, title: str, legend_loc: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7, loc=legend_loc)


def saved(plt, fig, folder, name: str) -> list[str]:
    """Write ``fig`` as ``folder/name`` and close it; the names written."""
    save_png(fig, Path(folder) / name)
    plt.close(fig)
    return [name]


def render(folder: str | os.PathLike) -> Path:
    """(Re)write the report of a result folder: its SVG figures and ``report.html`` (figures inline)."""
    res = results.read(folder)
    names = render_into(res.folder, res.summary)
    results.register_derived(res.folder, names)
    return res.folder / results.REPORT


CAPTIONS = {
    "errors": "Relative position errors before (grey) and after (green) calibration. Training pairs are "
              "measured (odometry noise included); held-out walks and random configurations are against the "
              "truth, with the calibrated model's own 2-std prediction (dashed): the errors should lie left of it "
              "about 95 % of the time.",
    "directions": "Each row is a combination of joint-origin parameters the data determine (label: its largest "
                  "terms); its estimate with 2 std, against the prior's 2 std (shaded) and, in simulation, the "
                  "true value. Single parameters are rarely determined alone.",
    "information": "Per direction, how much the data know relative to the prior. Above the line the data "
                   "determine the direction; below it the prior does; grey ones the measurements cannot see at all.",
    "postures": "Per posture, the error of a calibration fitted on the other folds (green) and of the nominal "
                "chain with its tracker frame fitted on the same folds (grey); below, the robust weight the full "
                "fit gave the posture (1: fully trusted).",
    "convergence": "Mean relative position and orientation error of the training pairs per iteration.",
    "support": "Pelvis height difference over the two soles; single support beyond +-eps, double support dropped.",
    "clock_offset": "The calibration's cost (link twists fitted again) at each camera clock lag tried; the "
                    "estimate is its minimum, the band its std.",
    "sole_motion": "The paper's model holds while the support sole stays put. Through the calibrated chain (the "
                   "nominal one when the fit is a misfit) each frame of a stance gives the sole's pose relative to "
                   "the stance's first; a still sole of a robot bent by millimetres seems to turn by a milliradian "
                   "or two. Outlined bars are phases named as rolled or slipped.",
}


#: The errors' caption of a walk without a truth to compare with (a real robot's).
TRAINING_ONLY_CAPTION = ("Relative position errors of the training pairs before (grey) and after (green) "
                         "calibration, measured (odometry noise included): how well each model fits these pairs. How "
                         "the calibration predicts other motions, poecal validate on another walk says.")

#: Captions that differ for a tracker's postures.
TRACKER_CAPTIONS = {
    "errors": "Marker position errors before (grey: the nominal chain with its tracker frame and marker fitted) "
              "and after (green) calibration: on the training postures, and on each posture predicted by a "
              "calibration fitted without it (cross-validation). Only the held-out panel says how the calibrated "
              "URDF will do.",
    "convergence": "Mean marker position error of the training postures per iteration.",
}


def render_into(folder: Path, summary: dict) -> list[str]:
    """Write the figures and ``report.html`` into ``folder`` (a result folder or its staging folder) from its
    tables and ``summary``; returns the names written."""
    res = results.ResultFolder(Path(folder), summary, {})
    d = _load(res)
    figures = dict(FIGURES)
    if d["directions"] is None or not len(d["directions"]):
        figures.pop("directions")
    if d["frames"] is None:
        figures.pop("support")
    if d["measurements"] is not None:
        figures = {"errors": fig_errors, "postures": fig_postures, **{k: v for k, v in figures.items() if k != "errors"}}
    if d["clock_offset"] is not None:
        figures["clock_offset"] = fig_clock_offset
    if (d["summary"].get("sole_motion") or {}).get("per_phase"):
        figures["sole_motion"] = fig_sole_motion
    images = {}
    for name, draw in figures.items():
        fig = draw(d)
        fig.id = f"fig-{name}-"
        images[name] = fig.to_svg()
        files.write_text(folder / f"{name}.svg", images[name])
    summ = d["summary"]
    # messages recorded with the library's option marks read as its keywords here
    summary_html = "".join(f"<tr><th>{html.escape(a)}</th><td>{html.escape(render_message(b))}</td></tr>"
                           for a, b in _rows(summ) + d["validation"])
    nulls = "".join(f"<li><code>{html.escape(n)}</code></li>" for n in summ["unidentifiable_directions"])
    params = Table(d["parameters"])
    for c in ("nominal", "calibrated", "std") + (("actual",) if "actual" in params else ()):
        params[c] = np.asarray(params[c], float)

    captions = {**CAPTIONS, **(TRACKER_CAPTIONS if summ.get("kind") == "tracker" else {})}
    if summ.get("kind") != "tracker" and (d["evaluation"] is None or not len(d["evaluation"])):
        captions["errors"] = TRAINING_ONLY_CAPTION

    def img(name):
        return (f'<figure id="fig-{html.escape(name)}">{images[name]}'
                f"<figcaption>{html.escape(captions[name])}</figcaption></figure>")

    sections = [("Errors", "errors"), ("Postures", "postures"), ("What the data determine", "directions"), ("Information", "information"),
                ("Convergence", "convergence"), ("Support detection", "support"),
                ("Did the support sole stay put?", "sole_motion"), ("Clock offset", "clock_offset")]
    body = "\n".join(f"<h2>{title}</h2>\n{img(name)}" for title, name in sections if name in images)
    directions_html = ""
    if d["directions"] is not None and len(d["directions"]):
        cols = [c for c in ("label", "estimate_mm", "std_mm", "prior_std_mm", "actual_mm") if c in d["directions"]]
        directions_html = (f"<details><summary>The {len(d['directions'])} determined combinations (mm-equivalent)"
                           f"</summary>{_table(d['directions'], cols)}</details>")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>poecal calibration report</title>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; line-height: 1.4; }}
table.t, table.s {{ border-collapse: collapse; font-size: 13px; }}
table.t td, table.t th, table.s td, table.s th {{ padding: 3px 8px; border-bottom: 1px solid #ddd; text-align: right; }}
table.s th {{ text-align: left; }} table.s td {{ text-align: left; }}
p.verdict {{ font-size: 15px; background: #f3f7f3; padding: 0.8em 1em; border-left: 4px solid #2ca02c; }}
figure {{ margin: 1.2em 0; }} img, svg {{ max-width: 100%; height: auto; }} figcaption {{ font-size: 13px; color: #555; }}
details {{ margin: 1em 0; }} code {{ font-size: 12px; }}
</style></head><body>
<h1>poecal calibration report</h1>
<p class="verdict">{html.escape(render_message(verdict(d)))}</p>
<table class="s">{summary_html}</table>
{body}
{directions_html}
<details><summary>All {len(params)} parameters (nominal, calibrated, posterior std, actual when known)</summary>
{_table(params)}</details>
<details><summary>{len(summ["unidentifiable_directions"])} directions not determined, by name</summary><ul>{nulls}</ul></details>
</body></html>
"""
    files.write_text(folder / results.REPORT, page)
    return [f"{name}.svg" for name in images] + [results.REPORT]
