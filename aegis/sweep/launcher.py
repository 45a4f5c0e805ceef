"""The sweep launcher: every job of a sweep file an MLflow child run, run by `aegis.jobs`'s
scheduler on a Backend.

One launch:
1. opens the store and creates the experiment, before any worker starts (the schema race);
2. marks KILLED the sweep's runs left RUNNING by a launcher that is gone;
3. skips jobs whose config digest has a FINISHED run in the experiment, and says which of those
   runs learned from other data than the task's file holds now (`aegis.sweep.datacheck`);
4. runs the rest, `workers` at a time, under a parent run; each attempt is a new child run.
   Workers report through their events file, which the launcher relays to MLflow (one writer);
   a job's final metrics come back in its result.json;
5. a job that fails (raises, crashes, is killed, or outlives `timeout`) is marked FAILED with its
   log's tail and retried up to `retries` times; the others go on;
6. SIGINT/SIGTERM stop the workers and mark their runs (and the parent) KILLED.
The polling, timeouts, retries and signals are the scheduler's; this module decides what each
job's attempts are in MLflow.
"""

from __future__ import annotations

import collections
import enum
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from aegis.errors import ConfigError
from aegis.jobs.backend import Backend, WorkItem
from aegis.jobs.display import ProgressDisplay, eta_seconds
from aegis.jobs.guards import exclusive_dir
from aegis.jobs.limits import JobLimits
from aegis.jobs.liveness import Owner, ProcessIdentity, owner_state
from aegis.jobs.logtail import failure_note
from aegis.jobs.scheduler import (Attempt, End, Ending, SchedulerOptions, drive,
                                  exit_code)
from aegis.sweep.datacheck import data_changes, precision_changes
from aegis.sweep.sweepfile import Job, Sweep, select
from aegis.sweep.worker import JobSpec
from aegis.tracking import runs as R

if TYPE_CHECKING:
    from aegis.tracking.relay import RunRelay



@dataclass(frozen=True)
class LaunchOptions(JobLimits):
    only: tuple[str, ...] = ()
    experiment: str = ""
    """Default: the sweep's experiment."""
    out: Path | None = None
    """Root of the job directories; default runs/<sweep name>."""
    device: str = "auto"
    poll_seconds: float = 0.2
    command: str = ""
    """The command line that started the launch (recorded on the parent run)."""

    @classmethod
    def from_sweep(cls, sweep: Sweep, **overrides: Any) -> LaunchOptions:
        """The sweep file's limits with the command line's where given (None: not given)."""
        limits = {k: overrides.pop(k, None) for k in JobLimits().limits()}
        given = {k: v for k, v in overrides.items() if v is not None}
        return cls(**sweep.run.overridden(**limits).limits(), **given)

    def experiment_of(self, sweep: Sweep) -> str:
        return self.experiment or sweep.experiment

    def out_of(self, sweep: Sweep) -> Path:
        return (self.out or Path("runs") / sweep.name).resolve()


class Outcome(enum.Enum):
    """What became of a job in one launch."""

    FINISHED = "FINISHED"
    FAILED = "FAILED"
    """Failed on its last attempt (retries used up)."""
    KILLED = "KILLED"
    """Stopped by a signal to the launcher (or never started because of one)."""
    SKIPPED = "SKIPPED"
    """Not run: a FINISHED run of the same config exists."""


@dataclass
class JobOutcome:
    job: Job
    outcome: Outcome
    run_id: str = ""
    attempts: int = 0
    error: str = ""
    log_path: Path | None = None
    seconds: float = 0.0
    """The launcher's wall time of the last attempt, submit to end."""
    result: dict[str, Any] | None = None
    """The worker's result.json of a FINISHED job (metrics and timings)."""

    @property
    def metrics(self) -> dict[str, float]:
        return dict((self.result or {}).get("metrics", {}))

    @property
    def overhead_seconds(self) -> float | None:
        """Launcher wall time minus the job's own run_job time."""
        if not self.result:
            return None
        return self.seconds - float(self.result.get("job_seconds", 0.0))


