"""Evaluation results: per-episode arrays, per-budget metrics (FR, CRR...), CSV rows.

Metric keys (`EvaluationReport.metrics`), one set per initial budget delta_0, written
`<name>/<delta_0>` with delta_0 as Python prints the float (e.g. `fr/2.0`):

- `fr`: feasibility rate, the share of episodes with delta_t >= 0 for every t (paper §5.1).
- `crr`: constrained reward return, the mean over feasible episodes of the discounted reward
  return normalized as (R - R_min) / (R_max - R_min), where (R_min, R_max) is `return_range`:
  the min and max of the offline data's discounted episode reward returns with the same gamma.
  NaN when no episode is feasible (never 0); absent when no return_range was given.
- `reward_return_feasible`: the same mean, not normalized (NaN when no episode is feasible).
- `reward_return`, `cost_return`: mean discounted returns over all episodes.
- `reward_return_undiscounted`, `cost_return_undiscounted`: mean undiscounted returns. Report
  the undiscounted cost beside FR: once delta_t reaches the cap, costs no longer reduce it
  (aegis.learner.budget), so a feasible episode can still spend many cost steps.
- `normalized_reward`: DSRL's score, the mean over all episodes of the undiscounted reward
  return normalized with the task's max/min_reward_return (only for tasks with DSRL constants).
- `episode_length`: mean number of steps (Hopper and Walker2d episodes can end early).
- `mean_speed`: mean over episodes of each episode's mean velocity, the one its cost measures.
- `discounted_speed`: the same with each step weighted by gamma^t, the speed the discounted
  returns see.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from aegis.envs.tasks import TaskSpec


@dataclass(frozen=True, eq=False)
class EpisodeResults:
    """One entry per episode, budgets in order, episodes within each budget in order."""

    budget: np.ndarray
    """delta_0 of the episode."""
    episode: np.ndarray
    """Index of the episode within its budget."""
    env_seed: np.ndarray
    """The seed its environment was reset with (seed + episode)."""
    feasible: np.ndarray
    length: np.ndarray
    terminated: np.ndarray
    """True when the episode ended by termination (a fall), not by the time limit."""
    reward_return: np.ndarray
    """Discounted: sum_t gamma^t r_t."""
    reward_return_undiscounted: np.ndarray
    cost_return: np.ndarray
    """Discounted: sum_t gamma^t c_t."""
    cost_return_undiscounted: np.ndarray
    min_budget: np.ndarray
    """min_t delta_t (feasible iff >= 0)."""
    final_budget: np.ndarray
    """delta after the last step."""
    first_violation: np.ndarray
    """The first t with delta_t < 0, or -1."""
    mean_speed: np.ndarray
    """Mean over the episode's steps of the velocity its cost measures (TaskSpec.speed: the
    signed x-velocity, or the planar speed), as the paper's Figures 3 and 4 plot it; NaN for
    an environment that reports no velocity."""
    discounted_speed: np.ndarray
    """The same mean weighted by gamma^t, sum_t gamma^t v_t / sum_t gamma^t: the speed the
    discounted returns see. Below `mean_speed`, the episode ran faster late, where gamma^t is
    small (a budget left unspent grows by 1/gamma a step, so spending late costs the same
    discounted budget); NaN as mean_speed."""
    fallbacks_before_violation: np.ndarray
    """In an over-budget episode, the fallbacks among the decisions made before its budget first
    went negative: 0 means every pick passed the filter until then (Q_f was optimistic on the
    states it led to), more means the critic saw no way within the budget first. NaN for a
    feasible episode or a policy that does not report its decisions."""
    fallback_decisions: np.ndarray
    """Decisions at which no candidate had Q_f <= delta_t, so appendix D's fallback took the
    smallest Q_f whatever its reward (NaN: the policy does not report its decisions)."""
    disagree_decisions: np.ndarray
    """Decisions at which the highest-Q_r feasible candidate was not the first feasible one."""
    first_in_budget_step: np.ndarray
    """The first t at which delta_t >= the smallest candidate Q_f (the fallback stops), -1 if
    never, NaN if not reported."""
    v_f_initial: np.ndarray
    """V_f(s_0), the feasibility value of the initial state (NaN if not reported)."""
    q_f_gap_policy: np.ndarray
    """Mean of Q_f(s_t, a_t) - G_c(t) over the episode's own steps: the chosen action's Q_f
    against the discounted cost the episode then paid (rollout.policy_calibration; NaN if not
    reported)."""
    filter_overspend: np.ndarray
    """Share of the episode's steps where the filter passed (Q_f(s_t, a_t) <= delta_t) yet the
    episode then spent more than delta_t."""
    q_r_gap_policy: np.ndarray
    """Mean of Q_r(s_t, delta_t, a_t) - G_r(t), the discounted training reward the episode then
    earned (rollout.reward_calibration; NaN if not reported)."""

    def select(self, mask: np.ndarray) -> EpisodeResults:
        return EpisodeResults(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})


@dataclass(frozen=True)
class BudgetSummary:
    budget: float
    episodes: int
    fr: float
    crr: float | None
    """NaN when no episode is feasible; None without a return_range."""
    reward_return_feasible: float
    reward_return: float
    reward_return_undiscounted: float
    cost_return: float
    cost_return_undiscounted: float
    normalized_reward: float | None
    episode_length: float
    mean_speed: float | None = None
    """Mean over episodes of each one's mean speed (None: the environment reports none)."""
    discounted_speed: float | None = None
    """Mean over episodes of each one's gamma^t-weighted mean speed (None as mean_speed)."""
    fallback_rate: float | None = None
    """Share of all decisions that fell back (None when the policy does not report them)."""
    disagree_rate: float | None = None
    """Share of all decisions where Q_r's ranking changed the policy's first feasible sample."""
    first_in_budget_step: float | None = None
    """Mean over episodes of the first step with a candidate within the budget (an episode
    that never had one counts its length)."""
    v_f_initial: float | None = None
    """Mean V_f(s_0) over episodes, to read against delta_0."""
    q_f_gap_policy: float | None = None
    """Mean over episodes of Q_f(s_t, a_t) - G_c(t) along the policy's own trajectory."""
    filter_overspend: float | None = None
    """Mean over episodes of the share of steps the filter passed and the episode overspent."""
    overspend_warned: float | None = None
    """Share of the over-budget episodes with a fallback before the budget first went negative
    (None without over-budget episodes or decision reports)."""
    q_r_gap_policy: float | None = None
    """Mean over episodes of Q_r(s_t, delta_t, a_t) - G_r(t) along the policy's own trajectory."""


