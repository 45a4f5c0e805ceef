"""The Slurm backend: each job one submitit job, with a sweep or study file's [slurm] options.

The job function is the work item's `run_redirected` (its worker module's), so a Slurm job
writes the same job.log, events file and result.json as a local one (the job directories must
be on a file system the nodes share). submitit's own files go to `folder`.

What a real cluster adds (issue 13, measured on a one-node Slurm 22.05 with accounting):
- submitit learns a job's state from `sacct`, one call for all jobs, at intervals that grow to
  10 minutes; `poll` forces that call every `refresh_seconds` so that a job Slurm ended
  (scancel, a node failure) is not reported RUNNING for that long.
- A job Slurm ended leaves no result file, and submitit's `exception()` then waits 15 s for one:
  `poll` reads Slurm's state instead and never waits.
- A job near its time limit gets submitit's USR2 and ends itself with "timed-out and not
  checkpointable".
- A job on a failed node is requeued by Slurm (JobRequeue=1, the default) under the same id, but
  sacct first says NODE_FAIL, and submitit takes that as the end for good: `poll` asks
  slurmctld (squeue) whether the job is queued again, and reports it PENDING, then RUNNING,
  until the new attempt ends.
"""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aegis.jobs.backend import Failure, JobState, JobStatus, WorkItem
from aegis.jobs.logtail import last_error_line, log_tail


SLURM_ENDED_IT = ("CANCELLED", "TIMEOUT", "PREEMPTED", "NODE_FAIL", "OUT_OF_MEMORY", "DEADLINE",
                  "BOOT_FAIL")
"""Slurm job states in which Slurm, not the job, ended it (sacct's STATE, e.g. 'CANCELLED by 0')."""

MAY_BE_REQUEUED = ("NODE_FAIL", "PREEMPTED")
"""States after which Slurm may have queued the job again (sacct shows them first)."""

FINAL_STATES = SLURM_ENDED_IT + ("COMPLETED", "FAILED")

QUEUED_STATES = ("PENDING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED")
"""States of a queued job: seen after RUNNING, Slurm has queued it again."""

RUNNING_STATES = ("RUNNING", "COMPLETING", "CONFIGURING", "SIGNALING", "STAGE_OUT")
"""Slurm states of a started job; the others before the end (PENDING, REQUEUED, and UNKNOWN,
which is what submitit says until sacct knows the job) are PENDING."""

_SLURM_KEYS = {"partition": (str, None), "time": (int, 1), "gpus": (int, 0), "cpus": (int, 1)}


@dataclass(frozen=True)
class SlurmOptions:
    """A file's [slurm] table; the defaults fit a one-node cluster."""

    partition: str = ""
    time: int = 60
    """Minutes per job."""
    gpus: int = 0
    cpus: int = 1


def slurm_options(table: Any, fail) -> SlurmOptions:
    """The [slurm] table of a sweep or study file, checked (`fail(message)` raises)."""
    from aegis.tomlcheck import checked

    if not isinstance(table, dict):
        fail(f"'slurm' must be a table ([slurm]), got {table!r}")
    return SlurmOptions(**checked(table, _SLURM_KEYS, "slurm", fail))


REFRESH_SECONDS = 30.0
"""The longest `poll` lets submitit go without asking sacct (one call covers every job)."""

RESULT_GRACE_SECONDS = 15.0
"""How long a job that Slurm says ended on its own may take to show its result file (a shared
file system can lag); submitit waits as long, but blocking."""


def slurm_parameters(options: SlurmOptions, threads: int = 1) -> dict[str, Any]:
    """submitit's AutoExecutor parameters for one job per task."""
    params: dict[str, Any] = {"timeout_min": options.time, "nodes": 1, "tasks_per_node": 1,
                              "cpus_per_task": max(options.cpus, threads),
                              "gpus_per_node": options.gpus}
    if options.partition:
        params["slurm_partition"] = options.partition
    return params


@dataclass
class SlurmHandle:
    item: WorkItem
    job: Any
    """submitit.Job"""
    cancelled: bool = False
    ended_at: float | None = None
    """When Slurm was first seen to have ended the job while its result file was missing."""
    requeued: bool = False
    """Slurm queued the job again after ending an attempt (node failure, preemption)."""
    live: tuple[float, str] | None = None
    """(when, state) of the last squeue answer about a requeued job."""
    started: bool = False
    """Seen RUNNING once: PENDING after that is a requeue, even where no poll saw NODE_FAIL."""


