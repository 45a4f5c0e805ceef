"""The runs of a sweep in MLflow: creation, ending, and the searches that resuming and the tables
need. The names (tags, statuses, kinds, metric keys) live in `aegis.tracking.names`; they are
imported here too, so `runs.KIND` and the like keep working."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

from aegis.tracking.names import (ATTEMPT, COMMAND, DIGEST, ERROR, GIT_COMMIT,  # noqa: F401
                                  GIT_DIRTY, HOST, JOB_KEY, KIND, LAUNCHER_HOST, LAUNCHER_PID,
                                  LAUNCHER_STARTED, MAX_TAG_CHARS, METHOD, NOTE, OVERRIDES, PARENT,
                                  SWEEP, SWEEP_FILE, TASK, THREADS, Kind, RunStatus, status_is,
                                  tag_is)
from aegis.tracking.provenance import git_commit, host
from aegis.tracking.tracker import with_lock_retries

# The statuses by their old names: callers compare them with MLflow's strings, which they equal.
FINISHED, FAILED, KILLED, RUNNING = (RunStatus.FINISHED, RunStatus.FAILED, RunStatus.KILLED,
                                     RunStatus.RUNNING)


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
    all_tags = {KIND: Kind.SWEEP, SWEEP: name, SWEEP_FILE: sweep_file, **provenance_tags(), **dict(tags)}
    run = with_lock_retries(lambda: client.create_run(experiment_id, tags=all_tags, run_name=name))
    return run.info.run_id


def create_job_run(client, experiment_id: str, parent_id: str, sweep: str, key: str,
                   config: Any, task: str, attempt: int = 1, tags: Mapping[str, str] = ()) -> str:
    """A job's child run, named `key`; `task` is the task's short name (TaskSpec.short).
    The caller logs the params (the full resolved config) through its tracker."""
    all_tags = {PARENT: parent_id, KIND: Kind.JOB, SWEEP: sweep, JOB_KEY: key, DIGEST: config.digest(),
                TASK: task, METHOD: config.method, ATTEMPT: str(attempt),
                **provenance_tags(), **dict(tags)}
    run = with_lock_retries(lambda: client.create_run(experiment_id, tags=all_tags, run_name=key))
    return run.info.run_id


def set_tags(client, run_id: str, tags: Mapping[str, str]) -> None:
    from mlflow.entities import RunTag

    items = [RunTag(k, str(v)) for k, v in tags.items()]
    with_lock_retries(lambda: client.log_batch(run_id, tags=items))


def end_run(client, run_id: str, status: RunStatus, error: str = "", note: str = "") -> None:
    """Set a terminal status; a failure also records its one-line error and the log's tail."""
    from mlflow.entities import RunTag

    tags = []
    if error:
        tags.append(RunTag(ERROR, error[:MAX_TAG_CHARS]))
    if note:
        tags.append(RunTag(NOTE, note[-MAX_TAG_CHARS:]))
    if tags:
        with_lock_retries(lambda: client.log_batch(run_id, tags=tags))
    with_lock_retries(lambda: client.set_terminated(run_id, str(RunStatus(status)),
                                                    int(time.time() * 1000)))


def search(client, experiment_ids: str | Sequence[str], filter_string: str) -> list[Any]:
    """Every active run of the experiment(s) matching `filter_string`, page by page."""
    ids = [experiment_ids] if isinstance(experiment_ids, str) else list(experiment_ids)
    runs, token = [], None
    while True:
        page = client.search_runs(ids, filter_string, max_results=1000, page_token=token)
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def finished_job_runs(client, experiment_id: str) -> dict[str, Any]:
    """config digest -> every FINISHED job run in the experiment (with its inputs)."""
    runs = search(client, experiment_id, f"{status_is(RunStatus.FINISHED)} and {tag_is(KIND, Kind.JOB)}")
    return {run.data.tags[DIGEST]: run for run in runs if DIGEST in run.data.tags}


def finished_jobs(client, experiment_id: str) -> dict[str, str]:
    """config digest -> run id of every FINISHED job run in the experiment."""
    return run_ids(finished_job_runs(client, experiment_id))


def run_ids(runs: Mapping[str, Any]) -> dict[str, str]:
    """The same keys -> the runs' ids."""
    return {key: run.info.run_id for key, run in runs.items()}


def logged_digest(run) -> str:
    """The digest of the dataset input a job run logged (the data it learned from); "" if none."""
    inputs = run.inputs.dataset_inputs if run.inputs else []
    return inputs[0].dataset.digest if inputs else ""


def running_runs(client, experiment_id: str, sweep: str) -> list[Any]:
    """The sweep's runs (parent and jobs) that are RUNNING."""
    return search(client, experiment_id, f"{status_is(RunStatus.RUNNING)} and {tag_is(SWEEP, sweep)}")


def job_runs(client, experiment_id: str, sweep: str = "") -> list[Any]:
    """The job runs of an experiment (every status), optionally of one sweep."""
    where = tag_is(KIND, Kind.JOB) + (f" and {tag_is(SWEEP, sweep)}" if sweep else "")
    return search(client, experiment_id, where)


def sweep_names(client, experiment_id: str) -> list[str]:
    """The sweeps that have job runs in the experiment, sorted."""
    return sorted({r.data.tags.get(SWEEP, "?") for r in job_runs(client, experiment_id)})
