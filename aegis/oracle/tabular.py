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


def expectile(values: np.ndarray, probs: np.ndarray, tau) -> np.ndarray:
    """The tau-expectile of discrete distributions along the last axis, exactly.

    m solves sum_j p_j |tau - 1{x_j < m}| (x_j - m) = 0: at tau = 0.5 the mean, as tau -> 1 the
    largest x_j with p_j > 0. Between two sorted support points the solution is a weighted
    mean, m = sum_j w_j p_j x_j / sum_j w_j p_j with w = 1 - tau below m and tau above; the
    one split whose m lands inside its own interval is the answer. `tau` may be an array that
    broadcasts against values[..., 0].
    """
    values = np.asarray(values, dtype=np.float64)
    probs = np.broadcast_to(np.asarray(probs, dtype=np.float64), values.shape)
    tau = np.asarray(tau, dtype=np.float64)[..., None]
    # Points without mass must not split the support: move them onto its smallest point.
    lowest = np.where(probs > 0, values, np.inf).min(-1, keepdims=True)
    values = np.where(probs > 0, values, lowest)
    order = np.argsort(values, axis=-1)
    x = np.take_along_axis(values, order, -1)
    p = np.take_along_axis(probs, order, -1)
    below_p, below_px = np.cumsum(p, -1), np.cumsum(p * x, -1)  # mass at or below x_k
    above_p, above_px = below_p[..., -1:] - below_p, below_px[..., -1:] - below_px
    m = ((1 - tau) * below_px + tau * above_px) / ((1 - tau) * below_p + tau * above_p)
    upper = np.concatenate([x[..., 1:], np.full_like(x[..., :1], np.inf)], -1)
    inside = (m >= x - 1e-12) & (m <= upper + 1e-12)
    k = np.argmax(inside, -1)[..., None]
    return np.take_along_axis(m, k, -1)[..., 0]


def min_value(q: np.ndarray) -> np.ndarray:
    """V_f(s) = min_a Q_f(s, a)  # eq. 8, 9"""
    return q.min(axis=-1)


def implicit_value(behavior: np.ndarray, level: float) -> ValueFn:
    """V_f(s) = the `level`-expectile of Q_f(s, a) over a ~ behavior(.|s) (eq. 15-17 at the
    fixed point). With AegisConfig's safe-leaning convention, level = 1 - tau_f."""
    return lambda q: expectile(q, behavior, level)


def feasibility_backup(q: np.ndarray, P: np.ndarray, C: np.ndarray, gamma: float,
                       value: ValueFn = min_value) -> np.ndarray:
    """T_f Q(s, a) = ess sup_{s' ~ P(.|s,a)} [C(s, a) + gamma V_f(s')]  # eq. 8"""
    v = value(q)[..., None, None, :]
    worst = np.where(P > 0, v, -np.inf).max(-1)
    return C + gamma * worst


def expectile_feasibility_backup(q: np.ndarray, P: np.ndarray, C: np.ndarray, gamma: float,
                                 alpha, value: ValueFn = min_value) -> np.ndarray:
    """T_f^alpha Q(s, a) = E^alpha_{s' ~ P(.|s,a)} [C(s, a) + gamma V_f(s')]  # eq. 9

    `alpha` may be an array of levels: q then carries a leading axis, one Q per level.
    """
    v = value(q)[..., None, None, :]
    targets = C[..., None] + gamma * v
    alpha = np.asarray(alpha, dtype=np.float64)
    return expectile(targets, P, alpha.reshape(alpha.shape + (1, 1)))


@dataclass(frozen=True)
class FeasibilitySolution:
    q_f: np.ndarray
    """Q_f (or Q_f^alpha), shape (S, A)."""
    v_f: np.ndarray
    """The value operator applied to q_f, shape (S,)."""
    iterations: int


def solve_feasibility(P: np.ndarray, C: np.ndarray, gamma: float, alpha=None,
                      value: ValueFn = min_value, tol: float = 1e-10,
                      max_iter: int = 100_000) -> FeasibilitySolution:
    """Iterate T_f (alpha None) or T_f^alpha from Q = 0 until the sup-norm change is below tol.

    With an array of alphas, every level is solved at once and q_f is (len(alpha), S, A).
    """
    P, C = _check_mdp(P, C, gamma)
    shape = () if alpha is None else np.shape(alpha)

    def backup(q):
        if alpha is None:
            return feasibility_backup(q, P, C, gamma, value)
        return expectile_feasibility_backup(q, P, C, gamma, alpha, value)

    q, iterations = fixed_point(backup, np.zeros(shape + C.shape), tol, max_iter, "feasibility")
    return FeasibilitySolution(q, value(q), iterations)


def fixed_point(backup: Callable[[np.ndarray], np.ndarray], start: np.ndarray, tol: float,
                max_iter: int, what: str) -> tuple[np.ndarray, int]:
    """Iterate `backup` from `start` until the sup-norm change is below tol: (value, iterations)."""
    x = start
    for i in range(1, max_iter + 1):
        nxt = backup(x)
        change = np.abs(nxt - x).max()
        x = nxt
        if change < tol:
            return x, i
    raise RuntimeError(f"{what} iteration did not converge in {max_iter} steps")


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
