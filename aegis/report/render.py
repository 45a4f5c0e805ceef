"""The report's markdown, from its parsed CSVs and verdicts (no I/O)."""

from __future__ import annotations

import datetime
from collections import Counter
from collections.abc import Sequence

from aegis.report import claims as C
from aegis.report.data import CellRow, ReportData
from aegis.report.figures import Figure
from aegis.report.sources import TABLES
from aegis.tables.build import GAP, NO_FEASIBLE
from aegis.tables.render import markdown_table

LEVEL_HEADER = {"alpha": "α", "penalty": "n", "method": "method"}
PAPER_NAME = {"table4": "Table 4", "table5": "Table 5", "table1": "Table 1"}


def render_md(data: ReportData, verdicts: Sequence[C.Claim], figures: Sequence[Figure],
              assets: str, rebuild: str) -> str:
    """The whole report; `assets` is the figures' folder relative to the markdown file and
    `rebuild` the command that makes it again from the CSVs."""
    meta = data.meta
    out = ["# Reproduction: Tables 4, 5 and 1 and Figure 1", ""]
    out += [f"Made by `{meta.get('command', 'aegis report')}` from the MLflow store "
            f"`{meta.get('store', '?')}` (experiments: {meta.get('experiments', '?')}"
            + (f"; {meta['where']}" if meta.get("where") else "") + "). "
            f"FR and CRR at δ0 = {meta.get('budget', '?')}. Each table's CSV, Figure 1's "
            f"episodes and the job times are in `{assets}/`; `{rebuild}` rebuilds this file from "
            "them without the store.", ""]
    out += _verdicts(verdicts, meta)
    for spec in TABLES:
        out += _table_section(data, spec.name, spec.title, spec.selects, figures, assets)
    out += _figure1_section(data, figures, assets)
    out += _compute_section(data)
    return "\n".join(out).rstrip("\n") + "\n"


# ---- verdicts -----------------------------------------------------------------------------------

def _verdicts(verdicts: Sequence[C.Claim], meta) -> list[str]:
    out = ["## Verdicts", ""]
    out += [f"Each estimate is a mean over seeds with its {_confidence(meta)} interval, a "
            "percentile bootstrap that resamples seeds and each seed's evaluation episodes "
            f"({meta.get('resamples', '?')} replicates, generator seed {meta.get('seed', '?')}). "
            "Rule: a comparison *holds* when the interval of the side claimed larger lies wholly "
            "above the other's, *does not hold* when it lies wholly below, and is "
            "*inconclusive* when the two overlap or a side has no interval; a claim that a "
            "value rises also does not hold when both sides are the same single point, and a "
            "claim that one is at least the other holds then. A claim holds when all its "
            "comparisons hold, does not hold when any does not, and is inconclusive otherwise; "
            "*no runs* means the cells it needs are missing.", ""]
    for claim in verdicts:
        parts = [_comparison_text(c) for c in claim.comparisons]
        notes = "".join(f" Left out: {n}." for n in claim.notes)
        out.append(f"- **({claim.key})** {claim.statement}: **{claim.verdict}**. "
                   + "; ".join(parts) + "." + notes)
    return out + [""]


def _confidence(meta) -> str:
    try:
        return f"{float(meta.get('confidence', '')):.0%}"
    except ValueError:
        return "?"


def _comparison_text(c: C.Comparison) -> str:
    head = f"{c.what}: " if c.what else ""
    if c.lower is None or c.upper is None:
        return f"{head}no runs ({c.missing})"
    relation = "<" if c.strict else "≤"
    return (f"{head}{_estimate(c.lower)} {relation} {_estimate(c.upper)}? {c.verdict}")


def _estimate(e: C.Estimate) -> str:
    ci = f" ({e.low:.2f}–{e.high:.2f})" if e.low is not None and e.high is not None else \
        " (no interval)"
    return f"{e.label} {e.mean:.2f}{ci}"


