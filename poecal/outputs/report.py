"""The calibration report: PNG figures and one self-contained HTML page, from a result folder's files.

Figures: convergence (paper Fig. 5), parameters (paper Table II, with the actual values when known),
singular-value spectrum with the rank cut, residual histograms before/after per foot, and the support
timeline ``Z_left - Z_right`` with +-eps and the phases used (paper Fig. 1c).
"""

from __future__ import annotations

import base64
import html
import io
import os
from pathlib import Path

import numpy as np

from .. import files
from . import results

COLORS = {"left": "#1f77b4", "right": "#d62728", "nominal": "#7f7f7f", "calibrated": "#2ca02c", "actual": "#ff7f0e"}


def pyplot():
    """matplotlib's pyplot, off-screen, in the report's style; text is never read as math (URDF names may hold
    ``$`` and backslashes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9,
                         "text.parse_math": False, "text.usetex": False})
    return plt


def _load(res: results.ResultFolder) -> dict:
    return {
        "summary": res.summary,
        "history": res.table("history"),
        "parameters": res.table("parameters"),
        "pairs": res.table("pairs"),
        "frames": res.table("frames"),
        "singular_values": res.table("singular_values"),
        "clock_offset": res.table("clock_offset") if res.has("clock_offset") else None,
    }


def save_png(fig, path: Path) -> bytes:
    """Write a figure as PNG (atomically) and return its bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    data = buf.getvalue()
    files.write_bytes(path, data)
    return data


def fig_convergence(d, plt):
    h = d["history"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, col, label in ((axes[0], "mean_err_pos_mm", "mean relative position error [mm]"),
                           (axes[1], "mean_err_rot_mrad", "mean relative orientation error [mrad]")):
        ax.plot(h.iteration, h[col], "o-", color=COLORS["calibrated"])
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
    fig.suptitle("Convergence on the training pairs (paper Fig. 5)")
    return fig


def fig_parameters(d, plt):
    p = d["parameters"]
    has_actual = "actual" in p.columns
    mask = p.calibrated != p.nominal
    if has_actual:
        mask |= p.actual != p.nominal
    moved = p[mask] if mask.any() else p
    scale = 1e3  # m -> mm, rad -> mrad
    x = np.arange(len(moved))
    fig, ax = plt.subplots(figsize=(max(6, 0.22 * len(moved) + 2), 3.8))
    delta = (moved.calibrated - moved.nominal).to_numpy() * scale
    ax.bar(x - 0.2 if has_actual else x, delta, width=0.4, color=COLORS["calibrated"], label="calibrated - nominal")
    if has_actual:
        ax.bar(x + 0.2, (moved.actual - moved.nominal).to_numpy() * scale, width=0.4, color=COLORS["actual"],
               label="actual - nominal")
    std = moved["std"].to_numpy() * scale
    ok = np.isfinite(std)
    if ok.any():
        ax.errorbar((x - 0.2 if has_actual else x)[ok], delta[ok], yerr=std[ok], fmt="none", ecolor="k", capsize=2,
                    label="1 std (identifiable parameters)")
    ax.set_xticks(x, moved.name, rotation=90, fontsize=6)
    ax.set_ylabel("change [mm or mrad]")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    ax.set_title("Parameter changes (paper Table II); unidentifiable combinations stay at nominal")
    return fig


def fig_singular_values(d, plt):
    s = d["singular_values"].singular_value.to_numpy()
    summ = d["summary"]
    rank, structural = summ["rank"], summ["structural_rank"]
    fig, ax = plt.subplots(figsize=(8, 3.4))
    idx = np.arange(1, s.size + 1)
    smax = s.max() if s.size else 1.0
    sv = np.maximum(s / smax, 1e-18)
    ax.semilogy(idx[:rank], sv[:rank], "o", color=COLORS["calibrated"], label=f"identified ({rank})")
    ax.semilogy(idx[rank:structural], sv[rank:structural], "o", color=COLORS["actual"],
                label=f"weakly excited, kept at nominal ({structural - rank})")
    ax.semilogy(idx[structural:], sv[structural:], "o", color=COLORS["nominal"],
                label=f"structurally invisible ({s.size - structural})")
    ax.axvline(rank + 0.5, color="k", ls="--", lw=1)
    ax.text(rank + 0.7, sv[0] * 0.3, "rank cut", fontsize=8)
    ax.set_xlabel("direction")
    ax.set_ylabel("singular value / largest")
    ax.set_title(f"Singular values of the whitened Jacobian (condition number of the identified part "
                 f"{summ['condition_number']:.3g})")
    ax.legend(fontsize=7, loc="lower left")
    return fig


def fig_residuals(d, plt):
    pr = d["pairs"]
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.5))
    for i, foot in enumerate(("left", "right")):
        sub = pr[(pr.foot == foot) & (pr.frame_a != pr.frame_b)]  # not an anchored phase's self-pair
        for j, (kind, unit) in enumerate((("pos", "mm"), ("rot", "mrad"))):
            ax = axes[i, j]
            before, after = sub[f"err_{kind}_{unit}_nominal"], sub[f"err_{kind}_{unit}_calibrated"]
            if len(sub):
                bins = np.linspace(0, max(before.max(), after.max()) * 1.05 + 1e-12, 30)
                ax.hist(before, bins=bins, alpha=0.6, color=COLORS["nominal"], label=f"nominal (mean {before.mean():.3g})")
                ax.hist(after, bins=bins, alpha=0.6, color=COLORS["calibrated"],
                        label=f"calibrated (mean {after.mean():.3g})")
                ax.legend(fontsize=7)
            ax.set_xlabel(f"relative {'position' if kind == 'pos' else 'orientation'} error [{unit}]")
            ax.set_ylabel(f"{foot} pairs")
    fig.suptitle("Residuals of the training pairs, before and after calibration")
    fig.tight_layout()
    return fig


