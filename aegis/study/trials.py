"""A study's trials as jobs: the scheduler's driver behind `aegis study`.

Each trial is asked of Optuna here, in the runner (`study.ask`), and runs as one job of
`aegis.study.trial_worker` (its seeds one after the other). Its `report` events go to
`trial.report`; a trial the pruner stops has its job cancelled (`Backend.cancel`) and is told
PRUNED; its values come from the job's result; `study.tell` closes it. A failed attempt is
retried (`retries`) as a new job of the same trial; a trial whose last attempt failed is FAIL.

Exactly the asked count, not more: a trial is asked only while the COMPLETE and PRUNED trials and
those held here fall short of it, and only the runner asks (the journal file has no other
writer). Every attempt is an MLflow child run fed from the worker's events file (the runner is
the store's only writer). On an RDB storage the runner beats each held trial's heartbeat and,
before asking, fails trials whose heartbeat stopped (Optuna retries them once, same params).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aegis.jobs.backend import WorkItem
from aegis.jobs.display import ProgressDisplay, eta_seconds
from aegis.jobs.liveness import ProcessIdentity
from aegis.jobs.scheduler import Attempt, End, Ending
from aegis.study.objective import (CRR_DEFINED_TAG, KIND_TRIAL, RUN_ATTR, RUNNER_ATTR, STATE_TAG,
                                   STUDY_TAG, TRIAL_TAG, WORKER_ATTR, objective_keys, report,
                                   trial_values)
from aegis.study.studyfile import Study
from aegis.tracking import names as N
from aegis.tracking import runs as R
from aegis.tracking.relay import RunRelay
from aegis.tracking.tracker import MlflowTracker, with_lock_retries

MAX_CONSECUTIVE_FAILURES = 3
"""Trials failing one after the other before the runner asks for no more."""
HEARTBEAT_STALE = "its worker's heartbeat stopped (died, on any host): failed by a runner"
WORKER_MODULE = "aegis.study.trial_worker"


@dataclass
class HeldTrial:
    """A trial this runner asked for and has not told yet."""

    trial: Any
    """optuna.Trial"""
    configs: list
    pruned: str = ""
    """Why the pruner stopped it ('' while it runs)."""
    worker: dict[str, Any] | None = None
    last_beat: float = field(default_factory=time.monotonic)

    @property
    def number(self) -> int:
        return self.trial.number

    @property
    def last_step(self) -> int:
        return len(self.configs) * self.configs[-1].steps


@dataclass(frozen=True)
class TrialPlace:
    """Where one start's trials go."""

    out: Path
    """Trial directories: <out>/trial-<number>/ (job.json, job.log, seed-<seed>/)."""
    experiment_id: str
    parent_run_id: str
    storage_label: str
    """The storage URL with its password redacted (a tag)."""
    trials: int
    workers: int
    threads: int = 1
    device: str = "auto"


