"""The sweep launcher: every job of a sweep file an MLflow child run, run by a Backend.

One launch:
1. opens the store and creates the experiment, before any worker starts (the schema race);
2. marks KILLED the sweep's runs left RUNNING by a launcher that is gone;
3. skips jobs whose config digest has a FINISHED run in the experiment;
4. runs the rest, `workers` at a time, under a parent run; each attempt is a new child run.
   Workers report through their events file, which the launcher relays to MLflow (one writer);
   a job's final metrics come back in its result.json;
5. a job that fails (raises, crashes, is killed, or outlives `timeout`) is marked FAILED with its
   log's tail and retried up to `retries` times; the others go on;
6. SIGINT/SIGTERM stop the workers and mark their runs (and the parent) KILLED.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aegis.errors import ConfigError
from aegis.jobs.backend import Backend, JobState, WorkItem
from aegis.jobs.display import SweepDisplay, eta_seconds
from aegis.jobs.events import EventTail, replay
from aegis.jobs.liveness import ProcessIdentity
from aegis.jobs.guards import exclusive_dir, stop_signals
from aegis.jobs.logtail import log_tail
from aegis.launch.sweepfile import Job, Sweep, select
from aegis.launch.worker import JobSpec
from aegis.tracking import runs as R



@dataclass(frozen=True)
class LaunchOptions:
    workers: int = 1
    threads: int = 1
    retries: int = 0
    timeout: float = 0.0
    """Seconds per attempt (0: none)."""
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
        values = dict(workers=sweep.run.workers, threads=sweep.run.threads,
                      retries=sweep.run.retries, timeout=sweep.run.timeout)
        values.update({k: v for k, v in overrides.items() if v is not None})
        opts = cls(**values)
        for name in ("workers",):
            if getattr(opts, name) < 1:
                raise ConfigError(f"--{name} must be >= 1, got {getattr(opts, name)}")
        for name in ("threads", "retries", "timeout"):
            if getattr(opts, name) < 0:
                raise ConfigError(f"--{name} must be >= 0, got {getattr(opts, name)}")
        return opts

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
    signal: int | None = None
    seconds: float = 0.0

    def of(self, outcome: Outcome) -> list[JobOutcome]:
        return [o for o in self.outcomes if o.outcome == outcome]

    @property
    def exit_code(self) -> int:
        if self.signal is not None:
            return 128 + self.signal
        return 1 if self.of(Outcome.FAILED) or self.of(Outcome.KILLED) else 0


@dataclass
class _Active:
    job: Job
    attempt: int
    run_id: str
    item: WorkItem
    handle: Any
    tracker: Any
    tail: EventTail
    submitted: float
    running_since: float | None = None
    artifacts: list[tuple[str, str | None]] = field(default_factory=list)


@dataclass(frozen=True)
class Plan:
    """What a launch would do: each selected job and the FINISHED run that lets it be skipped."""

    jobs: tuple[Job, ...]
    finished: dict[str, str]
    """config digest -> FINISHED run id."""

    def to_run(self) -> list[Job]:
        return [j for j in self.jobs if j.digest not in self.finished]

    def skipped(self) -> list[Job]:
        return [j for j in self.jobs if j.digest in self.finished]


def plan(sweep: Sweep, opts: LaunchOptions, uri: str | None = None) -> Plan:
    """The dry run: reads the store if it exists, creates nothing."""
    from aegis.tracking.store import existing_experiment, tracking_uri

    jobs = tuple(select(sweep.jobs, opts.only))
    client, experiment_id = existing_experiment(uri or tracking_uri(), opts.experiment_of(sweep))
    finished = R.finished_jobs(client, experiment_id) if experiment_id else {}
    return Plan(jobs, finished)


def run_sweep(sweep: Sweep, opts: LaunchOptions, backend: Backend | None = None,
              live: bool | None = None, uri: str | None = None, console=None) -> SweepReport:
    """Launch `sweep` (module docstring); returns what became of every selected job.
    `live`: the rich progress display (default: when stderr is a terminal)."""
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
        finished = R.finished_jobs(client, experiment_id)
        todo = [j for j in jobs if j.digest not in finished]
        prepare_datasets(todo, progress=sys.stderr.isatty() if live is None else live)
        outcomes = {j.key: JobOutcome(j, Outcome.SKIPPED, run_id=finished[j.digest])
                    for j in jobs if j.digest in finished}
        report = SweepReport(sweep.name, experiment_id, "", [], reaped)
        if todo:
            if backend is None:
                from aegis.jobs.local import LocalBackend

                backend = LocalBackend(gpus=sweep.run.gpus)
            display = SweepDisplay(sweep.name, len(todo), live, console)
            tags = {R.LAUNCHER_HOST: me.host, R.LAUNCHER_PID: str(me.pid),
                    R.LAUNCHER_STARTED: me.started}
            report.parent_run_id = R.create_sweep_run(
                client, experiment_id, sweep.name, str(sweep.path),
                {**tags, **R.command_tags(opts.command, sweep.overrides)})
            run = _Run(sweep, opts, backend, client, experiment_id, report.parent_run_id, out,
                       display, tags)
            outcomes.update(run.execute(todo))
            report.signal = run.signal
        report.outcomes = [outcomes[j.key] for j in jobs]
        report.seconds = time.monotonic() - started
        return report


def job_dir_of(out: Path, job: Job) -> Path:
    """<out>/<job key>/<config digest>: editing a sweep's base config changes the digest, so a
    rerun starts afresh beside the old job's files instead of tripping over its checkpoint."""
    return out / job.key / job.digest


