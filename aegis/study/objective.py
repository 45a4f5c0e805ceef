"""One trial: the trainer run once per seed, FR and CRR at delta_0 averaged, an MLflow child run.

The trial is logged from inside the objective (optuna-integration's MLflowCallback is deprecated
and not safe across processes): the child run is created before training, holds the trial's
params, every intermediate evaluation as metrics with steps, the final FR and CRR, and tags for
the study, the trial number and the final state (COMPLETE, PRUNED, FAIL).

The objective values, at delta_0 = the study's budget:
  constrained: CRR, with the constraint FR >= fr_threshold given to `trial.set_constraint` as
               fr_threshold - FR (Optuna: feasible when <= 0);
  multi:       (FR, CRR), both maximized.
CRR is undefined when no episode is feasible; the objective then counts it as 0, the normalized
CRR of the worst return in the offline data (tag aegis.crr_defined = false records it).

With several seeds the seeds train one after the other. Intermediate values go to
`trial.report` at step (seed index x steps + step), so the pruner compares trials at equal
training effort; with several seeds a seed's metrics carry the prefix `seed<k>/`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from aegis.hooks import Hook
from aegis.study.studyfile import Study
from aegis.tracking import names as N
from aegis.tracking import runs as R
from aegis.tracking.tracker import MlflowTracker, with_lock_retries

KIND_TRIAL = N.Kind.TRIAL
STUDY_TAG, TRIAL_TAG, STATE_TAG = N.STUDY, N.TRIAL_NUMBER, N.TRIAL_STATE
CRR_DEFINED_TAG = N.CRR_DEFINED
RUN_ATTR, WORKER_ATTR = "mlflow_run_id", "aegis_worker"
"""Trial user attributes: the trial's MLflow run, and the worker process that runs it."""


def objective_keys(budget: float) -> tuple[str, str]:
    """The run_job metric names of FR and CRR at `budget` (aegis.evaluation's naming)."""
    return N.metric_key("fr", budget), N.metric_key("crr", budget)


@dataclass(frozen=True)
class TrialContext:
    """Where a worker's trials go."""

    tracking_uri: str
    experiment_id: str
    parent_run_id: str
    out: Path
    """Trial directories: <out>/trial-<number>/seed-<seed>/."""
    storage_label: str
    """The storage URL with its password redacted (a tag)."""
    device: str = "auto"


class SeedTracker:
    """The trial run's tracker as one seed's job sees it: the trial logs the params itself,
    metrics get the seed's prefix (with several seeds) and artifacts its folder."""

    def __init__(self, inner: MlflowTracker, prefix: str, folder: str | None):
        self.inner, self.prefix, self.folder = inner, prefix, folder

    def log_params(self, params: dict[str, object]) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        self.inner.log_metrics({self.prefix + k: v for k, v in metrics.items()}, step)

    def log_artifact(self, path: str, artifact_path: str | None = None) -> None:
        parts = [p for p in (self.folder, artifact_path) if p]
        self.inner.log_artifact(path, "/".join(parts) or None)

    def log_dataset(self, dataset: dict[str, object]) -> None:
        self.inner.log_dataset(dataset)  # every seed learns from the same data: MLflow keeps one


class ReportHook(Hook):
    """Hands each evaluation's CRR to `trial.report` and stops a trial the pruner rejects."""

    def __init__(self, trial, crr_key: str, offset: int, last_step: int | None = None):
        self.trial, self.crr_key, self.offset = trial, crr_key, offset
        self.last_step = last_step
        """The trial's final step (last seed's last step): reported, never pruned, since the
        training it would save is already spent."""

    def on_metrics(self, trainer, step: int, metrics: dict[str, float]) -> None:
        if not any(k.startswith(f"{N.EVAL_PREFIX}fr/") for k in metrics):
            return  # training losses, not an evaluation
        import optuna

        value = metrics.get(self.crr_key, 0.0)
        self.trial.report(value if math.isfinite(value) else 0.0, self.offset + step)
        if self.last_step is not None and self.offset + step >= self.last_step:
            return
        if self.trial.should_prune():
            raise optuna.TrialPruned(f"pruned at step {self.offset + step} (CRR {value:.4g})")


