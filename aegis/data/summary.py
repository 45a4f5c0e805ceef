"""What is in an offline dataset: sizes and episode return ranges (`aegis data info`) and
DSRL-style scatter plots of episode reward return against cost return."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aegis.data.dataset import OfflineDataset
from aegis.envs.tasks import TaskSpec


@dataclass(frozen=True)
class ReturnRange:
    min: float
    max: float
    mean: float

    @classmethod
    def of(cls, values: np.ndarray) -> ReturnRange:
        return cls(float(np.min(values)), float(np.max(values)), float(np.mean(values)))


@dataclass(frozen=True)
class DatasetSummary:
    transitions: int
    episodes: int
    obs_dim: int
    act_dim: int
    gamma: float
    episode_length: ReturnRange
    reward_return: ReturnRange
    """Undiscounted episode reward returns."""
    cost_return: ReturnRange
    discounted_reward_return: ReturnRange
    """sum_t gamma^t r_t per episode: its min and max are the CRR normalization range."""
    discounted_cost_return: ReturnRange
    normalized_reward_return: ReturnRange | None
    """DSRL's (R - min_return) / (max_return - min_return), where the task has constants."""


def summarize(dataset: OfflineDataset, gamma: float = 0.99,
              task: TaskSpec | None = None) -> DatasetSummary:
    rewards = dataset.reward_returns()
    lengths = np.diff(np.concatenate([[0], dataset.episode_ends()]))
    normalized = None
    if task is not None and task.max_reward_return is not None and task.min_reward_return is not None:
        span = task.max_reward_return - task.min_reward_return
        normalized = ReturnRange.of((rewards - task.min_reward_return) / span)
    return DatasetSummary(
        transitions=len(dataset), episodes=len(lengths), obs_dim=dataset.obs_dim,
        act_dim=dataset.act_dim, gamma=gamma, episode_length=ReturnRange.of(lengths),
        reward_return=ReturnRange.of(rewards), cost_return=ReturnRange.of(dataset.cost_returns()),
        discounted_reward_return=ReturnRange.of(dataset.reward_returns(gamma)),
        discounted_cost_return=ReturnRange.of(dataset.cost_returns(gamma)),
        normalized_reward_return=normalized)


def format_summary(summary: DatasetSummary) -> str:
    def row(label: str, r: ReturnRange | None, fmt: str = ".2f") -> str:
        if r is None:
            return ""
        return f"{label:<34} min {r.min:{fmt}}  max {r.max:{fmt}}  mean {r.mean:{fmt}}\n"

    g = f"{summary.gamma:g}"
    return (f"{'transitions':<34} {summary.transitions}\n"
            f"{'episodes':<34} {summary.episodes}\n"
            f"{'observation / action size':<34} {summary.obs_dim} / {summary.act_dim}\n"
            + row("episode length", summary.episode_length, ".0f")
            + row("reward return", summary.reward_return)
            + row("cost return", summary.cost_return)
            + row(f"discounted reward return (γ={g})", summary.discounted_reward_return)
            + row(f"discounted cost return (γ={g})", summary.discounted_cost_return)
            + row("DSRL normalized reward return", summary.normalized_reward_return, ".3f")).rstrip()


def plot_returns(dataset: OfflineDataset, path: str | os.PathLike, gamma: float = 0.99,
                 task: TaskSpec | None = None, title: str = "") -> Path:
    """PNG of per-episode reward return (y) against cost return (x), undiscounted (as in
    DSRL's dataset figures) and discounted. With a bounded-cost `task`, the discounted panel
    marks the paper's delta_0 = 20 / (L (1 - gamma)) and the undiscounted one its per-episode
    equivalent, 20 cost steps; with the energy task, the discounted panel marks its budgets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aegis.atomic import atomic_write

    lines: list[list[tuple[float, str]]] = [[], []]
    if task is not None and task.cost_bound == 1.0:
        delta0 = task.default_budget(gamma)
        lines = [[(20.0, "20 cost steps")], [(delta0, f"δ0 = {delta0:g}")]]
    elif task is not None and task.budgets:  # the energy task: its own delta_0s are discounted
        lines = [[], [(b, f"δ0 = {b:g}") for b in task.budgets]]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    panels = ((dataset.cost_returns(), dataset.reward_returns(), "undiscounted"),
              (dataset.cost_returns(gamma), dataset.reward_returns(gamma), f"discounted, γ = {gamma:g}"))
    styles = ("--", ":", "-.")
    for ax, (cost, reward, label), marks in zip(axes, panels, lines):
        ax.scatter(cost, reward, s=8, alpha=0.5, color="tab:blue", edgecolors="none")
        for (x, name), style in zip(marks, styles):
            ax.axvline(x, color="tab:red", linestyle=style, linewidth=1, label=name)
        if marks:
            ax.legend(loc="lower right")
        ax.set_xlabel(f"cost return ({label})")
        ax.set_ylabel(f"reward return ({label})")
        ax.grid(alpha=0.3)
    fig.suptitle(title or (task.name if task else "episode returns"))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)
    return path