@dataclass(frozen=True, eq=False)
class StepTrace:
    """Every step of every episode, as (episodes, episode_len) arrays in `EpisodeResults`' episode
    order; entries past an episode's length are NaN (False for `fallback`). It shows where a
    budget went: the step at which delta_t first goes negative, against the speed and cost
    around it and whether the filter still passed."""

    speed: np.ndarray
    """The velocity the task's cost measures (NaN: the environment reports none)."""
    cost: np.ndarray
    delta: np.ndarray
    """delta_t, the remaining budget the decision at step t saw."""
    q_f: np.ndarray
    """Q_f(s_t, a_t) of the acting candidate (NaN: the policy does not report it)."""
    fallback: np.ndarray
    """Whether no candidate had Q_f <= delta_t at step t (False: it did, or not reported)."""


@dataclass(frozen=True, eq=False)
class EvaluationReport:
    task: TaskSpec
    gamma: float
    seed: int
    budgets: tuple[float, ...]
    episodes: int
    """Episodes per budget."""
    return_range: tuple[float, float] | None
    results: EpisodeResults
    steps: StepTrace | None = None

    def normalize(self, reward_return: np.ndarray) -> np.ndarray | None:
        """(R - R_min) / (R_max - R_min) with `return_range`; None without one."""
        if self.return_range is None:
            return None
        lo, hi = self.return_range
        return (np.asarray(reward_return, dtype=np.float64) - lo) / (hi - lo)

    def dsrl_normalized(self, reward_return_undiscounted: np.ndarray) -> np.ndarray | None:
        """DSRL's (R - min_return) / (max_return - min_return); None without DSRL constants."""
        hi, lo = self.task.max_reward_return, self.task.min_reward_return
        if hi is None or lo is None:
            return None
        return (np.asarray(reward_return_undiscounted, dtype=np.float64) - lo) / (hi - lo)

    def for_budget(self, budget: float) -> EpisodeResults:
        return self.results.select(self.results.budget == float(budget))

    def summary(self, budget: float) -> BudgetSummary:
        ep = self.for_budget(budget)
        feasible_reward = ep.reward_return[ep.feasible]
        crr = None
        if self.return_range is not None:
            crr = float(np.mean(self.normalize(feasible_reward))) if ep.feasible.any() else math.nan
        dsrl = self.dsrl_normalized(ep.reward_return_undiscounted)
        return BudgetSummary(
            budget=float(budget), episodes=len(ep.feasible), fr=float(np.mean(ep.feasible)), crr=crr,
            reward_return_feasible=float(np.mean(feasible_reward)) if ep.feasible.any() else math.nan,
            reward_return=float(np.mean(ep.reward_return)),
            reward_return_undiscounted=float(np.mean(ep.reward_return_undiscounted)),
            cost_return=float(np.mean(ep.cost_return)),
            cost_return_undiscounted=float(np.mean(ep.cost_return_undiscounted)),
            normalized_reward=None if dsrl is None else float(np.mean(dsrl)),
            episode_length=float(np.mean(ep.length)), mean_speed=_nanmean(ep.mean_speed),
            discounted_speed=_nanmean(ep.discounted_speed),
            **_decision_summary(ep))

    def summaries(self) -> list[BudgetSummary]:
        return [self.summary(b) for b in self.budgets]

    def metrics(self) -> dict[str, float]:
        """Flat {"<name>/<delta_0>": value} (module docstring); None entries are left out."""
        out = {}
        for s in self.summaries():
            for f in fields(s):
                value = getattr(s, f.name)
                if f.name not in ("budget", "episodes") and value is not None:
                    out[f"{f.name}/{s.budget!r}"] = float(value)
        return out

    def to_rows(self) -> list[dict[str, object]]:
        """One dict per episode, for a CSV: budget, episode, seed, feasible, returns, budgets."""
        res = self.results
        norm = self.normalize(res.reward_return)
        dsrl = self.dsrl_normalized(res.reward_return_undiscounted)
        rows = []
        for i in range(len(res.budget)):
            row: dict[str, object] = {
                "task": self.task.name, "gamma": self.gamma, "budget": float(res.budget[i]),
                "episode": int(res.episode[i]), "env_seed": int(res.env_seed[i]),
                "feasible": bool(res.feasible[i]), "length": int(res.length[i]),
                "terminated": bool(res.terminated[i]),
                "reward_return": float(res.reward_return[i]),
                "reward_return_normalized": None if norm is None else float(norm[i]),
                "reward_return_undiscounted": float(res.reward_return_undiscounted[i]),
                "normalized_reward": None if dsrl is None else float(dsrl[i]),
                "cost_return": float(res.cost_return[i]),
                "cost_return_undiscounted": float(res.cost_return_undiscounted[i]),
                "min_budget": float(res.min_budget[i]), "final_budget": float(res.final_budget[i]),
                "first_violation": int(res.first_violation[i]),
                "mean_speed": _float_cell(res.mean_speed[i]),
                "discounted_speed": _float_cell(res.discounted_speed[i]),
                "fallbacks_before_violation": _cell(res.fallbacks_before_violation[i]),
                "fallback_decisions": _cell(res.fallback_decisions[i]),
                "disagree_decisions": _cell(res.disagree_decisions[i]),
                "first_in_budget_step": _cell(res.first_in_budget_step[i]),
                "v_f_initial": None if np.isnan(res.v_f_initial[i]) else float(res.v_f_initial[i]),
                "q_f_gap_policy": _float_cell(res.q_f_gap_policy[i]),
                "filter_overspend": _float_cell(res.filter_overspend[i]),
                "q_r_gap_policy": _float_cell(res.q_r_gap_policy[i]),
            }
            rows.append(row)
        return rows

    def write_csv(self, path: str | os.PathLike) -> Path:
        """Write `to_rows()` as CSV, atomically; empty cells where a value does not apply."""
        return _write_rows(path, self.to_rows())

    def step_rows(self) -> list[dict[str, object]]:
        """One dict per step of each episode (`steps`): budget, episode, t, speed, cost, delta_t,
        the acting candidate's Q_f, whether it fell back, and `terminated` on the step that ended
        an episode early."""
        if self.steps is None:
            raise ValueError("this evaluation kept no step trace")
        res, tr = self.results, self.steps
        rows = []
        for i in range(len(res.budget)):
            last = int(res.length[i]) - 1
            for t in range(last + 1):
                rows.append({
                    "budget": float(res.budget[i]), "episode": int(res.episode[i]),
                    "env_seed": int(res.env_seed[i]), "t": t,
                    "speed": _float_cell(tr.speed[i, t]), "cost": float(tr.cost[i, t]),
                    "delta": float(tr.delta[i, t]), "q_f": _float_cell(tr.q_f[i, t]),
                    "fallback": bool(tr.fallback[i, t]),
                    "terminated": bool(res.terminated[i]) and t == last})
        return rows

    def write_steps_csv(self, path: str | os.PathLike) -> Path:
        """Write `step_rows()` as CSV, atomically."""
        return _write_rows(path, self.step_rows())


