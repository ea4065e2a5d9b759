"""``poecal study run`` and ``poecal study summarize``: grids of seeded trials and their summaries."""

from __future__ import annotations

import os

from ..jobs import study
from . import common

__all__ = ["register", "run_study", "summarize"]



def register(parser) -> None:
    from . import Parser

    sub = parser.add_subparsers(dest="study_command", required=True, parser_class=Parser)
    sr = sub.add_parser("run", help="run a study file's unfinished trials")
    sr.add_argument("study", help="study file (TOML), e.g. studies/noise.toml")
    sr.add_argument("--out", required=True, help="results folder (one Parquet file per trial)")
    sr.add_argument("--workers", type=common.count, default=max(1, (os.cpu_count() or 1)),
                    help="local processes (default: one per core; the rows are the same with any number)")
    sr.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://HOST:8786")
    sr.add_argument("--quiet", action="store_true", help="no progress bar")
    sr.add_argument("--fresh", action="store_true",
                    help="if --out holds trials of another study definition (an edited grid), remove them and start "
                         "again (without it such a folder is refused: one folder, one definition)")
    sr.set_defaults(func=run_study)
    ss = sub.add_parser("summarize", help="grouped tables and plots of a results folder")
    ss.add_argument("dir")
    ss.add_argument("--no-plots", action="store_true")
    ss.set_defaults(func=summarize)


def run_study(args) -> int:
    spec = study.load(args.study)
    n_total = len(study.trials(spec))
    ran = study.run(spec, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet,
                    fresh=args.fresh)
    print(f"study {spec['name']}: {ran} trial(s) run now, {n_total - ran} already finished; results in {args.out}")
    return 0


def summarize(args) -> int:
    table = study.summarize(args.dir, plot=not args.no_plots)
    print(study.printed_table(table))
    print("(medians over the trials; interquartile ranges and more columns in the CSV)")
    print(f"wrote {args.dir}/_summary/summary.csv" + ("" if args.no_plots else " and effect_*.png"))
    return 0
