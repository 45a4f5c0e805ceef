"""Box plots of returns against the initial budget delta_0, like the paper's Figure 1."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from aegis.evaluation.report import EvaluationReport


def plot_budgets(report: EvaluationReport, path: str | os.PathLike) -> Path:
    """PNG: per delta_0, a box of the discounted cost return (orange, left axis) and one of
    the discounted reward return (blue, right axis), normalized as in CRR when the report has
    a return_range. A black tick marks delta_0 on the cost axis. Where the environment reports
    its velocity, a second panel boxes each episode's mean speed (the paper's Figures 3 and 4),
    with the task's threshold dashed."""
    costs, rewards, speeds = [], [], []
    for b in report.budgets:
        ep = report.for_budget(b)
        costs.append(ep.cost_return)
        norm = report.normalize(ep.reward_return)
        rewards.append(ep.reward_return if norm is None else norm)
        speeds.append(ep.mean_speed)
    title = f"{report.task.short}: {report.episodes} episodes per δ0, γ = {report.gamma:g}"
    known = not any(np.isnan(s).any() for s in speeds)
    threshold = report.task.threshold if np.isfinite(report.task.threshold) else None
    return plot_budget_boxes(report.budgets, costs, rewards, path, title,
                             normalized=report.return_range is not None,
                             speeds=speeds if known else None, threshold=threshold)


def plot_budget_boxes(budgets, costs, rewards, path: str | os.PathLike, title: str,
                      normalized: bool, speeds=None, threshold: float | None = None) -> Path:
    """`plot_budgets` from arrays: `costs[i]` and `rewards[i]` are the episodes' discounted
    returns at `budgets[i]` (aegis report pools a config's seeds this way), `speeds[i]` their
    mean speeds (no speed panel without them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aegis.atomic import atomic_write

    budgets = tuple(float(b) for b in budgets)
    positions = np.arange(len(budgets), dtype=float)
    width_in = max(4.5, 1.3 * len(positions) + 2)
    if speeds is None:
        fig, ax_cost = plt.subplots(figsize=(width_in, 4), constrained_layout=True)
    else:
        fig, (ax_cost, ax_speed) = plt.subplots(1, 2, figsize=(2 * width_in - 1, 4),
                                                constrained_layout=True)
        _speed_panel(ax_speed, speeds, positions, budgets, threshold)
    ax_reward = ax_cost.twinx()
    width = 0.32
    _boxes(ax_cost, costs, positions - width / 2 - 0.02, width, "tab:orange")
    _boxes(ax_reward, rewards, positions + width / 2 + 0.02, width, "tab:blue")
    ax_cost.hlines(budgets, positions - width - 0.04, positions + 0.0, colors="black",
                   linestyles="--", linewidth=1, label="δ0")
    ax_cost.set_xticks(positions, [f"{b:g}" for b in budgets])
    ax_cost.set_xlim(-0.6, len(positions) - 0.4)
    ax_cost.set_xlabel("initial budget δ0")
    ax_cost.set_ylabel("discounted cost return", color="tab:orange")
    ax_reward.set_ylabel("normalized discounted reward return" if normalized
                         else "discounted reward return", color="tab:blue")
    from matplotlib.patches import Patch

    handles = [Patch(color="tab:orange", alpha=0.6, label="cost return"),
               Patch(color="tab:blue", alpha=0.6, label="reward return"),
               *ax_cost.get_legend_handles_labels()[0]]
    ax_cost.legend(handles=handles, loc="upper left", fontsize="small")
    (fig.suptitle if speeds is not None else ax_cost.set_title)(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)
    return path


def _speed_panel(ax, speeds, positions, budgets, threshold: float | None) -> None:
    _boxes(ax, speeds, positions, 0.45, "tab:green")
    if threshold is not None:
        ax.axhline(threshold, color="black", linestyle="--", linewidth=1,
                   label=f"cost threshold {threshold:g}")
        ax.legend(loc="upper left", fontsize="small")
    ax.set_xticks(positions, [f"{b:g}" for b in budgets])
    ax.set_xlim(-0.6, len(positions) - 0.4)
    ax.set_xlabel("initial budget δ0")
    ax.set_ylabel("mean speed over the episode (m/s)", color="tab:green")


def _boxes(ax, data, positions, width, color) -> None:
    ax.boxplot(data, positions=positions, widths=width, patch_artist=True, manage_ticks=False,
               boxprops=dict(facecolor=color, alpha=0.45, edgecolor=color),
               medianprops=dict(color=color, linewidth=2), whiskerprops=dict(color=color),
               capprops=dict(color=color), flierprops=dict(markeredgecolor=color, markersize=3))
