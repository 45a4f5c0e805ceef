"""Study files: a base config, a search space over its fields, an objective and a budget (TOML).

    name = "study-aegis"                # the Optuna study, the MLflow experiment, runs/studies/<name>/
    description = "tune alpha and n"    # optional
    experiment = "study-aegis"          # optional; default: name

    [base]                              # a preset plus any AegisConfig field, as in sweep files
    preset = "cpu"
    task = "OfflineHalfCheetahVelocityGymnasium-v1"

    [space.alpha]                       # one table per tuned AegisConfig field
    type = "float"                      # float, int or categorical
    low = 0.5
    high = 0.95
    [space.learning_rate]
    type = "float"
    low = 1e-4
    high = 1e-3
    log = true                          # sample on a log scale (float and int)
    [space.penalty]
    type = "int"
    low = 0
    high = 12
    step = 4                            # optional grid step (float and int; not with log)
    [space.num_candidates]
    type = "categorical"
    choices = [16, 32, 64]

    [objective]
    kind = "constrained"                # maximize CRR s.t. FR >= fr_threshold; or "multi": max (FR, CRR)
    fr_threshold = 0.75
    budget = 2.0                        # delta_0 of FR and CRR (default: the task's 20 / (L (1 - gamma)))
    seeds = [0]                         # each trial trains one job per seed; FR and CRR are averaged

    [sampler]
    name = "tpe"                        # tpe or random
    seed = 0
    startup_trials = 4                  # random trials before TPE models the space

    [pruner]
    name = "median"                     # median, hyperband or none (multi-objective: none only)
    warmup_steps = 0                    # training steps before a trial may be pruned

    [run]
    trials = 8                          # finished (COMPLETE or PRUNED) trials the study ends with
    workers = 2                         # trials at a time, each one job
    threads = 1                         # torch threads per trial (0: no limit)
    retries = 0                         # extra attempts for a trial whose job failed
    timeout = 0                         # seconds per attempt (0: none)

    [slurm]                             # optional, for --backend slurm: as in sweep files, per trial
    partition = "gpu"
    time = 240

`load_study(path, overrides)` applies command-line overrides of base fields first (`steps=20000`,
`preset=cpu`; `aegis.overrides`). A study has no axes, so a comma list is an error, and so
is an override of a field the [space] tunes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aegis.config import AegisConfig
from aegis.errors import ConfigError
from aegis.jobs.limits import FILE_KEYS, JobLimits, file_limits
from aegis.jobs.slurm import SlurmOptions, slurm_options
from aegis.overrides import Override, parse_overrides
from aegis.tomlcheck import (base_table, checked, checked_config, header, read_toml, subtable,
                             unknown_keys)

KINDS = ("constrained", "multi")
SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "hyperband", "none")
PARAM_TYPES = ("float", "int", "categorical")
# Fields a study cannot tune: they say what is trained and on what, not how.
UNTUNABLE = ("task", "dataset", "seed", "eval_budgets", "eval_episodes")


class StudyFileError(ConfigError):
    """A study file is missing, not TOML, or has a bad key or value; the message names both."""


@dataclass(frozen=True)
class Param:
    """One dimension of the search space."""

    name: str
    """The AegisConfig field it sets."""
    type: str
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial) -> Any:
        """The trial's value, through Optuna's suggest API."""
        if self.type == "float":
            return trial.suggest_float(self.name, self.low, self.high, log=self.log, step=self.step)
        if self.type == "int":
            return trial.suggest_int(self.name, self.low, self.high, log=self.log, step=self.step or 1)
        return trial.suggest_categorical(self.name, list(self.choices))


@dataclass(frozen=True)
class Objective:
    kind: str = "constrained"
    fr_threshold: float = 0.75
    budget: float | None = None
    """delta_0 of FR and CRR; None: the task's default budget."""
    seeds: tuple[int, ...] = (0,)

    @property
    def directions(self) -> tuple[str, ...]:
        return ("maximize",) if self.kind == "constrained" else ("maximize", "maximize")

    @property
    def names(self) -> tuple[str, ...]:
        return ("crr",) if self.kind == "constrained" else ("fr", "crr")


