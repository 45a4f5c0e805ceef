"""Sweep files: a base config and the axes it is varied along, read from TOML.

    name = "table4-alpha"               # the MLflow experiment and runs/<name>/ (letters, digits, . _ -)
    description = "Table 4: alpha"      # optional
    experiment = "table4-alpha"         # optional; default: name

    [base]                              # a preset plus any AegisConfig field
    preset = "paper"
    penalty = 8

    [axes]                              # crossed as a product, in file order (the last varies fastest)
    task = ["OfflineHalfCheetahVelocityGymnasium-v1", "OfflineHopperVelocityGymnasium-v1"]
    alpha = [0.5, 0.9]

    [[zip]]                             # optional, repeatable: equal-length lists that vary together,
    method = ["aegis", "idql-saute"]    # one dimension of the product; a list may repeat a
    penalty = [8, 100]                  # value, no two rows may be the same

    [run]                               # optional; all have defaults
    workers = 2                         # jobs at a time
    threads = 1                         # torch threads per job (0: torch's default, all cores)
    gpus = []                           # CUDA device indices, shared round-robin; empty: CPU
    retries = 0                         # extra attempts for a failed job
    timeout = 0                         # seconds per job attempt (0: none)

    [slurm]                             # optional; used by `aegis sweep --backend slurm`
    partition = "gpu"
    time = 240                          # minutes per job
    gpus = 1                            # per job
    cpus = 4                            # per job

Every job's config goes through `make_config`, so a bad value is named with the key it came from.
`load_sweep(path, overrides)` applies command-line overrides (`aegis.sweep.overrides`) first:
`KEY=VALUE` sets a base field, `KEY=V1,V2` makes an axis, in place of the file's.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aegis.config import AegisConfig
from aegis.errors import ConfigError
from aegis.jobs.limits import FILE_KEYS, JobLimits, file_limits
from aegis.jobs.slurm import SlurmOptions, slurm_options
from aegis.overrides import Override, parse_overrides
from aegis.tomlcheck import (base_table, canonical_task, checked, checked_config, header, read_toml,
                             subtable)

# The fields every job name shows (conventions: HalfCheetahVel-a0.9-n8-s0).
NAMED_FIELDS = ("task", "alpha", "penalty", "seed", "method")


class SweepFileError(ConfigError):
    """A sweep file is missing, not TOML, or has a bad key or value; the message names both."""


@dataclass(frozen=True)
class RunOptions(JobLimits):
    gpus: tuple[int, ...] = ()
    """CUDA devices the jobs share out (each job one, round robin)."""


@dataclass(frozen=True)
class Job:
    key: str
    """Stable and unique within the sweep, readable (the MLflow run name and the job's directory)."""
    config: AegisConfig
    values: tuple[tuple[str, Any], ...]
    """The axis values that made this job, in axis order."""

    @property
    def digest(self) -> str:
        return self.config.digest()


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    experiment: str
    description: str
    preset: str
    base: tuple[tuple[str, Any], ...]
    dimensions: tuple[tuple[tuple[str, tuple[Any, ...]], ...], ...]
    """The product's dimensions: an [axes] entry is one (key, values) pair, a [[zip]] group several."""
    run: RunOptions
    slurm: SlurmOptions | None
    jobs: tuple[Job, ...]
    overrides: tuple[str, ...] = ()
    """The command-line overrides applied to the file, as typed."""


_TOP = ("name", "description", "experiment", "base", "axes", "zip", "run", "slurm")
_RUN = {**FILE_KEYS, "gpus": (list, None)}


def load_sweep(path: str | Path, overrides: Sequence[str] = ()) -> Sweep:
    """Read and check a sweep file with `overrides` (`KEY=VALUE`, `KEY=V1,V2`) applied; every
    error, in the file or an override, is a one-line SweepFileError."""
    path = Path(path)
    data = read_toml(path, "sweep file", SweepFileError)
    if overrides:
        data = apply_overrides(data, parse_overrides(overrides, _failing(path)), _failing(path))
    return parse_sweep(data, path, tuple(overrides))


def apply_overrides(data: dict[str, Any], overrides: Sequence[Override], fail) -> dict[str, Any]:
    """The sweep file's table with each override in place: one value replaces the key's base value
    or its axis (leaving its [[zip]] group); a list replaces its base value, its axis or its list
    in a zip group, else becomes a new axis (the last of [axes]). Each value is checked on the base
    config here, so an error names the override rather than the file."""
    data = dict(data)
    base = dict(subtable(data, "base", fail, required=True))
    axes = dict(subtable(data, "axes", fail))
    groups = [dict(g) if isinstance(g, dict) else g for g in data.get("zip", [])]
    for o in overrides:
        if o.key == "preset":
            base["preset"] = o.values[0]
    preset = base.get("preset", "paper")
    for o in overrides:
        if o.key == "preset":
            continue
        fixed = {k: v for k, v in base.items() if k not in ("preset", o.key)}
        for v in o.values:
            checked_config(preset, {**fixed, o.key: v}, fail, f"override '{o.text}'")
        zipped = [g for g in groups if isinstance(g, dict) and o.key in g]
        base.pop(o.key, None)
        if o.axis and zipped:
            zipped[0][o.key] = list(o.values)
            continue
        axes.pop(o.key, None)
        for g in zipped:
            del g[o.key]
        if o.axis:
            axes[o.key] = list(o.values)
        else:
            base[o.key] = o.values[0]
    data["base"], data["axes"] = base, axes
    if "zip" in data:
        data["zip"] = [g for g in groups if g != {}]
    return data


def _failing(path: Path):
    def fail(message: str):
        raise SweepFileError(f"{path}: {message}")
    return fail


def parse_sweep(data: dict[str, Any], path: Path, overrides: tuple[str, ...] = ()) -> Sweep:
    fail = _failing(path)

    name, experiment, description = header(data, _TOP, fail)
    preset, base, _ = base_table(data, fail)

    dimensions = []
    seen: dict[str, str] = {}
    for key, values in subtable(data, "axes", fail).items():
        where = f"axes.{key}"
        dimensions.append(((key, _axis(values, where, fail)),))
        _claim(key, where, seen, base, fail)
    groups = data.get("zip", [])
    if not isinstance(groups, list) or not all(isinstance(g, dict) for g in groups):
        fail("'zip' must be an array of tables ([[zip]])")
    for i, group in enumerate(groups, 1):
        if not group:
            fail(f"zip group {i} is empty")
        group_dims = []
        for key, values in group.items():
            where = f"zip[{i}].{key}"
            group_dims.append((key, _axis(values, where, fail, unique=False)))
            _claim(key, where, seen, base, fail)
        lengths = {len(v) for _, v in group_dims}
        if len(lengths) > 1:
            fail(f"zip group {i} has lists of unequal length: "
                 + ", ".join(f"{k} ({len(v)})" for k, v in group_dims))
        # a field may repeat a value (eval_budgets = [[], [], [1, 2], []]); a whole row may not
        rows = list(zip(*(v for _, v in group_dims)))
        for j, row in enumerate(rows):
            if row in rows[:j]:
                fail(f"zip group {i} lists the row "
                     + ", ".join(f"{k} = {group[k][j]!r}" for k, _ in group_dims) + " twice")
        dimensions.append(tuple(group_dims))
    for dim in dimensions:
        for key, values in dim:
            where = seen[key]
            for j, value in enumerate(values):
                checked_config(preset, {**base, key: value}, fail, f"{where}[{j}]")

    run = _run_options(subtable(data, "run", fail), fail)
    slurm = slurm_options(data["slurm"], fail) if "slurm" in data else None
    jobs = expand(preset, base, dimensions, fail)
    return Sweep(name, path, experiment, description, preset, tuple(base.items()),
                 tuple(dimensions), run, slurm, jobs, overrides)


def expand(preset: str, base: dict[str, Any],
           dimensions: Sequence[tuple[tuple[str, tuple[Any, ...]], ...]], fail) -> tuple[Job, ...]:
    """The product of the dimensions (a zip group advances its lists together)."""
    varied = [key for dim in dimensions for key in _named_keys(dim)]
    ranges = [range(len(dim[0][1])) for dim in dimensions]
    jobs, keys = [], {}
    for picks in itertools.product(*ranges):
        values = tuple((key, vals[i]) for dim, i in zip(dimensions, picks) for key, vals in dim)
        cfg = checked_config(preset, {**base, **dict(values)}, fail,
                      "job " + ", ".join(f"{k}={v!r}" for k, v in values))
        key = job_key(cfg, varied)
        if key in keys:
            fail(f"jobs {keys[key]} and {dict(values)} have the same name '{key}'")
        keys[key] = dict(values)
        jobs.append(Job(key, cfg, values))
    return tuple(jobs)


def _named_keys(dim: tuple[tuple[str, tuple[Any, ...]], ...]) -> list[str]:
    """The keys of a dimension that its jobs' names show. A zip group whose named fields (alpha,
    penalty, ...) already tell its rows apart names no more: in Table 4's zip of alpha with
    eval_budgets, `a0.9` says which row it is."""
    named = [vals for key, vals in dim if key in NAMED_FIELDS]
    if named and len(set(zip(*named))) == len(dim[0][1]):
        return [key for key, _ in dim if key in NAMED_FIELDS]
    return [key for key, _ in dim]


def job_key(cfg: AegisConfig, varied: Iterable[str] = ()) -> str:
    """`HalfCheetahVel-a0.9-n8-s0` (+ `-idql-saute`), plus `-field=value` for each other varied field."""
    from aegis.envs.tasks import short_name

    parts = [short_name(cfg.task), f"a{_fmt(cfg.alpha)}", f"n{_fmt(cfg.penalty)}", f"s{cfg.seed}"]
    if cfg.method != "aegis":
        parts.append(cfg.method)
    for key in varied:
        if key not in NAMED_FIELDS:
            parts.append(f"{key}={_fmt(getattr(cfg, key))}")
    return re.sub(r"[^A-Za-z0-9_.=-]", "_", "-".join(parts))


def select(jobs: Sequence[Job], only: Sequence[str]) -> list[Job]:
    """Jobs matching every `key=value` filter (several filters on one key: any of the values)."""
    from aegis.config import check_keys, coerce

    wanted: dict[str, list[Any]] = {}
    for item in only:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--only expects key=value, got {item!r}")
        check_keys({key: None})
        value = coerce(key, raw.strip())
        if key == "task":
            value = canonical_task(value)
        wanted.setdefault(key, []).append(value)

    def matches(job: Job) -> bool:
        for key, values in wanted.items():
            have = getattr(job.config, key)
            if not any(_equal(have, v) for v in values):
                return False
        return True

    chosen = [job for job in jobs if matches(job)]
    if wanted and not chosen:
        raise ConfigError(f"--only {' '.join(only)} matches none of the {len(jobs)} jobs")
    return chosen


# ---- helpers ------------------------------------------------------------------------------------


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else repr(value)
    if isinstance(value, tuple):
        return "_".join(_fmt(v) for v in value) or "default"
    if isinstance(value, str) and ("/" in value or "\\" in value):
        return Path(value).stem
    return str(value)


def _axis(values: Any, where: str, fail, unique: bool = True) -> tuple[Any, ...]:
    if not isinstance(values, list):
        fail(f"'{where}' must be a list of values, got {values!r}")
    if not values:
        fail(f"'{where}' is an empty list")
    canon = [tuple(v) if isinstance(v, list) else v for v in values]
    for i, v in enumerate(canon):
        if unique and v in canon[:i]:
            fail(f"'{where}' lists {values[i]!r} twice")
    return tuple(canon)


def _claim(key: str, where: str, seen: dict[str, str], base: dict[str, Any], fail) -> None:
    if key in seen:
        fail(f"'{key}' is varied twice ({seen[key]} and {where})")
    if key in base:
        fail(f"'{key}' is set in [base] and varied in {where}; keep one")
    seen[key] = where


def _run_options(table: dict[str, Any], fail) -> RunOptions:
    values = checked(table, _RUN, "run", fail)
    gpus = values.pop("gpus", [])
    for g in gpus:
        if not isinstance(g, int) or isinstance(g, bool) or g < 0:
            fail(f"'run.gpus' must list device indices (integers >= 0), got {gpus!r}")
    if len(set(gpus)) != len(gpus):
        fail(f"'run.gpus' lists a device twice: {gpus!r}")
    return RunOptions(gpus=tuple(gpus), **file_limits(values))
