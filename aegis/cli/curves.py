"""`aegis curves`: learning curves of a sweep's job runs, seeds pooled per config, from MLflow."""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from aegis.curves import BAND, DEFAULT_BUDGET, METRICS, WINDOW

    parser = subparsers.add_parser(
        "curves", help="learning curves of a sweep's runs: mean and 95%% interval over seeds",
        description="Read the FINISHED and RUNNING job runs (tag aegis.kind=job) of an MLflow "
                    "experiment with each metric's full history (a resumed job's curve joined to "
                    "its KILLED or FAILED earlier attempts'), group them by config with the seed "
                    "removed, and at each evaluation step take the mean over seeds with a 95% "
                    "interval (percentile bootstrap for 3 or more seeds, min-max for 2, none for "
                    "1). Writes curves.csv and curves.png to --out, prints each group's last step "
                    "as a markdown table, then (with CRR) each group's CRR at S/2 and at S, S "
                    "being the actor's steps (steps less critic_warmup) and the median hours a "
                    "job, then each seed of a config trained on past another's S (the same config "
                    "but steps) at S and at its end, on single evaluations and on means over "
                    "--window steps, and logs both files on the sweep's parent run (artifacts "
                    "curves/). A seed that a config lacks and a longer config (the same but "
                    "steps) has is read from that run up to the config's steps, the same training "
                    "there, and noted. The store is $MLFLOW_TRACKING_URI, else ./mlflow.db.")
    parser.add_argument("--experiment", required=True, metavar="NAME",
                        help="MLflow experiment (a sweep's experiment is its name by default)")
    parser.add_argument("--metric", action="append", default=[], metavar="NAME",
                        help="a metric to draw (repeatable; default: every one of these the runs "
                             f"logged): {', '.join(METRICS)}")
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET, metavar="DELTA0",
                        help="initial budget of the eval/ metrics (eval/NAME/DELTA0; default: "
                             f"{DEFAULT_BUDGET}); calib/ metrics have none")
    parser.add_argument("--sweep", default="", metavar="NAME",
                        help="only the runs of this sweep (tag aegis.sweep)")
    parser.add_argument("--pool", action="append", default=[], metavar="FIELD",
                        help="a config field whose values share a curve (repeatable), such as "
                             "eval_every: it sets when the policy is read, not how it trains; each "
                             "step's mean is then over the seeds that logged it")
    parser.add_argument("--finished-only", action="store_true",
                        help="leave out RUNNING runs (by default they count, flagged)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="where curves.csv and curves.png go (default: curves/<experiment>)")
    parser.add_argument("--window", type=int, default=WINDOW, metavar="STEPS",
                        help="the plateau table's window: each side of a run trained on past S "
                             "is also read as the mean of its CRR readings in the last STEPS "
                             f"steps up to S and up to its end (default: {WINDOW})")
    parser.add_argument("--band", type=float, default=BAND, metavar="CRR",
                        help="the plateau table's band: where each trained-on seed's window "
                             f"means stay within CRR of one another from (default: {BAND})")
    parser.add_argument("--no-log", action="store_true",
                        help="do not log the files on the sweep's parent run")
    parser.set_defaults(func=_curves)


def _curves(args: argparse.Namespace) -> int:
    from aegis.atomic import atomic_write
    from aegis.curves import (ARTIFACT_DIR, METRICS, build_curves, check_pool, log_on_parent,
                              metric_keys, plot_curves, read_curve_runs, render_csv, render_md)
    from aegis.errors import ConfigError

    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ConfigError(f"--budget must be a positive number, got {args.budget}")
    names = list(dict.fromkeys(args.metric)) or list(METRICS)
    keys = metric_keys(names, args.budget)  # an unknown name fails here, before MLflow loads
    check_pool(args.pool)
    if args.window <= 0:
        raise ConfigError(f"--window must be a positive number of steps, got {args.window}")
    if not (math.isfinite(args.band) and args.band > 0):
        raise ConfigError(f"--band must be a positive number, got {args.band}")
    runs = read_curve_runs(args.experiment, keys.values(), args.sweep, args.finished_only)
    title = (f"Experiment {args.experiment}" + (f", sweep {args.sweep}" if args.sweep else "")
             + f", δ0 = {float(args.budget)!r}")
    curves = build_curves(runs, names, args.budget, required=bool(args.metric), title=title,
                          pool=tuple(dict.fromkeys(args.pool)))
    # An experiment name may hold '/' (MLflow allows it); the default folder is one level.
    out = args.out or Path("curves") / re.sub(r"[^A-Za-z0-9_.=-]", "_", args.experiment)
    csv_path = atomic_write(out / "curves.csv", lambda tmp: tmp.write_text(render_csv(curves)))
    png_path = plot_curves(curves, out / "curves.png")
    sys.stdout.write(render_md(curves, args.window, args.band))
    print(f"\nwrote {csv_path} and {png_path}")
    if args.no_log:
        return 0
    parent = log_on_parent(args.experiment, runs, [csv_path, png_path], args.sweep)
    if parent is None:
        print("not logged: the runs have no sweep parent run (aegis.kind=sweep) in the experiment")
    else:
        print(f"logged both on the sweep's parent run {parent} (artifacts {ARTIFACT_DIR}/)")
    return 0