@dataclass(frozen=True)
class SamplerOptions:
    name: str = "tpe"
    seed: int = 0
    startup_trials: int = 10

    def make(self, worker: int = 0):
        """The sampler; each worker seeds its own from `seed` + its index, so parallel workers
        do not propose the same points."""
        import optuna

        seed = self.seed + worker
        if self.name == "random":
            return optuna.samplers.RandomSampler(seed=seed)
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=self.startup_trials)


@dataclass(frozen=True)
class PrunerOptions:
    name: str = "median"
    warmup_steps: int = 0
    startup_trials: int = 2

    def make(self):
        import optuna

        if self.name == "median":
            return optuna.pruners.MedianPruner(n_startup_trials=self.startup_trials,
                                               n_warmup_steps=self.warmup_steps)
        if self.name == "hyperband":
            return optuna.pruners.HyperbandPruner(min_resource=max(1, self.warmup_steps))
        return optuna.pruners.NopPruner()


@dataclass(frozen=True)
class RunOptions(JobLimits):
    trials: int = 8
    """Trials the study should hold."""


@dataclass(frozen=True)
class Study:
    name: str
    path: Path
    experiment: str
    description: str
    preset: str
    base: tuple[tuple[str, Any], ...]
    space: tuple[Param, ...]
    objective: Objective
    sampler: SamplerOptions
    pruner: PrunerOptions
    run: RunOptions
    slurm: SlurmOptions | None = None
    """Used by `aegis study FILE --backend slurm`: each trial one Slurm job (sweep files' keys)."""
    overrides: tuple[str, ...] = ()
    """The command-line overrides of base fields applied to the file, as typed."""

    def config(self, params: dict[str, Any], seed: int) -> AegisConfig:
        """The trainer config of one trial's job: base, the trial's params, the seed, and the
        objective's budget among the evaluated ones."""
        values = {**dict(self.base), **params, "seed": seed}
        values["eval_budgets"] = self.eval_budgets()
        return checked_config(self.preset, values, _raise, "trial")

    def eval_budgets(self) -> tuple[float, ...]:
        base = dict(self.base)
        budgets = tuple(float(b) for b in base.get("eval_budgets", ()))
        budget = self.budget()
        return budgets if budget in budgets else (budget, *budgets)

    def budget(self) -> float:
        """delta_0 of the objective."""
        if self.objective.budget is not None:
            return float(self.objective.budget)
        base_cfg = checked_config(self.preset, dict(self.base), _raise, "[base]")
        from aegis.envs.tasks import get_task

        return get_task(base_cfg.task).default_budget(base_cfg.gamma)


def _raise(message: str):
    raise StudyFileError(message)


_TOP = ("name", "description", "experiment", "base", "space", "objective", "sampler", "pruner", "run",
        "slurm")
_OBJECTIVE = {"kind": (str, None), "fr_threshold": (float, None), "budget": (float, None),
              "seeds": (list, None)}
_SAMPLER = {"name": (str, None), "seed": (int, None), "startup_trials": (int, 0)}
_PRUNER = {"name": (str, None), "warmup_steps": (int, 0), "startup_trials": (int, 0)}
_RUN = {"trials": (int, 1), **FILE_KEYS}
_PARAM = ("type", "low", "high", "log", "step", "choices")


def load_study(path: str | Path, overrides: Sequence[str] = ()) -> Study:
    """Read and check a study file with base-field `overrides` (`KEY=VALUE`) applied; every
    error, in the file or an override, is a one-line StudyFileError."""
    path = Path(path)
    data = read_toml(path, "study file", StudyFileError)

    def fail(message: str):
        raise StudyFileError(f"{path}: {message}")

    if overrides:
        data = apply_overrides(data, parse_overrides(overrides, fail), fail)
    return parse_study(data, path, tuple(overrides))