@dataclass
class SweepReport:
    sweep: str
    experiment_id: str
    parent_run_id: str
    outcomes: list[JobOutcome]
    reaped: list[str] = field(default_factory=list)
    """Run ids marked KILLED because their launcher was gone."""
    data_changed: dict[str, str] = field(default_factory=dict)
    """Skipped job key -> how its FINISHED run's data differs from today's (aegis.sweep.datacheck)."""
    precision_changed: dict[str, str] = field(default_factory=dict)
    """Skipped job key -> how its FINISHED run's precision differs from auto's here."""
    signal: int | None = None
    seconds: float = 0.0

    def of(self, outcome: Outcome) -> list[JobOutcome]:
        return [o for o in self.outcomes if o.outcome == outcome]

    @property
    def exit_code(self) -> int:
        return exit_code(self.signal, not (self.of(Outcome.FAILED) or self.of(Outcome.KILLED)))


@dataclass(frozen=True)
class Plan:
    """What a launch would do: each selected job and the FINISHED run that lets it be skipped."""

    jobs: tuple[Job, ...]
    finished: dict[str, str]
    """config digest -> FINISHED run id."""
    data_changed: dict[str, str] = field(default_factory=dict)
    """Skipped job key -> how its FINISHED run's data differs from today's (aegis.sweep.datacheck)."""
    precision_changed: dict[str, str] = field(default_factory=dict)
    """Skipped job key -> how its FINISHED run's precision differs from auto's here."""

    def to_run(self) -> list[Job]:
        return [j for j in self.jobs if j.digest not in self.finished]

    def skipped(self) -> list[Job]:
        return [j for j in self.jobs if j.digest in self.finished]


def plan(sweep: Sweep, opts: LaunchOptions, uri: str | None = None) -> Plan:
    """The dry run: reads the store if it exists, creates nothing."""
    from aegis.tracking.store import existing_experiment, tracking_uri

    jobs = tuple(select(sweep.jobs, opts.only))
    client, experiment_id = existing_experiment(uri or tracking_uri(), opts.experiment_of(sweep))
    done = R.finished_job_runs(client, experiment_id) if experiment_id else {}
    return Plan(jobs, R.run_ids(done), data_changes(jobs, done),
                precision_changes(jobs, done, opts.device))


def run_sweep(sweep: Sweep, opts: LaunchOptions, backend: Backend | None = None,
              live: bool | None = None, uri: str | None = None, console=None) -> SweepReport:
    """Launch `sweep` (module docstring); returns what became of every selected job.
    `live`: the rich progress display (default: when stderr is a terminal)."""
    from aegis.data.lookup import prepare_datasets
    from aegis.tracking.store import ensure_experiment, open_store, tracking_uri

    started = time.monotonic()
    uri = uri or tracking_uri()
    jobs = select(sweep.jobs, opts.only)
    out = opts.out_of(sweep)
    out.mkdir(parents=True, exist_ok=True)
    with exclusive_dir(out, "a sweep"):
        client = open_store(uri)
        experiment_id = ensure_experiment(client, opts.experiment_of(sweep))
        me = ProcessIdentity.current()
        reaped = reap_stale_runs(client, experiment_id, sweep.name, me)
        done = R.finished_job_runs(client, experiment_id)
        finished = R.run_ids(done)
        todo = [j for j in jobs if j.digest not in finished]
        prepare_datasets([j.config for j in todo],
                         progress=sys.stderr.isatty() if live is None else live)
        outcomes = {j.key: JobOutcome(j, Outcome.SKIPPED, run_id=finished[j.digest])
                    for j in jobs if j.digest in finished}
        report = SweepReport(sweep.name, experiment_id, "", [], reaped,
                             data_changes(jobs, done), precision_changes(jobs, done, opts.device))
        if todo:
            if backend is None:
                from aegis.jobs.local import LocalBackend

                backend = LocalBackend(gpus=sweep.run.gpus)
            tags = {R.LAUNCHER_HOST: me.host, R.LAUNCHER_PID: str(me.pid),
                    R.LAUNCHER_STARTED: me.started}
            report.parent_run_id = R.create_sweep_run(
                client, experiment_id, sweep.name, str(sweep.path),
                {**tags, **R.command_tags(opts.command, sweep.overrides)})
            place = _Place(out, experiment_id, report.parent_run_id, tags)
            report.signal = _launch(todo, sweep, opts, backend, client, place, outcomes,
                                    ProgressDisplay(sweep.name, len(todo), live, console))
        report.outcomes = [outcomes[j.key] for j in jobs]
        report.seconds = time.monotonic() - started
        return report


