"""`aegis study FILE` (run or resume a study) and `aegis study report FILE|NAME`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SUBCOMMANDS = ("run", "report")


def normalize_argv(argv: list[str]) -> list[str]:
    """`aegis study FILE ...` means `aegis study run FILE ...`."""
    if argv and argv[0] == "study" and len(argv) > 1 and argv[1] not in (*SUBCOMMANDS, "-h", "--help"):
        return ["study", "run", *argv[1:]]
    return argv


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study", help="an Optuna study over the trainer: parallel workers, every trial an MLflow run",
        description="Optuna studies over AEGIS's hyperparameters. `aegis study FILE` runs (or "
                    "resumes) the study of a study file; `aegis study report FILE|NAME` prints its "
                    "best feasible trial or Pareto front and parameter importances, and logs "
                    "plots on the study's MLflow parent run.",
        epilog="The study file format is described in aegis/study/studyfile.py; sweeps/study-*.toml "
               "are examples. The same storage opens in optuna-dashboard: "
               "`optuna-dashboard ./optuna-journal.log` (journal file) or "
               "`optuna-dashboard postgresql://...`.")
    ss = p.add_subparsers(dest="study_command", metavar="SUBCOMMAND", parser_class=type(p))
    ss.required = True

    run = ss.add_parser(
        "run", help="run or resume a study (also: aegis study FILE)",
        description="Run the study of a study file until it holds the asked number of COMPLETE or "
                    "PRUNED trials; rerunning the same file resumes it. The runner asks Optuna for "
                    "each trial and runs it as one job (a process here, or a Slurm job), "
                    "--workers at a time; the study lives in one Optuna storage: by default a "
                    "JournalFileBackend file next to the MLflow store (optuna-journal.log beside "
                    "mlflow.db); any RDB URL works, with heartbeats. Each trial is an MLflow child "
                    "run of the study's parent run. Overrides after FILE set base fields without "
                    "editing the file, as in a sweep (KEY=VALUE, one value each: a study's search "
                    "space stays in the file); they enter every trial's config, the parent run "
                    "records them (tag aegis.overrides), and a resume must give the same ones.",
        epilog="Exit status: 0 when the study holds the asked trials, 1 when workers stopped "
               "short, 2 for bad input, 128+N when stopped by signal N. "
               "Example: aegis study sweeps/study-aegis-cpu.toml steps=10000 --workers 2 --trials 8 "
               "(overrides come right after FILE)")
    run.add_argument("file", type=Path, metavar="FILE", help="the study file (TOML)")
    run.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                     help="a base field in place of the file's; a bad key or value is the same "
                          "one-line error as in the file")
    run.add_argument("--workers", type=int, default=None,
                     help="trials at a time, each its own job (default: the file's run.workers, "
                          "else 1)")
    run.add_argument("--trials", type=int, default=None,
                     help="COMPLETE or PRUNED trials the study ends with (default: the file's "
                          "run.trials)")
    run.add_argument("--storage", default=None, metavar="URL",
                     help="Optuna storage: an RDB URL (postgresql://user:pass@host/db) or a "
                          "journal file path (default: optuna-journal.log next to the MLflow store)")
    run.add_argument("--threads", type=int, default=None,
                     help="torch threads per trial, 0 = no limit (default: the file's run.threads)")
    run.add_argument("--retries", type=int, default=None,
                     help="extra attempts for a trial whose job failed (default: the file's "
                          "run.retries, else 0)")
    run.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                     help="fail a trial's attempt that runs longer than this (default: the file's "
                          "run.timeout, else none)")
    run.add_argument("--experiment", default="", help="MLflow experiment (default: the file's)")
    run.add_argument("--out", type=Path, default=None,
                     help="trial directories (default: runs/studies/<name>/)")
    run.add_argument("--backend", choices=("local", "slurm"), default="local",
                     help="trials as processes here (default) or as Slurm jobs through submitit")
    run.add_argument("--device", default="auto", help="torch device of each trial (default: auto)")
    run.add_argument("--no-progress", action="store_true", help="no live progress display")
    run.set_defaults(func=handle_run)

    report = ss.add_parser(
        "report", help="best feasible trial or Pareto front, importances, plots",
        description="Print a study's best feasible trial (constrained) or its Pareto front "
                    "(multi-objective) and parameter importances (fANOVA), and save an "
                    "optimization-history and an importance plot (PNG) that are logged as "
                    "artifacts on the study's MLflow parent run.")
    report.add_argument("target", metavar="FILE|NAME", help="a study file or a study name")
    report.add_argument("--storage", default=None, metavar="URL",
                        help="Optuna storage (default: optuna-journal.log next to the MLflow store)")
    report.add_argument("--out", type=Path, default=None,
                        help="where the plots go (default: runs/studies/<name>/report/)")
    report.set_defaults(func=handle_report)


def handle_run(args: argparse.Namespace) -> int:
    from aegis.errors import ConfigError
    from aegis.study.runner import StudyOptions, run_study
    from aegis.study.studyfile import load_study

    from aegis.cli.sweep import command_line

    study = load_study(args.file, args.overrides)
    opts = StudyOptions(workers=args.workers, trials=args.trials, storage=args.storage,
                        threads=args.threads, retries=args.retries, timeout=args.timeout,
                        out=args.out, experiment=args.experiment,
                        device=args.device, command=command_line())
    backend = None
    if args.backend == "slurm":
        from aegis.jobs.slurm import SlurmBackend
        from aegis.jobs.slurm import SlurmOptions

        if opts.storage is None:
            raise ConfigError("--backend slurm needs --storage with an RDB URL (a study run from a "
                              "cluster's batch job is resumed from wherever it runs next)")
        # no [slurm] table: the defaults fit a one-node cluster (default partition, 1 CPU, 60 min)
        backend = SlurmBackend(opts.out_of(study) / ".submitit", study.slurm or SlurmOptions(),
                               opts.threads or 1)
    result = run_study(study, opts, backend=backend, live=False if args.no_progress else None)
    print(f"study {result.name}: {result.done}/{result.trials} trials COMPLETE or PRUNED, "
          f"{result.failed} failed, in {result.seconds:.0f} s; storage {result.storage}; "
          f"parent run {result.parent_run_id}")
    if result.reaped:
        print(f"marked FAIL trials {result.reaped}: their runner was gone")
    for error in result.worker_errors:
        print(f"  trial failed: {error}", file=sys.stderr)
    if result.done >= result.trials:
        from aegis.study.report import study_report

        for line in study_report(str(args.file), storage=args.storage).lines():
            print(line)
    return result.exit_code


def handle_report(args: argparse.Namespace) -> int:
    from aegis.study.report import study_report

    for line in study_report(args.target, storage=args.storage, out=args.out).lines():
        print(line)
    return 0
