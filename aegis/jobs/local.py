"""The local backend: each job a `python -m <worker module>` process on this machine.

A worker gets its own session (so a Ctrl-C at the terminal reaches only the launcher, which then
stops the workers itself), its output in the job's job.log, thread limits in its environment and,
with GPUs, one CUDA device: the least busy of `gpus`, round-robin among equals.

The workers die with the launcher through PR_SET_PDEATHSIG, which fires when the *thread* that
started them ends: submit from the launcher's main thread.

Where the kernel shares the CPU between sessions first (Linux's autogroup), a nice value ranks a
process only within its session, so a worker's new session gets the launcher's niceness
(`share_niceness`): `nice aegis sweep` then yields to other work as it says.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import aegis
from aegis.jobs.backend import Failure, JobState, JobStatus, WorkItem
from aegis.jobs.logtail import TAIL_LINES, last_error_line, log_tail
from aegis.jobs.worker import PARENT_ENV, read_result, thread_env


@dataclass
class LocalHandle:
    item: WorkItem
    process: subprocess.Popen
    gpu: int | None
    log_offset: int
    """Where this attempt's output starts in job.log (earlier attempts and a header precede it)."""
    cancelled: bool = False
    status: JobStatus | None = field(default=None, repr=False)


class LocalBackend:
    def __init__(self, gpus: tuple[int, ...] = (), grace_seconds: float = 3.0,
                 python: str = sys.executable, nice: int | None = None):
        self.gpus, self.grace, self.python = tuple(gpus), grace_seconds, python
        self.nice = os.getpriority(os.PRIO_PROCESS, 0) if nice is None else nice
        """The workers' sessions' niceness: the launcher's own unless given."""
        self._running: list[LocalHandle] = []
        self._next_gpu = 0

    def submit(self, item: WorkItem) -> LocalHandle:
        gpu = self._pick_gpu()
        env = dict(os.environ)
        env.update(thread_env(item.threads))
        # CPU jobs see no GPU at all, so 'auto' devices resolve to the CPU.
        env["CUDA_VISIBLE_DEVICES"] = "" if gpu is None else str(gpu)
        env["PYTHONUNBUFFERED"] = "1"
        env[PARENT_ENV] = str(os.getpid())
        # The worker imports the same aegis as the launcher, whatever its cwd and sys.path.
        root = str(Path(aegis.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
        item.job_dir.mkdir(parents=True, exist_ok=True)
        with open(item.log_path, "ab") as log:
            log.write(f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} attempt of run {item.token}"
                      f"{'' if gpu is None else f' on GPU {gpu}'} ====\n".encode())
            log.flush()
            offset = log.tell()
            process = subprocess.Popen(
                [self.python, "-m", item.module, str(item.spec_path)],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                start_new_session=True)
        share_niceness(process.pid, self.nice)
        handle = LocalHandle(item, process, gpu, offset)
        self._running.append(handle)
        return handle

    def poll(self, handle: LocalHandle) -> JobStatus:
        if handle.status is not None:
            return handle.status
        code = handle.process.poll()
        if code is None:
            return JobStatus(JobState.RUNNING, detail=self._detail(handle))
        return self._finish(handle, code)

    def cancel(self, handle: LocalHandle) -> None:
        if handle.status is not None:
            return
        handle.cancelled = True
        _signal_group(handle.process, signal.SIGTERM)
        try:
            handle.process.wait(self.grace)
        except subprocess.TimeoutExpired:
            _signal_group(handle.process, signal.SIGKILL)
            handle.process.wait()
        # Anything the worker started in its session goes too.
        _signal_group(handle.process, signal.SIGKILL)
        self._finish(handle, handle.process.returncode)

    def _finish(self, handle: LocalHandle, code: int) -> JobStatus:
        self._running.remove(handle)
        detail = self._detail(handle)
        item = handle.item
        if handle.cancelled:
            status = JobStatus(JobState.CANCELLED, detail=detail)
        elif code == 0:
            result = read_result(item.result_path, item.token)
            status = (JobStatus(JobState.SUCCEEDED, result=result, detail=detail) if result
                      else self._failed(handle, 0, "exited without writing its result"))
        elif code < 0:
            name = signal.Signals(-code).name if -code in signal.valid_signals() else str(-code)
            status = self._failed(handle, code, f"killed by signal {name}")
        else:
            status = self._failed(handle, code, f"exited with code {code}")
        handle.status = status
        return status

    def _failed(self, handle: LocalHandle, code: int, what: str) -> JobStatus:
        last = last_error_line(log_tail(handle.item.log_path, handle.log_offset, TAIL_LINES))
        error = f"{what}: {last}" if last else what
        return JobStatus(JobState.FAILED, failure=Failure(error, handle.item.log_path, code),
                         detail=self._detail(handle))

    def _detail(self, handle: LocalHandle) -> dict:
        detail = {"pid": handle.process.pid}
        if handle.gpu is not None:
            detail["gpu"] = handle.gpu
        return detail

    def _pick_gpu(self) -> int | None:
        if not self.gpus:
            return None
        busy = Counter(h.gpu for h in self._running)
        order = self.gpus[self._next_gpu:] + self.gpus[:self._next_gpu]
        gpu = min(order, key=lambda g: busy[g])  # min keeps the first of equals: round-robin
        self._next_gpu = (self.gpus.index(gpu) + 1) % len(self.gpus)
        return gpu


def share_niceness(pid: int, nice: int) -> bool:
    """Set the autogroup niceness of process `pid`'s session to `nice` (module docstring); True
    where it was set. Only a positive value is written: 0 is every session's default, and a
    negative one needs privileges. Without autogroup (no /proc/PID/autogroup: another kernel, or
    the process already gone) there is nothing to set."""
    if nice <= 0:
        return False
    try:
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")
    except OSError:
        return False
    return True


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(process.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass

