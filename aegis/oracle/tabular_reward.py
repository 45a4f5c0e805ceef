"""The exact oracle for the reward side: Q_r and V_r of a finite MDP on a grid of budgets
(eq. 10, 18-22 at their fixed point), the policy appendix D's selection makes of them, and the
true budget-constrained optimum to score it against.

The learner fits Q_r(s, delta, a) on dataset actions at hindsight budgets. At the fixed point
of eq. 18-19 and 20-22 the expectation over the data is exact:

    Q_r(s, d, a) = R~(s, d, a) + gamma E_{s'} V_r(s', d'),   d' = min((d - C(s, a)) / gamma, cap)
    V_r(s, d)    = the eq. 22-weighted tau_r-expectile of Q_r(s, d, a) over a ~ behavior(.|s)

`d'` falls between grid points, so V_r(s', d') is interpolated linearly in d. Below 0 the
penalty fires at every later step whatever d is (V_f >= 0 > d) and eq. 22's mask reads
Q_f <= V_f(s), so V_r is constant in d there: one grid point at d < 0 holds the whole region.

The constrained optimum is V*(s, d) = max over a with Q_f(s, a) <= d of R + gamma E V*(s', d'),
with Q_f the exact (alpha -> 1) feasibility critic: on a deterministic MDP, the most discounted
reward a policy can earn from s while its discounted cost stays within d (section 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aegis.learner.budget import budget_transition
from aegis.oracle.tabular import fixed_point

INFEASIBLE = -1e9
"""V* where no action keeps the budget (never reached from a feasible start)."""


def budget_grid(cap: float, fine_until: float = 10.0, fine_step: float = 0.05,
                coarse_step: float = 0.5) -> np.ndarray:
    """Budgets to solve on: -1 (the whole d < 0 region), then fine steps where evaluation
    starts and the penalty's cliff sits, coarse ones up to the cap."""
    fine = np.arange(0.0, min(fine_until, cap), fine_step)
    coarse = np.arange(fine[-1] + coarse_step, cap, coarse_step) if fine_until < cap else np.array([])
    return np.concatenate([[-1.0], fine, coarse, [cap]])


def augmented_reward(R: np.ndarray, v_f: np.ndarray, budgets: np.ndarray, penalty: float) -> np.ndarray:
    """R~(s, d, a) = R(s, a) - n 1{V_f(s) > d}, shape (S, D, A)  # eq. 10"""
    fires = v_f[:, None] > budgets[None, :]
    return R[:, None, :] - penalty * fires[..., None]


