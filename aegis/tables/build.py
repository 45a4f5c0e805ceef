"""Runs to cells: `build_table` makes a ResultTable of JobRuns (pure, no MLflow, no text).

A cell is FR and CRR at the initial budget delta_0 (paper §5.1), as mean ± sample std over seeds
with the seed count and, when asked (`bootstrap`), a percentile-bootstrap interval of the mean that
resamples seeds and, where every counted run's eval.csv is at hand, each seed's evaluation
episodes too (`aegis.intervals`); otherwise it resamples the seeds' values only, and the cell says
which. The average row has no interval. Only FINISHED runs count.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from aegis.config import fields_added_later, fields_not_in_digest
from aegis.episodes import Episodes
from aegis.errors import ConfigError, DataError
from aegis.intervals import Bootstrap, Interval, Sample, interval
from aegis.tracking import names as N
from aegis.tracking.names import RunStatus, metric_key

BY_CHOICES = ("alpha", "penalty", "method", "uniform_weights")
DEFAULT_BUDGET = 2.0
GAP = "—"
NO_FEASIBLE = "n/f"
FINISHED = RunStatus.FINISHED
PAPER_TABLE = {"alpha": "table4", "penalty": "table5", "method": "table1"}
PAPER_TABLE_NAME = {"table1": "Table 1", "table4": "Table 4", "table5": "Table 5"}
# aegis.method tag -> the paper's column name in Table 1.
PAPER_METHOD = {"aegis": "AEGIS", "idql-saute": "IDQL-Saute"}
AVERAGE = "Average"
OVER_EPISODES, OVER_SEEDS = "seeds and episodes", "seeds"


WALL_SECONDS = "train/wall_seconds"
"""A run's training time summed over resumes (`aegis.learner.trainer.Trainer.wall_seconds`)."""


def wall_hours(wall_seconds: float | None, start_ms: int, end_ms: int | None) -> float | None:
    """A job run's wall hours: its train/wall_seconds where logged, which leaves out the time
    a resumed run waited to be resumed; else MLflow's start to end; None while it has neither."""
    if wall_seconds is not None:
        return wall_seconds / 3600
    return None if end_ms is None else (end_ms - start_ms) / 3.6e6


@dataclass(frozen=True)
class JobRun:
    """What a table needs of one MLflow run: its status, params, tags and latest metric values."""

    run_id: str
    name: str
    status: str
    start_time: int = 0
    """Milliseconds since the epoch (MLflow's run start), to pick the latest of duplicates."""
    params: Mapping[str, str] = field(default_factory=dict)
    tags: Mapping[str, str] = field(default_factory=dict)
    metrics: Mapping[str, float] = field(default_factory=dict)
    episodes: Episodes | None = None
    """The final evaluation's episodes (its eval.csv), when read."""
    end_time: int | None = None
    """Milliseconds since the epoch (MLflow's run end); None while RUNNING."""

    @property
    def hours(self) -> float | None:
        """Its wall hours (`wall_hours`)."""
        return wall_hours(self.metrics.get(WALL_SECONDS), self.start_time, self.end_time)

    @property
    def task(self) -> str:
        return self.tags.get(N.TASK) or self.params.get("task", "?")

    def param(self, key: str, missing: str = "") -> str:
        """The run's param `key`; a config field added after the run was recorded reads as the
        value the run had (`aegis.config.fields_added_later`), and `precision = 'auto'` reads as
        the precision it took (`train/bf16`): fp32 on an AVX2 CPU, bf16 where AVX512-BF16 is, so
        runs of one precision group together however they asked for it."""
        took = N.precision_taken(self.metrics) if key == "precision" else None
        if took and self.params.get(key) == "auto":
            return took
        if key in self.params:
            return self.params[key]
        later = fields_added_later()
        return str(later[key]) if key in later else missing

    @property
    def seed(self) -> str:
        return self.params.get("seed", "?")

    @property
    def digest(self) -> str:
        """The job's identity: its config digest (the run id if the tag is missing)."""
        return self.tags.get(N.DIGEST) or self.run_id

    def level(self, by: str) -> str:
        """The run's column: its alpha, penalty or uniform_weights written canonically, or its
        method."""
        if by == "method":
            return self.tags.get(N.METHOD) or self.params.get("method", "?")
        return canonical_number(self.param(by, "?"))


@dataclass(frozen=True)
class Stat:
    mean: float
    std: float | None
    """Sample standard deviation (n - 1); None for a single value."""
    n: int


