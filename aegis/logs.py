"""Where the package's own log lines go: stderr, one plain line each, for the CLI and workers
(a worker's stderr is its job.log). Other libraries' loggers are left as they are."""

from __future__ import annotations

import logging
import sys


def log_to_stderr(level: int = logging.INFO) -> None:
    logger = logging.getLogger("aegis")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("aegis: %(message)s"))
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