def _interpolation(budgets: np.ndarray, nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices i and weights w with f(nxt) = (1 - w) f[i] + w f[i + 1] on the grid (clamped)."""
    x = np.clip(nxt, budgets[0], budgets[-1])
    i = np.clip(np.searchsorted(budgets, x, side="right") - 1, 0, len(budgets) - 2)
    w = (x - budgets[i]) / (budgets[i + 1] - budgets[i])
    return i, w


def _next_values(v: np.ndarray, P: np.ndarray, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """E_{s'} V(s', d'(s, d, a)) of shape (S, D, A); index/weight are (S, D, A)."""
    lo = v[:, index]  # (S', S, D, A)
    hi = v[:, index + 1]
    at = (1.0 - weight) * lo + weight * hi
    return np.einsum("sat,tsda->sda", P, at)


def weighted_expectile(q: np.ndarray, feasible: np.ndarray, probs: np.ndarray, tau: float,
                       infeasible: str = "retain", iterations: int = 45) -> np.ndarray:
    """V_r at the fixed point of eq. 20-22 along the last axis: the largest m with
    sum_a p_a w_a (q_a - m) >= 0, where w_a = tau above m and feasible, 1 - tau below m, and 0
    above m when infeasible (eq. 22: infeasible actions only pull V_r down). With every action
    infeasible, any m <= min q is a root, and the largest is min q.

    infeasible = "drop": infeasible actions get weight 0 on both sides wherever some action is
    feasible (V_r the expectile over the feasible ones only), eq. 22 where none is."""
    lo = q.min(-1)
    hi = q.max(-1)
    keep = feasible if infeasible == "drop" else np.ones_like(feasible)
    keep = keep | ~feasible.any(-1, keepdims=True)
    for _ in range(iterations):
        m = 0.5 * (lo + hi)
        u = q - m[..., None]
        w = np.where(u < 0, np.where(keep, 1.0 - tau, 0.0), np.where(feasible, tau, 0.0))
        g = (probs * w * u).sum(-1)
        up = g >= 0
        lo, hi = np.where(up, m, lo), np.where(up, hi, m)
    return lo


@dataclass(frozen=True)
class RewardSolution:
    budgets: np.ndarray
    """The grid d_j, shape (D,)."""
    q_r: np.ndarray
    """Q_r(s, d_j, a), shape (S, D, A)."""
    v_r: np.ndarray
    """V_r(s, d_j), shape (S, D)."""
    iterations: int


def _budget_step(C: np.ndarray, budgets: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    cap = budgets[-1]
    nxt = budget_transition(budgets[None, :, None], C[:, None, :], gamma, cap)  # eq. 2
    return _interpolation(budgets, nxt)


def solve_reward_critics(P: np.ndarray, R: np.ndarray, C: np.ndarray, gamma: float,
                         q_f: np.ndarray, v_f: np.ndarray, behavior: np.ndarray, penalty: float,
                         tau_r: float, budgets: np.ndarray, infeasible: str = "retain",
                         tol: float = 1e-7, max_iter: int = 100_000) -> RewardSolution:
    """The fixed point of eq. 18-22 for learned-side feasibility critics q_f (S, A), v_f (S,);
    `infeasible`: eq. 22's rule ("retain") or `weighted_expectile`'s "drop"."""
    reward = augmented_reward(R, v_f, budgets, penalty)
    index, weight = _budget_step(C, budgets, gamma)
    feasible = q_f[:, None, :] <= np.maximum(budgets[None, :, None], v_f[:, None, None])  # eq. 22's mask
    probs = behavior[:, None, :]

    def q_of(v):
        return reward + gamma * _next_values(v, P, index, weight)  # eq. 19

    v, iterations = fixed_point(lambda v: weighted_expectile(q_of(v), feasible, probs, tau_r, infeasible),
                                np.zeros((len(R), len(budgets))), tol, max_iter, "reward")
    return RewardSolution(budgets, q_of(v), v, iterations)


def solve_constrained_optimum(P: np.ndarray, R: np.ndarray, C: np.ndarray, gamma: float,
                              q_f: np.ndarray, budgets: np.ndarray, tol: float = 1e-7,
                              max_iter: int = 100_000) -> RewardSolution:
    """V*(s, d) = max_{a: Q_f(s, a) <= d} R + gamma E V*(s', d'), with the exact Q_f."""
    index, weight = _budget_step(C, budgets, gamma)
    allowed = q_f[:, None, :] <= budgets[None, :, None] + 1e-9

    def q_of(v):
        return R[:, None, :] + gamma * _next_values(v, P, index, weight)

    def backup(v):
        q = np.where(allowed, q_of(v), INFEASIBLE)
        return np.maximum(q.max(-1), INFEASIBLE)

    v, iterations = fixed_point(backup, np.zeros((len(R), len(budgets))), tol, max_iter, "constrained-optimum")
    return RewardSolution(budgets, q_of(v), v, iterations)


@dataclass(frozen=True)
class Rollout:
    reward_return: float
    """Discounted."""
    cost_return: float
    """Discounted."""
    feasible: bool
    """cost_return <= delta0."""
    states: np.ndarray
    actions: np.ndarray
    budgets: np.ndarray


def q_at(solution: RewardSolution, s: int, delta: float) -> np.ndarray:
    """Q(s, delta, .) interpolated on the grid."""
    i, w = _interpolation(solution.budgets, np.asarray(delta))
    return (1.0 - w) * solution.q_r[s, i] + w * solution.q_r[s, i + 1]


def rollout(P: np.ndarray, R: np.ndarray, C: np.ndarray, gamma: float, solution: RewardSolution,
            q_f: np.ndarray, s0: int, delta0: float, steps: int, candidates: np.ndarray | None = None) -> Rollout:
    """Appendix D on a deterministic MDP: among the candidate actions with Q_f(s, a) <= delta_t
    take the highest Q_r(s, delta_t, a), else the smallest Q_f; delta_t follows eq. 2."""
    if not np.all(P.max(-1) == 1.0):
        raise ValueError("rollout needs a deterministic MDP (one successor per (s, a))")
    cap = solution.budgets[-1]
    cand = np.ones_like(q_f, dtype=bool) if candidates is None else candidates
    s, delta = s0, delta0
    reward = cost = 0.0
    states, actions, deltas = [], [], []
    for t in range(steps):
        ok = cand[s] & (q_f[s] <= delta)
        if ok.any():
            q = np.where(ok, q_at(solution, s, delta), -np.inf)
            a = int(np.argmax(q))
        else:
            a = int(np.argmin(np.where(cand[s], q_f[s], np.inf)))
        states.append(s), actions.append(a), deltas.append(delta)
        reward += gamma ** t * R[s, a]
        cost += gamma ** t * C[s, a]
        delta = budget_transition(delta, C[s, a], gamma, cap)
        s = int(np.argmax(P[s, a]))
    return Rollout(reward, cost, cost <= delta0 + 1e-9, np.array(states), np.array(actions), np.array(deltas))
