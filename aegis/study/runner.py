"""`aegis study FILE`: an Optuna study over the trainer, its trials pulled by parallel workers.

One start:
1. opens the MLflow store and creates the experiment before any worker starts (the schema race),
   and opens (or creates) the Optuna study in its storage; rerunning the same file resumes it;
2. fails the study's RUNNING trials whose worker process is gone (a journal file has no
   heartbeats; an RDB's heartbeats handle workers on other hosts) and ends their MLflow runs;
3. finds or builds the dataset once, then starts `workers` worker processes through a launcher
   Backend (the sweeps' machinery), under the study's MLflow parent run; their job.json holds
   the storage and tracking URLs redacted, and a password reaches them through a file of mode
   600 (`secrets_path`) that is removed when this start ends;
4. watches them: a worker that dies has its trial failed at once, and the others go on;
5. ends when the study holds the asked number of COMPLETE or PRUNED trials, then prints the
   report and logs its plots on the parent run. SIGINT/SIGTERM stop the workers, fail their
   trials and mark their runs KILLED.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aegis.errors import ConfigError
from aegis.jobs.backend import Backend, JobState, WorkItem
from aegis.jobs.display import SweepDisplay, eta_seconds
from aegis.jobs.guards import exclusive_dir, stop_signals
from aegis.jobs.liveness import ProcessIdentity
from aegis.study.objective import RUN_ATTR, STUDY_TAG, WORKER_ATTR
from aegis.study.studyfile import Study
from aegis.tracking import names as N
from aegis.tracking import runs as R
from aegis.tracking.tracker import with_lock_retries

KIND_STUDY = N.Kind.STUDY
STORAGE_TAG = N.STORAGE
OBJECTIVE_ATTR = "aegis_objective"
OVERRIDES_ATTR = "aegis_overrides"
"""The command-line overrides the study was started with (a resume must give the same)."""


@dataclass(frozen=True)
class StudyOptions:
    workers: int | None = None
    trials: int | None = None
    storage: str | None = None
    """Optuna storage URL or journal path; default: the journal file next to the MLflow store."""
    threads: int | None = None
    out: Path | None = None
    """Trial directories; default runs/studies/<name>."""
    experiment: str = ""
    device: str = "auto"
    poll_seconds: float = 0.5
    command: str = ""
    """The command line that started the study (recorded on the parent run)."""

    def resolved(self, study: Study) -> StudyOptions:
        values = dict(workers=self.workers or study.run.workers,
                      trials=self.trials or study.run.trials,
                      threads=study.run.threads if self.threads is None else self.threads)
        for name in ("workers", "trials"):
            given = getattr(self, name)
            if given is not None and given < 1:
                raise ConfigError(f"--{name} must be >= 1, got {given}")
        if self.threads is not None and self.threads < 0:
            raise ConfigError(f"--threads must be >= 0, got {self.threads}")
        return StudyOptions(**{**self.__dict__, **values})

    def out_of(self, study: Study) -> Path:
        return (self.out or Path("runs") / "studies" / study.name).resolve()


@dataclass
class StudyRun:
    """What one start of a study did."""

    name: str
    storage: str
    """Redacted."""
    experiment_id: str
    parent_run_id: str
    trials: int
    done: int = 0
    failed: int = 0
    reaped: list[int] = field(default_factory=list)
    """Trial numbers failed because their worker was gone."""
    worker_errors: list[str] = field(default_factory=list)
    signal: int | None = None
    seconds: float = 0.0

    @property
    def exit_code(self) -> int:
        if self.signal is not None:
            return 128 + self.signal
        return 0 if self.done >= self.trials else 1


def open_optuna_study(study: Study, storage, create: bool = True):
    """The Optuna study of `study` in `storage` (created with the file's directions if absent);
    a stored study with other directions is an error, never silently reused."""
    import optuna

    try:
        existing = optuna.load_study(study_name=study.name, storage=storage)
    except KeyError:
        existing = None
    if existing is not None:
        have = tuple(d.name.lower() for d in existing.directions)
        if have != study.objective.directions:
            raise ConfigError(f"study '{study.name}' in the storage optimizes {list(have)}, the "
                              f"file asks {list(study.objective.directions)} (objective.kind "
                              f"changed?); rename the study or use another storage")
        started_with = tuple(existing.user_attrs.get(OVERRIDES_ATTR, ()))
        if started_with != study.overrides:
            raise ConfigError(f"study '{study.name}' in the storage was started with overrides "
                              f"{' '.join(started_with) or '(none)'}, this start gives "
                              f"{' '.join(study.overrides) or '(none)'}: its trials would mix "
                              f"configs; give the same overrides, or rename the study")
        return existing
    if not create:
        raise ConfigError(f"no study '{study.name}' in the storage")
    created = optuna.create_study(study_name=study.name, storage=storage,
                                  directions=list(study.objective.directions), load_if_exists=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # experimental since 3.2, used by optuna-dashboard
        created.set_metric_names(list(study.objective.names))
    created.set_user_attr(OBJECTIVE_ATTR, {
        "kind": study.objective.kind, "fr_threshold": study.objective.fr_threshold,
        "budget": study.budget(), "seeds": list(study.objective.seeds)})
    created.set_user_attr(OVERRIDES_ATTR, list(study.overrides))
    return created


def fail_stale_trials(optuna_study, client, journal: bool) -> list[int]:
    """FAIL the RUNNING trials whose worker is gone and end their MLflow runs FAILED.

    A worker on another host is left to the RDB's heartbeats. A trial that never recorded its
    worker (it died between creating the trial and its first write) is stale on a journal file,
    whose workers all run on this machine under one runner."""
    from optuna.trial import TrialState

    from aegis.study.objective import end_orphaned_run

    failed = []
    for trial in optuna_study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = trial.user_attrs.get(WORKER_ATTR)
        if worker:
            alive = ProcessIdentity(worker.get("host", ""), int(worker.get("pid", -1)),
                                    worker.get("started", "")).is_alive()
            if alive is not False:
                continue
            why = f"worker pid {worker.get('pid')} on {worker.get('host')} ended during the trial"
        elif journal:
            why = "the trial's worker ended before it started training"
        else:
            continue
        fail_trial(optuna_study, trial, why)
        run_id = trial.user_attrs.get(RUN_ATTR)
        if run_id and client is not None:
            end_orphaned_run(client, run_id, "FAIL", R.FAILED, why)
        failed.append(trial.number)
    return failed


def fail_trial(optuna_study, trial, why: str) -> None:
    """FAIL another process's RUNNING trial, with the reason as its user attribute aegis_error.
    Optuna has no public call to annotate a trial one does not hold, hence the storage; the state
    goes through `tell`, which takes a trial number."""
    from optuna.trial import TrialState

    optuna_study._storage.set_trial_user_attr(trial._trial_id, "aegis_error", why)
    optuna_study.tell(trial.number, state=TrialState.FAIL)


def find_parent_runs(client, experiment_id: str, name: str, storage_label: str) -> list:
    """The parent runs of study `name` on the storage `storage_label` (redacted URL)."""
    runs = R.search(client, experiment_id,
                    f"{N.tag_is(N.KIND, KIND_STUDY)} and {N.tag_is(STUDY_TAG, name)}")
    return [r for r in runs if r.data.tags.get(STORAGE_TAG) == storage_label]


def parent_run(client, experiment_id: str, study: Study, storage_label: str) -> str:
    """The study's parent run: the one an earlier start made (resumed), else a new one."""
    runs = find_parent_runs(client, experiment_id, study.name, storage_label)
    if runs:
        run_id = runs[0].info.run_id
        with_lock_retries(lambda: client.update_run(run_id, status=R.RUNNING))
        return run_id
    tags = {R.KIND: KIND_STUDY, STUDY_TAG: study.name, N.STUDY_FILE: str(study.path),
            STORAGE_TAG: storage_label, N.OBJECTIVE: study.objective.kind,
            **R.provenance_tags()}
    run = with_lock_retries(lambda: client.create_run(experiment_id, tags=tags, run_name=study.name))
    return run.info.run_id


def run_study(study: Study, opts: StudyOptions, backend: Backend | None = None,
              live: bool | None = None, uri: str | None = None, console=None) -> StudyRun:
    """Run `study` until it holds `trials` finished trials (module docstring)."""
    from aegis.study.storage import (default_storage, journal_path, open_storage, redact,
                                     redact_text, shares_database)
    from aegis.study.worker import counts
    from aegis.tracking.store import ensure_experiment, open_store, tracking_uri

    started = time.monotonic()
    opts = opts.resolved(study)
    uri = uri or tracking_uri()
    storage_url = opts.storage or default_storage(uri)
    label = redact(storage_url)
    if shares_database(storage_url, uri):
        raise ConfigError(f"--storage {label} is the MLflow store's own database; Optuna and "
                          f"MLflow cannot share one (each keeps its schema version in the same "
                          f"alembic_version table): give the study another database, e.g. "
                          f"CREATE DATABASE optuna")
    out = opts.out_of(study)
    out.mkdir(parents=True, exist_ok=True)
    with exclusive_dir(out, f"study '{study.name}'"):
        client = open_store(uri)
        experiment_id = ensure_experiment(client, opts.experiment or study.experiment)
        storage = open_storage(storage_url)
        optuna_study = open_optuna_study(study, storage)
        journal = journal_path(storage_url) is not None
        reaped = fail_stale_trials(optuna_study, client, journal)
        _prepare_dataset(study, progress=sys.stderr.isatty() if live is None else live)
        parent_id = parent_run(client, experiment_id, study, label)
        command = redact_text(redact_text(opts.command, storage_url), uri)  # --storage's password
        for key, value in R.command_tags(command, study.overrides).items():
            with_lock_retries(lambda: client.set_tag(parent_id, key, value))  # the latest start's
        report = StudyRun(study.name, label, experiment_id, parent_id, opts.trials, reaped=reaped)
        with contextlib.ExitStack() as stack:
            done, _, _ = counts(optuna_study)
            ok = False
            try:
                if done < opts.trials:
                    if backend is None:
                        from aegis.jobs.local import LocalBackend

                        backend = LocalBackend()
                    display = stack.enter_context(SweepDisplay(study.name, opts.trials, live, console))
                    watch = _Watch(study, opts, backend, optuna_study, client, display, journal)
                    stack.enter_context(watch.signals())
                    watch.run(_worker_items(study, opts, out, storage_url, uri, experiment_id,
                                            parent_id))
                    report.signal, report.worker_errors = watch.signal, watch.errors
                ok = True
            finally:
                secrets_path(out).unlink(missing_ok=True)  # the workers have ended
                report.done, _, report.failed = counts(optuna_study)
                status = (R.FINISHED if report.done >= opts.trials else
                          R.KILLED if report.signal is not None or not ok else R.FAILED)
                with contextlib.suppress(*(() if ok else (Exception,))):
                    _parent_summary(client, parent_id, optuna_study, study)
                    R.end_run(client, parent_id, status)
        report.seconds = time.monotonic() - started
        return report


def _prepare_dataset(study: Study, progress: bool) -> None:
    """Find (or build, once) the dataset before any worker starts (see launcher.prepare_datasets)."""
    from aegis.data.lookup import resolve_dataset

    cfg = study.config({}, study.objective.seeds[0])
    resolve_dataset(cfg.task, cfg.dataset, progress=progress)


def secrets_path(out: Path) -> Path:
    """The workers' full URLs where one holds a password (WorkerSpec.secrets)."""
    return out / "workers" / "secrets.json"


def _worker_items(study: Study, opts: StudyOptions, out: Path, storage_url: str, uri: str,
                  experiment_id: str, parent_id: str) -> list[WorkItem]:
    from aegis.study.storage import redact, write_secrets
    from aegis.study.worker import WorkerSpec

    secrets = write_secrets(secrets_path(out), {"storage": storage_url, "tracking_uri": uri})
    items = []
    for index in range(opts.workers):
        token = uuid.uuid4().hex
        item = WorkItem(f"{study.name}-worker{index}", out / "workers" / f"worker{index}", token,
                        opts.threads, module="aegis.study.worker")
        item.job_dir.mkdir(parents=True, exist_ok=True)
        item.result_path.unlink(missing_ok=True)
        WorkerSpec(str(study.path.resolve()), study.name, redact(storage_url), opts.trials, index,
                   redact(uri), experiment_id, parent_id, str(out), token, opts.threads,
                   opts.device, study.overrides, str(secrets or "")).write(item.spec_path)
        items.append(item)
    return items


class _Watch:
    """The workers of one start and what the runner shows and records while they run."""

    def __init__(self, study: Study, opts: StudyOptions, backend: Backend, optuna_study, client,
                 display: SweepDisplay, journal: bool):
        self.study, self.opts, self.backend, self.journal = study, opts, backend, journal
        self.optuna_study, self.client, self.display = optuna_study, client, display
        self.signal: int | None = None
        self.errors: list[str] = []
        self._seen: set[int] = {t.number for t in optuna_study.get_trials(deepcopy=False)
                                if t.state.is_finished()}

    def run(self, items: list[WorkItem]) -> None:
        active = [(item, self.backend.submit(item)) for item in items]
        try:
            while active and self.signal is None:
                for item, handle in list(active):
                    status = self.backend.poll(handle)
                    if status.state.done:
                        active.remove((item, handle))
                        if status.state is JobState.FAILED:
                            error = status.failure.error if status.failure else "failed"
                            self.errors.append(f"{item.key}: {error}")
                            self.display.message(f"worker {item.key} ended: {error}  "
                                                 f"log: {item.log_path}")
                        for number in fail_stale_trials(self.optuna_study, self.client, self.journal):
                            self.display.message(f"trial {number}: FAIL (its worker is gone)")
                self._show(len(active))
                if active and self.signal is None:
                    time.sleep(self.opts.poll_seconds)
        finally:
            if active:
                for _, handle in active:
                    with contextlib.suppress(Exception):
                        self.backend.cancel(handle)
                why = ("interrupted by signal " + signal.Signals(self.signal).name
                       if self.signal else "the runner failed")
                self._fail_running(why)
            self._show(0)

    def _fail_running(self, why: str) -> None:
        """After the workers are stopped: their trials FAIL, their runs KILLED."""
        from optuna.trial import TrialState

        from aegis.study.objective import end_orphaned_run

        for trial in self.optuna_study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            with contextlib.suppress(Exception):
                fail_trial(self.optuna_study, trial, why)
                run_id = trial.user_attrs.get(RUN_ATTR)
                if run_id:
                    end_orphaned_run(self.client, run_id, "FAIL", R.KILLED, why)

    def _show(self, workers: int) -> None:
        from optuna.trial import TrialState

        trials = self.optuna_study.get_trials(deepcopy=False)
        finished = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
        running = [t for t in trials if t.state == TrialState.RUNNING]
        failed = sum(t.state == TrialState.FAIL for t in trials)
        for t in trials:
            if t.state.is_finished() and t.number not in self._seen:
                self._seen.add(t.number)
                self.display.message(describe_trial(t))
        durations = [(t.datetime_complete - t.datetime_start).total_seconds() for t in finished
                     if t.datetime_complete and t.datetime_start]
        now = time.time()
        elapsed = [now - t.datetime_start.timestamp() for t in running if t.datetime_start]
        pending = max(0, self.opts.trials - len(finished) - len(running))
        eta = eta_seconds(durations, elapsed, pending, self.opts.workers)
        self.display.update(len(finished), len(running), failed, eta)

    def signals(self):
        return stop_signals(lambda signum: setattr(self, "signal", signum))


def describe_trial(trial) -> str:
    values = ""
    if trial.state.name == "PRUNED" and trial.intermediate_values:
        step = max(trial.intermediate_values)
        values = f"  at step {step} (CRR {trial.intermediate_values[step]:.3f})"
    elif trial.values is not None:
        fr, crr = trial.user_attrs.get("fr"), trial.user_attrs.get("crr")
        values = f"  FR {fr:.3f}  CRR {crr:.3f}" if fr is not None and crr is not None else \
            f"  values {trial.values}"
    feasible = ""
    if trial.constraints:
        feasible = "  feasible" if all(v <= 0 for v in trial.constraints.values()) else "  infeasible"
    params = ", ".join(f"{k}={_short(v)}" for k, v in trial.params.items())
    return f"trial {trial.number:<3} {trial.state.name:<8}{values}{feasible}  {params}"


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _parent_summary(client, parent_id: str, optuna_study, study: Study) -> None:
    from optuna.trial import TrialState

    from aegis.tracking.tracker import MlflowTracker

    trials = optuna_study.get_trials(deepcopy=False)
    with MlflowTracker(client, parent_id) as tracker:
        tracker.log_metrics({f"trials/{s.name.lower()}": float(sum(t.state == s for t in trials))
                             for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)}, 0)
        if study.path.is_file():
            tracker.log_artifact(str(study.path))
