"""The paper's Tables 4 and 5 (and Table 1's AEGIS/IDQL-Sauté rows) from a sweep's MLflow runs,
and the same layout by `uniform_weights` for the uniform-weight control (no paper counterpart).

Three pure steps, testable without MLflow:
    runs (JobRun) --build_table--> ResultTable (cells) --render_md / render_latex / render_csv--> text
and one reader, `read_job_runs`, the only part that talks to MLflow.

A cell is FR and CRR at the initial budget delta_0 (paper §5.1), as mean ± sample std over seeds
with the seed count and, when asked (`bootstrap`), a percentile-bootstrap interval of the mean that
resamples seeds and, where every counted run's eval.csv is at hand, each seed's evaluation
episodes too (`aegis.intervals`); otherwise it resamples the seeds' values only, and the cell says
which. The average row has no interval. Only FINISHED runs count. Anything that is not a number
is a named gap: `—` (no FINISHED run, listed in the notes with what there is instead) or `n/f`
(CRR when no evaluation episode was feasible, as the paper leaves its cell empty).
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aegis.episodes import Episodes
from aegis.errors import ConfigError, DataError
from aegis.intervals import Bootstrap, Interval, Sample, interval
from aegis.tracking import names as N
from aegis.tracking import runs as R
from aegis.tracking.names import RunStatus, metric_key  # noqa: F401  (metric_key: for curves)
from aegis.tracking.store import check_store, read_store, require_experiment  # noqa: F401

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

    @property
    def task(self) -> str:
        return self.tags.get(N.TASK) or self.params.get("task", "?")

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
        return canonical_number(self.params.get(by, "?"))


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


# ---- runs -> cells ------------------------------------------------------------------------------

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
        if not any(key in r.params for r in runs):
            known = sorted({k for r in runs for k in r.params})
            raise ConfigError(f"--where: no job run has param '{key}'; params: {', '.join(known)}")
        runs = [r for r in runs if canonical_number(r.params.get(key, "")) == canonical_number(value)]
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
                         if k.startswith(f"{N.EVAL_PREFIX}fr/")}, key=_number_or_text)
        raise DataError(f"no FINISHED job run logged {fr_key}; budgets logged: "
                        f"{', '.join(logged) or 'none'} (pick one with --budget)")

    paper_table = PAPER_TABLE[by] if paper_rows is not None else ""
    paper = _paper_values(paper_rows or (), paper_table, by)
    tasks = tuple(sorted({r.task for r in runs}, key=_task_order(paper_rows or ())))
    levels = tuple(sorted({r.level(by) for r in runs}, key=_level_order(by)))
    seeds = sorted({r.seed for r in runs}, key=_number_or_text)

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
            pooled = _varying_params(counted, exclude=("seed", by))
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


def _varying_params(runs: Sequence[JobRun], exclude: Sequence[str]) -> str:
    keys = sorted({k for r in runs for k in r.params} - set(exclude))
    varying = []
    for k in keys:
        values = sorted({canonical_number(r.params.get(k, "")) for r in runs})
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
    return _number_or_text


def _number_or_text(text: str):
    try:
        return (0, float(text), "")
    except ValueError:
        return (1, 0.0, text)


# ---- cells -> text ------------------------------------------------------------------------------

def format_stat(stat: Stat | None, gap: str = GAP, ci: Interval | None = None) -> str:
    """`0.97 ± 0.02 (3)`; a single seed has no std: `0.97 (1)`; an interval joins the seed
    count: `0.97 ± 0.02 (3; 0.93–1.00)`."""
    if stat is None:
        return gap
    count = f"{stat.n}" if ci is None else f"{stat.n}; {format_interval(ci)}"
    if stat.std is None:
        return f"{stat.mean:.2f} ({count})"
    return f"{stat.mean:.2f} ± {stat.std:.2f} ({count})"


def format_interval(ci: Interval) -> str:
    return f"{ci.low:.2f}–{ci.high:.2f}"


def cell_texts(table: ResultTable, task: str, level: str) -> tuple[str, str]:
    """The FR and CRR text of one cell, with the paper's value in brackets when asked."""
    cell = table.cells[(task, level)]
    fr = format_stat(cell.fr, ci=cell.fr_interval)
    crr = format_stat(cell.crr, _crr_gap(cell), cell.crr_interval)
    if table.paper:
        fr += f" [{_paper_text(cell.paper_fr, cell.paper_has_row, 'fr')}]"
        crr += f" [{_paper_text(cell.paper_crr, cell.paper_has_row, 'crr')}]"
    return fr, crr


def _crr_gap(cell: Cell) -> str:
    """n/f when every counted seed had no feasible episode, else — (no FINISHED run)."""
    return NO_FEASIBLE if cell.crr is None and cell.crr_infeasible else GAP