def apply_overrides(data: dict[str, Any], overrides: Sequence[Override], fail) -> dict[str, Any]:
    """The study file's table with each override's value in [base], checked there (so an error
    names the override)."""
    file_base = dict(subtable(data, "base", fail, required=True))
    space = subtable(data, "space", fail)
    base = dict(file_base)
    for o in overrides:
        if o.axis:
            fail(f"override '{o.text}': a study takes one value per field (its search space is "
                 "[space]); a comma list is for sweeps")
        if o.key in space:
            fail(f"override '{o.text}': '{o.key}' is tuned by [space.{o.key}]; an override sets "
                 "only fields the study does not tune")
        base[o.key] = o.values[0]
    preset = base.get("preset", "paper")
    for o in overrides:
        if o.key != "preset":
            fixed = {k: v for k, v in file_base.items() if k not in ("preset", o.key)}
            checked_config(preset, {**fixed, o.key: o.values[0]}, fail, f"override '{o.text}'")
    return {**data, "base": base}


def parse_study(data: dict[str, Any], path: Path, overrides: tuple[str, ...] = ()) -> Study:
    def fail(message: str):
        raise StudyFileError(f"{path}: {message}")

    name, experiment, description = header(data, _TOP, fail)
    preset, base, base_cfg = base_table(data, fail)
    from aegis.oracle.toy import is_toy

    if is_toy(base_cfg.task):
        fail(f"'base.task' must be a MuJoCo task (a study's objective is FR and CRR), got "
             f"toy task {base_cfg.task!r}")
    if not base_cfg.train_actor:
        fail("'base.train_actor' must be true: FR and CRR need a trained policy")

    space_table = subtable(data, "space", fail, required=True)
    if not space_table:
        fail("[space] is empty; give at least one [space.<field>] table")
    space = tuple(_param(key, value, preset, base, fail) for key, value in space_table.items())

    objective = _objective(subtable(data, "objective", fail), fail)
    sampler = _sampler(subtable(data, "sampler", fail), fail)
    pruner = _pruner(subtable(data, "pruner", fail), objective, fail)
    run = RunOptions(**file_limits(checked(subtable(data, "run", fail), _RUN, "run", fail)))
    slurm = slurm_options(data["slurm"], fail) if "slurm" in data else None
    study = Study(name, path, experiment, description, preset, tuple(base.items()), space,
                  objective, sampler, pruner, run, slurm, overrides)
    budget = study.budget()
    if not (math.isfinite(budget) and 0 <= budget <= 1 / (1 - base_cfg.gamma)):
        fail(f"'objective.budget' must lie in [0, 1/(1-gamma)] = [0, {1 / (1 - base_cfg.gamma):g}], "
             f"got {budget!r}")
    return study