@dataclass(frozen=True)
class Cell:
    """FR and CRR of one (task, level), and the paper's values for it."""

    fr: Stat | None
    crr: Stat | None
    crr_infeasible: tuple[str, ...] = ()
    """Seeds whose CRR is NaN (no feasible episode)."""
    paper_fr: float | None = None
    paper_crr: float | None = None
    paper_has_row: bool = False
    """The paper reports this (task, level); with paper_crr None that means its CRR is empty (n/f)."""
    fr_interval: Interval | None = None
    crr_interval: Interval | None = None
    interval_over: str = ""
    """What the intervals resample: OVER_EPISODES, OVER_SEEDS, or '' without intervals."""


@dataclass(frozen=True)
class AverageCell:
    """Mean over tasks of the per-task means, with the tasks that entered it."""

    fr: float | None
    crr: float | None
    fr_tasks: tuple[str, ...]
    crr_tasks: tuple[str, ...]
    paper_fr: float | None = None
    paper_crr: float | None = None


@dataclass(frozen=True)
class ResultTable:
    by: str
    budget: float
    tasks: tuple[str, ...]
    levels: tuple[str, ...]
    cells: Mapping[tuple[str, str], Cell]
    average: Mapping[str, AverageCell]
    notes: tuple[str, ...]
    """One line per gap (missing, FAILED, KILLED, RUNNING run; missing metric; n/f seeds)."""
    warnings: tuple[str, ...]
    """Things that should not happen: duplicate FINISHED runs, cells pooling different configs."""
    paper: str = ""
    """'table4' etc. when the paper's numbers are set beside ours, else ''."""
    title: str = ""



def canonical_number(text: str) -> str:
    """'0.90' and '0.9' are one column, '8.0' and '8' too (shortest round-trip form)."""
    try:
        value = float(text)
    except ValueError:
        return text
    return str(int(value)) if value.is_integer() else repr(value)


def level_label(by: str, level: str, latex: bool = False) -> str:
    if by == "method":
        return PAPER_METHOD.get(level, level)
    symbol = {"alpha": r"$\alpha$" if latex else "α", "penalty": "$n$" if latex else "n",
              "uniform_weights": "uniform"}[by]
    return f"{symbol}={level}"


def select_runs(runs: Iterable[JobRun], where: Sequence[str]) -> list[JobRun]:
    """Keep the runs whose params match every KEY=VALUE (numbers compare as numbers)."""
    runs = list(runs)
    for clause in where:
        key, sep, value = clause.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key:
            raise ConfigError(f"--where must be KEY=VALUE, got '{clause}'")
        if not any(key in r.params for r in runs) and key not in fields_added_later():
            known = sorted({k for r in runs for k in r.params})
            raise ConfigError(f"--where: no job run has param '{key}'; params: {', '.join(known)}")
        runs = [r for r in runs if canonical_number(r.param(key)) == canonical_number(value)]
    return runs