def fig_support(d, plt):
    fr = d["frames"]
    eps = d["summary"]["pair_options"]["epsilon_m"]
    fig, ax = plt.subplots(figsize=(10, 3.2))
    dz = (fr.z_left_m - fr.z_right_m).to_numpy()
    ax.plot(fr.t_s, dz, color="k", lw=1, label="Z_left - Z_right")
    for foot in ("left", "right"):
        used = (fr.foot == foot).to_numpy() & (fr.phase >= 0).to_numpy()
        ax.scatter(fr.t_s[used], dz[used], s=6, color=COLORS[foot], label=f"{foot} support, used", zorder=3)
    ax.axhline(eps, color="grey", ls="--", lw=1)
    ax.axhline(-eps, color="grey", ls="--", lw=1, label=f"+-eps = {eps:g} m")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("[m]")
    ax.set_title("Support foot detection (paper eq. 1, Fig. 1c)")
    ax.legend(fontsize=7, ncol=4, loc="upper right")
    return fig


def fig_clock_offset(d, plt):
    """The calibrated cost over the camera clock offsets tried, with the estimate and its std."""
    prof, clock = d["clock_offset"], d["summary"]["clock_offset"]
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(10, 3.2))
    ms, best, std = prof.offset_s * 1e3, clock["offset_s"] * 1e3, clock["std_s"] * 1e3
    near = (ms - best).abs() <= max(10 * std, 5.0)
    for a, m in ((ax, slice(None)), (zoom, near.to_numpy())):
        a.plot(ms[m], prof.cost[m], "o-", ms=3, color="k", lw=1)
        a.axvspan(best - std, best + std, color=COLORS["calibrated"], alpha=0.25, label="estimate +- std")
        a.axvline(best, color=COLORS["calibrated"], lw=1.5)
        a.set_xlabel("camera clock lag behind the joints [ms]")
    ax.set_ylabel("calibrated cost")
    ax.set_title("Clock offset: the calibration's cost at each offset")
    zoom.set_title(f"near the estimate: {best:.2f} +- {std:.2f} ms")
    zoom.legend(fontsize=7)
    return fig


#: The report's figures, in page order: name -> function(data, pyplot) -> figure.
FIGURES = {
    "convergence": fig_convergence,
    "parameters": fig_parameters,
    "singular_values": fig_singular_values,
    "residuals": fig_residuals,
    "support": fig_support,
}


def _table(df) -> str:
    return df.to_html(index=False, float_format=lambda v: f"{v:.6g}", border=0, classes="t", na_rep="-")


