"""The estimator study's table: per robot, pattern and duration, the medians over the seeds of the held-out and
random-configuration errors of truncation, of the best fixed prior of the sweep (chosen per trial, on the truth:
an oracle no calibration has) and of the data-chosen prior, its ratio to that oracle, and the coverage of its
predicted std. For reference the same criteria for the fixed prior at the perturbation's own std (3 mm / 6 mrad
against uniform +-5 mm / +-10 mrad, std 2.9 mm / 5.8 mrad): the prior a calibration would pick if it knew how
the robot was bent, which the data-chosen one can at best match.

    python studies/estimator_report.py results/estimator/
"""

from __future__ import annotations

import sys

import pandas as pd

#: The fixed prior of the sweep at the perturbation's std (uniform +-5 mm: 2.9 mm).
TRUE_SCALE_MM = 3.0


def table(df: pd.DataFrame) -> pd.DataFrame:
    keys = ["robot", "pattern", "duration_s"]
    ok = df[df.status != "failed"]
    rows = []
    for (robot, pattern, duration, seed), g in ok.groupby(keys + ["seed"]):
        ev, tr, fixed = g[g.estimator == "evidence"], g[g.estimator == "truncate"], g[g.estimator == "prior"]
        if ev.empty or tr.empty or fixed.empty:
            continue
        best = fixed.loc[fixed.heldout_err_pos_mm_calibrated.idxmin()]
        e = ev.iloc[0]
        true_scale = fixed[fixed.prior_mm == TRUE_SCALE_MM]
        rows.append({"robot": robot, "pattern": pattern, "duration_s": duration, "seed": seed,
                     "heldout_nominal": e.heldout_err_pos_mm_nominal, "heldout_truncate": tr.iloc[0].heldout_err_pos_mm_calibrated,
                     "heldout_best_fixed": best.heldout_err_pos_mm_calibrated, "best_fixed_mm": best.prior_mm,
                     "heldout_evidence": e.heldout_err_pos_mm_calibrated,
                     "ratio_to_best": e.heldout_err_pos_mm_calibrated / best.heldout_err_pos_mm_calibrated,
                     "random_nominal": e.random_err_pos_mm_nominal, "random_truncate": tr.iloc[0].random_err_pos_mm_calibrated,
                     "random_evidence": e.random_err_pos_mm_calibrated,
                     "random_not_worse": e.random_err_pos_mm_calibrated <= e.random_err_pos_mm_nominal,
                     "chosen_mm": e.prior_std_mm, "heldout_within_2std": e.heldout_within_2std,
                     "random_within_2std": e.random_within_2std,
                     "solve_s_evidence": e.solve_time_s, "solve_s_truncate": tr.iloc[0].solve_time_s,
                     "heldout_true_scale": true_scale.heldout_err_pos_mm_calibrated.iloc[0] if len(true_scale) else None,
                     "random_true_scale": true_scale.random_err_pos_mm_calibrated.iloc[0] if len(true_scale) else None})
    return pd.DataFrame(rows)


def main(folder: str) -> None:
    from poecal.jobs import study

    per_seed = table(study.read(folder))
    keys = ["robot", "pattern", "duration_s"]
    med = per_seed.groupby(keys).median(numeric_only=True).reset_index()
    cols = keys + ["heldout_nominal", "heldout_truncate", "heldout_best_fixed", "heldout_evidence", "ratio_to_best",
                   "random_nominal", "random_truncate", "random_evidence", "chosen_mm", "heldout_within_2std",
                   "random_within_2std"]
    print(med[cols].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"\n{len(per_seed)} trials (robot x pattern x duration x seed); medians over the seeds above")
    print(f"random configurations not worse than nominal: {int(per_seed.random_not_worse.sum())} of {len(per_seed)}")
    r = per_seed.ratio_to_best
    print(f"held-out error over the best fixed prior's: median {r.median():.3f}, within 1.05 in {(r <= 1.05).mean():.0%}, "
          f"max {r.max():.3f}")
    q = (per_seed.heldout_true_scale / per_seed.heldout_best_fixed).dropna()
    print(f"the same for the fixed prior at the perturbation's std ({TRUE_SCALE_MM:g} mm): median {q.median():.3f}, "
          f"within 1.05 in {(q <= 1.05).mean():.0%}, max {q.max():.3f}")
    print(f"coverage of 2 predicted std (95 % if right): held-out {per_seed.heldout_within_2std.mean():.3f}, "
          f"random configurations {per_seed.random_within_2std.mean():.3f} (means over the trials)")
    for name, label in (("evidence", "120 s walks against 15 s, same robot, pattern and seed"),
                        ("true_scale", "  the same with the fixed prior at the perturbation's std")):
        longer = per_seed.pivot_table(index=["robot", "pattern", "seed"], columns="duration_s",
                                      values=[f"heldout_{name}", f"random_{name}"]).dropna()
        if len(longer) and (f"heldout_{name}", 120.0) in longer.columns:
            h = (longer[(f"heldout_{name}", 120.0)] <= longer[(f"heldout_{name}", 15.0)]).mean()
            w = (longer[(f"random_{name}", 120.0)] <= longer[(f"random_{name}", 15.0)]).mean()
            print(f"{label}: held-out not worse in {h:.0%}, random in {w:.0%}")
    ratio = (per_seed.solve_s_evidence / per_seed.solve_s_truncate)[per_seed.duration_s == 15.0]
    print(f"solve time of the 15 s walks, evidence over truncation: median {ratio.median():.2f}x")


if __name__ == "__main__":
    main(sys.argv[1])