def build_table(runs: Iterable[JobRun], by: str, budget: float = DEFAULT_BUDGET,
                paper_rows: Sequence[Mapping[str, str]] | None = None, title: str = "",
                bootstrap: Bootstrap | None = None) -> ResultTable:
    """Tasks as rows, levels of `by` as columns, FR and CRR at `budget` per cell.

    The expected jobs are every (task, level, seed) of the tasks, levels and seeds seen in `runs`;
    each one without a FINISHED run becomes a note. `paper_rows` (paper_tables.csv rows) sets the
    paper's values beside ours; `bootstrap` adds each cell's intervals (module docstring)."""
    if by not in BY_CHOICES:
        raise ConfigError(f"--by must be one of {', '.join(BY_CHOICES)}, got '{by}'")
    if paper_rows is not None and by not in PAPER_TABLE:
        raise ConfigError(f"the paper has no table by {by}; drop --paper")
    runs = list(runs)
    if not runs:
        raise DataError("no job runs to tabulate")
    fr_key, crr_key = metric_key("fr", budget), metric_key("crr", budget)
    finished = [r for r in runs if r.status == FINISHED]
    if finished and not any(fr_key in r.metrics for r in finished):
        logged = sorted({k.rsplit("/", 1)[1] for r in finished for k in r.metrics
                         if k.startswith(f"{N.EVAL_PREFIX}fr/")}, key=number_or_text)
        raise DataError(f"no FINISHED job run logged {fr_key}; budgets logged: "
                        f"{', '.join(logged) or 'none'} (pick one with --budget)")

    paper_table = PAPER_TABLE[by] if paper_rows is not None else ""
    paper = _paper_values(paper_rows or (), paper_table, by)
    tasks = tuple(sorted({r.task for r in runs}, key=_task_order(paper_rows or ())))
    levels = tuple(sorted({r.level(by) for r in runs}, key=_level_order(by)))
    seeds = sorted({r.seed for r in runs}, key=number_or_text)

    by_job: dict[tuple[str, str, str], list[JobRun]] = defaultdict(list)
    for r in runs:
        by_job[(r.task, r.level(by), r.seed)].append(r)

    notes: list[str] = []
    warnings: list[str] = []
    cells: dict[tuple[str, str], Cell] = {}
    for task in tasks:
        for level in levels:
            where = f"{task} {level_label(by, level)}"
            counted: list[JobRun] = []
            gaps: list[str] = []
            for seed in seeds:
                job_runs = by_job.get((task, level, seed), [])
                chosen, gap, warning = _count_job(job_runs, fr_key)
                counted.extend(chosen)
                if gap:
                    gaps.append(f"seed {seed} {gap}")
                if warning:
                    warnings.append(f"{where} seed {seed}: {warning}")
            fr_values = [(r.seed, r.metrics[fr_key]) for r in counted]
            crr_pairs = [(r.seed, r.metrics[crr_key]) for r in counted if crr_key in r.metrics]
            no_crr = [r for r in counted if crr_key not in r.metrics]
            if no_crr:
                gaps.append(f"seed {', '.join(r.seed for r in no_crr)} FINISHED without {crr_key}")
            infeasible = tuple(s for s, v in crr_pairs if not math.isfinite(v))
            if infeasible:
                gaps.append(f"CRR {NO_FEASIBLE} (no feasible episode) for seed "
                            + ", ".join(infeasible))
            if gaps:
                notes.append(f"{where}: " + "; ".join(gaps))
            pooled = varying_params(counted, exclude=("seed", by))
            if pooled:
                warnings.append(f"{where} pools runs whose params differ: {pooled} "
                                "(narrow with --where KEY=VALUE)")
            p = paper.get((task, level))
            intervals = {}
            if bootstrap is not None and counted:
                intervals, warning = _intervals(counted, fr_key, crr_key, budget, bootstrap)
                if warning:
                    warnings.append(f"{where}: {warning}")
            cells[(task, level)] = Cell(
                fr=_stat([v for _, v in fr_values]),
                crr=_stat([v for _, v in crr_pairs if math.isfinite(v)]),
                crr_infeasible=infeasible,
                paper_fr=p[0] if p else None, paper_crr=p[1] if p else None,
                paper_has_row=p is not None, **intervals)

    average = {level: _average(tasks, level, cells, paper_table != "") for level in levels}
    return ResultTable(by, float(budget), tasks, levels, cells, average, tuple(notes),
                       tuple(warnings), paper_table, title)


def _intervals(counted: Sequence[JobRun], fr_key: str, crr_key: str, budget: float,
               bootstrap: Bootstrap) -> tuple[dict, str]:
    """(Cell interval fields, warning or ''): over seeds and episodes when every counted run has
    episodes at `budget` that agree with its logged FR and CRR, else over the seeds' values."""
    episodes = [r.episodes.at(budget) if r.episodes is not None else None for r in counted]
    warning = ""
    if all(e is not None and len(e) for e in episodes):
        disagree = [r.name for r, e in zip(counted, episodes) if not _agrees(r, e, fr_key, crr_key)]
        if not disagree:
            return {"fr_interval": interval([e.fr_sample() for e in episodes], bootstrap),
                    "crr_interval": interval([e.crr_sample() for e in episodes], bootstrap),
                    "interval_over": OVER_EPISODES}, ""
        warning = (f"eval.csv disagrees with the logged {fr_key} or {crr_key} of "
                   f"{', '.join(disagree)}; intervals over the seeds' values only")
    fr = [Sample.of([r.metrics[fr_key]]) for r in counted]
    crr = [Sample.of([r.metrics[crr_key]]) for r in counted
           if math.isfinite(r.metrics.get(crr_key, math.nan))]
    return {"fr_interval": interval(fr, bootstrap), "crr_interval": interval(crr, bootstrap),
            "interval_over": OVER_SEEDS}, warning


