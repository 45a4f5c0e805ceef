"""The process one job runs in: `python -m aegis.launch.worker JOB_DIR/job.json`.

It limits threads before torch is imported, dies with its launcher, runs `run_job` with an
`EventWriter` as its tracker (the launcher relays the events to MLflow) and finally writes
`result.json` atomically: the job's final metrics as a value, never scraped from a log.
This module imports nothing heavy at import time, so a Slurm worker can set threads first too.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from aegis.logs import log_to_stderr

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
PARENT_ENV = "AEGIS_PARENT_PID"
"""Set by the local backend: the worker dies when this process does."""


@dataclass(frozen=True)
class JobSpec:
    """What the launcher tells a worker (the job's `job.json`)."""

    key: str
    config: dict[str, Any]
    token: str
    """The MLflow run id of this attempt; copied into result.json."""
    attempt: int = 1
    threads: int = 1
    device: str = "auto"

    def write(self, path: Path) -> None:
        from aegis.atomic import atomic_write

        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(asdict(self), indent=2)))

    @classmethod
    def read(cls, path: Path) -> JobSpec:
        return cls(**json.loads(Path(path).read_text()))


def thread_env(threads: int) -> dict[str, str]:
    """Environment limiting OpenMP/MKL/OpenBLAS pools; empty for 0 (no limit)."""
    return {name: str(threads) for name in THREAD_VARS} if threads > 0 else {}


def limit_threads(threads: int):
    """Limit OpenMP/MKL/OpenBLAS and torch to `threads` (0: no limit); returns torch, which is
    imported only here, after the limits: OpenMP reads them once, at load."""
    os.environ.update(thread_env(threads))
    import torch

    if threads > 0:
        torch.set_num_threads(threads)
    return torch


def redirect_output(log_path: Path) -> None:
    """Send this process's stdout and stderr (file descriptors 1 and 2) to the end of `log_path`."""
    log = open(log_path, "ab", buffering=0)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)


def start_worker_process() -> None:
    """What every local worker does first: tracebacks on a segfault, and death with its launcher."""
    import faulthandler

    faulthandler.enable()  # a segfault leaves a Python traceback in job.log
    parent = os.environ.get(PARENT_ENV)
    if parent:
        from aegis.launch.liveness import die_with_parent

        die_with_parent(int(parent))


def run_spec(spec_path: Path, started: float | None = None) -> dict[str, Any]:
    """Run the job of `spec_path` and write its result.json; returns the result."""
    started = time.perf_counter() if started is None else started
    spec_path = Path(spec_path)
    job_dir = spec_path.parent
    spec = JobSpec.read(spec_path)
    lock = _lock_job_dir(job_dir)  # held until the result is written (or the process ends)
    torch = limit_threads(spec.threads)
    from aegis.atomic import atomic_write
    from aegis.config import config_from_dict
    from aegis.launch.events import EventWriter
    from aegis.launch.faults import fault_hooks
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
    atomic_write(job_dir / "result.json",
                 lambda tmp: tmp.write_text(json.dumps(result, indent=2, allow_nan=True)))
    lock.close()
    return result


def _lock_job_dir(job_dir: Path):
    """One worker per job directory: a second one (say a Slurm job still running after its
    launcher died, and its rerun) fails at once instead of sharing the checkpoint."""
    import fcntl

    f = open(job_dir / ".worker.lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "?"
        f.close()
        raise RuntimeError(f"job directory {job_dir} is in use by another worker (pid {holder})") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def read_result(path: Path, token: str) -> dict[str, Any] | None:
    """The result in `path` if it belongs to the attempt `token`, else None."""
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return result if isinstance(result, dict) and result.get("token") == token else None


def run_redirected(spec_path: str) -> dict[str, Any]:
    """Entry point for submitit (Slurm): output goes to the job's job.log like a local worker's."""
    started = time.perf_counter()
    redirect_output(Path(spec_path).parent / "job.log")
    log_to_stderr()
    _announce(JobSpec.read(Path(spec_path)), "(submitit)")
    return run_spec(Path(spec_path), started)


def _announce(spec: JobSpec, where: str = "") -> None:
    print(f"aegis worker pid {os.getpid()}{' ' + where if where else ''}: job {spec.key}, "
          f"attempt {spec.attempt}, run {spec.token}, threads {spec.threads or 'default'}",
          flush=True)


def main(argv: list[str] | None = None) -> int:
    started = time.perf_counter()
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m aegis.launch.worker JOB_DIR/job.json", file=sys.stderr)
        return 2
    start_worker_process()
    log_to_stderr()
    spec = JobSpec.read(Path(argv[0]))
    _announce(spec)
    result = run_spec(Path(argv[0]), started)
    print(f"aegis worker: done in {result['worker_seconds']:.1f} s", flush=True)
    return 0


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: with torch loaded it takes ~1.5 s here, and
    everything the job produced is already written (result.json atomically, logs flushed)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run_as_main(main) -> None:
    """`main()`'s exit status (a traceback in the log for an exception), then `exit_now`."""
    try:
        status = main()
    except SystemExit as stop:
        status = stop.code if isinstance(stop.code, int) else 1
    except BaseException:
        import traceback

        traceback.print_exc()
        status = 1
    exit_now(status)


if __name__ == "__main__":
    run_as_main(main)
