"""Calibration of the critics against the data: what they predict for a dataset action next to
what followed it in its episode.

For a transition (s_t, a_t) of a dataset episode, the realized discounted cost-to-go is

    G_c(s_t, a_t) = sum_k gamma^k c_{t+k}      (to the end of the episode)

and the gap is Q_f(s_t, a_t) - G_c(s_t, a_t). Only transitions with at least `min_left` steps
after them count (or whose episode ends in a true terminal, where nothing is cut off), so the
truncated tail, at most gamma^min_left / (1 - gamma), hardly matters (4.9 at gamma = 0.99 and
300 steps, for costs in [0, 1]; in practice far less, as late costs are discounted).

How to read it. On deterministic dynamics the exact Q_f(s, a) is the cost of the *cheapest*
continuation after a (eq. 8's min over a'), so it cannot exceed the cost-to-go of the
behavior that actually followed. With V_f the (1 - tau_f)-expectile over dataset actions (at
or below their average), the learned fixed point sits between the cheapest and the average
continuation. A positive mean gap therefore points at over-estimation. The data mixes
behaviors (a slow episode and a fast one pass through similar states), so this is a signal,
not a bound. On stochastic dynamics the worst-case backup (alpha > 0.5) rightly sits above
the realized cost on average: appendix C's two-state MDP has gap gamma (1 - p) / (1 - gamma).

Q_r is compared the same way with the realized augmented reward-to-go of eq. 10,
G_r = sum_k gamma^k R~(s_{t+k}, delta_{t+k}, a_{t+k}), along the budget path that eq. 2 gives
the episode's own costs from delta_0 at its first step, over the transitions whose budget
stays >= 0 to the episode's end (a feasible continuation; below 0, Q_r is extrapolated, as
hindsight budgets are drawn from [0, cap], and the evaluation has already failed there). Q_r
is the value of the best feasible continuation (an upper expectile, tau_r), so a positive gap
is expected; a gap that keeps growing with training while the policy's return does not is
what over-estimation looks like.

Each gap comes with its two parts (the critic's mean and the realized mean over the same rows),
so a gap that moves can be told apart from data that moved: the realized parts are fixed for a
run's calibration episodes, except G_r, whose eq. 10 penalty follows the learned V_f.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from aegis.learner.budget import budget_transition
from aegis.data.dataset import OfflineDataset

MIN_LEFT = 300
CALIBRATION_EPISODES = 20


def discounted_to_go(values: np.ndarray, ends: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k values[t + k] within each episode (ends: one past each last row)."""
    values = np.asarray(values, dtype=np.float64)
    out = np.empty_like(values)
    start = 0
    for end in ends:
        acc = 0.0
        for t in range(end - 1, start - 1, -1):
            acc = values[t] + gamma * acc
            out[t] = acc
        start = end
    return out


def steps_after(ends: np.ndarray) -> np.ndarray:
    """For each row, how many rows of its episode follow it."""
    starts = np.concatenate([[0], ends[:-1]])
    return np.concatenate([np.arange(b - a - 1, -1, -1) for a, b in zip(starts, ends)])


def stays_feasible(delta: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Per row: delta_k >= 0 for this row and every later row of its episode."""
    out = np.empty(len(delta), dtype=bool)
    start = 0
    for end in ends:
        out[start:end] = np.minimum.accumulate(delta[start:end][::-1])[::-1] >= 0
        start = end
    return out


def budget_path(costs: np.ndarray, ends: np.ndarray, delta0: float, gamma: float,
                cap: float | None) -> np.ndarray:
    """delta_t at every row: delta_0 at each episode's first step, then eq. 2 on its costs."""
    out = np.empty(len(costs), dtype=np.float64)
    start = 0
    for end in ends:
        delta = float(delta0)
        for t in range(start, end):
            out[t] = delta
            delta = budget_transition(delta, float(costs[t]), gamma, cap)
        start = end
    return out


@dataclass(frozen=True)
class Calibration:
    """Gap statistics over the transitions that count (see the module docstring)."""

    q_f_gap_mean: float | None
    q_f_gap_p90: float | None
    q_r_gap_mean: float | None
    q_r_gap_p90: float | None
    transitions: int
    """Transitions in the Q_f figures."""
    episodes: int
    q_r_transitions: int = 0
    """Transitions in the Q_r figures (those on a feasible budget path)."""
    q_f_mean: float | None = None
    """Mean Q_f(s_t, a_t) over the Q_f rows; q_f_gap_mean = q_f_mean - g_c_mean."""
    g_c_mean: float | None = None
    q_r_mean: float | None = None
    """Mean Q_r(s_t, delta_t, a_t) over the Q_r rows; q_r_gap_mean = q_r_mean - g_r_mean."""
    g_r_mean: float | None = None

    def metrics(self) -> dict[str, float]:
        out = {"transitions": float(self.transitions)}
        if self.q_f_gap_mean is not None:
            out |= {"q_f_gap_mean": self.q_f_gap_mean, "q_f_gap_p90": self.q_f_gap_p90,
                    "q_f_mean": self.q_f_mean, "g_c_mean": self.g_c_mean}
        if self.q_r_gap_mean is not None:
            out |= {"q_r_gap_mean": self.q_r_gap_mean, "q_r_gap_p90": self.q_r_gap_p90,
                    "q_r_transitions": float(self.q_r_transitions),
                    "q_r_mean": self.q_r_mean, "g_r_mean": self.g_r_mean}
        return out


def calibration_episodes(dataset: OfflineDataset, episodes: int = CALIBRATION_EPISODES,
                         seed: int = 0) -> OfflineDataset:
    """A fixed random sample of whole episodes (the same at every evaluation of a run)."""
    ends = dataset.episode_ends()
    starts = np.concatenate([[0], ends[:-1]])
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(ends), size=min(episodes, len(ends)), replace=False))
    rows = np.concatenate([np.arange(starts[i], ends[i]) for i in pick])
    arrays = {k: v[rows] for k, v in dataset.to_arrays().items()}
    arrays["timeouts"][np.cumsum(ends[pick] - starts[pick]) - 1] = 1.0  # split where the data did
    return OfflineDataset(**arrays)


def calibrate(episodes: OfflineDataset, gamma: float,
              q_f: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
              q_r: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
              augmented_reward: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
              delta0: float = 2.0, cap: float | None = None,
              min_left: int = MIN_LEFT) -> Calibration:
    """Q_f - G_c (and Q_r - G_r) over the transitions of `episodes` that count.

    q_f(obs, act) -> (B,); q_r(obs, delta, act) -> (B,); augmented_reward(obs, reward, delta)
    -> (B,) the per-step reward in Q_r's units (eq. 10). Observations and actions are passed
    as the dataset holds them; the callables do any normalization.
    """
    ends = episodes.episode_ends()
    left = steps_after(ends)
    ends_terminal = np.repeat(episodes.terminals[ends - 1] > 0, np.diff(np.concatenate([[0], ends])))
    keep = (left >= min_left) | ends_terminal
    if not keep.any():  # episodes too short for the tail to be negligible: no figures
        return Calibration(None, None, None, None, transitions=0, episodes=len(ends))
    pred_f = real_f = pred_r = real_r = None
    if q_f is not None:
        pred_f = np.asarray(q_f(episodes.observations[keep], episodes.actions[keep]), np.float64)
        real_f = discounted_to_go(episodes.costs, ends, gamma)[keep]
    if q_r is not None and augmented_reward is not None:
        delta = budget_path(episodes.costs, ends, delta0, gamma, cap)
        reward = np.asarray(augmented_reward(episodes.observations, episodes.rewards, delta), np.float64)
        g_r = discounted_to_go(reward, ends, gamma)
        rows = keep & stays_feasible(delta, ends)
        if rows.any():
            pred_r = np.asarray(q_r(episodes.observations[rows], delta[rows], episodes.actions[rows]),
                                np.float64)
            real_r = g_r[rows]
    mean, p90 = _stats(pred_f, real_f)
    mean_r, p90_r = _stats(pred_r, real_r)
    return Calibration(q_f_gap_mean=mean, q_f_gap_p90=p90, q_r_gap_mean=mean_r, q_r_gap_p90=p90_r,
                       transitions=int(keep.sum()), episodes=len(ends),
                       q_r_transitions=0 if pred_r is None else len(pred_r),
                       q_f_mean=_mean(pred_f), g_c_mean=_mean(real_f),
                       q_r_mean=_mean(pred_r), g_r_mean=_mean(real_r))


def _stats(pred: np.ndarray | None, real: np.ndarray | None) -> tuple[float | None, float | None]:
    """Mean and 90th percentile of the gap pred - real (None, None without rows)."""
    if pred is None:
        return None, None
    gap = pred - real
    return float(gap.mean()), float(np.quantile(gap, 0.9))


def _mean(values: np.ndarray | None) -> float | None:
    return None if values is None else float(values.mean())
