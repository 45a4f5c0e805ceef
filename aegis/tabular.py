"""The exact oracle: feasibility critics of a finite MDP by value iteration (§3.3, §4.1).

A finite MDP is given as arrays P[s, a, s'] (transition probabilities), C[s, a] (costs in
[0, 1]) and gamma. `solve_feasibility` iterates the feasibility Bellman operator T_f (eq. 8),
or its alpha-expectile version T_f^alpha (eq. 9), to the fixed point. Both are gamma-contractions
in the sup norm (appendix B.4-B.5), so the iteration converges from any bounded start.

The neural critics learn V_f by an expectile over *dataset* actions rather than an exact min
(eq. 15-17); `implicit_value` is that operator, so the oracle can also give the exact fixed
point of what the learner optimizes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ValueFn = Callable[[np.ndarray], np.ndarray]


def expectile(values: np.ndarray, probs: np.ndarray, tau: float, iters: int = 200) -> np.ndarray:
    """The tau-expectile of discrete distributions, along the last axis.

    m solves sum_j p_j |tau - 1{x_j < m}| (x_j - m) = 0: at tau = 0.5 the mean, as tau -> 1 the
    largest x_j with p_j > 0. The left side is decreasing in m, so bisection finds it.
    """
    values = np.asarray(values, dtype=np.float64)
    probs = np.broadcast_to(np.asarray(probs, dtype=np.float64), values.shape)
    support = probs > 0
    lo = np.where(support, values, np.inf).min(-1)
    hi = np.where(support, values, -np.inf).max(-1)
    for _ in range(iters):
        m = 0.5 * (lo + hi)
        u = values - m[..., None]
        grad = (probs * np.abs(tau - (u < 0)) * u).sum(-1)
        lo, hi = np.where(grad > 0, m, lo), np.where(grad > 0, hi, m)
    return 0.5 * (lo + hi)


def min_value(q: np.ndarray) -> np.ndarray:
    """V_f(s) = min_a Q_f(s, a)  # eq. 8, 9"""
    return q.min(axis=1)


def implicit_value(behavior: np.ndarray, level: float) -> ValueFn:
    """V_f(s) = the `level`-expectile of Q_f(s, a) over a ~ behavior(.|s) (eq. 15-17 at the
    fixed point). With AegisConfig's safe-leaning convention, level = 1 - tau_f."""
    return lambda q: expectile(q, behavior, level)


def feasibility_backup(q: np.ndarray, P: np.ndarray, C: np.ndarray, gamma: float,
                       value: ValueFn = min_value) -> np.ndarray:
    """T_f Q(s, a) = ess sup_{s' ~ P(.|s,a)} [C(s, a) + gamma V_f(s')]  # eq. 8"""
    v = value(q)
    reachable = P > 0
    worst = np.where(reachable, v[None, None, :], -np.inf).max(-1)
    return C + gamma * worst


def expectile_feasibility_backup(q: np.ndarray, P: np.ndarray, C: np.ndarray, gamma: float,
                                 alpha: float, value: ValueFn = min_value) -> np.ndarray:
    """T_f^alpha Q(s, a) = E^alpha_{s' ~ P(.|s,a)} [C(s, a) + gamma V_f(s')]  # eq. 9"""
    v = value(q)
    targets = C[..., None] + gamma * np.broadcast_to(v, P.shape)
    return expectile(targets, P, alpha)


@dataclass(frozen=True)
class FeasibilitySolution:
    q_f: np.ndarray
    """Q_f (or Q_f^alpha), shape (S, A)."""
    v_f: np.ndarray
    """The value operator applied to q_f, shape (S,)."""
    iterations: int


def solve_feasibility(P: np.ndarray, C: np.ndarray, gamma: float, alpha: float | None = None,
                      value: ValueFn = min_value, tol: float = 1e-10,
                      max_iter: int = 100_000) -> FeasibilitySolution:
    """Iterate T_f (alpha None) or T_f^alpha from Q = 0 until the sup-norm change is below tol."""
    P, C = _check_mdp(P, C, gamma)
    q = np.zeros_like(C)
    for i in range(1, max_iter + 1):
        if alpha is None:
            nxt = feasibility_backup(q, P, C, gamma, value)
        else:
            nxt = expectile_feasibility_backup(q, P, C, gamma, alpha, value)
        change = np.abs(nxt - q).max()
        q = nxt
        if change < tol:
            return FeasibilitySolution(q, value(q), i)
    raise RuntimeError(f"feasibility iteration did not converge in {max_iter} steps")


def two_state_mdp(p: float) -> tuple[np.ndarray, np.ndarray]:
    """Appendix C: states {H, T}, one action, s' = T with probability p from either state,
    C(H) = 0 and C(T) = 1. Returns (P, C) with H = 0, T = 1."""
    P = np.array([[[1 - p, p]], [[1 - p, p]]], dtype=np.float64)
    C = np.array([[0.0], [1.0]])
    return P, C


def two_state_closed_form(p: float, gamma: float) -> dict[str, float]:
    """Appendix C's exact answers: Q_f(H) = gamma/(1-gamma), Q_f(T) = 1/(1-gamma), and at
    alpha = 0.5 the expected backup gives Q_f^0.5(H) = p gamma/(1-gamma)."""
    return {"q_f_H": gamma / (1 - gamma), "q_f_T": 1 / (1 - gamma),
            "q_half_H": p * gamma / (1 - gamma), "q_half_T": 1 + p * gamma / (1 - gamma)}


def _check_mdp(P: np.ndarray, C: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    P, C = np.asarray(P, dtype=np.float64), np.asarray(C, dtype=np.float64)
    if P.ndim != 3 or P.shape[0] != P.shape[2] or P.shape[:2] != C.shape:
        raise ValueError(f"P must be (S, A, S) and C (S, A); got {P.shape} and {C.shape}")
    if not np.allclose(P.sum(-1), 1.0) or (P < 0).any():
        raise ValueError("each P[s, a, :] must be a probability distribution")
    if not 0 < gamma < 1:
        raise ValueError(f"gamma must lie in (0, 1), got {gamma}")
    return P, C
