"""The report's PNGs: FR and CRR against α (Table 4) and against n (Table 5) per task with
interval bars and the paper's values, and Figure 1's box plots per task."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from aegis.report.data import ReportData, Table

AXIS = {"alpha": "α", "penalty": "penalty n"}


@dataclass(frozen=True)
class Figure:
    section: str
    """table4, table5 or figure1."""
    task: str
    file: str
    caption: str


def planned(data: ReportData) -> list[Figure]:
    """The figures `draw` makes of `data`, in the report's order."""
    out = []
    for name in ("table4", "table5"):
        table = data.tables.get(name)
        if table is None:
            continue
        for task in table.tasks:
            out.append(Figure(name, task, f"{name}-{task}.png",
                              f"{task}: FR and CRR against {AXIS[table.by]}, ours (mean and "
                              "interval over seeds) and the paper's"))
    for task in sorted({e.task for e in data.episodes}):
        out.append(Figure("figure1", task, f"figure1-{task}.png",
                          f"{task}: discounted cost and reward returns against δ0, every "
                          "episode of every seed"))
    return out


def draw(data: ReportData, folder: Path) -> list[Path]:
    """Write every planned figure into `folder`; their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for fig in planned(data):
        path = folder / fig.file
        if fig.section == "figure1":
            _budget_boxes(data, fig.task, path)
        else:
            _levels(data.tables[fig.section], fig.task, path)
        paths.append(path)
    return paths


def _levels(table: Table, task: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aegis.atomic import atomic_write

    levels = table.levels
    x = [float(lv) for lv in levels]
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.3), layout="constrained")
    for ax, metric in zip(axes, ("FR", "CRR")):
        cells = [table.cell(task, lv, metric) for lv in levels]
        ours = [(xi, c) for xi, c in zip(x, cells) if c is not None and c.mean is not None]
        if ours:
            xs = [xi for xi, _ in ours]
            means = [c.mean for _, c in ours]
            err = [[c.mean - c.low if c.low is not None else 0 for _, c in ours],
                   [c.high - c.mean if c.high is not None else 0 for _, c in ours]]
            ax.errorbar(xs, means, yerr=err, marker="o", capsize=4, label="ours")
        paper = [(xi, _paper_value(c.paper)) for xi, c in zip(x, cells) if c is not None]
        paper = [(xi, v) for xi, v in paper if v is not None]
        if paper:
            ax.plot([p[0] for p in paper], [p[1] for p in paper], "kx--", linewidth=0.8,
                    label="paper")
        ax.set_xticks(x, levels)
        ax.set_xlabel(AXIS[table.by])
        ax.set_title(f"{task} {metric}")
        if metric == "FR":
            ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize="small")
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


def _budget_boxes(data: ReportData, task: str, path: Path) -> None:
    import numpy as np

    from aegis.evaluation.plots import plot_budget_boxes

    rows = [e for e in data.episodes if e.task == task]
    budgets = sorted({e.budget for e in rows})
    costs = [np.array([e.cost_return for e in rows if e.budget == b]) for b in budgets]
    rewards = [np.array([e.reward_return for e in rows if e.budget == b]) for b in budgets]
    seeds = len({e.run for e in rows})
    plot_budget_boxes(budgets, costs, rewards, path,
                      f"{task}: α = 0.9, n = 8, {seeds} seed(s) pooled",
                      normalized=all(e.reward_normalized for e in rows))


def _paper_value(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None