class StudyTrials:
    def __init__(self, study: Study, place: TrialPlace, optuna_study, storage, client,
                 display: ProgressDisplay):
        from optuna.trial import TrialState

        from aegis.study.storage import has_heartbeat

        self.study, self.place, self.optuna_study, self.storage = study, place, optuna_study, storage
        self.client, self.display = client, display
        states = [t.state for t in optuna_study.get_trials(deepcopy=False)]
        self.done = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
        self.failed = states.count(TrialState.FAIL)
        self.held: dict[int, HeldTrial] = {}
        self.runs: dict[str, RunRelay] = {}
        """Attempt token (its run id) -> the relay into its run."""
        self.errors: list[str] = []
        """`<trial key>: <error>` of each failed attempt."""
        self.failed_in_a_row = 0
        self.durations: list[float] = []
        self.me = ProcessIdentity.current()
        self.heartbeat = has_heartbeat(storage)

    # ---- the scheduler's callbacks --------------------------------------------------------------

    def next_work(self) -> HeldTrial | None:
        while self.failed_in_a_row < MAX_CONSECUTIVE_FAILURES:
            if self.done + len(self.held) >= self.place.trials:
                return None
            if self.heartbeat:  # before asking: Optuna queues a stale trial's retry, ask takes it
                self._fail_heartbeat_stale()
            with warnings.catch_warnings():
                # Optuna says heartbeats go with study.optimize; the runner beats them itself
                warnings.filterwarnings("ignore", "Heartbeat of storage")
                trial = self.optuna_study.ask()
            trial.set_user_attr(RUNNER_ATTR, self.me.as_record())
            held = HeldTrial(trial, [])
            self.held[trial.number] = held
            self._beat(held)
            try:
                params = {p.name: p.suggest(trial) for p in self.study.space}
                held.configs = [self.study.config(params, s) for s in self.study.objective.seeds]
            except Exception as err:  # a config the space allows but the trainer refuses
                self._tell_fail(held, f"{type(err).__name__}: {err}".splitlines()[0][:500])
                continue
            return held
        return None

    def prepare(self, held: HeldTrial, attempt: int) -> WorkItem:
        from aegis.envs.tasks import short_name
        from aegis.study.trial_worker import TrialSpec

        place, cfg, number = self.place, held.configs[0], held.number
        tags = {R.PARENT: place.parent_run_id, R.KIND: KIND_TRIAL, STUDY_TAG: self.study.name,
                TRIAL_TAG: str(number), STATE_TAG: "RUNNING", R.TASK: short_name(cfg.task),
                R.METHOD: cfg.method, N.STORAGE: place.storage_label, R.ATTEMPT: str(attempt),
                **R.provenance_tags()}
        run = with_lock_retries(lambda: self.client.create_run(
            place.experiment_id, tags=tags, run_name=f"{self.study.name}-trial{number}"))
        run_id = run.info.run_id
        held.trial.set_user_attr(RUN_ATTR, run_id)
        tracker = MlflowTracker(self.client, run_id)
        tracker.log_params({**cfg.to_dict(), "seed": str(list(self.study.objective.seeds))})
        self.runs[run_id] = RunRelay(tracker)
        item = WorkItem(f"{self.study.name}-trial{number}", place.out / f"trial-{number:04d}",
                        run_id, place.threads, module=WORKER_MODULE)
        item.job_dir.mkdir(parents=True, exist_ok=True)
        for stale in (item.result_path, item.events_path):
            stale.unlink(missing_ok=True)
        fr_key, crr_key = objective_keys(self.study.budget())
        TrialSpec(item.key, [c.to_dict() for c in held.configs], run_id,
                  crr_key if self.study.objective.kind == "constrained" else "", fr_key, attempt,
                  place.threads, place.device).write(item.spec_path)
        return item

    def on_start(self, attempt: Attempt) -> None:
        pid = attempt.detail.get("pid")
        if pid is not None:  # a local process: known now, before its first event
            self._set_worker(attempt.work, ProcessIdentity.of_pid(int(pid)).as_record())

    def on_event(self, attempt: Attempt, event: dict[str, Any]) -> str | None:
        held: HeldTrial = attempt.work
        kind = event.get("kind")
        if kind == "worker":  # the worker's own word (a Slurm job's node and pid)
            self._set_worker(held, {k: event.get(k) for k in ("host", "pid", "started")})
        elif kind == "report":
            if held.pruned:
                return None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a retried attempt reports its steps again
                held.pruned = report(held.trial, float(event["value"]), int(event["step"]),
                                     held.last_step)
            return held.pruned or None
        else:
            self.runs[attempt.item.token].feed(event)
        return None

    def on_finish(self, end: End) -> None:
        a, held = end.attempt, end.attempt.work
        run_id = a.item.token
        relay = self.runs.pop(run_id)
        relay.close(a.item.log_path if a.handle is not None else None)
        if end.ending is Ending.SUCCEEDED:
            try:
                self._complete(held, relay.tracker, end)
                return
            except ValueError as err:
                end = End(a, Ending.FAILED, str(err), seconds=end.seconds)
        if end.ending is Ending.CANCELLED:
            self._end_run(run_id, "PRUNED", R.FINISHED)
            self._tell(held, state="PRUNED")
            self.durations.append(end.seconds)
            return
        if end.ending is Ending.STOPPED:
            self._end_run(run_id, "FAIL", R.KILLED, end.error)
            self._tell_fail(held, end.error)
            return
        why = self._why(held, end.error)
        self.errors.append(f"{a.item.key}: {end.error}")
        self._end_run(run_id, "FAIL", R.FAILED, why)
        if end.retry:
            self.display.message(f"trial {held.number} attempt {a.number} FAILED (will retry): "
                                 f"{end.error}  log: {a.item.log_path}")
        else:
            self._tell_fail(held, why)

    def on_tick(self, active: list[Attempt]) -> None:
        for a in active:
            self.runs[a.item.token].tick()
        if self.heartbeat:
            from aegis.study.storage import HEARTBEAT_SECONDS

            now = time.monotonic()
            for held in self.held.values():
                if now - held.last_beat >= HEARTBEAT_SECONDS:
                    self._beat(held)
        now = time.monotonic()
        pending = max(0, self.place.trials - self.done - len(active))
        eta = eta_seconds(self.durations, [now - a.submitted for a in active], pending,
                          self.place.workers)
        self.display.update(self.done, len(active), self.failed, eta)

    def close(self, why: str) -> None:
        """After the loop: trials still held (a retry that never came) are FAIL."""
        for held in list(self.held.values()):
            self._tell_fail(held, why)

    # ---- ending a trial ---------------------------------------------------------------------------

    def _complete(self, held: HeldTrial, tracker: MlflowTracker, end: End) -> None:
        values = trial_values(self.study, end.result or {})
        trial = held.trial
        tracker.log_metrics({N.OBJECTIVE_FR: values.fr, N.OBJECTIVE_CRR: values.crr},
                            held.configs[-1].steps)
        tracker.set_tags({CRR_DEFINED_TAG: str(values.crr_defined).lower()})
        tracker.flush()
        trial.set_user_attr("fr", values.fr)
        trial.set_user_attr("crr", values.crr)
        trial.set_user_attr("fr_per_seed", values.fr_per_seed)
        if self.study.objective.kind == "constrained":
            trial.set_constraint("fr", self.study.objective.fr_threshold - values.fr)
        self._end_run(end.attempt.item.token, "COMPLETE", R.FINISHED)
        self._tell(held, values=values.values)
        self.durations.append(end.seconds)

    def _tell_fail(self, held: HeldTrial, why: str) -> None:
        held.trial.set_user_attr("aegis_error", why)
        self._tell(held, state="FAIL")

    def _tell(self, held: HeldTrial, values=None, state: str | None = None) -> None:
        from optuna.trial import TrialState

        self.held.pop(held.number, None)
        if state is None:
            self.optuna_study.tell(held.trial, values)
        else:
            self.optuna_study.tell(held.trial, state=TrialState[state])
        if state == "FAIL":
            self.failed += 1
            self.failed_in_a_row += 1
            if self.failed_in_a_row == MAX_CONSECUTIVE_FAILURES:
                self.display.message(f"{self.failed_in_a_row} trials in a row failed; asking for "
                                     "no more (see the trials' aegis.error tags)")
        else:
            self.done += 1
            self.failed_in_a_row = 0
        frozen = self.optuna_study.get_trials(deepcopy=False)[held.number]
        self.display.message(describe_trial(frozen))

    def _end_run(self, run_id: str, state: str, status, error: str = "") -> None:
        R.set_tags(self.client, run_id, {STATE_TAG: state})
        R.end_run(self.client, run_id, status, error=error)

    def _why(self, held: HeldTrial, error: str) -> str:
        worker = held.worker or {}
        if not worker or error.startswith(("timed out", "could not start")):
            return error
        return f"worker pid {worker.get('pid')} on {worker.get('host')} ended during the trial: {error}"

    # ---- owners and heartbeats -------------------------------------------------------------------

    def _set_worker(self, held: HeldTrial, record: dict[str, Any]) -> None:
        if record != held.worker:
            held.worker = record
            held.trial.set_user_attr(WORKER_ATTR, record)

    def _beat(self, held: HeldTrial) -> None:
        if self.heartbeat:
            self.storage.record_heartbeat(held.trial._trial_id)
            held.last_beat = time.monotonic()

    def _fail_heartbeat_stale(self) -> None:
        """Optuna's reaping of heartbeat-stale trials (FAIL, and a retry: storage's
        RetryAsNewAttempt), and what Optuna cannot do: end each one's MLflow run FAILED."""
        import optuna

        callback = self.storage.get_heartbeat_stale_trial_callback()  # open_storage's: it records them
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(self.optuna_study)
        reaped, callback.reaped[:] = list(callback.reaped), []
        for number, attrs in reaped:
            if attrs.get(RUN_ATTR):
                end_orphaned_run(self.client, attrs[RUN_ATTR], "FAIL", R.FAILED, HEARTBEAT_STALE)
            self.failed += 1
            self.display.message(f"trial {number}: FAIL ({HEARTBEAT_STALE})")


def end_orphaned_run(client, run_id: str, state: str, status: str, why: str) -> None:
    """End a trial's run whose runner is gone (stale and heartbeat-stale trials)."""
    try:
        run = client.get_run(run_id)
    except Exception:
        return
    if run.info.status != R.RUNNING:
        return
    R.set_tags(client, run_id, {STATE_TAG: state})
    R.end_run(client, run_id, status, error=why)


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
