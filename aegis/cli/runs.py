"""`aegis runs export|import`: FINISHED runs into a folder and back, to outlive a store."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from aegis.tracking.archive import MAX_ARTIFACT_BYTES

    parser = subparsers.add_parser(
        "runs", help="export FINISHED runs to a folder, or import them into a store",
        description="Carry finished work from one MLflow store to another, e.g. from a machine "
                    "that will not last to the next one: `export` writes each FINISHED job "
                    "run of the experiments, and the parent runs of their sweeps, as a folder "
                    "(run.json, metrics.csv with every metric's history, artifacts/ without "
                    "the checkpoints); `import` recreates them with their times, tags and "
                    "parents. Importing twice adds nothing, and a FINISHED job whose config "
                    "already has a FINISHED run is left out, so a sweep launched afterwards "
                    "skips the imported jobs. The store is $MLFLOW_TRACKING_URI, else ./mlflow.db.")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", parser_class=type(parser))
    sub.required = True
    export = sub.add_parser("export", help="write the FINISHED job runs of experiments into DIR",
                            description="Write every FINISHED job run of the experiments, and the "
                                        "parent runs of their sweeps, into DIR/<experiment>/<run id>/. "
                                        "Runs already there are left as they are.")
    export.add_argument("folder", type=Path, metavar="DIR")
    export.add_argument("--experiment", action="append", required=True, metavar="NAME",
                        help="an MLflow experiment (repeatable)")
    export.add_argument("--max-artifact-mb", type=float, default=MAX_ARTIFACT_BYTES / 2**20,
                        metavar="MB", help="leave out artifacts larger than this (default: "
                                           f"{MAX_ARTIFACT_BYTES / 2**20:g}; checkpoints are larger)")
    export.set_defaults(func=_export)
    imp = sub.add_parser("import", help="recreate the runs of DIR in the store",
                         description="Recreate every run exported under DIR that the store does "
                                     "not hold yet, in its experiment (created if needed).")
    imp.add_argument("folder", type=Path, metavar="DIR")
    imp.set_defaults(func=_import)


def _export(args: argparse.Namespace) -> int:
    from aegis.errors import ConfigError
    from aegis.tracking.archive import export_runs
    from aegis.tracking.store import read_store

    if not args.max_artifact_mb > 0:
        raise ConfigError(f"--max-artifact-mb must be > 0, got {args.max_artifact_mb}")
    client, uri = read_store()
    outcome = export_runs(client, args.experiment, args.folder, uri, int(args.max_artifact_mb * 2**20),
                          on_run=lambda name: print(f"exported {name}", flush=True))
    print(f"{len(outcome.done)} runs exported to {args.folder}, {len(outcome.skipped)} already there")
    return 0


def _import(args: argparse.Namespace) -> int:
    from aegis.tracking.archive import import_archived, read_archive
    from aegis.tracking.store import open_store, tracking_uri

    archive = read_archive(args.folder)  # a bad folder is an error before any store is made
    client = open_store(tracking_uri())
    outcome = import_archived(client, archive, on_run=lambda name: print(f"imported {name}", flush=True))
    for folder, why in outcome.skipped:
        print(f"left out {folder}: {why}")
    print(f"{len(outcome.done)} runs imported, {len(outcome.skipped)} left out")
    return 0
