"""Where jobs run: the one seam between a parent and processes, clusters and so on.

A backend starts a job's worker (the work item's module: `aegis.sweep.worker` for a sweep job,
`aegis.study.trial_worker` for a trial) and reports on it. It knows nothing of MLflow: the parent
owns the runs, the backend only the processes. Failures come back as values (a `Failure` with the
error text and the log's path), never as exceptions.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol


class JobState(enum.Enum):
    PENDING = "pending"
    """Submitted, not started yet (queued on a cluster)."""
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    """Exited cleanly and wrote its result."""
    FAILED = "failed"
    """Raised, crashed, was killed by the OS, or exited without a result."""
    CANCELLED = "cancelled"
    """Stopped by `Backend.cancel`."""

    @property
    def done(self) -> bool:
        return self in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


@dataclass(frozen=True)
class WorkItem:
    """One attempt of one job: the worker reads `spec_path` and writes into `job_dir`."""

    key: str
    job_dir: Path
    token: str
    """The attempt's id (its MLflow run id); a result file carrying another token is stale."""
    threads: int = 1
    """Torch (and OpenMP/MKL) threads; 0 leaves the worker's default (all cores)."""
    module: str = "aegis.sweep.worker"
    """The worker's module: run as `python -m <module> <spec_path>`; its `run_redirected(spec_path)`
    is the Slurm entry point (sweep jobs and trials differ only here)."""

    @property
    def spec_path(self) -> Path:
        return self.job_dir / "job.json"

    @property
    def log_path(self) -> Path:
        return self.job_dir / "job.log"

    @property
    def result_path(self) -> Path:
        return self.job_dir / "result.json"

    @property
    def events_path(self) -> Path:
        return self.job_dir / "events.jsonl"


@dataclass(frozen=True)
class Failure:
    error: str
    """One line: what went wrong (the exception, the signal, the exit code)."""
    log_path: Path
    exit_code: int | None = None


@dataclass(frozen=True)
class JobStatus:
    state: JobState
    result: dict[str, Any] | None = None
    """The worker's result (its `metrics` and timings) when SUCCEEDED."""
    failure: Failure | None = None
    """Set when FAILED."""
    detail: dict[str, Any] = field(default_factory=dict)
    """Backend-specific facts worth recording (e.g. the GPU or the Slurm job id)."""


class Backend(Protocol):
    def submit(self, item: WorkItem) -> Any:
        """Start the job; returns a handle for `poll` and `cancel`."""

    def poll(self, handle: Any) -> JobStatus:
        """The job's state now; never blocks for long."""

    def cancel(self, handle: Any) -> None:
        """Stop the job (and anything it started); afterwards `poll` says CANCELLED."""
