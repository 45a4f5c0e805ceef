"""Test-only fault injection: make chosen jobs raise, crash, hang or stall.

The worker reads the environment variable AEGIS_TEST_FAULT, a comma-separated list of
`<match>:<mode>`; a job whose key contains <match> ('*': every job) gets the fault after its first
training step. Modes: raise, raise-once (only the first attempt, for retries), segfault,
kill (SIGKILL, as the OOM killer does), exit (os._exit(3)), hang, sleep=<seconds> (once).
Nothing in a config or a sweep file can turn this on.
"""

from __future__ import annotations

import ctypes
import os
import signal
import time
from pathlib import Path

from aegis.learner.hooks import Hook

ENV = "AEGIS_TEST_FAULT"


class InjectedFault(RuntimeError):
    pass


class FaultHook(Hook):
    def __init__(self, mode: str, job_dir: Path):
        self.mode, self.job_dir = mode, job_dir

    def after_step(self, trainer, step: int) -> None:
        if step == 1:
            inject(self.mode, self.job_dir)


def fault_hooks(key: str, job_dir: Path, spec: str | None = None) -> list[Hook]:
    spec = os.environ.get(ENV, "") if spec is None else spec
    hooks = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        match, _, mode = item.partition(":")
        if match == "*" or match in key:
            hooks.append(FaultHook(mode, job_dir))
    return hooks


def inject(mode: str, job_dir: Path) -> None:
    if mode == "raise":
        raise InjectedFault("injected fault")
    if mode == "raise-once":
        marker = job_dir / ".fault-raised"
        if not marker.exists():
            marker.touch()
            raise InjectedFault("injected fault (first attempt only)")
        return
    if mode == "segfault":
        ctypes.string_at(0)
    if mode == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if mode == "exit":
        os._exit(3)
    if mode == "hang":
        while True:
            time.sleep(60)
    if mode.startswith("sleep="):
        time.sleep(float(mode.partition("=")[2]))
        return
    raise ValueError(f"{ENV}: unknown fault mode '{mode}'")
