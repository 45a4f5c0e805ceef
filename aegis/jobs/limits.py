"""How many jobs run at once and what each may take: the [run] table that sweep and study files
share, and the command-line flags that override it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar

from aegis.errors import ConfigError

L = TypeVar("L", bound="JobLimits")

FILE_KEYS = {"workers": (int, 1), "threads": (int, 0), "retries": (int, 0), "timeout": (float, 0)}
"""The limits' keys in a file's [run] table, with type and minimum (`aegis.tomlcheck.checked`)."""


@dataclass(frozen=True)
class JobLimits:
    workers: int = 1
    """Jobs (or trials) at a time."""
    threads: int = 1
    """torch threads per job; 0: torch's default (every core)."""
    retries: int = 0
    """Extra attempts of a job whose attempt FAILED."""
    timeout: float = 0.0
    """Seconds an attempt may run (0: no limit)."""

    def overridden(self: L, **given: Any) -> L:
        """These limits with the command line's where given (None: not given), checked
        (`check_limits`)."""
        check_limits(**given)
        return dataclasses.replace(self, **{k: v for k, v in given.items() if v is not None})

    def limits(self) -> dict[str, Any]:
        """The four limits alone, for an options class that holds them too."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(JobLimits)}


def file_limits(values: dict[str, Any]) -> dict[str, Any]:
    """A checked [run] table's values with the timeout as a float (TOML may give an int)."""
    return {**values, **({"timeout": float(values["timeout"])} if "timeout" in values else {})}


def check_limits(**given: float | None) -> None:
    """Limits given on the command line (None: not given): `workers` and `trials` at least 1,
    the others (`threads`, `retries`, `timeout`) at least 0; else a one-line ConfigError."""
    for name, value in given.items():
        low = 1 if name in ("workers", "trials") else 0
        if value is not None and value < low:
            raise ConfigError(f"--{name} must be >= {low}, got {value:g}")
