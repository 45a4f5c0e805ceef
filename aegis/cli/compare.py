"""`aegis compare`: two evaluations side by side, with bootstrap intervals of the changes."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="compare two evaluations (eval.csv) for FR and CRR, with intervals",
        description="Read two eval.csv files written by aegis eval (or the directories holding "
                    "them), and print FR and CRR of each at every shared budget, the change from "
                    "BEFORE to AFTER and its percentile-bootstrap interval over each side's "
                    "episodes, drawn independently. With --band, a verdict on the CRR change.")
    p.add_argument("before", type=Path, help="the earlier evaluation: an eval.csv or its directory")
    p.add_argument("after", type=Path, help="the later evaluation: an eval.csv or its directory")
    p.add_argument("--budget", type=float, nargs="+", default=None, metavar="DELTA0",
                   help="budgets to compare (default: every budget both files have)")
    p.add_argument("--band", type=float, default=None, metavar="WIDTH",
                   help="judge the CRR change against +-WIDTH, e.g. 0.05 for issue 8's plateau rule")
    p.add_argument("--resamples", type=int, default=10_000, help="bootstrap replicates (default 10000)")
    p.add_argument("--confidence", type=float, default=0.95, help="interval level (default 0.95)")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's random seed (default 0)")
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    from rich.table import Table

    from aegis.cli.show import console, fmt
    from aegis.cli.table import bootstrap_of
    from aegis.comparison import compare, read_episodes, shared_budgets, verdict
    from aegis.errors import ConfigError

    if args.band is not None and not (args.band >= 0 and math.isfinite(args.band)):
        raise ConfigError(f"--band must be a finite number >= 0, got {args.band}")
    if args.resamples < 1:  # bootstrap_of takes 0 for "no intervals"; a comparison needs them
        raise ConfigError(f"--resamples must be at least 1, got {args.resamples}")
    settings = bootstrap_of(args.resamples, args.confidence, args.seed)
    before, after = read_episodes(args.before), read_episodes(args.after)
    names = (str(args.before), str(args.after))
    rows = compare(before, after, shared_budgets(before, after, args.budget, names), settings)

    def change(delta, iv, digits):
        if math.isnan(delta):
            return "-"
        if iv is None:  # one episode a side: nothing to resample
            return f"{delta:+.{digits}f}"
        return f"{delta:+.{digits}f} [{iv.low:+.{digits}f}, {iv.high:+.{digits}f}]"

    pct = f"{100 * args.confidence:g}%"
    table = Table(title=f"{args.before} -> {args.after}")
    for col in ("delta_0", "episodes", "FR before", "FR after", f"FR change [{pct}]",
                "CRR before", "CRR after", f"CRR change [{pct}]", *(["verdict"] if args.band is not None else [])):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(fmt(r.budget, 2), f"{r.episodes[0]} / {r.episodes[1]}",
                      fmt(r.fr[0], 2), fmt(r.fr[1], 2), change(r.fr_delta, r.fr_change, 2),
                      fmt(r.crr[0]), fmt(r.crr[1]), change(r.crr_delta, r.crr_change, 3),
                      *([verdict(r.crr_delta, args.band)] if args.band is not None else []))
    out = console()
    out.print(table)
    out.print(f"change: AFTER - BEFORE; interval: percentile bootstrap, {args.resamples} "
              f"replicates, each side's episodes drawn independently (seed {args.seed})"
              + ("; verdict: the CRR change against the band" if args.band is not None else ""))
    return 0
