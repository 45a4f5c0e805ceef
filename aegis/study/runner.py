"""`aegis study FILE`: an Optuna study over the trainer, each trial one job on `aegis.jobs`'s
scheduler (the trials themselves: `aegis.study.trials`).

One start:
1. opens the MLflow store and creates the experiment before any worker starts (the schema race),
   and opens (or creates) the Optuna study in its storage; rerunning the same file resumes it;
2. fails the study's RUNNING trials whose runner is gone (a journal file has no heartbeats; an
   RDB's heartbeats handle runners on other hosts) and ends their MLflow runs; a live runner of
   the same study on this host is an error;
3. finds or builds the dataset once, then runs trials `workers` at a time through a Backend,
   under the study's MLflow parent run; a trial's job.json holds its configs, no store's URL;
4. a worker that dies, raises or outlives `timeout` fails its trial's attempt (retried
   `retries` times), and the others go on;
5. ends when the study holds the asked number of COMPLETE or PRUNED trials, then prints the
   report and logs its plots on the parent run. SIGINT/SIGTERM stop the workers, fail their
   trials and mark their runs KILLED.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from aegis.errors import ConfigError
from aegis.jobs.backend import Backend
from aegis.jobs.display import ProgressDisplay
from aegis.jobs.guards import exclusive_dir
from aegis.jobs.liveness import Owner, ProcessIdentity, owner_state
from aegis.jobs.scheduler import SchedulerOptions, drive, exit_code, quiet_unless
from aegis.study.objective import RUN_ATTR, RUNNER_ATTR, STUDY_TAG, WORKER_ATTR
from aegis.study.studyfile import Study
from aegis.study.trials import StudyTrials, TrialPlace, end_orphaned_run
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
    retries: int | None = None
    """Extra attempts of a trial whose job failed (default: the file's run.retries, else 0)."""
    timeout: float | None = None
    """Seconds per trial attempt, 0: none (default: the file's run.timeout, else none)."""
    out: Path | None = None
    """Trial directories; default runs/studies/<name>."""
    experiment: str = ""
    device: str = "auto"
    poll_seconds: float = 0.5
    command: str = ""
    """The command line that started the study (recorded on the parent run)."""

    def resolved(self, study: Study) -> StudyOptions:
        """The study file's limits and trials where these options give none."""
        run = study.run.overridden(workers=self.workers, trials=self.trials, threads=self.threads,
                                   retries=self.retries, timeout=self.timeout)
        return dataclasses.replace(self, trials=run.trials, **run.limits())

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
    """Trial numbers failed because their runner was gone."""
    worker_errors: list[str] = field(default_factory=list)
    """`<trial>: <error>` of every trial attempt that failed (its job raised, died, timed out)."""
    signal: int | None = None
    seconds: float = 0.0

    @property
    def exit_code(self) -> int:
        return exit_code(self.signal, self.done >= self.trials)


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


def fail_stale_trials(optuna_study, client, journal: bool, me: ProcessIdentity | None = None
                      ) -> list[int]:
    """FAIL the RUNNING trials whose runner is gone (or is this very process, which is not running
    them now) and end their MLflow runs FAILED; a live runner of the study on this host is an
    error (it would ask trials beside this one). The owner is the runner (`aegis_runner`), or, for
    a trial an earlier aegis held in a worker, that worker.

    A runner on another host is left to the RDB's heartbeats. A trial that never recorded its
    owner (the runner died between asking for it and its first write) is stale on a journal file,
    which only runners on this machine write."""
    from optuna.trial import TrialState

    me = me or ProcessIdentity.current()
    failed = []
    for trial in optuna_study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        what = "runner" if trial.user_attrs.get(RUNNER_ATTR) else "worker"
        owner = ProcessIdentity.from_record(trial.user_attrs.get(RUNNER_ATTR)
                                            or trial.user_attrs.get(WORKER_ATTR))
        if owner is not None:
            state = owner_state(owner, me)
            if state is Owner.ALIVE:
                raise ConfigError(f"study '{optuna_study.study_name}' is being run by pid "
                                  f"{owner.pid} on this host (trial {trial.number}); wait for it "
                                  "or stop it first")
            if state is Owner.ELSEWHERE:
                continue
            why = f"{what} pid {owner.pid} on {owner.host} ended during the trial"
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
    import optuna

    from aegis.data.lookup import prepare_datasets
    from aegis.study.storage import (default_storage, journal_path, open_storage, redact,
                                     redact_text, shares_database)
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
        open_optuna_study(study, storage)
        # the runner alone asks and tells, with the file's sampler and pruner
        optuna_study = optuna.load_study(study_name=study.name, storage=storage,
                                         sampler=study.sampler.make(), pruner=study.pruner.make())
        journal = journal_path(storage_url) is not None
        reaped = fail_stale_trials(optuna_study, client, journal)
        prepare_datasets([study.config({}, study.objective.seeds[0])],
                         progress=sys.stderr.isatty() if live is None else live)
        parent_id = parent_run(client, experiment_id, study, label)
        command = redact_text(redact_text(opts.command, storage_url), uri)  # --storage's password
        for key, value in R.command_tags(command, study.overrides).items():
            with_lock_retries(lambda: client.set_tag(parent_id, key, value))  # the latest start's
        report = StudyRun(study.name, label, experiment_id, parent_id, opts.trials, reaped=reaped)
        if backend is None:
            from aegis.jobs.local import LocalBackend

            backend = LocalBackend()
        place = TrialPlace(out, experiment_id, parent_id, label, opts.trials, opts.workers,
                           opts.threads, opts.device)
        display = ProgressDisplay(study.name, opts.trials, live, console)
        trials = StudyTrials(study, place, optuna_study, storage, client, display)

        def finish(ok: bool, sig: int | None) -> None:
            report.signal, report.worker_errors = sig, trials.errors
            with quiet_unless(ok):
                trials.close("interrupted by signal " + signal.Signals(sig).name
                             if sig else "the runner failed")
            report.done, _, report.failed = counts(optuna_study)
            status = (R.FINISHED if report.done >= opts.trials else
                      R.KILLED if sig is not None or not ok else R.FAILED)
            _parent_summary(client, parent_id, optuna_study, study)
            R.end_run(client, parent_id, status)

        drive(backend, trials, SchedulerOptions(opts.workers, opts.retries, opts.timeout,
                                                opts.poll_seconds, parent="the runner"),
              display, finish)
        report.seconds = time.monotonic() - started
        return report


def counts(study) -> tuple[int, int, int]:
    """(COMPLETE + PRUNED, RUNNING, FAIL) trials of `study`."""
    from optuna.trial import TrialState

    states = [t.state for t in study.get_trials(deepcopy=False)]
    done = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
    return done, states.count(TrialState.RUNNING), states.count(TrialState.FAIL)


def _parent_summary(client, parent_id: str, optuna_study, study: Study) -> None:
    from optuna.trial import TrialState

    from aegis.tracking.tracker import MlflowTracker

    trials = optuna_study.get_trials(deepcopy=False)
    with MlflowTracker(client, parent_id) as tracker:
        tracker.log_metrics({f"trials/{s.name.lower()}": float(sum(t.state == s for t in trials))
                             for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)}, 0)
        if study.path.is_file():
            tracker.log_artifact(str(study.path))