def average_texts(table: ResultTable, level: str) -> tuple[str, str]:
    avg = table.average[level]
    out = []
    for value, tasks, paper in ((avg.fr, avg.fr_tasks, avg.paper_fr),
                                (avg.crr, avg.crr_tasks, avg.paper_crr)):
        text = GAP if value is None else f"{value:.2f} ({len(tasks)} task{'s' * (len(tasks) != 1)})"
        if table.paper:
            text += f" [{GAP if paper is None else f'{paper:.2f}'}]"
        out.append(text)
    return out[0], out[1]


def _paper_text(value: float | None, has_row: bool, kind: str) -> str:
    if value is not None:
        return f"{value:.2f}"
    return NO_FEASIBLE if has_row and kind == "crr" else GAP


def legend(table: ResultTable) -> list[str]:
    lines = [f"FR and CRR at delta_0 = {table.budget!r}: mean ± sample std over seeds "
             f"(seed count); only FINISHED runs count. {GAP} = no FINISHED run, "
             f"{NO_FEASIBLE} = no feasible evaluation episode."]
    over = sorted({c.interval_over for c in table.cells.values() if c.interval_over})
    if over:
        lines.append("lo–hi after the seed count: a percentile-bootstrap interval of the mean, "
                     + _interval_note(table, over) + " (aegis.intervals).")
    if table.paper:
        lines.append(f"[x] = the paper's value ({PAPER_TABLE_NAME[table.paper]}; its average row is "
                     "the paper's values averaged over the same tasks as ours).")
    lines.append(_average_note(table))
    return lines


def _interval_note(table: ResultTable, over: Sequence[str]) -> str:
    if len(over) == 1:
        return f"resampling {over[0]}"
    seeds_only = [f"{t} {level_label(table.by, lv)}" for (t, lv), c in table.cells.items()
                  if c.interval_over == OVER_SEEDS]
    return (f"resampling {OVER_EPISODES}, except {', '.join(seeds_only)} ({OVER_SEEDS} only: "
            "a run there lacks its eval.csv or disagrees with it)")


def _average_note(table: ResultTable) -> str:
    """Which tasks entered the average row: all of them, except where a column says otherwise."""
    sets = {(level, kind): tasks for level, avg in table.average.items()
            for kind, tasks in (("FR", avg.fr_tasks), ("CRR", avg.crr_tasks))}
    text = f"{AVERAGE}: mean over tasks of the per-task means, over {', '.join(table.tasks)}"
    exceptions = [f"{level_label(table.by, level)} {kind}: {', '.join(tasks) or 'no task'}"
                  for (level, kind), tasks in sets.items() if tasks != table.tasks]
    if exceptions:
        text += " (except " + "; ".join(exceptions) + " only)"
    return text + "."


def render_md(table: ResultTable) -> str:
    header = ["Task"] + [f"{level_label(table.by, lv)} {m}" for lv in table.levels
                         for m in ("FR", "CRR")]
    rows = [[t] + [x for lv in table.levels for x in cell_texts(table, t, lv)] for t in table.tasks]
    rows.append([AVERAGE] + [x for lv in table.levels for x in average_texts(table, lv)])
    out = []
    if table.title:
        out += [table.title, ""]
    out += markdown_table(header, rows)
    out += [""] + legend(table)
    out += _notes_block(table, prefix="- ")
    return "\n".join(out) + "\n"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A markdown table's lines, each column padded to its widest cell."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"

    return [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, rows)]


def render_latex(table: ResultTable) -> str:
    n = len(table.levels)
    out = [r"\begin{tabular}{l" + " cc" * n + "}", r"\toprule"]
    out.append("Task & " + " & ".join(
        rf"\multicolumn{{2}}{{c}}{{{level_label(table.by, lv, latex=True)}}}"
        for lv in table.levels) + r" \\")
    out.append(" ".join(rf"\cmidrule(lr){{{2 + 2 * i}-{3 + 2 * i}}}" for i in range(n)))
    out.append(" & " + " & ".join(["FR", "CRR"] * n) + r" \\")
    out.append(r"\midrule")
    for t in table.tasks:
        cells = [x for lv in table.levels for x in cell_texts(table, t, lv)]
        out.append(" & ".join([_tex(t)] + [_tex(c) for c in cells]) + r" \\")
    out.append(r"\midrule")
    cells = [x for lv in table.levels for x in average_texts(table, lv)]
    out.append(" & ".join([AVERAGE] + [_tex(c) for c in cells]) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}"]
    # The gaps are named in comments so the source that goes into a paper keeps them.
    comments = ([table.title] if table.title else []) + legend(table) + _notes_block(table, "")
    out += ["% " + c for c in comments if c]
    return "\n".join(out) + "\n"


