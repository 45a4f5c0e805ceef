"""The runs of a sweep in MLflow: their tags (notes/mlflow_conventions.md), creation, ending and
the searches that resuming needs."""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from typing import Any

from aegis.tracking.provenance import git_commit, host
from aegis.tracking.tracker import with_lock_retries

KIND, SWEEP, SWEEP_FILE, JOB_KEY = "aegis.kind", "aegis.sweep", "aegis.sweep_file", "aegis.job_key"
DIGEST, GIT_COMMIT, GIT_DIRTY, HOST = ("aegis.config_digest", "aegis.git_commit", "aegis.git_dirty",
                                       "aegis.host")
TASK, METHOD, ATTEMPT, ERROR = "aegis.task", "aegis.method", "aegis.attempt", "aegis.error"
LAUNCHER_HOST, LAUNCHER_PID, LAUNCHER_STARTED = ("aegis.launcher_host", "aegis.launcher_pid",
                                                 "aegis.launcher_started")
COMMAND, OVERRIDES = "aegis.command", "aegis.overrides"
"""On a sweep's or study's parent run: the command line that started it, and its overrides."""
PARENT = "mlflow.parentRunId"
NOTE = "mlflow.note.content"
MAX_TAG_CHARS = 7000  # MLflow 3 allows 8000 characters per tag value

FINISHED, FAILED, KILLED, RUNNING = "FINISHED", "FAILED", "KILLED", "RUNNING"


def provenance_tags() -> dict[str, str]:
    commit, dirty = git_commit()
    return {GIT_COMMIT: commit, GIT_DIRTY: str(dirty).lower(), HOST: host()}


def command_tags(command: str, overrides: tuple[str, ...] = ()) -> dict[str, str]:
    """The parent run's record of how it was started (empty parts left out)."""
    tags = {COMMAND: command[:MAX_TAG_CHARS]} if command else {}
    if overrides:
        tags[OVERRIDES] = " ".join(overrides)[:MAX_TAG_CHARS]
    return tags


def create_sweep_run(client, experiment_id: str, name: str, sweep_file: str,
                     tags: Mapping[str, str] = ()) -> str:
    """The parent run of one launch of sweep `name`."""
    all_tags = {KIND: "sweep", SWEEP: name, SWEEP_FILE: sweep_file, **provenance_tags(), **dict(tags)}
    run = with_lock_retries(lambda: client.create_run(experiment_id, tags=all_tags, run_name=name))
    return run.info.run_id


def create_job_run(client, experiment_id: str, parent_id: str, sweep: str, key: str,
                   config: Any, task: str, attempt: int = 1, tags: Mapping[str, str] = ()) -> str:
    """A job's child run, named `key`; `task` is the task's short name (TaskSpec.short).
    The caller logs the params (the full resolved config) through its tracker."""
    all_tags = {PARENT: parent_id, KIND: "job", SWEEP: sweep, JOB_KEY: key, DIGEST: config.digest(),
                TASK: task, METHOD: config.method, ATTEMPT: str(attempt),
                **provenance_tags(), **dict(tags)}
    run = with_lock_retries(lambda: client.create_run(experiment_id, tags=all_tags, run_name=key))
    return run.info.run_id


def end_run(client, run_id: str, status: str, error: str = "", note: str = "") -> None:
    """Set a terminal status; a failure also records its one-line error and the log's tail."""
    from mlflow.entities import RunTag

    tags = []
    if error:
        tags.append(RunTag(ERROR, error[:MAX_TAG_CHARS]))
    if note:
        tags.append(RunTag(NOTE, note[-MAX_TAG_CHARS:]))
    if tags:
        with_lock_retries(lambda: client.log_batch(run_id, tags=tags))
    with_lock_retries(lambda: client.set_terminated(run_id, status, int(time.time() * 1000)))


def search(client, experiment_id: str, filter_string: str) -> Iterator[Any]:
    """Every run matching `filter_string`, page by page."""
    token = None
    while True:
        page = client.search_runs([experiment_id], filter_string, max_results=1000, page_token=token)
        yield from page
        token = page.token
        if not token:
            return


def finished_jobs(client, experiment_id: str) -> dict[str, str]:
    """config digest -> run id of every FINISHED job run in the experiment."""
    runs = search(client, experiment_id, f"attributes.status = '{FINISHED}' and tags.\"{KIND}\" = 'job'")
    return {run.data.tags[DIGEST]: run.info.run_id for run in runs if DIGEST in run.data.tags}


def running_runs(client, experiment_id: str, sweep: str) -> list[Any]:
    """The sweep's runs (parent and jobs) that are RUNNING."""
    return list(search(client, experiment_id,
                       f"attributes.status = '{RUNNING}' and tags.\"{SWEEP}\" = '{_quote(sweep)}'"))


def _quote(value: str) -> str:
    return value.replace("'", "\\'")