class TrialObjective:
    """The callable handed to `study.optimize`."""

    def __init__(self, study: Study, context: TrialContext, before_trial=None):
        self.study, self.context = study, context
        self.before_trial = before_trial
        """Called with the trial once it exists (the worker releases its slot lock here)."""
        self._client = None

    @property
    def client(self):
        if self._client is None:
            from aegis.tracking.store import open_store

            self._client = open_store(self.context.tracking_uri)
        return self._client

    def __call__(self, trial):
        import optuna

        from aegis.jobs.liveness import ProcessIdentity

        if self.before_trial is not None:
            self.before_trial(trial)
        me = ProcessIdentity.current()
        trial.set_user_attr(WORKER_ATTR, {"host": me.host, "pid": me.pid, "started": me.started})
        params = {p.name: p.suggest(trial) for p in self.study.space}
        configs = [self.study.config(params, seed) for seed in self.study.objective.seeds]
        run_id = self._create_run(trial, configs[0])
        trial.set_user_attr(RUN_ATTR, run_id)
        tracker = MlflowTracker(self.client, run_id)
        state, error = "FAIL", ""
        try:
            tracker.log_params({**configs[0].to_dict(),
                                "seed": str(list(self.study.objective.seeds))})
            values = self._train(trial, configs, tracker)
            state = "COMPLETE"
            return values
        except optuna.TrialPruned:
            state = "PRUNED"
            raise
        except BaseException as err:
            error = f"{type(err).__name__}: {err}".splitlines()[0][:500]
            raise
        finally:
            tracker.flush()
            self._end_run(run_id, state, error)

    def _train(self, trial, configs, tracker: MlflowTracker):
        from aegis.run import run_job

        objective = self.study.objective
        fr_key, crr_key = objective_keys(self.study.budget())
        several = len(configs) > 1
        frs, crrs = [], []
        for index, cfg in enumerate(configs):
            job_dir = self.context.out / f"trial-{trial.number:04d}" / f"seed-{cfg.seed}"
            seed_tracker = SeedTracker(tracker, f"seed{cfg.seed}/" if several else "",
                                       f"seed-{cfg.seed}" if several else None)
            hooks = [] if objective.kind == "multi" else [
                ReportHook(trial, crr_key, index * cfg.steps, len(configs) * cfg.steps)]
            hooks += _fault_hooks(self.study.name, trial.number, cfg.seed, job_dir)
            job = run_job(cfg, job_dir, tracker=seed_tracker, hooks=hooks,
                          device=self.context.device, progress=False, resume=False)
            if fr_key not in job.metrics:
                raise RuntimeError(f"the job reported no {fr_key} (is {self.study.budget()!r} "
                                   f"among its eval_budgets?)")
            frs.append(job.metrics[fr_key])
            crrs.append(job.metrics.get(crr_key, math.nan))
        fr = sum(frs) / len(frs)
        defined = [c for c in crrs if math.isfinite(c)]
        # Seeds with no feasible episode count as CRR 0 (module docstring).
        crr = sum(defined) / len(crrs) if defined else 0.0
        tracker.log_metrics({N.OBJECTIVE_FR: fr, N.OBJECTIVE_CRR: crr}, configs[-1].steps)
        trial.set_user_attr("fr", fr)
        trial.set_user_attr("crr", crr)
        trial.set_user_attr("fr_per_seed", frs)
        tracker.set_tags({CRR_DEFINED_TAG: str(bool(defined)).lower()})
        if objective.kind == "constrained":
            trial.set_constraint("fr", objective.fr_threshold - fr)
            return crr
        return fr, crr

    def _create_run(self, trial, cfg) -> str:
        from aegis.envs.tasks import short_name

        ctx = self.context
        tags = {R.PARENT: ctx.parent_run_id, R.KIND: KIND_TRIAL, STUDY_TAG: self.study.name,
                TRIAL_TAG: str(trial.number), STATE_TAG: "RUNNING", R.TASK: short_name(cfg.task),
                R.METHOD: cfg.method, N.STORAGE: ctx.storage_label,
                **R.provenance_tags()}
        run = with_lock_retries(lambda: self.client.create_run(
            ctx.experiment_id, tags=tags, run_name=f"{self.study.name}-trial{trial.number}"))
        return run.info.run_id

    def _end_run(self, run_id: str, state: str, error: str) -> None:
        R.set_tags(self.client, run_id, {STATE_TAG: state})
        R.end_run(self.client, run_id, R.FAILED if state == "FAIL" else R.FINISHED, error=error)


def _fault_hooks(study: str, number: int, seed: int, job_dir: Path) -> list[Hook]:
    """Test-only faults (aegis.jobs.faults), matched against `<study>-trial<number>-s<seed>`."""
    from aegis.jobs.faults import fault_hooks

    return fault_hooks(f"{study}-trial{number}-s{seed}", job_dir)


def end_orphaned_run(client, run_id: str, state: str, status: str, why: str) -> None:
    """End a trial's run whose worker is gone (the runner and stale-trial reaping use this)."""
    try:
        run = client.get_run(run_id)
    except Exception:
        return
    if run.info.status != R.RUNNING:
        return
    R.set_tags(client, run_id, {STATE_TAG: state})
    R.end_run(client, run_id, status, error=why)

