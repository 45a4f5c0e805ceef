"""Cells to text: a ResultTable as Markdown, LaTeX or CSV, its legend and notes (pure).

Anything that is not a number is a named gap: `—` (no FINISHED run, listed in the notes with what
there is instead) or `n/f` (CRR when no evaluation episode was feasible, as the paper leaves its
cell empty).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence

from aegis.intervals import Interval
from aegis.tables.build import (AVERAGE, GAP, NO_FEASIBLE, OVER_EPISODES, OVER_SEEDS,
                                PAPER_TABLE_NAME, Cell, ResultTable, Stat, level_label)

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
                row = [t, lv, metric, number_text(stat and stat.mean), number_text(stat and stat.std),
                       stat.n if stat else 0, number_text(ci and ci.low), number_text(ci and ci.high),
                       cell.interval_over if ci else "", gap]
                if table.paper:
                    row.append(_paper_text(paper, cell.paper_has_row, metric.lower())
                               if paper is None else number_text(paper))
                w.writerow(row)
    for lv in table.levels:
        avg = table.average[lv]
        for metric, value, tasks, paper in (("FR", avg.fr, avg.fr_tasks, avg.paper_fr),
                                            ("CRR", avg.crr, avg.crr_tasks, avg.paper_crr)):
            row = [AVERAGE, lv, metric, number_text(value), "", len(tasks), "", "", "",
                   "" if value is not None else "missing"]
            if table.paper:
                row.append(number_text(paper) if paper is not None else GAP)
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


def number_text(x: float | None) -> str:
    return "" if x is None else repr(float(x))


_TEX = {"±": r"$\pm$", "—": "--", "–": "--", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#"}


def _tex(text: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in text)


RENDERERS = {"md": render_md, "latex": render_latex, "csv": render_csv}
