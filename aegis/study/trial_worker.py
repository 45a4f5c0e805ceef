"""The process one trial runs in: `python -m aegis.study.trial_worker TRIAL_DIR/job.json`.

The runner asked Optuna for the trial and wrote its configs (one per objective seed) into
job.json; this process trains them one after the other with `run_job` and reports only through
its events file: each seed's metrics (prefixed `seed<k>/` when there are several), its data and
artifacts, and every evaluation's CRR at the trial's step (`report` events, which the runner
hands to `trial.report`). Its result.json holds each seed's final metrics, from which the runner
computes the objective. It never opens the Optuna storage or the MLflow store, and imports
neither optuna nor mlflow.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aegis.jobs.worker import (SpecFile, WorkerEntry, limit_threads, lock_job_dir, run_as_main,
                               write_result)


@dataclass(frozen=True)
class TrialSpec(SpecFile):
    """What the runner tells a trial's worker (its job.json)."""

    key: str
    """`<study>-trial<number>`: the Slurm job's name, and what test faults match (`-s<seed>` added)."""
    configs: list[dict[str, Any]]
    """One trainer config per objective seed, in order."""
    token: str
    """The attempt's MLflow run id; copied into result.json."""
    crr_key: str = ""
    """The evaluation metric to report for pruning ('' : no reports, a multi-objective study)."""
    fr_key: str = ""
    """The metric every seed's job must end with (the objective's FR)."""
    attempt: int = 1
    threads: int = 1
    device: str = "auto"


def run_trial(spec_path: Path, started: float | None = None) -> dict[str, Any]:
    """Train the trial's seeds and write its result.json; returns the result."""
    started = time.perf_counter() if started is None else started
    spec_path = Path(spec_path)
    trial_dir = spec_path.parent
    spec = TrialSpec.read(spec_path)
    lock = lock_job_dir(trial_dir)
    limit_threads(spec.threads)
    from aegis.config import config_from_dict
    from aegis.jobs.events import EventWriter
    from aegis.jobs.faults import fault_hooks
    from aegis.run import run_job
    from aegis.study.objective import ReportHook, SeedTracker

    configs = [config_from_dict(c) for c in spec.configs]
    several = len(configs) > 1
    seeds = []
    with EventWriter(trial_dir / "events.jsonl") as events:
        for index, cfg in enumerate(configs):
            seed_dir = trial_dir / f"seed-{cfg.seed}"
            tracker = SeedTracker(events, f"seed{cfg.seed}/" if several else "",
                                  f"seed-{cfg.seed}" if several else None)
            hooks = [ReportHook(events, spec.crr_key, index * cfg.steps)] if spec.crr_key else []
            hooks += fault_hooks(f"{spec.key}-s{cfg.seed}", seed_dir)
            job = run_job(cfg, seed_dir, tracker=tracker, hooks=hooks, device=spec.device,
                          progress=False, resume=False)
            if spec.fr_key and spec.fr_key not in job.metrics:
                raise RuntimeError(f"the job reported no {spec.fr_key} (is its budget among "
                                   f"the eval_budgets?)")
            seeds.append({"seed": cfg.seed, "metrics": job.metrics, "steps": job.steps})
    result = {"token": spec.token, "key": spec.key, "attempt": spec.attempt, "seeds": seeds,
              "worker_seconds": time.perf_counter() - started}
    write_result(trial_dir / "result.json", result)
    lock.close()
    return result


ENTRY = WorkerEntry("aegis trial worker", "aegis.study.trial_worker", TrialSpec.read, run_trial)
run_redirected = ENTRY.run_redirected
main = ENTRY.main


if __name__ == "__main__":
    run_as_main(main)