def _param(key: str, table: Any, preset: str, base: dict[str, Any], fail) -> Param:
    where = f"space.{key}"
    if not isinstance(table, dict):
        fail(f"'{where}' must be a table ([{where}]) with a type, got {table!r}")
    from aegis.config import check_keys

    try:
        check_keys({key: None})
    except ConfigError as err:
        fail(f"'{where}': {err}")
    if key in UNTUNABLE:
        fail(f"'{where}': field '{key}' cannot be tuned (a study varies how a job trains, "
             f"not what: {', '.join(UNTUNABLE)})")
    if key in base:
        fail(f"'{key}' is set in [base] and tuned in [{where}]; keep one")
    unknown_keys(table, _PARAM, f"{where}.", fail)
    kind = table.get("type")
    if kind not in PARAM_TYPES:
        fail(f"'{where}.type' must be one of {', '.join(PARAM_TYPES)}, got {kind!r}")
    log = table.get("log", False)
    if not isinstance(log, bool):
        fail(f"'{where}.log' must be true or false, got {log!r}")

    if kind == "categorical":
        for extra in ("low", "high", "log", "step"):
            if extra in table:
                fail(f"'{where}.{extra}' does not apply to a categorical parameter (use choices)")
        choices = table.get("choices")
        if not isinstance(choices, list) or not choices:
            fail(f"'{where}.choices' must be a non-empty list, got {choices!r}")
        for i, choice in enumerate(choices):
            if not isinstance(choice, (bool, int, float, str)):
                fail(f"'{where}.choices[{i}]' must be a number, a string or a boolean, got {choice!r}")
            if choice in choices[:i]:
                fail(f"'{where}.choices' lists {choice!r} twice")
            checked_config(preset, {**base, key: choice}, fail, f"{where}.choices[{i}]")
        return Param(key, kind, choices=tuple(choices))

    if "choices" in table:
        fail(f"'{where}.choices' applies only to type = \"categorical\"")
    number = int if kind == "int" else (int, float)
    bounds = {}
    for bound in ("low", "high"):
        if bound not in table:
            fail(f"missing key '{where}.{bound}'")
        value = table[bound]
        if not isinstance(value, number) or isinstance(value, bool) or not math.isfinite(value):
            fail(f"'{where}.{bound}' must be {'an integer' if kind == 'int' else 'a number'}, "
                 f"got {value!r}")
        checked_config(preset, {**base, key: value}, fail, f"{where}.{bound}")
        bounds[bound] = value
    low, high = bounds["low"], bounds["high"]
    if low >= high:
        fail(f"'{where}': low must be below high, got low={low!r}, high={high!r}")
    if log and low <= 0:
        fail(f"'{where}': a log scale needs low > 0, got {low!r}")
    step = table.get("step")
    if step is not None:
        if log:
            fail(f"'{where}': step and log cannot be combined")
        if not isinstance(step, number) or isinstance(step, bool) or not step > 0:
            fail(f"'{where}.step' must be a positive {'integer' if kind == 'int' else 'number'}, "
                 f"got {step!r}")
    if kind == "float":
        low, high = float(low), float(high)
        step = None if step is None else float(step)
    return Param(key, kind, low, high, log, step)


def _objective(table: dict[str, Any], fail) -> Objective:
    values = checked(table, _OBJECTIVE, "objective", fail)
    kind = values.get("kind", "constrained")
    if kind not in KINDS:
        fail(f"'objective.kind' must be one of {', '.join(KINDS)}, got {kind!r}")
    threshold = float(values.get("fr_threshold", 0.75))
    if not 0 <= threshold <= 1:
        fail(f"'objective.fr_threshold' must lie in [0, 1], got {threshold!r}")
    if kind == "multi" and "fr_threshold" in values:
        fail("'objective.fr_threshold' applies only to kind = \"constrained\"")
    seeds = values.get("seeds", [0])
    if not seeds:
        fail("'objective.seeds' is an empty list")
    for s in seeds:
        if not isinstance(s, int) or isinstance(s, bool) or s < 0:
            fail(f"'objective.seeds' must list integers >= 0, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        fail(f"'objective.seeds' lists a seed twice: {seeds!r}")
    budget = values.get("budget")
    return Objective(kind, threshold, None if budget is None else float(budget), tuple(seeds))


def _sampler(table: dict[str, Any], fail) -> SamplerOptions:
    values = checked(table, _SAMPLER, "sampler", fail)
    if values.get("name", "tpe") not in SAMPLERS:
        fail(f"'sampler.name' must be one of {', '.join(SAMPLERS)}, got {values['name']!r}")
    return SamplerOptions(**values)


def _pruner(table: dict[str, Any], objective: Objective, fail) -> PrunerOptions:
    values = checked(table, _PRUNER, "pruner", fail)
    name = values.setdefault("name", "median" if objective.kind == "constrained" else "none")
    if name not in PRUNERS:
        fail(f"'pruner.name' must be one of {', '.join(PRUNERS)}, got {name!r}")
    if objective.kind == "multi" and name != "none":
        fail(f"'pruner.name' must be \"none\" for a multi-objective study (Optuna prunes only "
             f"single-objective studies), got {name!r}")
    return PrunerOptions(**values)