class SlurmBackend:
    def __init__(self, folder: str | Path, options: SlurmOptions, threads: int = 1,
                 cluster: str | None = None, refresh_seconds: float = REFRESH_SECONDS):
        """`cluster=None` lets submitit detect Slurm; 'local' runs jobs as local processes
        through submitit (for tests), 'slurm' insists on Slurm."""
        import submitit

        self.options, self.refresh_seconds = options, refresh_seconds
        self._next_refresh = 0.0
        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
        self.executor.update_parameters(**slurm_parameters(options, threads))

    def submit(self, item: WorkItem) -> SlurmHandle:
        import importlib

        run_redirected = importlib.import_module(item.module).run_redirected
        self.executor.update_parameters(name=item.key)
        return SlurmHandle(item, self.executor.submit(run_redirected, str(item.spec_path)))

    def poll(self, handle: SlurmHandle) -> JobStatus:
        if handle.cancelled:  # Backend.cancel's promise, whatever Slurm has got to yet
            return JobStatus(JobState.CANCELLED, detail={"slurm_job_id": str(handle.job.job_id)})
        now = time.monotonic()
        if now >= self._next_refresh:
            self._next_refresh = now + self.refresh_seconds
            handle.job.done(force_check=True)
        return slurm_status(handle, self.options.time, now, self.refresh_seconds)

    def cancel(self, handle: SlurmHandle) -> None:
        handle.cancelled = True
        handle.job.cancel(check=False)


def slurm_status(handle: SlurmHandle, time_limit: int, now: float,
                 recheck_seconds: float = REFRESH_SECONDS) -> JobStatus:
    """The job's status from submitit's result file, else from Slurm's state; never blocks
    (beyond one squeue or sacct call, at most every `recheck_seconds`, for a requeued job)."""
    job, item = handle.job, handle.item
    detail = {"slurm_job_id": str(job.job_id)}
    state = str(job.state or "")
    if not job.done():
        if state.split(" ")[0] in RUNNING_STATES:
            handle.started = True
            return JobStatus(JobState.RUNNING, detail=detail)
        if (handle.started or handle.requeued) and state.split(" ")[0] in QUEUED_STATES:
            handle.requeued = True  # queued again between two polls, NODE_FAIL unseen
            return JobStatus(JobState.PENDING, detail=detail | {"slurm_state": state, "requeued": True})
        return JobStatus(JobState.PENDING, detail=detail)
    if job.paths.result_pickle.exists():
        error = job.exception()
        if error is None:
            result = job.result()
            token = result.get("token") if isinstance(result, dict) else None
            if token != item.token:
                return JobStatus(JobState.FAILED, detail=detail, failure=Failure(
                    f"Slurm job {job.job_id} returned the result of another attempt "
                    f"(token {token!r}, expected {item.token!r})", item.log_path))
            return JobStatus(JobState.SUCCEEDED, result=result, detail=detail)
    else:
        error = None
        if handle.requeued or state.split(" ")[0] in MAY_BE_REQUEUED:
            if handle.live is None or now - handle.live[0] >= recheck_seconds:
                handle.live = (now, squeue_state(str(job.job_id)))
            live = handle.live[1]
            if live and live.split(" ")[0] not in FINAL_STATES:
                handle.requeued, handle.ended_at = True, None
                started = live.split(" ")[0] in RUNNING_STATES
                return JobStatus(JobState.RUNNING if started else JobState.PENDING,
                                 detail=detail | {"slurm_state": live, "requeued": True})
            if handle.requeued:  # the new attempt ended: submitit's cached state is the old one
                state = sacct_state(str(job.job_id)) or live or state
    if state.split(" ")[0] in SLURM_ENDED_IT:
        # scancel, the time limit or the node ended it: Slurm's word says why, where the
        # worker's last line (e.g. submitit's "Bypassing signal SIGTERM") would not
        return JobStatus(JobState.FAILED, detail=detail | {"slurm_state": state}, failure=Failure(
            f"Slurm job {job.job_id} ended by Slurm: {state}", item.log_path))
    if error is None:  # ended on its own, but no result file (yet)
        handle.ended_at = handle.ended_at if handle.ended_at is not None else now
        if now - handle.ended_at < RESULT_GRACE_SECONDS:
            return JobStatus(JobState.RUNNING, detail=detail)
        last = last_error_line(log_tail(item.log_path))
        return JobStatus(JobState.FAILED, detail=detail | {"slurm_state": state}, failure=Failure(
            f"Slurm job {job.job_id} ended ({state or 'state unknown'}) without a result"
            + (f": {last}" if last else ""), item.log_path))
    text = str(error)
    if "not requeued because: timed-out" in text:
        # submitit's USR2 handler, shortly before Slurm's own limit
        return JobStatus(JobState.FAILED, detail=detail, failure=Failure(
            f"Slurm job {job.job_id} timed out (time limit {time_limit} min; submitit stopped it: "
            "not checkpointable)", item.log_path))
    last = last_error_line(log_tail(item.log_path)) or last_error_line(text) or type(error).__name__
    return JobStatus(JobState.FAILED, detail=detail, failure=Failure(
        f"Slurm job {job.job_id} failed: {last}", item.log_path))


def squeue_state(job_id: str) -> str:
    """slurmctld's own state of the job now ('' once it has forgotten the job, after MinJobAge)."""
    try:
        out = subprocess.run(["squeue", "-h", "-j", job_id, "-o", "%T"], capture_output=True,
                             text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def sacct_state(job_id: str) -> str:
    """The state of the job's latest attempt in Slurm's accounting ('' if sacct cannot say)."""
    try:
        out = subprocess.run(["sacct", "-n", "-X", "-P", "-o", "State", "-j", job_id],
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    lines = out.stdout.strip().splitlines() if out.returncode == 0 else []
    return lines[-1].strip() if lines else ""