@dataclass(frozen=True)
class _Place:
    """Where one launch's attempts go."""

    out: Path
    experiment_id: str
    parent_run_id: str
    tags: dict[str, str]
    """The launcher's identity, on every run it makes (reap_stale_runs reads it)."""


def _launch(todo: Sequence[Job], sweep: Sweep, opts: LaunchOptions, backend: Backend, client,
            place: _Place, outcomes: dict[str, JobOutcome], display: ProgressDisplay) -> int | None:
    """Run `todo` on the scheduler, recording each job's outcome; ends the parent run. Returns
    the signal that stopped it, if one did."""
    jobs = _SweepJobs(todo, sweep, opts, client, place, outcomes, display)

    def finish(ok: bool, signal: int | None) -> None:
        for job in todo:
            outcomes.setdefault(job.key, JobOutcome(job, Outcome.KILLED, error="not started"))
        status = (R.KILLED if signal is not None or not ok else
                  R.FAILED if any(outcomes[j.key].outcome != Outcome.FINISHED for j in todo)
                  else R.FINISHED)
        jobs.parent_summary()
        R.end_run(client, place.parent_run_id, status)

    return drive(backend, jobs, SchedulerOptions(opts.workers, opts.retries, opts.timeout,
                                                 opts.poll_seconds, parent="the launcher"),
                 display, finish)


def job_dir_of(out: Path, job: Job) -> Path:
    """<out>/<job key>/<config digest>: editing a sweep's base config changes the digest, so a
    rerun starts afresh beside the old job's files instead of tripping over its checkpoint."""
    return out / job.key / job.digest


def reap_stale_runs(client, experiment_id: str, sweep: str, me: ProcessIdentity) -> list[str]:
    """Mark KILLED the sweep's RUNNING runs whose launcher is gone (or is this very process, which
    is not running them now). A live launcher elsewhere on this host is an error: it would race.
    Runs whose launcher lives on another host are left alone."""
    reaped = []
    for run in R.running_runs(client, experiment_id, sweep):
        tags = run.data.tags
        if R.LAUNCHER_PID not in tags:
            continue
        owner = ProcessIdentity(tags.get(R.LAUNCHER_HOST, ""), int(tags[R.LAUNCHER_PID]),
                                tags.get(R.LAUNCHER_STARTED, ""))
        state = owner_state(owner, me)
        if state is Owner.ALIVE:
            raise ConfigError(f"sweep '{sweep}' is being run by launcher pid {owner.pid} on this "
                              f"host (run {run.info.run_id}); wait for it or stop it first")
        if state is Owner.ELSEWHERE:
            continue
        why = f"launcher pid {owner.pid} on {owner.host} ended without finishing this run"
        R.end_run(client, run.info.run_id, R.KILLED, error=why)
        reaped.append(run.info.run_id)
    return reaped