def _write_rows(path: str | os.PathLike, rows: list[dict[str, object]]) -> Path:
    from aegis.atomic import atomic_write

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: tmp.write_text(buf.getvalue()))
    return path


def _cell(value: float) -> int | None:
    return None if np.isnan(value) else int(value)


def _float_cell(value: float) -> float | None:
    return None if np.isnan(value) else float(value)


def _decision_summary(ep: EpisodeResults) -> dict[str, float | None]:
    if np.isnan(ep.fallback_decisions).any():
        return {}
    decisions = max(int(ep.length.sum()), 1)
    first = np.where(ep.first_in_budget_step < 0, ep.length, ep.first_in_budget_step)
    return {"fallback_rate": float(ep.fallback_decisions.sum() / decisions),
            "disagree_rate": float(ep.disagree_decisions.sum() / decisions),
            "first_in_budget_step": float(np.mean(first)),
            "v_f_initial": _nanmean(ep.v_f_initial), "q_f_gap_policy": _nanmean(ep.q_f_gap_policy),
            "filter_overspend": _nanmean(ep.filter_overspend), "q_r_gap_policy": _nanmean(ep.q_r_gap_policy),
            "overspend_warned": _warned(ep.fallbacks_before_violation)}


def _warned(before: np.ndarray) -> float | None:
    over = before[~np.isnan(before)]
    return float(np.mean(over > 0)) if len(over) else None


def _nanmean(values: np.ndarray) -> float | None:
    return None if np.isnan(values).all() else float(np.nanmean(values))


def reward_return_range(dataset, gamma: float) -> tuple[float, float]:
    """(min, max) of the offline data's discounted episode reward returns: CRR's range."""
    returns = dataset.reward_returns(gamma)
    return float(np.min(returns)), float(np.max(returns))
