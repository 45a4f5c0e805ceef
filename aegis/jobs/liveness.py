"""Is a process still the one we think it is, and making sure a worker dies with its parent.

A parent identifies itself by host, pid and the process's start time (ticks since boot plus the
boot id, on Linux), so a recycled pid is not mistaken for a live parent. `owner_state` is the one
rule by which a parent decides whether what another parent left RUNNING (a sweep's runs, a
study's trials) is stale.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import sys
import threading
import enum
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class ProcessIdentity:
    host: str
    pid: int
    started: str
    """Start time of the process as '<boot id>/<ticks since boot>' ('' where unknown)."""

    @classmethod
    def current(cls) -> ProcessIdentity:
        return cls(socket.gethostname(), os.getpid(), process_start(os.getpid()))

    @classmethod
    def of_pid(cls, pid: int) -> ProcessIdentity:
        """A process of this host."""
        return cls(socket.gethostname(), pid, process_start(pid))

    @classmethod
    def from_record(cls, record: Mapping | None) -> ProcessIdentity | None:
        """The identity stored as `as_record` wrote it, None when there is none."""
        if not record or "pid" not in record:
            return None
        return cls(str(record.get("host", "")), int(record["pid"]), str(record.get("started", "")))

    def as_record(self) -> dict[str, object]:
        return asdict(self)

    def is_alive(self) -> bool | None:
        """True or False on this host; None when the process lives on another host."""
        if self.host != socket.gethostname():
            return None
        if self.started:
            return process_start(self.pid) == self.started
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True


class Owner(enum.Enum):
    GONE = "gone"
    """Ended (or is the asking process itself, which is not running the thing now): stale."""
    ALIVE = "alive"
    """Running on this host: another parent at work, which the asker must not race."""
    ELSEWHERE = "elsewhere"
    """On another host, which this one cannot see: left to that host (or heartbeats)."""


def owner_state(owner: ProcessIdentity, me: ProcessIdentity) -> Owner:
    if owner == me:
        return Owner.GONE
    alive = owner.is_alive()
    return Owner.ELSEWHERE if alive is None else Owner.ALIVE if alive else Owner.GONE


def process_start(pid: int) -> str:
    """'<boot id>/<start ticks>' of a Linux process, '' if it does not exist, has ended (a zombie)
    or this is not Linux."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""
    # The command name (field 2) may hold spaces and parentheses; fields resume after the last ')'.
    fields = stat[stat.rindex(")") + 2:].split()
    if fields[0] in ("Z", "X"):
        # A zombie has ended; one whose parent died first may never be reaped (pid 1 here
        # does not reap), and it must not pass for a live worker.
        return ""
    return f"{boot}/{fields[19]}"  # field 22 of stat: starttime


def die_with_parent(parent_pid: int, interval: float = 1.0) -> None:
    """Make this process die when `parent_pid` does: PR_SET_PDEATHSIG where Linux has it, and a
    watcher thread everywhere (it also covers a parent that died before we got here)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            threading.Event().wait(interval)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