def prepare_datasets(jobs: Sequence[Job], progress: bool = False) -> None:
    """Find (or build, once) every dataset the jobs need, before any worker starts: a missing
    file is one error now instead of one failed job each, and two workers never build the same
    built-in dataset side by side."""
    from aegis.data.lookup import resolve_dataset
    from aegis.toy import is_toy

    for task, dataset in sorted({(j.config.task, j.config.dataset) for j in jobs}):
        if not is_toy(task):
            resolve_dataset(task, dataset, progress=progress)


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
        alive = owner.is_alive()
        if alive and owner != me:
            raise ConfigError(f"sweep '{sweep}' is being run by launcher pid {owner.pid} on this "
                              f"host (run {run.info.run_id}); wait for it or stop it first")
        if alive is None:
            continue
        R.end_run(client, run.info.run_id, R.KILLED,
                  error=f"launcher pid {owner.pid} on {owner.host} ended without finishing this run")
        reaped.append(run.info.run_id)
    return reaped


class _Run:
    """One launch's job loop (state lives here, for one sweep, never globally)."""

    def __init__(self, sweep: Sweep, opts: LaunchOptions, backend: Backend, client,
                 experiment_id: str, parent_id: str, out: Path, display: SweepDisplay,
                 tags: dict[str, str]):
        self.sweep, self.opts, self.backend, self.client = sweep, opts, backend, client
        self.experiment_id, self.parent_id, self.out = experiment_id, parent_id, out
        self.display, self.tags = display, tags
        self.signal: int | None = None
        self.durations: list[float] = []
        self.failed_attempts = 0

    def execute(self, jobs: Sequence[Job]) -> dict[str, JobOutcome]:
        pending = collections.deque((job, 1) for job in jobs)
        active: list[_Active] = []
        outcomes: dict[str, JobOutcome] = {}
        ok = False
        with self._signals(), self.display:
            try:
                while (pending or active) and self.signal is None:
                    while pending and len(active) < self.opts.workers and self.signal is None:
                        job, attempt = pending.popleft()
                        started = self._start(job, attempt, outcomes)
                        if started is not None:
                            active.append(started)
                        elif attempt <= self.opts.retries:
                            pending.append((job, attempt + 1))
                    for a in list(active):
                        done = self._check(a, outcomes)
                        if done:
                            active.remove(a)
                            if outcomes[a.job.key].outcome == Outcome.FAILED and a.attempt <= self.opts.retries:
                                pending.append((a.job, a.attempt + 1))
                    self._show(outcomes, active, len(pending))
                    if active and self.signal is None:
                        time.sleep(self.opts.poll_seconds)
                ok = True
            finally:
                # Interrupted, or the launcher itself failed: stop every worker first, then record
                # KILLED (if the launcher failed, the store may be what failed: best effort).
                why = ("interrupted by signal " + signal.Signals(self.signal).name if self.signal
                       else "the launcher failed")
                for a in active:
                    with contextlib.suppress(Exception):
                        self.backend.cancel(a.handle)
                for a in active:
                    with contextlib.suppress(*(() if ok else (Exception,))):
                        self._end(a, outcomes, Outcome.KILLED, why)
                for job, _ in pending:
                    if job.key not in outcomes:
                        outcomes[job.key] = JobOutcome(job, Outcome.KILLED, error="not started")
                status = (R.KILLED if self.signal is not None or not ok else
                          R.FAILED if any(o.outcome != Outcome.FINISHED for o in outcomes.values())
                          else R.FINISHED)
                with contextlib.suppress(*(() if ok else (Exception,))):
                    self._parent_summary(outcomes)
                    R.end_run(self.client, self.parent_id, status)
        return outcomes

    # ---- one attempt -------------------------------------------------------------------------

    def _start(self, job: Job, attempt: int, outcomes: dict[str, JobOutcome]) -> _Active | None:
        from aegis.envs.tasks import short_name
        from aegis.tracking.tracker import MlflowTracker

        job_dir = job_dir_of(self.out, job)
        job_dir.mkdir(parents=True, exist_ok=True)
        run_id = R.create_job_run(self.client, self.experiment_id, self.parent_id, self.sweep.name,
                                  job.key, job.config, short_name(job.config.task), attempt,
                                  self.tags)
        tracker = MlflowTracker(self.client, run_id)
        tracker.log_params(job.config.to_dict())
        item = WorkItem(job.key, job_dir, run_id, self.opts.threads)
        for stale in (item.result_path, item.events_path):
            stale.unlink(missing_ok=True)
        JobSpec(job.key, job.config.to_dict(), run_id, attempt, self.opts.threads,
                self.opts.device).write(item.spec_path)
        try:
            handle = self.backend.submit(item)
        except Exception as err:  # e.g. the cluster refused the job
            error = f"could not start: {type(err).__name__}: {err}"
            R.end_run(self.client, run_id, R.FAILED, error=error)
            outcomes[job.key] = JobOutcome(job, Outcome.FAILED, run_id, attempt, error, item.log_path)
            self._message(f"FAILED   {job.key} (attempt {attempt}): {error}")
            return None
        return _Active(job, attempt, run_id, item, handle, tracker, EventTail(item.events_path),
                       time.monotonic())

    def _check(self, a: _Active, outcomes: dict[str, JobOutcome]) -> bool:
        """Relay the job's new events; True once it has ended (and its outcome is recorded)."""
        self._relay(a)
        status = self.backend.poll(a.handle)
        now = time.monotonic()
        if status.state is JobState.RUNNING and a.running_since is None:
            a.running_since = now
        if not status.state.done:
            if self.opts.timeout and a.running_since is not None \
                    and now - a.running_since > self.opts.timeout:
                self.backend.cancel(a.handle)
                self._end(a, outcomes, Outcome.FAILED, f"timed out after {self.opts.timeout:g} s")
                return True
            return False
        if status.state is JobState.SUCCEEDED:
            self._end(a, outcomes, Outcome.FINISHED, result=status.result)
        elif status.state is JobState.FAILED:
            self._end(a, outcomes, Outcome.FAILED, status.failure.error if status.failure else "failed")
        else:
            self._end(a, outcomes, Outcome.KILLED, "cancelled")
        return True

    def _end(self, a: _Active, outcomes: dict[str, JobOutcome], outcome: Outcome, error: str = "",
             result: dict[str, Any] | None = None) -> None:
        seconds = time.monotonic() - a.submitted
        self._relay(a)
        a.tracker.flush()
        for path, artifact_path in a.artifacts:
            if Path(path).is_file():
                a.tracker.log_artifact(path, artifact_path)
        if a.item.log_path.is_file():
            a.tracker.log_artifact(str(a.item.log_path))
        note = ""
        if outcome != Outcome.FINISHED:
            tail = log_tail(a.item.log_path, 0)
            note = f"**{outcome.value}**: {error}\n\nlog tail ({a.item.log_path}):\n\n```\n{tail}\n```"
        status = {Outcome.FINISHED: R.FINISHED, Outcome.FAILED: R.FAILED}.get(outcome, R.KILLED)
        R.end_run(self.client, a.run_id, status, error=error, note=note)
        outcomes[a.job.key] = JobOutcome(a.job, outcome, a.run_id, a.attempt, error,
                                         a.item.log_path, seconds, result)
        if outcome == Outcome.FINISHED:
            self.durations.append(seconds)
            self._message(f"FINISHED {a.job.key} in {seconds:.1f} s")
        else:
            if outcome == Outcome.FAILED:
                self.failed_attempts += 1
            retry = " (will retry)" if outcome == Outcome.FAILED and a.attempt <= self.opts.retries else ""
            self._message(f"{outcome.value:<8} {a.job.key} (attempt {a.attempt}){retry}: {error}  "
                          f"log: {a.item.log_path}")

    def _relay(self, a: _Active) -> None:
        for event in a.tail.read():
            artifact = replay(event, a.tracker)
            if artifact:  # sent when the job ends, when its files are final
                a.artifacts.append(artifact)
        a.tracker.flush_if_due()

    # ---- display, summary, signals -----------------------------------------------------------

    def _show(self, outcomes: dict[str, JobOutcome], active: list[_Active], pending: int) -> None:
        now = time.monotonic()
        done = sum(o.outcome == Outcome.FINISHED for o in outcomes.values())
        failed = sum(o.outcome == Outcome.FAILED for o in outcomes.values()
                     if o.job.key not in {a.job.key for a in active})
        eta = eta_seconds(self.durations, [now - a.submitted for a in active], pending,
                          self.opts.workers)
        self.display.update(done, len(active), failed, eta)

    def _message(self, text: str) -> None:
        self.display.message(text)

    def _parent_summary(self, outcomes: dict[str, JobOutcome]) -> None:
        counts = collections.Counter(o.outcome for o in outcomes.values())
        from aegis.tracking.tracker import MlflowTracker

        with MlflowTracker(self.client, self.parent_id) as t:
            t.log_metrics({f"jobs/{k.value.lower()}": float(counts.get(k, 0)) for k in
                           (Outcome.FINISHED, Outcome.FAILED, Outcome.KILLED)}
                          | {"jobs/failed_attempts": float(self.failed_attempts)}, 0)

    def _signals(self):
        return stop_signals(lambda signum: setattr(self, "signal", signum))