# ---- tables -------------------------------------------------------------------------------------

def _table_section(data: ReportData, name: str, title: str, selects: str,
                   figures: Sequence[Figure], assets: str) -> list[str]:
    out = [f"## {title}", ""]
    table = data.tables.get(name)
    if table is None:
        reason = "; ".join(data.notes_of(name, "missing")) or "no job run"
        return out + [f"No runs: {reason}.", ""]
    header = ["Task", LEVEL_HEADER[table.by], "FR", "paper FR", "CRR", "paper CRR"]
    rows = []
    for task in table.tasks + ("Average",):
        for level in table.levels:
            fr, crr = table.cell(task, level, "FR"), table.cell(task, level, "CRR")
            if fr is None or crr is None:
                continue
            rows.append([task, _level(table.by, level), _cell(fr), _paper(fr.paper),
                         _cell(crr), _paper(crr.paper)])
    out += markdown_table(header, rows)
    over = sorted({r.interval for r in table.rows if r.interval})
    out += ["", f"{selects[0].upper() + selects[1:]}, FINISHED runs only. Mean ± sample std over "
                f"seeds (seed count; interval{', resampling ' + ' or '.join(over) if over else ''}); "
                f"{GAP} = no FINISHED run, {NO_FEASIBLE} = no feasible evaluation episode. "
                f"Paper: its {PAPER_NAME[name]}; the Average row is the mean over our tasks of "
                "the per-task means, the paper's over the same tasks.", ""]
    for fig in figures:
        if fig.section == name:
            out += [f"![{fig.caption}]({assets}/{fig.file})", ""]
    out += _notes(data, name)
    return out


def _level(by: str, level: str) -> str:
    return C.METHOD_LABEL.get(level, level) if by == "method" else level


def _cell(row: CellRow) -> str:
    """As `aegis table` prints a cell: `0.95 ± 0.05 (3; 0.90–1.00)`."""
    if row.mean is None:
        return NO_FEASIBLE if row.gap == NO_FEASIBLE else GAP
    count = str(row.n)
    if row.task == "Average":
        return f"{row.mean:.2f} ({row.n} task{'s' * (row.n != 1)})"
    if row.low is not None and row.high is not None:
        count += f"; {row.low:.2f}–{row.high:.2f}"
    std = f" ± {row.std:.2f}" if row.std is not None else ""
    return f"{row.mean:.2f}{std} ({count})"


def _paper(text: str) -> str:
    try:
        return f"{float(text):.2f}"
    except ValueError:
        return text or GAP


def _notes(data: ReportData, section: str) -> list[str]:
    out = []
    gaps = data.notes_of(section, "note")
    if gaps:
        out += ["Gaps:", ""] + [f"- {g}" for g in gaps] + [""]
    warnings = data.notes_of(section, "warning")
    if warnings:
        out += ["Warnings:", ""] + [f"- {w}" for w in warnings] + [""]
    return out


# ---- Figure 1 -----------------------------------------------------------------------------------

def _figure1_section(data: ReportData, figures: Sequence[Figure], assets: str) -> list[str]:
    out = ["## Figure 1: budget generalization", ""]
    if not data.figure1:
        reason = "; ".join(data.notes_of("figure1", "missing")) or "no runs"
        return out + [f"No runs: {reason}.", ""]
    out += ["AEGIS at α = 0.9, n = 8, evaluated from each δ0: the discounted cost and reward "
            "returns (the reward normalized as in CRR where the runs have the data's range), "
            "mean over seeds with the interval resampling seeds and episodes.", ""]
    for task in data.figure1_tasks:
        costs = data.budget_points(task, "cost_return")
        rewards = {p.budget: p for p in data.budget_points(task, "reward_return")}
        rows = [[f"{p.budget:g}", _point(p), _point(rewards.get(p.budget)), str(p.seeds),
                 str(p.episodes)] for p in costs]
        normalized = all(p.reward_normalized for p in rewards.values())
        out += [f"### {task}", ""]
        out += markdown_table(["δ0", "cost return", "reward return" + (" (normalized)" if normalized
                                                                        else ""),
                               "seeds", "episodes"], rows)
        out.append("")
        for fig in figures:
            if fig.section == "figure1" and fig.task == task:
                out += [f"![{fig.caption}]({assets}/{fig.file})", ""]
    out += _notes(data, "figure1")
    return out