def render_csv(table: ResultTable) -> str:
    """Long format, one row per (task, level, metric): task, <by>, metric, mean, std, n, low, high,
    interval, gap[, paper]. `low` and `high` bound the interval ('' without one) and `interval`
    says what it resampled; `gap` is '' for a number, 'missing' for no FINISHED run, 'n/f' for no
    feasible episode; the average rows have task 'Average' and n = the number of tasks."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["task", table.by, "metric", "mean", "std", "n", "low", "high", "interval", "gap"]
               + (["paper"] if table.paper else []))
    for t in table.tasks:
        for lv in table.levels:
            cell = table.cells[(t, lv)]
            for metric, stat, ci, paper in (("FR", cell.fr, cell.fr_interval, cell.paper_fr),
                                            ("CRR", cell.crr, cell.crr_interval, cell.paper_crr)):
                gap = "" if stat is not None else (
                    NO_FEASIBLE if metric == "CRR" and _crr_gap(cell) == NO_FEASIBLE else "missing")
                ci = ci if stat is not None else None
                row = [t, lv, metric, _num(stat and stat.mean), _num(stat and stat.std),
                       stat.n if stat else 0, _num(ci and ci.low), _num(ci and ci.high),
                       cell.interval_over if ci else "", gap]
                if table.paper:
                    row.append(_paper_text(paper, cell.paper_has_row, metric.lower())
                               if paper is None else _num(paper))
                w.writerow(row)
    for lv in table.levels:
        avg = table.average[lv]
        for metric, value, tasks, paper in (("FR", avg.fr, avg.fr_tasks, avg.paper_fr),
                                            ("CRR", avg.crr, avg.crr_tasks, avg.paper_crr)):
            row = [AVERAGE, lv, metric, _num(value), "", len(tasks), "", "", "",
                   "" if value is not None else "missing"]
            if table.paper:
                row.append(_num(paper) if paper is not None else GAP)
            w.writerow(row)
    return buf.getvalue()


def notes_text(table: ResultTable) -> str:
    """The legend, gaps and warnings, for stderr when stdout carries CSV."""
    return "\n".join(legend(table) + _notes_block(table, "- ")) + "\n"


def _notes_block(table: ResultTable, prefix: str) -> list[str]:
    out = []
    if table.notes:
        out += ["", "Gaps (the jobs expected are every task x level x seed seen in the runs):"]
        out += [prefix + n for n in table.notes]
    if table.warnings:
        out += ["", "Warnings:"] + [prefix + w for w in table.warnings]
    return out


def _num(x: float | None) -> str:
    return "" if x is None else repr(float(x))


_TEX = {"±": r"$\pm$", "—": "--", "–": "--", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#"}


def _tex(text: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in text)


RENDERERS = {"md": render_md, "latex": render_latex, "csv": render_csv}


# ---- MLflow ------------------------------------------------------------------------------------
# Runs are read through aegis.tracking (its store, its names). `curves` and the UI import
# open_client, check_store, find_experiment and search_all_runs from here.

open_client = read_store
find_experiment = require_experiment
search_all_runs = R.search


def _quote(value: str, what: str) -> str:
    if "'" in value:
        raise ConfigError(f"{what} must not contain a quote, got {value!r}")
    return f"'{value}'"


def search_job_runs(client, uri: str, experiment: str, sweep: str = "") -> list:
    """The MLflow runs tagged aegis.kind=job of an experiment, optionally of one sweep; none is a
    DataError naming the experiment (and the sweeps there)."""
    exp = require_experiment(client, experiment, uri)
    if sweep:
        _quote(sweep, "--sweep")
    runs = R.job_runs(client, exp.experiment_id, sweep)
    if not runs:
        if sweep:
            raise DataError(f"experiment '{experiment}' has no job runs of sweep '{sweep}'; "
                            f"sweeps there: {', '.join(R.sweep_names(client, exp.experiment_id)) or 'none'}")
        raise DataError(f"experiment '{experiment}' has no job runs (runs tagged {N.KIND}={N.Kind.JOB})")
    return runs


def job_run(run, episodes: Episodes | None = None) -> JobRun:
    """A JobRun of an MLflow run, with each metric's latest value."""
    return JobRun(run.info.run_id, run.info.run_name or run.info.run_id, run.info.status,
                  run.info.start_time or 0, dict(run.data.params), dict(run.data.tags),
                  dict(run.data.metrics), episodes)


def read_episodes(client, run) -> Episodes | None:
    """The run's eval.csv artifact, or None where it has none (a toy task, a run that ended
    before its artifacts, an artifact store out of reach)."""
    import tempfile

    from mlflow.exceptions import MlflowException

    from aegis.episodes import EVAL_CSV, parse_eval_csv

    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run.info.run_id, EVAL_CSV, tmp)
        except (MlflowException, OSError):
            return None
        text = Path(path).read_text()
    return parse_eval_csv(text, f"{EVAL_CSV} of run {run.info.run_name or run.info.run_id}")


def read_job_runs(experiment: str, sweep: str = "", uri: str | None = None,
                  episodes: bool = False) -> list[JobRun]:
    """The job runs (tag aegis.kind=job) of an experiment, optionally of one sweep; with
    `episodes`, each FINISHED run's final evaluation episodes too (for the intervals)."""
    client, uri = read_store(uri)
    runs = search_job_runs(client, uri, experiment, sweep)
    return [job_run(r, read_episodes(client, r) if episodes and r.info.status == FINISHED else None)
            for r in runs]
