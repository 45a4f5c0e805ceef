"""What every worker process does, whatever job it runs: thread limits before torch loads, its
output into the job's log, death with its parent, one worker per job directory, and the result
file it leaves as its value (`result.json`, carrying the attempt's token).

A worker module (`aegis.sweep.worker` for sweep jobs, `aegis.study.trial_worker` for trials)
runs as `python -m <module> JOB_DIR/job.json` (local backend) or through its `run_redirected`
(Slurm); both entry points are a `WorkerEntry`'s. This module imports nothing heavy, so a worker
can limit threads before torch is imported.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from dataclasses import asdict, dataclass
from typing import Any, Callable

from aegis.logs import log_to_stderr

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
PARENT_ENV = "AEGIS_PARENT_PID"
"""Set by the local backend: the worker dies when this process does."""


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
    """What every local worker does first: tracebacks on a segfault, and death with its parent."""
    import faulthandler

    faulthandler.enable()  # a segfault leaves a Python traceback in job.log
    parent = os.environ.get(PARENT_ENV)
    if parent:
        from aegis.jobs.liveness import die_with_parent

        die_with_parent(int(parent))


def lock_job_dir(job_dir: Path):
    """One worker per job directory: a second one (say a Slurm job still running after its
    parent died, and its rerun) fails at once instead of sharing the checkpoint. The lock is
    held while the returned file is open (or the process lives)."""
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


COMPILE_CACHE = ".inductor"
"""Each job's own torch.compile cache, inside its job directory."""


def isolate_compile_cache(job_dir: Path) -> Path:
    """Point inductor's code cache at the job's own directory. Workers that share the default
    /tmp/torchinductor_$USER race on it: one loads a kernel's .so while another is still writing
    it ("ImportError: ... .so: file too short", pytorch/torchdynamo#1347; it failed a HopperVel
    job here when two resumed at once). A resumed job keeps its cache; a new one compiles
    afresh (~40 s, COMPILE_SECONDS)."""
    cache = Path(job_dir).resolve() / COMPILE_CACHE
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(cache)
    return cache


def write_result(path: Path, result: dict[str, Any]) -> None:
    """The job's value, atomically (NaN kept: CRR with no feasible episode)."""
    from aegis.atomic import atomic_write

    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(result, indent=2, allow_nan=True)))


def read_result(path: Path, token: str) -> dict[str, Any] | None:
    """The result in `path` if it belongs to the attempt `token`, else None."""
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return result if isinstance(result, dict) and result.get("token") == token else None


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


class SpecFile:
    """A worker's spec (a dataclass) as its job.json: the parent writes it, the worker reads it."""

    def write(self, path: Path) -> None:
        from aegis.atomic import atomic_write

        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(asdict(self), indent=2)))

    @classmethod
    def read(cls, path: Path):
        return cls(**json.loads(Path(path).read_text()))


@dataclass(frozen=True)
class WorkerEntry:
    """A worker module's two entry points around `run(spec_path, started) -> result`: `main`
    (`python -m <module> JOB_DIR/job.json`) and `run_redirected` (submitit). `read(spec_path)`
    gives the spec (its key, attempt, token and threads go into the log's first line)."""

    name: str
    """'aegis worker', 'aegis trial worker': how the log's lines begin."""
    module: str
    read: Callable[[Path], Any]
    run: Callable[[Path, float], dict[str, Any]]

    def announce(self, spec_path: Path, where: str = "") -> None:
        from aegis.jobs.events import announce

        spec = self.read(spec_path)
        announce(spec_path.parent / "events.jsonl")
        cache = isolate_compile_cache(spec_path.parent)
        print(f"{self.name} pid {os.getpid()}{' ' + where if where else ''}: job {spec.key}, "
              f"attempt {spec.attempt}, run {spec.token}, threads {spec.threads or 'default'}, "
              f"compile cache {cache}", flush=True)

    def run_redirected(self, spec_path: str) -> dict[str, Any]:
        """Entry point for submitit (Slurm): output goes to the job's job.log like a local worker's."""
        started = time.perf_counter()
        redirect_output(Path(spec_path).parent / "job.log")
        log_to_stderr()
        self.announce(Path(spec_path), "(submitit)")
        return self.run(Path(spec_path), started)

    def main(self, argv: list[str] | None = None) -> int:
        started = time.perf_counter()
        argv = sys.argv[1:] if argv is None else argv
        if len(argv) != 1:
            print(f"usage: python -m {self.module} JOB_DIR/job.json", file=sys.stderr)
            return 2
        start_worker_process()
        log_to_stderr()
        self.announce(Path(argv[0]))
        result = self.run(Path(argv[0]), started)
        print(f"{self.name}: done in {result['worker_seconds']:.1f} s", flush=True)
        return 0
