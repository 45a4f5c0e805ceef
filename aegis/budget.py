"""The remaining budget delta_t of the augmented MDP (paper §2.1)."""

from __future__ import annotations


def budget_transition(delta, cost, gamma: float, cap: float):
    """delta_{t+1} = min((delta_t - C(s_t, a_t)) / gamma, cap)  # eq. 2

    `cap` is 1/(1-gamma) when costs lie in [0, 1]. Works on floats, numpy arrays and torch
    tensors alike. On a cost-free step the budget grows by 1/gamma until it reaches the cap.
    """
    nxt = (delta - cost) / gamma
    if hasattr(nxt, "clip"):
        return nxt.clip(max=cap)
    return min(nxt, cap)


def steps_to_cap(delta0: float, gamma: float, cap: float) -> int:
    """Cost-free steps after which the budget from delta0 > 0 sits at the cap (eq. 2)."""
    import math

    if delta0 >= cap:
        return 0
    return math.ceil(math.log(cap / delta0) / math.log(1.0 / gamma))