def _agrees(run: JobRun, episodes: Episodes, fr_key: str, crr_key: str) -> bool:
    """The episodes give the run's logged FR and CRR (NaN CRR: no feasible episode)."""
    crr = run.metrics.get(crr_key)
    same_crr = crr is None or (math.isnan(crr) and math.isnan(episodes.crr())) or \
        math.isclose(crr, episodes.crr(), rel_tol=1e-9, abs_tol=1e-12)
    return math.isclose(run.metrics[fr_key], episodes.fr(), abs_tol=1e-12) and same_crr


def _count_job(job_runs: list[JobRun], fr_key: str) -> tuple[list[JobRun], str, str]:
    """(runs to count, gap text or '', warning or '') for one (task, level, seed)."""
    if not job_runs:
        return [], "missing (no run)", ""
    done = [r for r in job_runs if r.status == FINISHED]
    if not done:
        latest = max(job_runs, key=lambda r: r.start_time)
        return [], f"{latest.status} (run {latest.name})", ""
    by_digest: dict[str, list[JobRun]] = defaultdict(list)
    for r in done:
        by_digest[r.digest].append(r)
    chosen, warning = [], ""
    for digest, same in by_digest.items():
        latest = max(same, key=lambda r: r.start_time)
        if len(same) > 1:
            warning = (f"{len(same)} FINISHED runs of one job (config digest {digest}): "
                       + ", ".join(r.run_id for r in same) + f"; counted once (latest, {latest.run_id})")
        chosen.append(latest)
    with_metric = [r for r in chosen if fr_key in r.metrics]
    if not with_metric:
        return [], f"FINISHED without {fr_key} (run {chosen[0].name})", warning
    return with_metric, "", warning


def _stat(values: Sequence[float]) -> Stat | None:
    if not values:
        return None
    std = statistics.stdev(values) if len(values) > 1 else None
    return Stat(statistics.fmean(values), std, len(values))


def _average(tasks, level, cells, with_paper: bool) -> AverageCell:
    fr = [(t, cells[(t, level)].fr.mean) for t in tasks if cells[(t, level)].fr is not None]
    crr = [(t, cells[(t, level)].crr.mean) for t in tasks if cells[(t, level)].crr is not None]
    paper_fr = paper_crr = None
    if with_paper:
        # The paper's mean over the same tasks, so the two averages compare like with like.
        pf = [cells[(t, level)].paper_fr for t, _ in fr]
        pc = [cells[(t, level)].paper_crr for t, _ in crr]
        paper_fr = statistics.fmean(pf) if pf and None not in pf else None
        paper_crr = statistics.fmean(pc) if pc and None not in pc else None
    return AverageCell(statistics.fmean(v for _, v in fr) if fr else None,
                       statistics.fmean(v for _, v in crr) if crr else None,
                       tuple(t for t, _ in fr), tuple(t for t, _ in crr), paper_fr, paper_crr)


def varying_params(runs: Sequence[JobRun], exclude: Sequence[str]) -> str:
    """The params whose values differ among `runs`, as 'key (value, value)'; those that say how a
    run runs or stores (`fields_not_in_digest`) do not count, and a run without a param (one
    recorded before it existed) shows 'unset'."""
    keys = sorted({k for r in runs for k in r.params} - set(exclude) - set(fields_not_in_digest()))
    varying = []
    for k in keys:
        values = sorted({canonical_number(r.param(k)) or "unset" for r in runs})
        if len(values) > 1:
            varying.append(f"{k} ({', '.join(values)})")
    return "; ".join(varying)


def _paper_values(rows, table: str, by: str) -> dict[tuple[str, str], tuple[float, float | None]]:
    values = {}
    reverse_method = {v: k for k, v in PAPER_METHOD.items()}
    for row in rows:
        if row["table"] != table:
            continue
        level = (reverse_method.get(row["value"], row["value"]) if by == "method"
                 else canonical_number(row["value"]))
        crr = float(row["crr"]) if row["crr"].strip() else None
        values[(row["task"], level)] = (float(row["fr"]), crr)
    return values


def _task_order(paper_rows):
    """The paper's row order, then any other task alphabetically."""
    order: dict[str, int] = {}
    for row in paper_rows:
        order.setdefault(row["task"], len(order))
    return lambda task: (order.get(task, len(order)), task)


def _level_order(by: str):
    if by == "method":
        known = list(PAPER_METHOD)[::-1]  # the paper's column order: IDQL-Saute, AEGIS
        return lambda m: (known.index(m) if m in known else len(known), m)
    return number_or_text


def number_or_text(text: str):
    try:
        return (0, float(text), "")
    except ValueError:
        return (1, 0.0, text)
