"""Where a run came from: the git commit of the code and the host."""

from __future__ import annotations

import functools
import socket
import subprocess
from pathlib import Path

import aegis


@functools.cache
def git_commit() -> tuple[str, bool]:
    """(commit hash, dirty) of the checkout aegis is imported from; ('unknown', False) outside git."""
    root = Path(aegis.__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown", False
    return commit or "unknown", bool(status.strip())


def host() -> str:
    return socket.gethostname()
