"""`aegis table`: the paper's Tables 4/5 layout (or Table 1's per-method one) from MLflow runs."""

from __future__ import annotations

import argparse
import math
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    from aegis.intervals import DEFAULT_CONFIDENCE, DEFAULT_RESAMPLES
    from aegis.tables.build import BY_CHOICES

    parser = subparsers.add_parser(
        "table", help="FR/CRR table of a sweep's runs, by alpha, penalty, method or uniform_weights",
        description="Read the job runs (tag aegis.kind=job) of an MLflow experiment and print "
                    "tasks as rows and the levels of --by as columns, FR and CRR at the initial "
                    "budget in each cell as mean ± std over seeds (seed count; 95% interval), "
                    "plus the average over tasks. The interval is a percentile bootstrap of the "
                    "mean that resamples seeds and each seed's evaluation episodes (from its "
                    "eval.csv artifact; the seeds' values alone where a run has none), with a "
                    "fixed random seed so a rerun prints the same numbers. Only FINISHED runs count; missing, FAILED, KILLED or RUNNING "
                    "jobs are gaps (—) named under the table, and a CRR with no feasible episode "
                    "is n/f. The store is $MLFLOW_TRACKING_URI, else ./mlflow.db.")
    parser.add_argument("--experiment", required=True, metavar="NAME",
                        help="MLflow experiment (a sweep's experiment is its name by default)")
    parser.add_argument("--by", required=True, choices=BY_CHOICES,
                        help="the columns: alpha (Table 4), penalty n (Table 5), method (Table 1) "
                             "or uniform_weights (AEGIS's weights against the uniform-weight "
                             "control; no --paper)")
    parser.add_argument("--format", default="md", choices=("md", "latex", "csv"),
                        help="md (default), latex (booktabs tabular) or csv (long format; "
                             "the notes go to stderr)")
    parser.add_argument("--paper", action="store_true",
                        help="set the paper's value beside each of ours, in brackets")
    parser.add_argument("--budget", type=float, default=2.0, metavar="DELTA0",
                        help="initial budget whose final evaluation to show "
                             "(metrics eval/fr/DELTA0, eval/crr/DELTA0; default: 2.0)")
    parser.add_argument("--sweep", default="", metavar="NAME",
                        help="only the runs of this sweep (tag aegis.sweep)")
    parser.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                        help="only runs whose param KEY equals VALUE, e.g. --where penalty=8 "
                             "for a --by alpha table of an alpha x penalty sweep (repeatable)")
    parser.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES, metavar="N",
                        help=f"bootstrap replicates per interval (default: {DEFAULT_RESAMPLES}; "
                             "0: no intervals, and no artifacts are read)")
    parser.add_argument("--confidence", type=float, default=DEFAULT_CONFIDENCE, metavar="C",
                        help=f"the intervals' confidence level (default: {DEFAULT_CONFIDENCE})")
    parser.set_defaults(func=_table)


def bootstrap_of(resamples: int, confidence: float, seed: int | None = None):
    """The Bootstrap of --resamples and --confidence (None for --resamples 0); a bad value is a
    ConfigError naming the option."""
    from aegis.errors import ConfigError
    from aegis.intervals import DEFAULT_SEED, Bootstrap

    if resamples < 0:
        raise ConfigError(f"--resamples must be 0 or more, got {resamples}")
    if not 0 < confidence < 1:
        raise ConfigError(f"--confidence must lie strictly between 0 and 1, got {confidence}")
    return Bootstrap(resamples, confidence, DEFAULT_SEED if seed is None else seed) if resamples else None


def _table(args: argparse.Namespace) -> int:
    from aegis.errors import ConfigError, DataError
    from aegis.reference import read_csv
    from aegis.tables.build import build_table, select_runs
    from aegis.tables.read import read_job_runs
    from aegis.tables.render import RENDERERS, notes_text

    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ConfigError(f"--budget must be a positive number, got {args.budget}")
    bootstrap = bootstrap_of(args.resamples, args.confidence)
    runs = read_job_runs(args.experiment, args.sweep, episodes=bootstrap is not None)
    selected = select_runs(runs, args.where)
    if not selected:
        raise DataError(f"no job run of experiment '{args.experiment}' matches "
                        + " and ".join(f"--where {w}" for w in args.where))
    title = (f"Experiment {args.experiment}" + (f", sweep {args.sweep}" if args.sweep else "")
             + "".join(f", {w}" for w in args.where) + f", by {args.by}")
    table = build_table(selected, args.by, args.budget,
                        read_csv("paper_tables.csv") if args.paper else None, title, bootstrap)
    sys.stdout.write(RENDERERS[args.format](table))
    if args.format == "csv":
        sys.stderr.write(notes_text(table))
    elif table.warnings:
        print(f"aegis table: {len(table.warnings)} warning(s), listed under the table",
              file=sys.stderr)
    return 0
