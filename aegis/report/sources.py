"""What a report is made of, as CSV texts: each table's export, Figure 1's episodes and their
summary, the job runs' times, the tables' notes, and the settings (meta.csv).

`build_sources` makes them from job runs (no MLflow); `write_sources` and `read_sources` put
them in and take them from a folder, which is what `aegis report --from-csv DIR` reads.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from aegis.errors import DataError
from aegis.intervals import Bootstrap, Sample, interval, seed_mean
from aegis.tables.build import (FINISHED, JobRun, build_table, canonical_number, number_or_text,
                                varying_params, wall_hours)
from aegis.tables.render import number_text, render_csv

META, NOTES, JOBS, EPISODES, FIGURE1 = ("meta.csv", "notes.csv", "jobs.csv", "episodes.csv",
                                        "figure1.csv")
BUDGET_METRICS = ("cost_return", "reward_return")


@dataclass(frozen=True)
class TableSpec:
    """Which runs one of the paper's tables takes, and by what it is laid out."""

    name: str
    """The CSV's stem and the paper's table id (tables.PAPER_TABLE)."""
    by: str
    title: str
    selects: str
    """The runs it takes, in words."""
    keep: Callable[[JobRun], bool]


def _param(run: JobRun, key: str) -> str:
    return canonical_number(run.params.get(key, ""))


def _aegis(run: JobRun) -> bool:
    # The uniform-weight control is another experiment (aegis table --by uniform_weights).
    return run.level("method") == "aegis" and _param(run, "uniform_weights") in ("", "False")


def figure1_run(run: JobRun) -> bool:
    """AEGIS at alpha = 0.9, n = 8: Figure 1's policies and Table 1's AEGIS column."""
    return _aegis(run) and _param(run, "alpha") == "0.9" and _param(run, "penalty") == "8"


TABLES = (
    TableSpec("table4", "alpha", "Table 4: FR and CRR by α", "AEGIS runs at n = 8",
              lambda r: _aegis(r) and _param(r, "penalty") == "8"),
    TableSpec("table5", "penalty", "Table 5: FR and CRR by the penalty n", "AEGIS runs at α = 0.9",
              lambda r: _aegis(r) and _param(r, "alpha") == "0.9"),
    TableSpec("table1", "method", "Table 1: AEGIS against IDQL-Sauté",
              "AEGIS runs at α = 0.9, n = 8, and IDQL-Sauté runs",
              lambda r: figure1_run(r) or r.level("method") == "idql-saute"),
)


@dataclass(frozen=True)
class JobRow:
    """When and where one job run ran (MLflow's run times, ms since the epoch): read from the
    store (`store.read_runs`), written to jobs.csv, and parsed back from it (`data.parse`)."""

    run: str
    experiment: str
    sweep: str
    task: str
    status: str
    start_ms: int
    end_ms: int | None
    """None while RUNNING."""
    host: str
    threads: int | None = None
    """The tag aegis.threads; None where not recorded; 0 is torch's default (all cores)."""
    wall_seconds: float | None = None
    """Its metric train/wall_seconds (training time summed over resumes); None where not logged."""
    data: str = ""
    """The digest of the dataset it learned from (its MLflow dataset input); "" where none."""

    @property
    def cores(self) -> int:
        """Cores its hours count for: its thread count, else one."""
        return self.threads if self.threads else 1

    @property
    def hours(self) -> float | None:
        """Its wall hours (`aegis.tables.build.wall_hours`)."""
        return wall_hours(self.wall_seconds, self.start_ms, self.end_ms)


def threads_of(text: str) -> int | None:
    """The aegis.threads tag (or jobs.csv cell) as a count; None where it holds none."""
    return int(text) if text.strip().isdigit() else None


@dataclass(frozen=True)
class Sources:
    """File name -> CSV text."""

    files: Mapping[str, str]

    def get(self, name: str) -> str | None:
        return self.files.get(name)


