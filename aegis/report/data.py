"""The report's CSVs parsed into plain records: what the verdicts, the markdown and the figures
are made from, on both paths (store or `--from-csv`)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from aegis.errors import DataError
from aegis.report.sources import (EPISODES, FIGURE1, JOBS, META, NOTES, TABLES, JobRow, Sources,
                                  threads_of)
from aegis.tables.build import AVERAGE


@dataclass(frozen=True)
class CellRow:
    """One (task, level, metric) of a table's CSV export (tables.render_csv)."""

    task: str
    level: str
    metric: str
    """FR or CRR."""
    mean: float | None
    std: float | None
    n: int
    low: float | None
    high: float | None
    interval: str
    """What the interval resampled ('' without one)."""
    gap: str
    """'' for a number, 'missing' or 'n/f'."""
    paper: str
    """The paper's value as text ('' when the table has no paper column, or a gap mark)."""


@dataclass(frozen=True)
class Table:
    name: str
    by: str
    rows: tuple[CellRow, ...]

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.task for r in self.rows if r.task != AVERAGE))

    @property
    def levels(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.level for r in self.rows))

    def cell(self, task: str, level: str, metric: str) -> CellRow | None:
        return next((r for r in self.rows if (r.task, r.level, r.metric) == (task, level, metric)),
                    None)


@dataclass(frozen=True)
class BudgetPoint:
    """Figure 1's summary: the mean over seeds of one return at one delta_0, with its interval."""

    task: str
    budget: float
    metric: str
    mean: float
    low: float | None
    high: float | None
    seeds: int
    episodes: int
    reward_normalized: bool


@dataclass(frozen=True)
class EpisodeRow:
    task: str
    run: str
    seed: str
    budget: float
    cost_return: float
    reward_return: float
    reward_normalized: bool


@dataclass(frozen=True)
class Note:
    section: str
    """table4, table5, table1 or figure1."""
    kind: str
    """missing (the section has no data, and why), note (a gap) or warning."""
    text: str


@dataclass(frozen=True)
class ReportData:
    meta: Mapping[str, str]
    tables: Mapping[str, Table]
    """Only the tables that had runs, by name (table4, ...)."""
    figure1: tuple[BudgetPoint, ...]
    episodes: tuple[EpisodeRow, ...]
    jobs: tuple[JobRow, ...]
    notes: tuple[Note, ...]

    def notes_of(self, section: str, kind: str) -> list[str]:
        return [n.text for n in self.notes if n.section == section and n.kind == kind]

    def budget_points(self, task: str, metric: str) -> list[BudgetPoint]:
        return sorted((p for p in self.figure1 if p.task == task and p.metric == metric),
                      key=lambda p: p.budget)

    @property
    def figure1_tasks(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(p.task for p in self.figure1))


def parse(sources: Sources) -> ReportData:
    """The records of a report's CSVs; a missing or malformed file is a DataError naming it."""
    meta = {r["key"]: r["value"] for r in _rows(sources, META, ("key", "value"))}
    tables = {}
    for spec in TABLES:
        name = f"{spec.name}.csv"
        if sources.get(name) is not None:
            rows = _rows(sources, name, ("task", spec.by, "metric", "mean", "std", "n", "low",
                                         "high", "interval", "gap"))
            tables[spec.name] = Table(spec.name, spec.by, tuple(
                _parsed(name, lambda r=r: CellRow(
                    r["task"], r[spec.by], r["metric"], _float(r["mean"]), _float(r["std"]),
                    int(r["n"]), _float(r["low"]), _float(r["high"]), r["interval"], r["gap"],
                    r.get("paper", ""))) for r in rows))
    figure1 = tuple(_parsed(FIGURE1, lambda r=r: BudgetPoint(
        r["task"], float(r["budget"]), r["metric"], float(r["mean"]), _float(r["low"]),
        _float(r["high"]), int(r["seeds"]), int(r["episodes"]), r["reward_normalized"] == "True"))
        for r in _rows(sources, FIGURE1, ("task", "budget", "metric", "mean", "low", "high",
                                           "seeds", "episodes", "reward_normalized"), True))
    episodes = tuple(_parsed(EPISODES, lambda r=r: EpisodeRow(
        r["task"], r["run"], r["seed"], float(r["budget"]), float(r["cost_return"]),
        float(r["reward_return"]), r["reward_normalized"] == "True"))
        for r in _rows(sources, EPISODES, ("task", "run", "seed", "budget", "cost_return",
                                            "reward_return", "reward_normalized"), True))
    jobs = tuple(_parsed(JOBS, lambda r=r: JobRow(
        r["run"], r["experiment"], r["sweep"], r["task"], r["status"], int(r["start_ms"]),
        int(r["end_ms"]) if r["end_ms"] else None, r["host"],
        threads_of(r["threads"]), _float(r.get("wall_seconds") or ""), r.get("data") or ""))
        for r in _rows(sources, JOBS, ("run", "experiment", "sweep", "task", "status",
                                        "start_ms", "end_ms", "host", "threads")))
    notes = tuple(Note(r["section"], r["kind"], r["text"])
                  for r in _rows(sources, NOTES, ("section", "kind", "text")))
    return ReportData(meta, tables, figure1, episodes, jobs, notes)


def _rows(sources: Sources, name: str, columns: Sequence[str],
          optional: bool = False) -> list[dict[str, str]]:
    text = sources.get(name)
    if text is None:
        if optional:
            return []
        raise DataError(f"the report's {name} is missing")
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in columns if c not in (reader.fieldnames or ())]
    if missing:
        raise DataError(f"the report's {name} lacks column(s) {', '.join(missing)}")
    return list(reader)


def _parsed(name: str, make):
    try:
        return make()
    except ValueError as err:
        raise DataError(f"the report's {name}: {err}") from None


def _float(text: str) -> float | None:
    if text == "":
        return None
    value = float(text)
    return None if math.isnan(value) else value
