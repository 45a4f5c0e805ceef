"""Checks shared by the TOML files users write (sweeps and studies): unknown keys, types and
ranges, and configs built from them; every failure goes through the caller's `fail(message)`,
which raises the file's own one-line error."""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from aegis.config import PRESETS, AegisConfig, make_config
from aegis.errors import ConfigError

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
"""Names of sweeps and studies: they become MLflow experiments and directory names."""


def read_toml(path: str | Path, what: str, error: type[ConfigError]) -> dict[str, Any]:
    """The table in TOML file `path`; `error` (one line naming the file) if it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} '{path}' does not exist" if not path.exists()
                    else f"{what} '{path}' is not a file")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: invalid TOML: {err}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a UTF-8 text file") from None


def header(data: dict[str, Any], top_keys: Iterable[str], fail) -> tuple[str, str, str]:
    """(name, experiment, description) of a sweep or study file, after rejecting unknown
    top-level keys; the experiment defaults to the name."""
    unknown_keys(data, top_keys, "", fail)
    name = data.get("name")
    if name is None:
        fail("missing key 'name'")
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        fail(f"'name' must be a string of letters, digits, '.', '_' or '-', got {name!r}")
    return name, string_value(data, "experiment", name, fail), string_value(data, "description", "", fail)


def base_table(data: dict[str, Any], fail) -> tuple[str, dict[str, Any], AegisConfig]:
    """(preset, the other [base] values, their checked config) of a sweep or study file."""
    base = dict(subtable(data, "base", fail, required=True))
    preset = base.pop("preset", "paper")
    if not isinstance(preset, str) or preset not in PRESETS:
        fail(f"'base.preset' must be one of {', '.join(PRESETS)}, got {preset!r}")
    return preset, base, checked_config(preset, base, fail, "[base]")


def canonical_task(name: str) -> str:
    from aegis.envs.tasks import TASKS

    by_short = {t.short: t.name for t in TASKS.values()}
    return by_short.get(name, name)


def unknown_keys(table: dict[str, Any], allowed: Iterable[str], prefix: str, fail) -> None:
    allowed = tuple(allowed)
    for key in table:
        if key not in allowed:
            fail(f"unknown key '{prefix}{key}'; valid keys: {', '.join(allowed)}")


def string_value(data: dict[str, Any], key: str, default: str, fail) -> str:
    value = data.get(key, default)
    if not isinstance(value, str):
        fail(f"'{key}' must be a string, got {value!r}")
    return value


def subtable(data: dict[str, Any], key: str, fail, required: bool = False) -> dict[str, Any]:
    if key not in data:
        if required:
            fail(f"missing table [{key}]")
        return {}
    value = data[key]
    if not isinstance(value, dict):
        fail(f"'{key}' must be a table ([{key}]), got {value!r}")
    return value


def checked_config(preset: str, values: dict[str, Any], fail, where: str) -> AegisConfig:
    values = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}
    if isinstance(values.get("task"), str):
        # One name per task, so the digest (and skipping finished jobs) does not depend on it.
        values["task"] = canonical_task(values["task"])
    try:
        return make_config(preset, **values)
    except ConfigError as err:
        fail(f"{where}: {err}")
        raise  # unreachable: fail raises


def checked(table: dict[str, Any], spec: dict[str, tuple[type, Any]], prefix: str, fail) -> dict:
    unknown_keys(table, spec, f"{prefix}.", fail)
    out = {}
    for key, value in table.items():
        kind, minimum = spec[key]
        name = f"{prefix}.{key}"
        if kind is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            kind_name = "a number"
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
            kind_name = "an integer"
        elif kind is str:
            ok, kind_name = isinstance(value, str), "a string"
        else:
            ok, kind_name = isinstance(value, list), "a list"
        if not ok:
            fail(f"'{name}' must be {kind_name}, got {value!r}")
        if minimum is not None and value < minimum:
            fail(f"'{name}' must be >= {minimum}, got {value!r}")
        out[key] = value
    return out
