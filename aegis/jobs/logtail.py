"""A job's log as a failure reports it: its last lines, and the line that says what went wrong."""

from __future__ import annotations

from pathlib import Path

TAIL_LINES = 40


def log_tail(path: Path, offset: int = 0, lines: int = TAIL_LINES, max_chars: int = 6000) -> str:
    """The last `lines` lines of a log from byte `offset` on (at most `max_chars`)."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read()
    except OSError:
        return ""
    text = data.decode("utf-8", errors="replace")
    tail = "\n".join(text.rstrip("\n").splitlines()[-lines:])
    return tail[-max_chars:]


def last_error_line(tail: str) -> str:
    """The exception line of a traceback in `tail` (its last line), else the last line."""
    lines = [line.strip() for line in tail.splitlines() if line.strip()]
    if not lines:
        return ""
    for line in reversed(lines):
        if not line.startswith(("File ", "^", "~")) and ("Error" in line or "Exception" in line
                                                        or "error:" in line):
            return line[:300]
    return lines[-1][:300]


def failure_note(what: str, error: str, log_path: Path) -> str:
    """A run's note for an attempt that did not succeed: what became of it, why, the log's tail."""
    tail = log_tail(log_path, 0)
    return f"**{what}**: {error}\n\nlog tail ({log_path}):\n\n```\n{tail}\n```"