def build_sources(runs: Sequence[JobRun], jobs: Sequence[JobRow], meta: Mapping[str, str],
                  budget: float, bootstrap: Bootstrap,
                  paper_rows: Sequence[Mapping[str, str]]) -> Sources:
    """The report's CSVs from job runs (with their episodes where read) and their times."""
    files: dict[str, str] = {META: _rows_csv(["key", "value"], meta.items())}
    notes: list[tuple[str, str, str]] = []
    for spec in TABLES:
        chosen = [r for r in runs if spec.keep(r)]
        if not chosen:
            notes.append((spec.name, "missing", f"no job run ({spec.selects})"))
            continue
        try:
            table = build_table(chosen, spec.by, budget, paper_rows, spec.title, bootstrap)
        except DataError as err:
            notes.append((spec.name, "missing", str(err)))
            continue
        files[f"{spec.name}.csv"] = render_csv(table)
        notes += [(spec.name, "note", n) for n in table.notes]
        notes += [(spec.name, "warning", w) for w in table.warnings]
    episodes, summary, figure_notes = _figure1(runs, bootstrap)
    notes += [("figure1", kind, text) for kind, text in figure_notes]
    if episodes:
        files[EPISODES] = _rows_csv(["task", "run", "seed", "budget", "cost_return",
                                     "reward_return", "reward_normalized"], episodes)
        files[FIGURE1] = _rows_csv(["task", "budget", "metric", "mean", "low", "high", "seeds",
                                    "episodes", "reward_normalized"], summary)
    files[NOTES] = _rows_csv(["section", "kind", "text"], notes)
    files[JOBS] = _rows_csv(["run", "experiment", "sweep", "task", "status", "start_ms",
                             "end_ms", "host", "threads", "wall_seconds", "data"],
                            [(j.run, j.experiment, j.sweep, j.task, j.status, j.start_ms,
                              "" if j.end_ms is None else j.end_ms, j.host,
                              "" if j.threads is None else j.threads,
                              "" if j.wall_seconds is None else j.wall_seconds, j.data)
                             for j in jobs])
    return Sources(files)


def _figure1(runs: Sequence[JobRun], bootstrap: Bootstrap):
    """(episode rows, summary rows, notes) of the alpha = 0.9, n = 8 policies' evaluations: per
    task and delta_0, the mean over seeds of the discounted cost and reward returns, with the
    interval resampling seeds and episodes. Rewards are normalized as in CRR where every run of
    the task has the range."""
    chosen = _latest_per_job([r for r in runs if figure1_run(r) and r.status == FINISHED])
    with_episodes = [r for r in chosen if r.episodes is not None and len(r.episodes)]
    notes = []
    if not chosen:
        notes.append(("missing", "no FINISHED AEGIS run at α = 0.9, n = 8"))
    elif not with_episodes:
        notes.append(("missing", f"none of the {len(chosen)} FINISHED AEGIS runs at α = 0.9, "
                                 "n = 8 has an eval.csv artifact"))
    elif len(with_episodes) < len(chosen):
        missing = sorted(r.name for r in chosen if r not in with_episodes)
        notes.append(("note", f"without an eval.csv, left out: {', '.join(missing)}"))
    episode_rows, summary = [], []
    for task in sorted({r.task for r in with_episodes}):
        task_runs = sorted((r for r in with_episodes if r.task == task),
                           key=lambda r: number_or_text(r.seed))
        pooled = varying_params(task_runs, exclude=("seed",))
        if pooled:
            notes.append(("warning", f"{task} pools runs whose params differ: {pooled}"))
        normalized = all(not math.isnan(v) for r in task_runs for v in r.episodes.reward_normalized)
        for r in task_runs:
            ep = r.episodes
            reward = ep.reward_normalized if normalized else ep.reward_return
            for i in range(len(ep)):
                episode_rows.append((task, r.name, r.seed, number_text(ep.budget[i]),
                                     number_text(ep.cost_return[i]), number_text(reward[i]), normalized))
        budgets = sorted({b for r in task_runs for b in r.episodes.budgets})
        for b in budgets:
            at = [r.episodes.at(b) for r in task_runs if b in r.episodes.budgets]
            for metric in BUDGET_METRICS:
                samples = [Sample.of(e.cost_return if metric == "cost_return" else
                                     (e.reward_normalized if normalized else e.reward_return))
                           for e in at]
                ci = interval(samples, bootstrap)
                summary.append((task, number_text(b), metric, number_text(seed_mean(samples)),
                                number_text(ci and ci.low), number_text(ci and ci.high), len(at),
                                sum(len(e) for e in at), normalized))
    return episode_rows, summary, notes


def _latest_per_job(runs: Sequence[JobRun]) -> list[JobRun]:
    """One run per config digest, the latest, as the tables count a job once."""
    latest: dict[str, JobRun] = {}
    for r in sorted(runs, key=lambda r: r.start_time):
        latest[r.digest] = r
    return list(latest.values())


def _rows_csv(header: Sequence[str], rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def write_sources(sources: Sources, folder: Path) -> list[Path]:
    """Write every CSV into `folder` (atomically each); their paths."""
    from aegis.atomic import atomic_write

    folder.mkdir(parents=True, exist_ok=True)
    return [atomic_write(folder / name, lambda tmp, t=text: tmp.write_text(t))
            for name, text in sorted(sources.files.items())]


def read_sources(folder: Path) -> Sources:
    """The CSVs a report wrote into `folder`; a folder that is not one is a DataError."""
    if not folder.is_dir():
        raise DataError(f"--from-csv: no folder {folder}")
    if not (folder / META).is_file():
        raise DataError(f"--from-csv: {folder} holds no {META}, so it is not a report's CSV folder")
    return Sources({p.name: p.read_text() for p in sorted(folder.glob("*.csv"))})
