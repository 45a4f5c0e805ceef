"""The one part of `aegis.tables` that talks to MLflow: a sweep's job runs as JobRuns, read
through `aegis.tracking` (its store, its names)."""

from __future__ import annotations

from pathlib import Path

from aegis.episodes import Episodes
from aegis.errors import ConfigError, DataError
from aegis.tables.build import FINISHED, JobRun
from aegis.tracking import names as N
from aegis.tracking import runs as R
from aegis.tracking.store import read_store, require_experiment


def quoted(value: str, what: str) -> str:
    if "'" in value:
        raise ConfigError(f"{what} must not contain a quote, got {value!r}")
    return f"'{value}'"


def search_job_runs(client, uri: str, experiment: str, sweep: str = "") -> list:
    """The MLflow runs tagged aegis.kind=job of an experiment, optionally of one sweep; none is a
    DataError naming the experiment (and the sweeps there)."""
    exp = require_experiment(client, experiment, uri)
    if sweep:
        quoted(sweep, "--sweep")
    runs = R.job_runs(client, exp.experiment_id, sweep)
    if not runs:
        if sweep:
            raise DataError(f"experiment '{experiment}' has no job runs of sweep '{sweep}'; "
                            f"sweeps there: {', '.join(R.sweep_names(client, exp.experiment_id)) or 'none'}")
        raise DataError(f"experiment '{experiment}' has no job runs (runs tagged {N.KIND}={N.Kind.JOB})")
    return runs


def job_run(run, episodes: Episodes | None = None) -> JobRun:
    """A JobRun of an MLflow run, with each metric's latest value."""
    return JobRun(run.info.run_id, run.info.run_name or run.info.run_id, run.info.status,
                  run.info.start_time or 0, dict(run.data.params), dict(run.data.tags),
                  dict(run.data.metrics), episodes, run.info.end_time)


def read_episodes(client, run) -> Episodes | None:
    """The run's eval.csv artifact, or None where it has none (a toy task, a run that ended
    before its artifacts, an artifact store out of reach)."""
    import tempfile

    from mlflow.exceptions import MlflowException

    from aegis.episodes import EVAL_CSV, parse_eval_csv

    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run.info.run_id, EVAL_CSV, tmp)
        except (MlflowException, OSError):
            return None
        text = Path(path).read_text()
    return parse_eval_csv(text, f"{EVAL_CSV} of run {run.info.run_name or run.info.run_id}")


def read_job_runs(experiment: str, sweep: str = "", uri: str | None = None,
                  episodes: bool = False) -> list[JobRun]:
    """The job runs (tag aegis.kind=job) of an experiment, optionally of one sweep; with
    `episodes`, each FINISHED run's final evaluation episodes too (for the intervals)."""
    client, uri = read_store(uri)
    runs = search_job_runs(client, uri, experiment, sweep)
    return [job_run(r, read_episodes(client, r) if episodes and r.info.status == FINISHED else None)
            for r in runs]
