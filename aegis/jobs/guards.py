"""What a parent holds while its jobs run: one parent per output directory, and SIGINT/SIGTERM
turned into a flag its loop reads (so it can stop the workers and record why)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from aegis.errors import ConfigError

LOCK_NAME = ".launcher.lock"


@contextlib.contextmanager
def stop_signals(on_signal) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM call `on_signal(signum)` instead of stopping the process
    (the caller's loop notices and shuts its workers down); the old handlers come back after.
    Signals reach only the main thread, so elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, lambda signum, frame: on_signal(signum))
           for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def exclusive_dir(out: Path, what: str = "a sweep") -> Iterator[None]:
    """One parent per output directory (the lock goes with the process, even on kill -9)."""
    f = open(out / LOCK_NAME, "a+")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"another launcher is running {what} into '{out}'") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield
    finally:
        f.close()