def render(folder: str | os.PathLike) -> Path:
    """(Re)write the report of a result folder: its PNG figures and ``report.html`` (images embedded)."""
    res = results.read(folder)
    names = render_into(res.folder, res.summary)
    results.register_derived(res.folder, names)
    return res.folder / results.REPORT


def render_into(folder: Path, summary: dict) -> list[str]:
    """Write the figures and ``report.html`` into ``folder`` (a result folder or its staging folder) from its
    tables and ``summary``; returns the names written."""
    res = results.ResultFolder(Path(folder), summary, {})
    d = _load(res)
    plt = pyplot()
    images = {}
    figures = dict(FIGURES)
    if d["clock_offset"] is not None:
        figures["clock_offset"] = fig_clock_offset
    for name, draw in figures.items():
        fig = draw(d, plt)
        images[name] = save_png(fig, folder / f"{name}.png")
        plt.close(fig)
    summ = d["summary"]
    evaluation = summ.get("evaluation")
    rows = [("pairs (left / right)", f"{summ['pairs']['left']} / {summ['pairs']['right']}"),
            ("identified directions", f"{summ['rank']} of {summ['parameters']} (structural rank "
                                      f"{summ['structural_rank']})"),
            ("rms position error, training", f"{summ['rms_err_pos_mm_before']:.4g} -> {summ['rms_err_pos_mm_after']:.4g} mm"),
            ("rms orientation error, training",
             f"{summ['rms_err_rot_mrad_before']:.4g} -> {summ['rms_err_rot_mrad_after']:.4g} mrad"),
            ("solver", f"{summ['solver']}: {summ['solver_status']}, {summ['iterations']} iterations, "
                       f"{summ['wall_time_s']:.2f} s")]
    if evaluation:
        for k, v in evaluation.items():
            rows.append((f"mean position error, {k}", f"{v['nominal_mm']:.4g} -> {v['calibrated_mm']:.4g} mm"))
    summary_html = "".join(f"<tr><th>{html.escape(a)}</th><td>{html.escape(b)}</td></tr>" for a, b in rows)
    nulls = "".join(f"<li><code>{html.escape(n)}</code></li>" for n in summ["unidentifiable_directions"])
    params = d["parameters"].copy()
    for c in ("nominal", "calibrated", "std") + (("actual",) if "actual" in params.columns else ()):
        params[c] = params[c].astype(float)

    def img(name, caption):
        b64 = base64.b64encode(images[name]).decode("ascii")
        return f'<figure><img src="data:image/png;base64,{b64}" alt="{name}"><figcaption>{caption}</figcaption></figure>'

    clock_html = ""
    if d["clock_offset"] is not None:
        clock_html = "<h2>Clock offset</h2>\n" + img(
            "clock_offset", "The calibration's cost (link twists fitted again) at each camera clock lag tried; "
            "the estimate is its minimum, the band its std.")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>poecal calibration report</title>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }}
table.t, table.s {{ border-collapse: collapse; font-size: 12px; }}
table.t td, table.t th, table.s td, table.s th {{ padding: 2px 8px; border-bottom: 1px solid #ddd; text-align: right; }}
table.s th {{ text-align: left; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }} figcaption {{ font-size: 12px; color: #555; }}
details {{ margin: 1em 0; }} code {{ font-size: 11px; }}
</style></head><body>
<h1>poecal calibration report</h1>
<table class="s">{summary_html}</table>
<h2>Convergence</h2>
{img("convergence", "Mean relative position and orientation error of the training pairs per iteration.")}
<h2>Parameters</h2>
{img("parameters", "Change of each parameter that moved (or whose actual value differs), mm / mrad.")}
<details><summary>All parameters (nominal, calibrated, actual when known, std, identifiable)</summary>
{_table(params)}</details>
<h2>Identifiability</h2>
{img("singular_values", "Directions left of the cut are identified; the others stay at nominal.")}
<details><summary>{len(summ["unidentifiable_directions"])} unidentified directions, by name</summary><ul>{nulls}</ul></details>
<h2>Residuals</h2>
{img("residuals", "Relative-pose errors of the training pairs before and after calibration, per support foot.")}
<h2>Support detection</h2>
{img("support", "Pelvis height difference over the two soles; single support beyond +-eps, double support dropped.")}
{clock_html}
</body></html>
"""
    files.write_text(folder / results.REPORT, page)
    return [f"{name}.png" for name in figures] + [results.REPORT]