class _SweepJobs:
    """The scheduler's driver for one launch: each attempt an MLflow child run fed from the
    worker's events, each ending an outcome (state lives here, for one launch)."""

    def __init__(self, todo: Sequence[Job], sweep: Sweep, opts: LaunchOptions, client,
                 place: _Place, outcomes: dict[str, JobOutcome], display: ProgressDisplay):
        self.pending = collections.deque(todo)
        self.sweep, self.opts, self.client, self.place = sweep, opts, client, place
        self.outcomes, self.display = outcomes, display
        self.runs: dict[str, RunRelay] = {}
        """Attempt token (its run id) -> the relay into its run."""
        self.durations: list[float] = []
        self.failed_attempts = 0
        self.waiting_retry = 0

    def next_work(self) -> Job | None:
        return self.pending.popleft() if self.pending else None

    def prepare(self, job: Job, attempt: int) -> WorkItem:
        from aegis.envs.tasks import short_name
        from aegis.tracking.relay import RunRelay
        from aegis.tracking.tracker import MlflowTracker

        place = self.place
        job_dir = job_dir_of(place.out, job)
        job_dir.mkdir(parents=True, exist_ok=True)
        run_id = R.create_job_run(self.client, place.experiment_id, place.parent_run_id,
                                  self.sweep.name, job.key, job.config,
                                  short_name(job.config.task), attempt,
                                  {**place.tags, R.THREADS: str(self.opts.threads)})
        tracker = MlflowTracker(self.client, run_id)
        tracker.log_params(job.config.to_dict())
        self.runs[run_id] = RunRelay(tracker)
        item = WorkItem(job.key, job_dir, run_id, self.opts.threads)
        for stale in (item.result_path, item.events_path):
            stale.unlink(missing_ok=True)
        JobSpec(job.key, job.config.to_dict(), run_id, attempt, self.opts.threads,
                self.opts.device).write(item.spec_path)
        return item

    def on_start(self, attempt: Attempt) -> None:
        if attempt.number > 1:
            self.waiting_retry -= 1

    def on_event(self, attempt: Attempt, event: dict[str, Any]) -> None:
        self.runs[attempt.item.token].feed(event)

    def on_finish(self, end: End) -> None:
        a, job = end.attempt, end.attempt.work
        outcome = {Ending.SUCCEEDED: Outcome.FINISHED, Ending.FAILED: Outcome.FAILED}.get(
            end.ending, Outcome.KILLED)
        error = end.error
        if end.ending is Ending.FAILED and a.handle is None:  # never ran: no log to attach
            R.end_run(self.client, a.item.token, R.FAILED, error=error)
        else:
            self.runs.pop(a.item.token).close(a.item.log_path)
            note = "" if outcome == Outcome.FINISHED else failure_note(outcome.value, error,
                                                                        a.item.log_path)
            status = {Outcome.FINISHED: R.FINISHED, Outcome.FAILED: R.FAILED}.get(outcome, R.KILLED)
            R.end_run(self.client, a.item.token, status, error=error, note=note)
        self.outcomes[job.key] = JobOutcome(job, outcome, a.item.token, a.number, error,
                                            a.item.log_path, end.seconds, end.result)
        if end.retry:
            self.waiting_retry += 1
        if outcome == Outcome.FINISHED:
            self.durations.append(end.seconds)
            self.display.message(f"FINISHED {job.key} in {end.seconds:.1f} s")
            return
        if outcome == Outcome.FAILED:
            self.failed_attempts += 1
        retry = " (will retry)" if end.retry else ""
        self.display.message(f"{outcome.value:<8} {job.key} (attempt {a.number}){retry}: {error}  "
                             f"log: {a.item.log_path}")

    def on_tick(self, active: list[Attempt]) -> None:
        for a in active:
            self.runs[a.item.token].tick()
        now = time.monotonic()
        running = {a.work.key for a in active}
        done = sum(o.outcome == Outcome.FINISHED for o in self.outcomes.values())
        failed = sum(o.outcome == Outcome.FAILED for o in self.outcomes.values()
                     if o.job.key not in running)
        pending = len(self.pending) + self.waiting_retry
        eta = eta_seconds(self.durations, [now - a.submitted for a in active], pending,
                          self.opts.workers)
        self.display.update(done, len(active), failed, eta)

    def parent_summary(self) -> None:
        from aegis.tracking.tracker import MlflowTracker

        counts = collections.Counter(o.outcome for o in self.outcomes.values())
        with MlflowTracker(self.client, self.place.parent_run_id) as t:
            t.log_metrics({f"jobs/{k.value.lower()}": float(counts.get(k, 0)) for k in
                           (Outcome.FINISHED, Outcome.FAILED, Outcome.KILLED)}
                          | {"jobs/failed_attempts": float(self.failed_attempts)}, 0)