def _point(p) -> str:
    if p is None:
        return GAP
    ci = f" ({p.low:.2f}–{p.high:.2f})" if p.low is not None and p.high is not None else ""
    return f"{p.mean:.2f}{ci}"


# ---- compute ------------------------------------------------------------------------------------

def _compute_section(data: ReportData) -> list[str]:
    out = ["## Compute", ""]
    jobs = data.jobs
    if not jobs:
        return out + ["No job runs.", ""]
    statuses = Counter(j.status for j in jobs)
    ended = [j for j in jobs if j.end_ms is not None]
    job_hours = sum(j.hours for j in ended)
    cpu_hours = sum(j.hours * j.cores for j in ended)
    timed = sum(1 for j in ended if j.wall_seconds is not None)
    guessed = sum(1 for j in ended if not j.threads)
    first = min(j.start_ms for j in jobs)
    last = max((j.end_ms for j in ended), default=first)
    hosts = Counter(j.host or "?" for j in jobs)
    running = statuses.get("RUNNING", 0)
    out += [
        f"- Job runs: {len(jobs)} ("
        + ", ".join(f"{n} {s}" for s, n in sorted(statuses.items())) + "), in experiments "
        + ", ".join(sorted({j.experiment for j in jobs})) + ".",
        f"- Job wall time: {job_hours:.2f} hours in all: " + _timed(timed, len(ended))
        + (f" ({running} RUNNING run(s) not counted)" if running else "") + ".",
        f"- CPU-hours: {cpu_hours:.2f}, each run's wall time times its torch threads (tag "
        "aegis.threads)" + (f"; {guessed} run(s) without a count, or with torch's default (0), "
                            "counted as one core" if guessed else "") + ".",
        f"- Elapsed: {_utc(first)} to {_utc(last)} UTC, {(last - first) / 3.6e6:.2f} hours.",
        "- Machine: " + ", ".join(f"{h} ({n} job run{'s' * (n != 1)})"
                                  for h, n in sorted(hosts.items())) + " (tag aegis.host).",
        _data_line(jobs),
        ""]
    return out


def _data_line(jobs) -> str:
    """Which dataset files (by digest) each task's runs learned from: a table that mixes two
    builds of one task's data says so here."""
    parts = []
    for task in sorted({j.task for j in jobs}):
        digests = Counter(j.data or "not recorded" for j in jobs if j.task == task)
        text = ", ".join(f"{d} ({n} run{'s' * (n != 1)})" for d, n in sorted(digests.items()))
        recorded = sum(d != "not recorded" for d in digests)
        parts.append(f"{task} {text}" + (f": **its runs learned from {recorded} different "
                                         "datasets**" if recorded > 1 else ""))
    return "- Data (dataset digests): " + "; ".join(parts) + "."


def _timed(timed: int, ended: int) -> str:
    """How the wall time was counted: a run's own train/wall_seconds leaves out the time it
    waited between an interruption and its resume; MLflow's start to end does not."""
    parts = []
    if timed:
        parts.append(f"{timed} run(s) by their train/wall_seconds (training time summed over "
                     "resumes)")
    if ended - timed:
        parts.append(f"{ended - timed} from MLflow's start to end")
    return ", ".join(parts) or "none ended"


def _utc(ms: int) -> str:
    return datetime.datetime.fromtimestamp(ms / 1000, datetime.UTC).strftime("%Y-%m-%d %H:%M")
