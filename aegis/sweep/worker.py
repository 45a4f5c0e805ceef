"""The process one sweep job runs in: `python -m aegis.sweep.worker JOB_DIR/job.json`.

It limits threads before torch is imported, dies with its launcher (`aegis.jobs.worker`), runs
`run_job` with an `EventWriter` as its tracker (the launcher relays the events to MLflow) and
finally writes `result.json` atomically: the job's final metrics as a value, never scraped from
a log. This module imports nothing heavy at import time, so a Slurm worker can set threads first.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aegis.jobs.worker import (SpecFile, WorkerEntry, limit_threads, lock_job_dir, run_as_main,
                               write_result)


@dataclass(frozen=True)
class JobSpec(SpecFile):
    """What the launcher tells a worker (the job's `job.json`)."""

    key: str
    config: dict[str, Any]
    token: str
    """The MLflow run id of this attempt; copied into result.json."""
    attempt: int = 1
    threads: int = 1
    device: str = "auto"


def run_spec(spec_path: Path, started: float | None = None) -> dict[str, Any]:
    """Run the job of `spec_path` and write its result.json; returns the result."""
    started = time.perf_counter() if started is None else started
    spec_path = Path(spec_path)
    job_dir = spec_path.parent
    spec = JobSpec.read(spec_path)
    lock = lock_job_dir(job_dir)  # held until the result is written (or the process ends)
    torch = limit_threads(spec.threads)
    from aegis.config import config_from_dict
    from aegis.jobs.events import EventWriter
    from aegis.jobs.faults import fault_hooks
    from aegis.run import run_job

    cfg = config_from_dict(spec.config)
    with EventWriter(job_dir / "events.jsonl") as tracker:
        job_start, job_cpu = time.perf_counter(), time.process_time()
        job = run_job(cfg, job_dir, tracker=tracker, hooks=fault_hooks(spec.key, job_dir),
                      device=spec.device, progress=False, resume=True)
        job_seconds, job_cpu = time.perf_counter() - job_start, time.process_time() - job_cpu
    result = {"token": spec.token, "key": spec.key, "attempt": spec.attempt,
              "metrics": job.metrics, "steps": job.steps, "train_seconds": job.seconds,
              "job_seconds": job_seconds, "worker_seconds": time.perf_counter() - started,
              "job_cpu_seconds": job_cpu, "worker_cpu_seconds": time.process_time(),
              "torch_threads": torch.get_num_threads()}
    write_result(job_dir / "result.json", result)
    lock.close()
    return result


ENTRY = WorkerEntry("aegis worker", "aegis.sweep.worker", JobSpec.read, run_spec)
run_redirected = ENTRY.run_redirected
main = ENTRY.main


if __name__ == "__main__":
    run_as_main(main)
