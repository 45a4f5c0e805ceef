"""The report's only MLflow part: read the job runs of some experiments (with each FINISHED
run's eval.csv) and their times, and log the report's files on the sweeps' parent runs."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from aegis.report.sources import JobRow, threads_of
from aegis.tables.build import FINISHED, WALL_SECONDS, JobRun
from aegis.tables.read import job_run, read_episodes, search_job_runs
from aegis.tracking.runs import logged_digest
from aegis.tracking.store import read_store
from aegis.tracking import names as N

ARTIFACT_DIR = "report"


def read_runs(experiments: Sequence[str], uri: str | None = None,
              ) -> tuple[list[JobRun], dict[str, JobRow], str]:
    """(job runs with episodes, run id -> its times, the store's uri). A missing store, an
    unknown experiment or one without job runs is a one-line DataError (aegis.tables.read)."""
    client, uri = read_store(uri)
    runs, times = [], {}
    for name in dict.fromkeys(experiments):
        for r in search_job_runs(client, uri, name):
            episodes = read_episodes(client, r) if r.info.status == FINISHED else None
            job = job_run(r, episodes)
            runs.append(job)
            times[job.run_id] = JobRow(job.name, name, job.tags.get(N.SWEEP, ""), job.task,
                                       job.status, r.info.start_time or 0, r.info.end_time,
                                       job.tags.get(N.HOST, ""),
                                       threads_of(job.tags.get(N.THREADS, "")),
                                       job.metrics.get(WALL_SECONDS), logged_digest(r))
    return runs, times, uri


def log_on_parents(runs: Sequence[JobRun], experiments: Sequence[str], markdown: Path,
                   assets: Sequence[Path], uri: str | None = None) -> list[str]:
    """Log the markdown and `assets` (under report/<assets folder>/) on the latest parent run of
    every sweep the runs come from; the parents' ids (none when the runs have no parent)."""
    from aegis.curves import pick_parent
    from aegis.tracking.runs import search as search_all_runs
    from aegis.tracking.store import require_experiment
    from aegis.tracking.tracker import with_lock_retries

    client, uri = read_store(uri)
    ids = [e.experiment_id for e in (require_experiment(client, n, uri) for n in experiments)]
    parents = search_all_runs(client, ids, N.tag_is(N.KIND, N.Kind.SWEEP))
    chosen = []
    for sweep in sorted({r.tags.get(N.SWEEP, "") for r in runs}):
        parent = pick_parent([r for r in runs if r.tags.get(N.SWEEP, "") == sweep], parents)
        if parent is not None and parent not in chosen:
            chosen.append(parent)
    for parent in chosen:
        with_lock_retries(lambda p=parent: client.log_artifact(p, str(markdown), ARTIFACT_DIR))
        for path in assets:
            folder = f"{ARTIFACT_DIR}/{path.parent.name}"
            with_lock_retries(lambda p=parent, a=path, f=folder: client.log_artifact(p, str(a), f))
    return chosen
