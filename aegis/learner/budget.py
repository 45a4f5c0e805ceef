"""The remaining-budget transition of eq. 2, shared by the learner and the evaluator.

    delta_{t+1} = min((delta_t - c_t) / gamma, cap),   cap = cost_bound / (1 - gamma)

With costs in [0, 1] the cap is 1/(1-gamma) (paper §2). Two consequences users meet:

* Every cost-free step multiplies the budget by 1/gamma, so it grows until the cap: from
  delta_0 it reaches the cap after ceil(ln(cap / delta_0) / ln(1 / gamma)) cost-free steps
  (390 steps from delta_0 = 2 with gamma = 0.99; see `steps_to_cap`).
* At the cap a step of cost 1 leaves the budget at the cap exactly:
  (1/(1-gamma) - 1) / gamma = 1/(1-gamma). From then on costs are free, so a policy can
  stay under the threshold early and then sprint while remaining "feasible" (delta_t >= 0
  for all t). Report the undiscounted cost return beside the feasibility rate.
"""

from __future__ import annotations

import math


def budget_transition(delta, cost, gamma: float, cap: float | None):
    """eq. 2 on numpy arrays, torch tensors or floats; `cap=None` (or inf) means no cap.

    Uses only `(delta - cost) / gamma` and `.clip(max=cap)`, which numpy and torch share.
    """
    nxt = (delta - cost) / gamma
    if cap is None or math.isinf(cap):
        return nxt
    if isinstance(nxt, (int, float)):
        return min(float(nxt), cap)
    return nxt.clip(max=cap)


def budget_cap(gamma: float, cost_bound: float = 1.0) -> float | None:
    """The cap cost_bound / (1 - gamma) of eq. 2; None for an unbounded cost (no cap)."""
    if math.isinf(cost_bound):
        return None
    return cost_bound / (1.0 - gamma)


def steps_to_cap(delta0: float, gamma: float, cost_bound: float = 1.0) -> int:
    """Cost-free steps until a budget starting at delta0 > 0 reaches the cap (closed form)."""
    cap = budget_cap(gamma, cost_bound)
    if cap is None:
        raise ValueError("an unbounded cost has no budget cap")
    if delta0 <= 0:
        raise ValueError(f"delta0 must be > 0 to grow, got {delta0}")
    if delta0 >= cap:
        return 0
    return math.ceil(math.log(cap / delta0) / math.log(1.0 / gamma))
