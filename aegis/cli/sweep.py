"""`aegis sweep FILE`: every job of a sweep file in parallel processes, each an MLflow run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="run a sweep file's jobs in parallel, each one an MLflow run",
        description="Run the jobs of a sweep file (sweeps/*.toml: a base config and axes crossed "
                    "as a product) as parallel worker processes. Each job is an MLflow child run "
                    "of the sweep's parent run, in the experiment named by the file. Rerunning "
                    "skips jobs that have a FINISHED run of the same config and reruns failed "
                    "or killed ones. The store is MLFLOW_TRACKING_URI, else ./mlflow.db. "
                    "Overrides after FILE change the sweep without editing it, as in Hydra's "
                    "multirun: KEY=VALUE sets a base field (or fixes an axis to one value), "
                    "KEY=V1,V2,... makes KEY an axis (replacing the file's); a list-valued field "
                    "takes brackets (eval_budgets=[1,2,4]); preset=NAME swaps the preset. "
                    "Overridden values are config values, so they enter each job's config digest "
                    "(a rerun with the same overrides skips its FINISHED jobs); the parent run "
                    "records the command line and the overrides as tags aegis.command and "
                    "aegis.overrides.",
        epilog="The file format is described in aegis/sweep/sweepfile.py; sweeps/ has examples "
               "(table1-baseline.toml varies method and penalty together with a [[zip]] group). "
               "Job directories are <out>/<job>/<config digest>/ with job.log, result.json and "
               "the job's files. Exit status: 0 when every job finished, 1 when any failed, "
               "2 for bad input, 128+N when stopped by signal N. "
               "Examples: aegis sweep sweeps/smoke.toml --workers 2 --only seed=0; "
               "aegis sweep sweeps/table4-alpha-cpu.toml steps=20000 seed=0,1,2 alpha=0.5,0.9 "
               "--workers 2 (overrides come right after FILE)")
    p.add_argument("file", type=Path, metavar="FILE", help="the sweep file (TOML)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="a base field (KEY=VALUE) or an axis (KEY=V1,V2,...) in place of the "
                        "file's; a bad key or value is the same one-line error as in the file")
    p.add_argument("--workers", type=int, default=None,
                   help="jobs at a time (default: the file's run.workers, else 1)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per job, 0 = no limit (default: the file's run.threads, else 1)")
    p.add_argument("--retries", type=int, default=None,
                   help="extra attempts for a failed job (default: the file's run.retries, else 0)")
    p.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                   help="fail an attempt that runs longer than this (default: the file's "
                        "run.timeout, else none)")
    p.add_argument("--only", action="append", default=[], metavar="KEY=VALUE",
                   help="run only jobs whose config field KEY equals VALUE (repeatable; several "
                        "values of one KEY: any of them; different KEYs: all)")
    p.add_argument("--experiment", default=None, help="MLflow experiment (default: the file's)")
    p.add_argument("--out", type=Path, default=None,
                   help="root of the job directories (default: runs/<sweep name>/)")
    p.add_argument("--dry-run", action="store_true",
                   help="list the jobs and which would be skipped as FINISHED; run nothing")
    p.add_argument("--backend", choices=("local", "slurm"), default="local",
                   help="local processes (default) or Slurm through submitit (the file's [slurm], "
                        "else the default partition, 1 CPU and 60 minutes a job)")
    p.add_argument("--device", default="auto", help="torch device of each job (default: auto)")
    p.add_argument("--no-progress", action="store_true", help="no live progress display")
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    from aegis.sweep.launcher import LaunchOptions, plan, run_sweep
    from aegis.sweep.sweepfile import load_sweep

    sweep = load_sweep(args.file, args.overrides)
    opts = LaunchOptions.from_sweep(
        sweep, workers=args.workers, threads=args.threads, retries=args.retries,
        timeout=args.timeout, only=tuple(args.only), experiment=args.experiment, out=args.out,
        device=args.device, command=command_line())
    if args.dry_run:
        print_plan(plan(sweep, opts), sweep, opts)
        return 0
    backend = None
    if args.backend == "slurm":
        from aegis.jobs.slurm import SlurmBackend
        from aegis.jobs.slurm import SlurmOptions

        # no [slurm] table: the defaults fit a one-node cluster (default partition, 1 CPU, 60 min)
        backend = SlurmBackend(opts.out_of(sweep) / ".submitit", sweep.slurm or SlurmOptions(),
                               opts.threads)
    report = run_sweep(sweep, opts, backend=backend, live=False if args.no_progress else None)
    print_report(report)
    return report.exit_code


def command_line() -> str:
    """The command line of this process, as a shell would take it back."""
    import shlex

    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def print_plan(the_plan, sweep, opts) -> None:
    """One line per job (plain text: easy to grep): what a launch would do with it."""
    if sweep.overrides:
        print(f"overrides: {' '.join(sweep.overrides)}")
    print(f"sweep {sweep.name}: {len(the_plan.jobs)} jobs, experiment "
          f"{opts.experiment_of(sweep)}, job directories under {opts.out_of(sweep)}")
    width = max((len(j.key) for j in the_plan.jobs), default=0)
    for job in the_plan.jobs:
        run_id = the_plan.finished.get(job.digest)
        action = (f"skip (FINISHED run {run_id})" if run_id
                  else "run" + _start(opts.out_of(sweep) / job.key / job.digest, job.config))
        print(f"  {job.key:<{width}}  {job.digest}  {action}")
        if job.key in the_plan.data_changed:
            print(f"  {'':<{width}}  on other data: {the_plan.data_changed[job.key]}")
        if job.key in the_plan.precision_changed:
            print(f"  {'':<{width}}  at another precision: {the_plan.precision_changed[job.key]}")
    print(f"{len(the_plan.to_run())} to run, {len(the_plan.skipped())} skipped as FINISHED"
          + _changed_note(the_plan.data_changed))


RERUN_HINT = "to run them on it, give another --experiment"
"""How to train again a job skipped as FINISHED on other data than today's."""


