"""`aegis report`: the reproduction report from an MLflow store, or again from its CSVs."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

DEFAULT_OUT = Path("docs/reproduction.md")


def register(subparsers: argparse._SubParsersAction) -> None:
    from aegis.intervals import DEFAULT_CONFIDENCE, DEFAULT_RESAMPLES

    parser = subparsers.add_parser(
        "report", help="the reproduction report: Tables 4, 5, 1 and Figure 1 with verdicts",
        description="Read the job runs of one or more MLflow experiments and write a markdown "
                    "report: Table 4 (AEGIS at n = 8 by alpha), Table 5 (AEGIS at alpha = 0.9 "
                    "by n) and Table 1 (AEGIS at 0.9/8 against IDQL-Sauté) with the paper's "
                    "values beside ours and 95% intervals, FR and CRR against alpha and n per "
                    "task (PNG), Figure 1's returns against delta_0 from the alpha = 0.9, n = 8 "
                    "runs' eval.csv, a verdict per claim by the rule it states, and the compute "
                    "used. The figures and every CSV it was made from go to a folder named "
                    "after the report (docs/reproduction/ for docs/reproduction.md); --from-csv "
                    "rebuilds the report from that folder alone. The files are also logged on "
                    "the sweeps' parent runs (artifacts report/). The store is "
                    "$MLFLOW_TRACKING_URI, else ./mlflow.db.")
    parser.add_argument("--experiment", action="append", default=[], metavar="NAME",
                        help="an MLflow experiment whose job runs enter (repeatable)")
    parser.add_argument("--from-csv", type=Path, default=None, metavar="DIR",
                        help="rebuild from the CSVs a report wrote to DIR, without MLflow")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="FILE",
                        help=f"the markdown file (default: {DEFAULT_OUT}); figures and CSVs go "
                             "to the folder beside it named after its stem")
    parser.add_argument("--budget", type=float, default=2.0, metavar="DELTA0",
                        help="initial budget of the tables (default: 2.0)")
    parser.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                        help="only runs whose param KEY equals VALUE (repeatable)")
    parser.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES, metavar="N",
                        help=f"bootstrap replicates per interval (default: {DEFAULT_RESAMPLES})")
    parser.add_argument("--confidence", type=float, default=DEFAULT_CONFIDENCE, metavar="C",
                        help=f"the intervals' confidence level (default: {DEFAULT_CONFIDENCE})")
    parser.add_argument("--no-log", action="store_true",
                        help="do not log the files on the sweeps' parent runs")
    parser.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from aegis.atomic import atomic_write
    from aegis.errors import ConfigError
    from aegis.report.claims import judge
    from aegis.report.data import parse
    from aegis.report.figures import draw, planned
    from aegis.report.render import render_md
    from aegis.report.sources import read_sources, write_sources

    if args.from_csv is not None and args.experiment:
        raise ConfigError("give --experiment or --from-csv, not both")
    assets = args.out.parent / args.out.stem
    runs = None
    if args.from_csv is not None:
        sources = read_sources(args.from_csv)
    elif args.experiment:
        runs, sources = _from_store(args)
    else:
        raise ConfigError("give --experiment NAME (repeatable) or --from-csv DIR")
    data = parse(sources)
    verdicts = judge(data)
    figures = planned(data)
    csvs = write_sources(sources, assets)
    pngs = draw(data, assets)
    rebuild = f"aegis report --from-csv {assets}" + (
        f" --out {args.out}" if args.out != DEFAULT_OUT else "")
    markdown = render_md(data, verdicts, figures, assets.name, rebuild)
    atomic_write(args.out, lambda tmp: tmp.write_text(markdown))
    for claim in verdicts:
        print(f"({claim.key}) {claim.verdict}: {claim.statement}")
    print(f"wrote {args.out}, {len(pngs)} figure(s) and {len(csvs)} CSV file(s) in {assets}")
    if runs is not None and not args.no_log:
        _log(runs, args.experiment, args.out, csvs + pngs)
    return 0


def _from_store(args: argparse.Namespace):
    from aegis.cli.table import bootstrap_of
    from aegis.errors import ConfigError, DataError
    from aegis.reference import read_csv
    from aegis.report.sources import build_sources
    from aegis.report.store import read_runs
    from aegis.tables.build import select_runs

    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ConfigError(f"--budget must be a positive number, got {args.budget}")
    if args.resamples < 1:
        raise ConfigError(f"--resamples must be at least 1 (the verdicts need intervals), "
                          f"got {args.resamples}")
    bootstrap = bootstrap_of(args.resamples, args.confidence)
    runs, times, uri = read_runs(args.experiment)
    runs = select_runs(runs, args.where)
    if not runs:
        raise DataError("no job run matches " + " and ".join(f"--where {w}" for w in args.where))
    command = " ".join(["aegis report", *(f"--experiment {e}" for e in args.experiment),
                        *(f"--where {w}" for w in args.where),
                        *([f"--budget {args.budget!r}"] if args.budget != 2.0 else []),
                        *([f"--out {args.out}"] if args.out != DEFAULT_OUT else [])])
    meta = {"command": command, "store": uri, "experiments": ", ".join(args.experiment),
            "where": " and ".join(args.where), "budget": repr(float(args.budget)),
            "resamples": str(bootstrap.resamples), "confidence": str(bootstrap.confidence),
            "seed": str(bootstrap.seed)}
    sources = build_sources(runs, [times[r.run_id] for r in runs], meta, args.budget,
                            bootstrap, read_csv("paper_tables.csv"))
    return runs, sources


def _log(runs, experiments, markdown: Path, assets) -> None:
    """Log on the parents; a store that cannot be written is a note, not a failure."""
    from mlflow.exceptions import MlflowException
    from sqlalchemy.exc import SQLAlchemyError

    from aegis.report.store import ARTIFACT_DIR, log_on_parents

    try:
        parents = log_on_parents(runs, experiments, markdown, assets)
    except (MlflowException, SQLAlchemyError, OSError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"not logged on the sweeps' parent runs: {first}", file=sys.stderr)
        return
    if parents:
        print(f"logged on the sweeps' parent run(s) {', '.join(parents)} "
              f"(artifacts {ARTIFACT_DIR}/)")
    else:
        print("not logged: the runs have no sweep parent run (aegis.kind=sweep)")
