"""The Slurm backend: each job one submitit job, from the same sweep file's [slurm] table.

The job function is the work item's `run_redirected` (`aegis.launch.worker`'s for sweep jobs), so a Slurm job writes the same job.log,
events file and result.json as a local one (the job directories must be on a file system the
nodes share). submitit's own files go to `folder`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aegis.launch.backend import Failure, JobState, JobStatus, WorkItem
from aegis.launch.local import last_error_line, log_tail
from aegis.launch.sweepfile import SlurmOptions


SLURM_ENDED_IT = ("CANCELLED", "TIMEOUT", "PREEMPTED", "NODE_FAIL", "OUT_OF_MEMORY", "DEADLINE")
"""Slurm job states in which Slurm, not the job, ended it (sacct's STATE, e.g. 'CANCELLED by 0')."""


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


class SlurmBackend:
    def __init__(self, folder: str | Path, options: SlurmOptions, threads: int = 1,
                 cluster: str | None = None):
        """`cluster=None` lets submitit detect Slurm; 'local' runs jobs as local processes
        through submitit (for tests), 'slurm' insists on Slurm."""
        import submitit

        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
        self.executor.update_parameters(**slurm_parameters(options, threads))

    def submit(self, item: WorkItem) -> SlurmHandle:
        import importlib

        run_redirected = importlib.import_module(item.module).run_redirected
        self.executor.update_parameters(name=item.key)
        return SlurmHandle(item, self.executor.submit(run_redirected, str(item.spec_path)))

    def poll(self, handle: SlurmHandle) -> JobStatus:
        job = handle.job
        detail = {"slurm_job_id": str(job.job_id)}
        if handle.cancelled:  # Backend.cancel's promise, whatever Slurm has got to yet
            return JobStatus(JobState.CANCELLED, detail=detail)
        if not job.done():
            state = JobState.PENDING if job.state in ("PENDING", "REQUEUED") else JobState.RUNNING
            return JobStatus(state, detail=detail)
        error = job.exception()
        if error is None:
            result = job.result()
            token = result.get("token") if isinstance(result, dict) else None
            if token != handle.item.token:
                return JobStatus(JobState.FAILED, detail=detail, failure=Failure(
                    f"Slurm job {job.job_id} returned the result of another attempt "
                    f"(token {token!r}, expected {handle.item.token!r})", handle.item.log_path))
            return JobStatus(JobState.SUCCEEDED, result=result, detail=detail)
        state = str(getattr(job, "state", "") or "")
        if state.split(" ")[0] in SLURM_ENDED_IT:
            # scancel, the time limit or the node ended it: Slurm's word says why, where the
            # worker's last line (e.g. submitit's "Bypassing signal SIGTERM") would not
            return JobStatus(JobState.FAILED, detail=detail | {"slurm_state": state}, failure=Failure(
                f"Slurm job {job.job_id} ended by Slurm: {state}", handle.item.log_path))
        tail = log_tail(handle.item.log_path)
        last = last_error_line(tail) or last_error_line(str(error)) or type(error).__name__
        return JobStatus(JobState.FAILED, failure=Failure(f"Slurm job {job.job_id} failed: {last}",
                                                          handle.item.log_path), detail=detail)

    def cancel(self, handle: SlurmHandle) -> None:
        handle.cancelled = True
        handle.job.cancel(check=False)