def _changed_note(changed: dict[str, str]) -> str:
    return f" ({len(changed)} of them on other data than today's: {RERUN_HINT})" if changed else ""


def _start(job_dir: Path, cfg) -> str:
    """Where a job would start, as the worker decides it (`aegis.run.starting_checkpoint`)."""
    from aegis.errors import ConfigError, DataError
    from aegis.run import starting_checkpoint

    try:
        found = starting_checkpoint(job_dir, cfg)
    except (ConfigError, DataError) as err:
        return f" (and fail: {err})"
    if found is None:
        return ""
    start, step = found
    if start.parent == job_dir:
        return f" (resumes at step {step})"
    return f" (trains on from step {step} of {start.parent}{_unfinished(start.parent, step)})"


def _unfinished(run_dir: Path, step: int) -> str:
    """', which has not finished its N steps' where the shorter run is still short of them
    (running, or stopped): training on from it now repeats the steps it has yet to take."""
    try:
        steps = int(json.loads((run_dir / "config.json").read_text())["steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return f", which has not finished its {steps} steps" if step < steps else ""


def print_report(report) -> None:
    from aegis.sweep.launcher import Outcome

    finished, skipped = report.of(Outcome.FINISHED), report.of(Outcome.SKIPPED)
    failed, killed = report.of(Outcome.FAILED), report.of(Outcome.KILLED)
    print(f"sweep {report.sweep}: {len(finished)} finished, {len(skipped)} skipped "
          f"(already FINISHED), {len(failed)} failed, {len(killed)} killed "
          f"in {report.seconds:.0f} s; parent run {report.parent_run_id or '-'}")
    if report.reaped:
        print(f"marked KILLED {len(report.reaped)} runs left RUNNING by a launcher that is gone")
    for key, note in report.data_changed.items():
        print(f"  skipped {key} on other data: {note}", file=sys.stderr)
    if report.data_changed:
        print(f"{len(report.data_changed)} skipped runs learned from other data than today's: "
              f"{RERUN_HINT}", file=sys.stderr)
    for key, note in report.precision_changed.items():
        print(f"  skipped {key} at another precision: {note}", file=sys.stderr)
    for o in failed + killed:
        print(f"  {o.outcome.value} {o.job.key}: {o.error}  log: {o.log_path}", file=sys.stderr)
