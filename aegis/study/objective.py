"""A trial's objective: what its worker reports while it trains, and its values from the result.

The values, at delta_0 = the study's budget:
  constrained: CRR, with the constraint FR >= fr_threshold given to `trial.set_constraint` as
               fr_threshold - FR (Optuna: feasible when <= 0);
  multi:       (FR, CRR), both maximized.
CRR is undefined when no episode is feasible; the objective then counts it as 0, the normalized
CRR of the worst return in the offline data (tag aegis.crr_defined = false records it).

With several seeds the seeds train one after the other in the trial's job. Intermediate values
are reported at step (seed index x steps + step), so the pruner compares trials at equal
training effort; with several seeds a seed's metrics carry the prefix `seed<k>/`.

Pure: the trial worker imports this, so nothing here imports optuna or mlflow at import time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from aegis.learner.hooks import Hook
from aegis.tracking import names as N

if TYPE_CHECKING:
    from aegis.study.studyfile import Study

KIND_TRIAL = N.Kind.TRIAL
STUDY_TAG, TRIAL_TAG, STATE_TAG = N.STUDY, N.TRIAL_NUMBER, N.TRIAL_STATE
CRR_DEFINED_TAG = N.CRR_DEFINED
RUN_ATTR, WORKER_ATTR, RUNNER_ATTR = "mlflow_run_id", "aegis_worker", "aegis_runner"
"""Trial user attributes: the trial's MLflow run (its latest attempt's), the process that trains
it, and the runner that holds it (asked it of Optuna and will tell its end)."""


def objective_keys(budget: float) -> tuple[str, str]:
    """The run_job metric names of FR and CRR at `budget` (aegis.evaluation's naming)."""
    return N.metric_key("fr", budget), N.metric_key("crr", budget)


class SeedTracker:
    """The trial's tracker as one seed's job sees it: the runner logs the params itself, metrics
    get the seed's prefix (with several seeds) and artifacts its folder."""

    def __init__(self, inner, prefix: str, folder: str | None):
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
    """Writes each evaluation's CRR as a `report` event at the trial's step (the runner hands it
    to `trial.report` and decides on pruning); no feasible episode reports 0."""

    def __init__(self, events, crr_key: str, offset: int):
        self.events, self.crr_key, self.offset = events, crr_key, offset

    def on_metrics(self, trainer, step: int, metrics: dict[str, float]) -> None:
        if not any(k.startswith(f"{N.EVAL_PREFIX}fr/") for k in metrics):
            return  # training losses, not an evaluation
        value = metrics.get(self.crr_key, 0.0)
        self.events.write_event("report", step=self.offset + step,
                                value=value if math.isfinite(value) else 0.0)


def report(trial, value: float, step: int, last_step: int) -> str:
    """Hand one intermediate value to `trial.report`; returns why the pruner stops the trial, or
    ''. The trial's final step is reported, never pruned: the training it would save is spent."""
    trial.report(value, step)
    if step >= last_step or not trial.should_prune():
        return ""
    return f"pruned at step {step} (CRR {value:.4g})"


@dataclass(frozen=True)
class TrialValues:
    fr: float
    crr: float
    fr_per_seed: list[float]
    crr_defined: bool
    values: float | tuple[float, float]
    """What `study.tell` takes."""


def trial_values(study: Study, result: dict[str, Any]) -> TrialValues:
    """The objective from the trial job's result (each seed's final metrics)."""
    fr_key, crr_key = objective_keys(study.budget())
    seeds = result.get("seeds") or []
    if not seeds or any(fr_key not in s.get("metrics", {}) for s in seeds):
        raise ValueError(f"the trial's result holds no {fr_key} for every seed")
    frs = [float(s["metrics"][fr_key]) for s in seeds]
    crrs = [float(s["metrics"].get(crr_key, math.nan)) for s in seeds]
    fr = sum(frs) / len(frs)
    defined = [c for c in crrs if math.isfinite(c)]
    crr = sum(defined) / len(crrs) if defined else 0.0  # seeds with no feasible episode: CRR 0
    values = crr if study.objective.kind == "constrained" else (fr, crr)
    return TrialValues(fr, crr, frs, bool(defined), values)
